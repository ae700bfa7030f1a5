"""User extensions of the command line (docs/extending.md): modules that register controllers,
plant presets, observations or training algorithms when they are imported.

Three ways name them, loaded in this order before a command reads a config or a registry:

- the entry-point group ``optocool.plugins`` of any installed package (``[project.entry-points.
  "optocool.plugins"] my_ext = "my_ext"`` in its pyproject.toml): the module is imported (an entry
  point naming a function, ``my_ext:setup``, is called with no arguments);
- ``$OPTOCOOL_PLUGINS``: module names or ``.py`` files, separated by ``os.pathsep`` (``:``);
- ``optocool --plugin MODULE_OR_FILE`` (repeatable, before or after the subcommand).

A module name is searched for in the current folder first (as ``python -m`` does), a file is
imported under its stem's name. Every plugin loaded is recorded in ``$OPTOCOOL_PLUGINS``, so that
the worker processes a command spawns (rollout pools, sweep and study trials) load the same ones
(:func:`load_inherited`). A plugin that fails to import is a :class:`PluginError`: one line naming
it and the reason (exit status 2).
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

#: the entry-point group scanned at start
GROUP = "optocool.plugins"
#: the environment variable naming further plugins (and the ones loaded, for child processes)
ENV = "OPTOCOOL_PLUGINS"

#: the plugins loaded in this process, by the name they were given (module, file or entry point)
LOADED: dict[str, object] = {}


class PluginError(Exception):
    """A plugin could not be loaded (the message names it and why)."""


def _reason(e: BaseException) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())


def load_module(spec: str, where: str = "--plugin") -> object:
    """Import one plugin: a module name or a path to a ``.py`` file (once per process)."""
    spec = spec.strip()
    if spec in LOADED:
        return LOADED[spec]
    if not spec:
        raise PluginError(f"{where}: empty plugin name (give a module name or a path/to/file.py)")
    try:
        if spec.endswith(".py") or os.sep in spec:
            module = _load_file(Path(spec), where)
        else:
            cwd = os.getcwd()
            added = cwd not in sys.path and "" not in sys.path
            if added:  # the current folder first, as `python -m` has it (during this import only)
                sys.path.insert(0, cwd)
            try:
                module = importlib.import_module(spec)
            finally:
                if added and cwd in sys.path:
                    sys.path.remove(cwd)
    except PluginError:
        raise
    except (Exception, SystemExit) as e:  # a plugin's own failure, whatever it is: one line naming it
        raise PluginError(f"plugin {spec!r} ({where}) failed to load: {_reason(e)}") from None
    LOADED[spec] = module
    _record(spec)
    return module


def _load_file(path: Path, where: str) -> object:
    import importlib.util

    if not path.is_file():
        raise PluginError(f"plugin {str(path)!r} ({where}): no such file (give a module name or a path/to/file.py)")
    name = path.stem
    if not name.isidentifier():
        raise PluginError(f"plugin {str(path)!r} ({where}): the file's name must be a Python identifier")
    have = sys.modules.get(name)
    if have is not None:  # imported already: the same file (a worker, a second name for it), or refused
        if Path(getattr(have, "__file__", "") or "").resolve() == path.resolve():
            return have
        raise PluginError(
            f"plugin {str(path)!r} ({where}): a module named {name!r} is imported already (rename the file)"
        )
    spec = importlib.util.spec_from_file_location(name, path.resolve())
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # classes defined there pickle by this name (worker processes)
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return module


def load_entry_points() -> list[str]:
    """Import (or call) every entry point of the group :data:`GROUP`; their names."""
    from importlib.metadata import entry_points

    names = []
    for ep in entry_points(group=GROUP):
        key = f"entry point {ep.name} = {ep.value}"
        if key in LOADED:
            continue
        try:
            obj = ep.load()
            if callable(obj) and not isinstance(obj, type(sys)):
                obj()
        except (Exception, SystemExit) as e:
            raise PluginError(
                f"plugin {ep.name!r} (entry point {GROUP!r}: {ep.value}"
                + (f", package {ep.dist.name}" if getattr(ep, "dist", None) else "")
                + f") failed to load: {_reason(e)} (fix or uninstall that package)"
            ) from None
        LOADED[key] = obj
        names.append(ep.name)
    return names


def _from_env() -> list[str]:
    return [s for s in os.environ.get(ENV, "").split(os.pathsep) if s.strip()]


def _record(spec: str) -> None:
    """Name ``spec`` in $OPTOCOOL_PLUGINS (a file by its absolute path) for child processes."""
    if spec.endswith(".py") or os.sep in spec:
        spec = str(Path(spec).resolve())
    have = _from_env()
    if spec not in have:
        os.environ[ENV] = os.pathsep.join([*have, spec])


def load_plugins(modules=()) -> None:
    """At a command's start: the entry points, then $OPTOCOOL_PLUGINS, then ``modules`` (--plugin)."""
    load_entry_points()
    for spec in _from_env():
        load_module(spec, where=f"${ENV}")
    for spec in modules:
        load_module(spec)


def load_inherited() -> None:
    """In a worker process: the plugins its parent loaded (entry points and $OPTOCOOL_PLUGINS)."""
    load_plugins()


def plugin_args(argv: list[str]) -> list[str]:
    """The values of every ``--plugin X`` / ``--plugin=X`` in ``argv`` (before or after the
    subcommand), read before the parser is built, so that the parser's help lists what they add."""
    out = []
    it = iter(range(len(argv)))
    for i in it:
        arg = argv[i]
        if arg == "--":
            break
        if arg == "--plugin":
            if i + 1 >= len(argv):
                raise PluginError("--plugin: give a module name or a path/to/file.py")
            out.append(argv[i + 1])
            next(it, None)
        elif arg.startswith("--plugin="):
            out.append(arg.split("=", 1)[1])
    return out
