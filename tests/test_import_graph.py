"""The import graph of both packages (optocool, optocool_plant), read with ast from the source files:
no cycles, no import that runs upward across the layers, no ``_private`` name taken from another module.

Layers, lowest first (a module may import its own layer and the ones below)::

    plant        optocool_plant: the physics core, its parameters, the slave, the FMU build
    config       optocool.config: the experiment's dataclasses (and the declarations it validates against)
    fmi          FMI access: optocool.fmi (the one module with raw FMI calls), the worker processes, the FMU files
    env          the batched cooling episodes, the Gymnasium/SB3 environments, the policies, the rollout engine
    agents       the controllers (baselines, limits) and the training (engine, algorithms, checkpoints)
    studies      evaluation, comparisons, reports, plots, sweeps
    cli          the command line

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

#: layer of every module, lowest first. A new module must be placed here (the test says so).
LAYERS: dict[str, tuple[str, ...]] = {
    "plant": (
        "optocool_plant",
        "optocool_plant.params",
        "optocool_plant.core",
        "optocool_plant.variables",
        "optocool_plant.state",
        "optocool_plant.slave",
        "optocool_plant.build",
    ),
    "config": (
        "optocool",
        "optocool.config",
        "optocool.machine",
        "optocool.loading",
        "optocool.files",
        "optocool.observations",
        "optocool.progress",
        "optocool.plugins",
        # leaf modules (they import nothing from optocool) that the config validates against
        # (train.algorithm) or the environments use (the rewards); their folder is training/
        "optocool.training",
        "optocool.training.algorithms",
        "optocool.training.returns",
    ),
    "fmi": (
        "optocool.fmi",
        "optocool.fmus",
        "optocool.parallel",
        "optocool.noise_file",
    ),
    "env": (
        "optocool.kalman",
        "optocool.env",
        "optocool.policy",
        "optocool.envs",
        "optocool.envs.gym_env",
        "optocool.envs.sb3",
        "optocool.controllers",
        "optocool.controllers.rollout",
    ),
    "agents": (
        "optocool.controllers.limits",
        "optocool.controllers.theory",
        "optocool.controllers.baselines",
        "optocool.controllers.tuning",
        "optocool.controllers.dp",
        "optocool.controllers.registry",
        "optocool.controllers.model_error",
        "optocool.controllers.identify",
        "optocool.training.guard",
        "optocool.training.runfolder",
        "optocool.training.checkpoint",
        "optocool.training.engine",
        "optocool.training.reinforce",
        "optocool.training.ppo",
        "optocool.training.warmstart",
    ),
    "studies": (
        "optocool.studies",
        "optocool.studies.evaluate",
        "optocool.studies.report",
        "optocool.studies.plots",
        "optocool.studies.compare",
        "optocool.studies.seeds",
        "optocool.studies.thermalization",
        "optocool.studies.sweep",
        "optocool.studies.ablation",
        "optocool.studies.fmu_docs",
        "optocool.studies.cross_terms",
        "optocool.studies.scaling",
        "optocool.studies.robustness",
    ),
    "cli": ("optocool.cli", "optocool.__main__"),
}
#: leaf modules placed below their folder's layer: they may import nothing from the packages
LEAVES = (
    "optocool.files",
    "optocool.observations",
    "optocool.progress",
    "optocool.training",
    "optocool.training.algorithms",
    "optocool.training.returns",
)

RANK = {m: i for i, mods in enumerate(LAYERS.values()) for m in mods}
LAYER_NAME = {m: name for name, mods in LAYERS.items() for m in mods}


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


def algorithm_modules() -> set[str]:
    """The modules of the ALGORITHMS table's "module:Class" rows (read with ast, not imported)."""
    tree = ast.parse(MODULES["optocool.training.algorithms"].read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and [t.id for t in node.targets if isinstance(t, ast.Name)] == ["ALGORITHMS"]:
            return {v.split(":")[0] for v in ast.literal_eval(node.value).values()}
    raise AssertionError("no ALGORITHMS table in optocool.training.algorithms")


# the engine imports the table's classes by name (optocool.training.engine.algorithm_class)
GRAPH["optocool.training.engine"][0].update(algorithm_modules())


def test_every_module_has_a_layer_and_the_layers_name_real_modules():
    assert sorted(set(MODULES) - set(RANK)) == [], "place these modules in LAYERS"
    assert sorted(set(RANK) - set(MODULES)) == [], "LAYERS names modules that do not exist"
    assert len(RANK) == sum(len(v) for v in LAYERS.values()), "a module is placed twice"


def test_no_import_runs_upward_across_the_layers():
    bad = [
        f"{m} ({LAYER_NAME[m]}) imports {d} ({LAYER_NAME[d]})"
        for m, (deps, _) in GRAPH.items()
        for d in sorted(deps)
        if RANK[d] > RANK[m]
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
