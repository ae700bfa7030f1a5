"""The import graph of both packages (optocool, optocool_plant), read with ast from the source files:
no cycles, no import that runs upward across the layers, no ``_private`` name taken from another module.

The folders are the layers: a module's layer is the folder it lives in, lowest first (a module may
import its own layer and the ones below)::

    optocool_plant/           plant     the physics core, its parameters, the slave, the FMU build
    optocool/*.py             core      the schema and its loading, FMI access, the batched episodes, the
                                        policies, the rollout engine, the algorithm table, the returns
    optocool/envs/            envs      the Gymnasium/SB3 environments
    optocool/controllers/     controllers  the baseline controllers, their tuning, the limits
    optocool/training/        training  the engine, the algorithms, checkpoints (and a learned controller)
    optocool/studies/         studies   evaluation, comparisons, reports, plots, sweeps
    optocool/cli/             cli       the command line

A package's ``__main__`` (``python -m optocool``) is its entry point: it runs the command line and
nothing imports it, so it stands in the top layer wherever its file is.

Every import counts: module level and inside functions, ``import a.b`` and ``from a import b``
(relative ones resolved). Importing ``a.b.c`` also runs the packages ``a`` and ``a.b``, so it is an
import of them too (a package ``__init__`` that imports upward makes every module import upward).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

PACKAGES = ("optocool_plant", "optocool")

#: the layers, lowest first: layer name -> the package (folder) whose modules it holds. A module
#: belongs to the deepest of these packages that contains it; a new folder must be placed here.
LAYERS: dict[str, str] = {
    "plant": "optocool_plant",
    "core": "optocool",
    "envs": "optocool.envs",
    "controllers": "optocool.controllers",
    "training": "optocool.training",
    "studies": "optocool.studies",
    "cli": "optocool.cli",
}
#: modules that import nothing from the packages (the config validates against them, or they size
#: its memory estimate: they stay torch-free leaves)
LEAVES = (
    "optocool.files",
    "optocool.policy_spec",
    "optocool.buffers",
    "optocool.observations",
    "optocool.progress",
    "optocool.algorithms",
    "optocool.returns",
)


def package_modules() -> dict[str, Path]:
    """module name -> source file, for every .py file of both packages (found without importing them)."""
    out = {}
    for pkg in PACKAGES:
        spec = importlib.util.find_spec(pkg)
        for root in spec.submodule_search_locations:
            root = Path(root)
            for f in sorted(root.rglob("*.py")):
                rel = f.relative_to(root).with_suffix("")
                parts = [pkg, *rel.parts]
                if parts[-1] == "__init__":
                    parts.pop()
                if all(p.isidentifier() for p in parts):
                    out[".".join(parts)] = f
    return out


MODULES = package_modules()


def _is_package(mod: str) -> bool:
    return MODULES[mod].name == "__init__.py"


def folder_of(mod: str) -> str:
    """The package (folder) a module's file lives in: itself for a package ``__init__``."""
    return mod if _is_package(mod) else mod.rpartition(".")[0]


def layer_of(mod: str) -> str:
    """The layer of a module: its folder's, or the top one for a ``__main__`` (an entry point)."""
    if mod.rpartition(".")[2] == "__main__":
        return list(LAYERS)[-1]
    folder = folder_of(mod)
    by_package = {pkg: name for name, pkg in LAYERS.items()}
    while folder not in by_package:
        assert "." in folder, f"{mod}: its folder is not a layer (place it in LAYERS)"
        folder = folder.rpartition(".")[0]
    return by_package[folder]


RANK = {name: i for i, name in enumerate(LAYERS)}


def _ours(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def _with_parents(mod: str, importer: str = "") -> list[str]:
    """``a.b.c`` -> [a, a.b, a.b.c]: what importing it runs (the parts that are our modules), except
    the packages of ``importer`` itself (they are loaded before it: not a dependency it chose)."""
    parts = mod.split(".")
    own = set(_with_parents(importer)) if importer else set()
    return [
        m for m in (".".join(parts[: i + 1]) for i in range(len(parts))) if m in MODULES and (m == mod or m not in own)
    ]


def _resolve(mod: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    pkg = mod if _is_package(mod) else mod.rpartition(".")[0]
    base = pkg.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(mod: str) -> tuple[set[str], list[str]]:
    """(the modules of our packages that ``mod`` imports, its imports of _private names from others)."""
    tree = ast.parse(MODULES[mod].read_text(), str(MODULES[mod]))
    deps: set[str] = set()
    private: list[str] = []
    aliases: dict[str, str] = {}  # local name -> our module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if _ours(a.name):
                    deps.update(_with_parents(a.name, mod))
                    if a.asname:
                        aliases[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            src = _resolve(mod, node)
            if not _ours(src):
                continue
            deps.update(_with_parents(src, mod))
            for a in node.names:
                sub = f"{src}.{a.name}"
                if sub in MODULES:  # from pkg import module
                    deps.add(sub)
                    aliases[a.asname or a.name] = sub
                elif a.name.startswith("_") and not a.name.startswith("__"):
                    private.append(f"{mod} imports {src}.{a.name} (line {node.lineno})")
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and aliases[node.value.id] != mod
        ):
            private.append(f"{mod} uses {aliases[node.value.id]}.{node.attr} (line {node.lineno})")
    deps.discard(mod)
    return deps, private


GRAPH = {m: imports_of(m) for m in MODULES}


def test_every_folder_is_a_layer_and_the_layers_name_real_packages():
    folders = {folder_of(m) for m in MODULES}
    assert sorted(folders - set(LAYERS.values())) == [], "place these folders in LAYERS"
    assert sorted(set(LAYERS.values()) - folders) == [], "LAYERS names packages that do not exist"


def test_no_import_runs_upward_across_the_layers():
    bad = [
        f"{m} ({layer_of(m)}) imports {d} ({layer_of(d)})"
        for m, (deps, _) in GRAPH.items()
        for d in sorted(deps)
        if RANK[layer_of(d)] > RANK[layer_of(m)]
    ]
    assert bad == []


def test_the_leaf_modules_import_nothing_of_the_packages():
    assert {m: sorted(GRAPH[m][0]) for m in LEAVES} == {m: [] for m in LEAVES}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_the_import_graph_has_no_cycle():
    graph = {m: deps for m, (deps, _) in GRAPH.items()}
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_no_private_name_is_imported_from_another_module():
    assert [p for _, (_, private) in GRAPH.items() for p in private] == []


def test_importing_the_package_loads_neither_gymnasium_nor_torch():
    """``import optocool.config`` (what every command imports first) stays light."""
    import subprocess
    import sys

    code = "import sys, optocool.config; print(sorted(m for m in ('gymnasium', 'torch') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize(
    "graph, cycle",
    [
        ({"a": {"b"}, "b": {"c"}, "c": set()}, None),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
        ({"a": {"a"}}, ["a", "a"]),
        ({"a": {"b", "c"}, "b": {"c"}, "c": {"b"}}, ["b", "c", "b"]),
    ],
)
def test_the_cycle_finder_on_small_graphs(graph, cycle):
    assert find_cycle(graph) == cycle
