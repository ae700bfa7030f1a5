"""The plant FMU files the agent steps: build one, or reuse the one a config needs if it is up to date.

Both wrap :mod:`optocool_plant.build` for the command line, the sweep's trials and the Gymnasium
environments (one place; errors are one-line :class:`~optocool.config.ConfigError`\\ s or
:class:`~optocool.fmi.FMUError`\\ s). The FMU a config needs for ``batch`` trajectories is
``cfg.fmu_path(batch)`` in the FMU folder (:func:`optocool_plant.build.fmu_dir`) unless ``out`` names another.
"""

from __future__ import annotations

from pathlib import Path

from optocool.config import ConfigError


def build_fmu(
    preset: str = "four_mode_linear",
    batch: int = 1,
    out=None,
    quiet: bool = False,
    binary: str = "native",
    modes: int | None = None,
) -> Path:
    """:func:`optocool_plant.build.build_fmu` with its errors as ConfigError (one line, exit 2)."""
    from optocool_plant.build import BuildError
    from optocool_plant.build import build_fmu as plant_build_fmu

    try:
        return plant_build_fmu(preset, batch, out, quiet=quiet, binary=binary, modes=modes)
    except BuildError as e:
        raise ConfigError(str(e)) from None


def ensure_fmu(cfg, batch: int, out=None, quiet: bool = False) -> Path:
    """The FMU of this config's preset for ``batch`` trajectories in the FMU folder ``out`` (default
    :func:`optocool_plant.build.fmu_dir`), built there unless a usable one exists (missing, stale or
    damaged: rebuilt). Safe when several processes (sweep trials) need FMUs at once: an exclusive
    lock on the folder itself (no lock file left behind) lets one build while the others wait and
    then find it."""
    import fcntl
    import os
    import sys

    from optocool.fmi import FMUError, FMUInstance

    path = cfg.fmu_path(batch) if out is None else Path(out) / cfg.fmu_path(batch).name
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        if path.is_file():
            try:
                FMUInstance(path).close()
                return path
            except Exception as e:  # a stale core: rebuilt quietly; a damaged or foreign file: with a notice
                if not (isinstance(e, FMUError) and str(e).startswith("stale FMU")):
                    why = " ".join(str(e).split()).removeprefix(f"{path}: ").removeprefix(f"{path} ").split(";")[0]
                    print(f"note: {path} is damaged ({why[:200]}); rebuilding it", file=sys.stderr)
        return build_fmu(cfg.preset, batch, out=path.parent, quiet=quiet, modes=cfg.plant.n_modes)
    finally:
        os.close(fd)  # releases the lock
