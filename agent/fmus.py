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
    """Build the FMU a config needs unless an up-to-date one exists; returns its path.

    ``out`` is the FMU folder (default :func:`optocool_plant.build.fmu_dir`, ``cfg.fmu_path``). Safe
    when several processes (sweep trials) need the same FMU at once: an exclusive lock on
    ``<fmu>.lock`` lets one build it while the others wait and then find it.
    """
    import fcntl

    from optocool.fmi import FMUError, FMUInstance

    path = cfg.fmu_path(batch) if out is None else Path(out) / cfg.fmu_path(batch).name
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            try:
                FMUInstance(path).close()
                return path
            except FMUError:
                pass  # stale: rebuild
        return build_fmu(cfg.preset, batch, out=path.parent, quiet=quiet, modes=cfg.plant.n_modes)
