"""Configs from files and overrides, and back: TOML files, a run's ``config.json``, ``--set``.

Unknown sections or keys and values of the wrong type raise :class:`~optocool.config.ConfigError`
with a one-line message naming the key (the ranges: the fields' rules in :mod:`optocool.config`);
TOML's ``inf``/``nan`` are refused. The shipped files are package data (``optocool/configs``) and
load by name; a path loads the user's own TOML file, or a run's ``config.json``. Every config read
here also passes the machine's limits (:func:`optocool.machine.check_machine_limits`).
"""

from __future__ import annotations

import importlib.resources
import json
import math
import tomllib
from dataclasses import fields, replace
from pathlib import Path

from optocool_plant.params import (
    PRESET_MODES,
    PRESETS,
    MembraneSpec,
    PlantConfig,
    preset_max_modes,
    quantum_limited_detector,
)

from optocool.config import (
    INT_MAX,
    SECTIONS,
    ConfigError,
    ExperimentConfig,
    check_action,
    check_config,
    default_config,
    renamed_keys,
)
from optocool.machine import check_machine_limits

#: the shipped experiment files: package data (agent/optocool/configs/ in a checkout)
CONFIG_DIR = Path(str(importlib.resources.files("optocool") / "configs"))


def _coerce(where: str, cls, key: str, value, current):
    known = {f.name: f for f in fields(cls)}
    if key not in known:
        raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}.{key} = {value!r}: must be true or false")
        return value
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}.{key} = {value!r}: must be an integer")
        if key.endswith("seed"):  # the range named in the message of :func:`optocool.config.check_config`
            return value
        if abs(value) > INT_MAX:
            raise ConfigError(f"{where}.{key} = {value!r}: must be an integer of at most 2**63 - 1 in magnitude")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a finite number")
        return float(value)
    if isinstance(current, tuple):
        vals = value if isinstance(value, list) else [value]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a list of numbers")
        if not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"{where}.{key} = {value!r}: every entry must be finite (no inf or nan)")
        if current and isinstance(current[0], int):  # widths: an integer each, never truncated
            if not all(isinstance(v, int) for v in vals):
                raise ConfigError(f"{where}.{key} = {value!r}: must be a list of integers")
            return tuple(vals)
        return tuple(type(current[0])(v) if current else v for v in vals)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a string")
        return value
    return value


def config_from_dict(data: dict, where: str = "config", name: str | None = None) -> ExperimentConfig:
    """An ExperimentConfig from a TOML-shaped dict (every key optional), validated, machine limits
    included (:func:`check_machine_limits`)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a table of sections, not a {type(data).__name__}")
    data = dict(data)
    known = {"name", "plant", *SECTIONS}
    for k in data:
        if k not in known:
            raise ConfigError(f"{where}: unknown section or key {k!r} (known: {', '.join(sorted(known))})")
    if "name" in data and not isinstance(data["name"], str):
        raise ConfigError(f"{where}: name = {data['name']!r}: must be a string (the run folder's name)")
    for sec in ("plant", *SECTIONS):
        if not isinstance(data.get(sec, {}), dict):
            raise ConfigError(f"{where}: {sec} = {data[sec]!r}: must be a table ([{sec}] section)")
    plant_d = dict(data.get("plant", {}))
    preset = plant_d.pop("preset", "four_mode_linear")
    if not isinstance(preset, str):
        raise ConfigError(f"{where}: plant.preset = {preset!r}: must be a string, one of {sorted(PRESETS)}")
    modes = plant_d.pop("modes", None)
    membrane = plant_d.pop("membrane", None)
    if "measurement_strength" in plant_d:  # a quantum-limited detector: sets imprecision and backaction
        k = plant_d.pop("measurement_strength")
        both = [x for x in ("imprecision", "backaction") if x in plant_d]
        if both:
            raise ConfigError(f"{where} [plant]: measurement_strength sets imprecision and backaction; drop {both[0]}")
        try:
            plant_d["imprecision"], plant_d["backaction"] = quantum_limited_detector(k)
        except ValueError as e:
            raise ConfigError(f"{where} [plant]: {e}") from None
    if membrane is not None:
        if not isinstance(membrane, dict):
            raise ConfigError(f"{where}: plant.membrane = {membrane!r}: must be a table ([plant.membrane])")
        cur = MembraneSpec()
        membrane = replace(
            cur,
            **{
                k: _coerce(f"{where} [plant.membrane]", MembraneSpec, k, v, getattr(cur, k, None))
                for k, v in membrane.items()
            },
        )
    base = default_config(preset, modes, membrane)
    plant_kw = {
        k: _coerce(f"{where} [plant]", PlantConfig, k, v, getattr(base.plant, k, None)) for k, v in plant_d.items()
    }
    try:
        plant = replace(base.plant, **plant_kw)
    except ValueError as e:
        raise ConfigError(f"{where} [plant]: {e}") from None
    if plant.n_modes > preset_max_modes(preset):
        raise ConfigError(
            f"{where} [plant]: {plant.n_modes} modes with preset {preset!r} ({PRESET_MODES[preset]} modes); "
            f"for more modes use preset = 'membrane' with modes = {plant.n_modes} (its FMU serves any "
            f"{plant.n_modes}-mode plant: every per-mode list you give overrides the membrane's)"
        )
    parts = {}
    for sec, cls in SECTIONS.items():
        cur = getattr(base, sec)
        sec_d = data.get(sec, {})
        if not isinstance(sec_d, dict):
            raise ConfigError(f"{where}: [{sec}] must be a table")
        sec_d = renamed_keys(sec, sec_d, where)
        parts[sec] = replace(
            cur, **{k: _coerce(f"{where} [{sec}]", cls, k, v, getattr(cur, k, None)) for k, v in sec_d.items()}
        )
    e = parts["eval"]
    if 1 <= e.trajectories < e.batch:  # one FMU instance holds them all (the rule of `evaluate --trajectories`)
        parts["eval"] = replace(e, batch=e.trajectories)
    cfg = ExperimentConfig(name=data.get("name", name or preset), preset=preset, plant=plant, **parts)
    check_action(cfg.action)
    if "drive_max" not in plant_d:  # follow the action set unless given explicitly
        try:
            cfg = replace(cfg, plant=replace(plant, drive_max=cfg.max_drive))
        except ValueError as e:
            raise ConfigError(f"{where} [plant]: {e}") from None
    cfg = check_config(cfg)
    check_machine_limits(cfg)
    return cfg


def _from_run_json(data, where: str, overrides=()) -> ExperimentConfig:
    """A run's config.json (ExperimentConfig.to_dict()) through the same checks as a TOML file, with
    ``overrides`` (``--set``) merged in like a TOML file's."""
    if not isinstance(data, dict) or not isinstance(data.get("plant"), dict):
        raise ConfigError(
            f"{where}: not a run's config.json (expected the sections name, preset, plant, {', '.join(SECTIONS)})"
        )
    d = {k: v for k, v in data.items() if k != "preset"}
    d["plant"] = {"preset": data.get("preset", "four_mode_linear"), **data["plant"]}
    return config_from_dict(apply_overrides(d, overrides), where=where)


def parse_override(item: str) -> tuple[list[str], object]:
    """``"section.key=value"`` -> (["section", "key"], value), the value read as a TOML value; a
    sub-table's key is ``section.table.key=value`` (``plant.membrane.aspect=1.1``).

    ``value`` is anything TOML accepts on the right of ``=`` (``2``, ``6e-4``, ``true``,
    ``[60, 60]``, ``"paper"``); a bare word that is not TOML (``paper``) is taken as a string.
    """
    key, sep, text = str(item).partition("=")
    key, text = key.strip(), text.strip()
    parts = key.split(".")
    if not sep or not key or not all(parts) or len(parts) > 3 or not text:
        raise ConfigError(
            f"--set {item!r}: must be section.key=value (e.g. train.epochs=2), "
            "section.table.key=value (e.g. plant.membrane.aspect=1.1) or name=value"
        )
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except RecursionError:
        raise ConfigError(f"--set {item[:60]!r}...: nested too deeply (lists or tables)") from None
    except tomllib.TOMLDecodeError:
        if not all(c.isalnum() or c in "_-+." for c in text):
            raise ConfigError(
                f"--set {item!r}: {text!r} is not a TOML value (quote strings, write lists as [a, b])"
            ) from None
        value = text
    return parts, value


def apply_overrides(data: dict, overrides=()) -> dict:
    """A copy of a TOML dict with ``section.key=value`` overrides merged in (validated later)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for item in overrides:
        parts, value = parse_override(item)
        if len(parts) == 1:
            out[parts[0]] = value
            continue
        table = out
        for depth, name in enumerate(parts[:-1]):
            sub = table.get(name, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"--set {item!r}: {'.'.join(parts[: depth + 1])!r} is not a table")
            sub = table[name] = dict(sub)  # copied: the caller's tables stay as they were
            table = sub
        table[parts[-1]] = value
    return out


def shipped_configs() -> dict[str, str]:
    """{name: one-line summary} of the shipped experiment files (:data:`CONFIG_DIR`), by name; the
    summary is the first line of the file's leading comment."""
    out = {}
    for f in sorted(CONFIG_DIR.glob("*.toml")):
        first = f.read_text(encoding="utf-8").splitlines()[:1]
        line = first[0].lstrip("#").strip() if first and first[0].startswith("#") else ""
        out[f.stem] = line if len(line) <= 90 else line[:89] + "…"
    return out


def toml_value(v) -> str:
    """``v`` written as a TOML value (what a TOML file or ``--set`` reads back as ``v``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def format_config(cfg: ExperimentConfig) -> str:
    """Every key of ``cfg`` and its value, as a TOML file would set them (``optocool configs NAME``)."""
    d = cfg.to_dict()
    lines = [f"name = {toml_value(d.pop('name'))}", "", "[plant]", f"preset = {toml_value(d.pop('preset'))}"]
    lines += [f"{k} = {toml_value(v)}" for k, v in d.pop("plant").items()]
    for sec in SECTIONS:
        lines += ["", f"[{sec}]", *(f"{k} = {toml_value(v)}" for k, v in d[sec].items())]
    return "\n".join(lines)


def overrides_between(base: ExperimentConfig, cfg: ExperimentConfig) -> list[str] | None:
    """The ``section.key=value`` overrides that turn ``base`` into ``cfg`` (``load_config(base_name,
    overrides) == cfg``), or None when no overrides can (another plant preset)."""
    if base.preset != cfg.preset:
        return None
    a, b = base.to_dict(), cfg.to_dict()
    out = [f"name={toml_value(b['name'])}"] if a["name"] != b["name"] else []
    for sec in ("plant", *SECTIONS):
        out += [f"{sec}.{k}={toml_value(v)}" for k, v in b[sec].items() if a[sec].get(k) != v]
    return out


def load_config(path: str | Path, overrides=()) -> ExperimentConfig:
    """Load an experiment TOML file, or a run's ``config.json``; a bare name (``four_mode_linear``)
    is one of the shipped files (package data, :data:`CONFIG_DIR`).

    ``overrides`` ("section.key=value" strings, the CLI's ``--set``) are merged into the file's
    tables before the config is built, so they are parsed and validated exactly like the file's keys.
    """
    p = Path(path)
    shipped = CONFIG_DIR / f"{path}.toml"
    if not p.exists() and str(path) and "/" not in str(path) and shipped.is_file():
        p = shipped
    if not p.exists():
        avail = ", ".join(sorted(f.stem for f in CONFIG_DIR.glob("*.toml")))
        raise ConfigError(f"config file not found: {path} (shipped configs: {avail})")
    if p.is_dir():
        raise ConfigError(f"config {p} is a directory: give a TOML file (or a run's config.json)")
    from optocool.files import CONFIG_MAX_BYTES, FileTooLargeError, read_bounded

    try:
        text = read_bounded(p, CONFIG_MAX_BYTES, "config file").decode("utf-8")
    except FileTooLargeError as e:
        raise ConfigError(str(e)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not a UTF-8 text file (byte {e.start}: {e.reason}); TOML files are UTF-8") from None
    except OSError as e:
        raise ConfigError(f"cannot read config {p}: {e.strerror or e}") from None
    overrides = list(overrides or ())
    where = f"{p} with --set" if overrides else str(p)
    if p.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{p}: malformed JSON: {e}") from None
        except RecursionError:
            raise ConfigError(f"{p}: nested too deeply (lists or objects) for a run's config.json") from None
        return _from_run_json(data, where, overrides)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: malformed TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{p}: nested too deeply (arrays or tables) for a config file") from None
    return config_from_dict(apply_overrides(data, overrides), where=where, name=p.stem)


def override_config(cfg: ExperimentConfig, overrides=(), where: str = "--set") -> ExperimentConfig:
    """``cfg`` with ``section.key=value`` overrides, validated like a TOML file (see :func:`load_config`)."""
    data = cfg.to_dict()
    data["plant"] = {"preset": data.pop("preset"), **data["plant"]}
    return config_from_dict(apply_overrides(data, overrides), where=where, name=cfg.name)
