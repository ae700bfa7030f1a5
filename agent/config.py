"""Configuration in one place: frozen dataclasses with documented fields, loadable from TOML.

An experiment file (``configs/*.toml``) has the sections ``[plant]``, ``[action]``, ``[policy]``,
``[train]``, ``[eval]``; every key is optional and defaults to the values below (the paper's).
``[plant] preset = "..."`` picks the plant defaults (``four_mode_linear``,
``single_mode_parametric``, ``thermalization``) that the other ``[plant]`` keys then override.
Unknown sections or keys, and values of the wrong type or range, raise :class:`ConfigError` with a
one-line message naming the key.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from optocool_plant.params import PRESETS, PlantConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "configs"
FMU_DIR = ROOT / "build" / "fmus"


class ConfigError(ValueError):
    """A bad configuration file or value (one-line message naming the key and the fix)."""


@dataclass(frozen=True)
class ActionConfig:
    """How the agent's discrete actions map onto the FMU's real ``drive`` input.

    Level of action a (a = 0..n_actions-1): ``level = scale * (a - offset)`` with offset 0 for
    one-sided kicks and (n_actions-1)/2 with ``plant.two_sided``. In free space the drive is the
    level (the intensity). With a finite cavity the drive is the input amplitude that gives that
    intensity in steady state, ``drive = kappa * sqrt(level)``.
    Linear task: ``scale`` is the kick scale s, F_j = -g_j s a. Parametric task: ``scale = I_max/10``.
    """

    n_actions: int = 11
    """Number of discrete actions (the paper: 11, a in {0..10})."""
    scale: float = 1.0
    """Drive level per action unit: kick scale s (linear) or I_max/(n_actions-1) (quadratic)."""


@dataclass(frozen=True)
class PolicyConfig:
    """Dense policy network: ReLU hidden layers, softmax over the actions (paper Table A1)."""

    hidden: tuple[int, ...] = (100, 100)
    """Hidden layer widths: (60, 60) for one mode, (100, 100) for four in the paper."""
    observation: str = "collective"
    """'collective': (Q, Qdot) (paper); 'full': every (q_j, w_j p_j), for comparison."""
    obs_scale: float = 0.0
    """Divide observations by this fixed scale; 0 means the thermal rms sqrt(sum_j (nbar_j+1/2))."""


@dataclass(frozen=True)
class TrainConfig:
    """REINFORCE training (paper: Methods C, Table A1)."""

    epochs: int = 400
    """Number of policy updates (one per batch)."""
    batch: int = 80
    """Trajectories per epoch (one batched FMU instance)."""
    steps: int = 4000
    """Control steps per trajectory (dt each)."""
    lr: float = 6e-4
    """Adam learning rate (paper: 8e-5 one mode, 6e-4 four modes)."""
    seed: int = 0
    """Seed of the agent's generator: initial states, noise normals, action sampling, weights."""
    device: str = "cpu"
    """Torch device for the policy ('cpu' or e.g. 'cuda')."""
    reward: str = "paper"
    """'paper': R_t = (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}); 'energy_drop': R_t = E_t - E_{t+dt}."""
    reward_to_go: bool = False
    """Weight log pi(a_t|s_t) by the return from t on instead of the whole trajectory's return."""
    baseline: str = "paper"
    """'paper': mean of earlier epochs' average returns; 'batch': this batch's mean; 'none'."""
    normalize_advantages: bool = False
    """Divide advantages by their batch standard deviation (after subtracting the baseline)."""
    reward_scale: float = 1.0
    """Multiply rewards by this (paper: 1.0)."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many epochs (and at the end)."""
    workers: int = 1
    """FMU worker processes stepping the batch (results do not depend on it)."""
    threads: int = 0
    """Torch threads for the batched policy update (0: min(cpu count, 4) when steps*batch >= 65536,
    else 1). The per-step rollout always runs on one thread: its ops are tiny and thread
    synchronisation would cost more. On a busy shared machine 1 can be faster. Results agree to
    float rounding across thread counts, bit for bit only at the same count."""


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of a trained policy (paper: 4000 fresh thermal trajectories, 20000 steps)."""

    trajectories: int = 4000
    steps: int = 20000
    batch: int = 1000
    """Trajectories per FMU instance (trajectories must be a multiple)."""
    greedy: bool = True
    """Act by argmax (paper); false samples from the policy."""
    seed: int = 12345
    """Seed for the test set's initial states and noise (distinct from training)."""
    record_every: int = 20
    """Record mean energies every this many steps."""


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "four_mode_linear"
    preset: str = "four_mode_linear"
    """Plant preset the [plant] keys override; also names the FMU build used."""
    plant: PlantConfig = field(default_factory=PlantConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    # ----------------------------------------------------------------- derived
    def drive_levels(self) -> np.ndarray:
        """The drive value of each action, shape (n_actions,)."""
        a = np.arange(self.action.n_actions, dtype=float)
        off = (self.action.n_actions - 1) / 2 if self.plant.two_sided else 0.0
        level = self.action.scale * (a - off)
        if self.plant.cavity:
            return self.plant.kappa * np.sqrt(level)
        return level

    def obs_scale(self) -> float:
        if self.policy.obs_scale > 0:
            return float(self.policy.obs_scale)
        return float(math.sqrt(sum(n + 0.5 for n in self.plant.nbar)))

    def fmu_path(self, batch: int) -> Path:
        return FMU_DIR / f"MembraneCavity_{self.preset}_b{batch}.fmu"

    def to_dict(self) -> dict:
        def conv(x):
            if dataclasses.is_dataclass(x):
                return {f.name: conv(getattr(x, f.name)) for f in fields(x)}
            if isinstance(x, tuple):
                return list(x)
            return x
        return conv(self)


_SECTIONS = {"action": ActionConfig, "policy": PolicyConfig, "train": TrainConfig, "eval": EvalConfig}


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
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a number")
        return float(value)
    if isinstance(current, tuple):
        vals = value if isinstance(value, list) else [value]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a list of numbers")
        return tuple(type(current[0])(v) if current else v for v in vals)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}.{key} = {value!r}: must be a string")
        return value
    return value


def _check(cfg: ExperimentConfig) -> ExperimentConfig:
    t, e, a, p = cfg.train, cfg.eval, cfg.action, cfg.policy
    rules = [
        (t.epochs >= 1, "train.epochs must be >= 1"), (t.batch >= 1, "train.batch must be >= 1"),
        (t.steps >= 1, "train.steps must be >= 1"), (t.lr > 0, "train.lr must be > 0"),
        (t.reward in ("paper", "energy_drop"), f"train.reward = {t.reward!r}: must be 'paper' or 'energy_drop'"),
        (t.baseline in ("paper", "batch", "none"), f"train.baseline = {t.baseline!r}: must be 'paper', 'batch' or 'none'"),
        (t.checkpoint_every >= 1, "train.checkpoint_every must be >= 1"),
        (t.threads >= 0, "train.threads must be >= 0 (0 = min(cpu count, 4))"),
        (t.workers >= 1 and t.batch % t.workers == 0, f"train.workers = {t.workers}: must be >= 1 and divide train.batch"),
        (e.trajectories >= 1 and e.batch >= 1 and e.trajectories % e.batch == 0,
         f"eval.trajectories = {e.trajectories} must be a positive multiple of eval.batch = {e.batch}"),
        (e.steps >= 1 and e.record_every >= 1, "eval.steps and eval.record_every must be >= 1"),
        (a.n_actions >= 2, "action.n_actions must be >= 2"),
        (a.scale > 0, "action.scale must be > 0"),
        (p.observation in ("collective", "full"), f"policy.observation = {p.observation!r}: must be 'collective' or 'full'"),
        (all(h >= 1 for h in p.hidden) and len(p.hidden) >= 1, "policy.hidden must be a list of positive widths"),
        (p.obs_scale >= 0, "policy.obs_scale must be >= 0 (0 = thermal rms)"),
    ]
    for ok, msg in rules:
        if not ok:
            raise ConfigError(msg)
    top = float(np.max(np.abs(cfg.drive_levels()))) if not cfg.plant.cavity else float(np.max(cfg.drive_levels()))
    if top > cfg.plant.drive_max * (1 + 1e-12):
        raise ConfigError(f"action.scale = {a.scale}: the largest drive {top} exceeds plant.drive_max = "
                          f"{cfg.plant.drive_max}; raise plant.drive_max or lower action.scale")
    return cfg


def default_config(preset: str = "four_mode_linear") -> ExperimentConfig:
    """The paper's settings for a preset (used when a TOML file leaves keys out)."""
    if preset not in PRESETS:
        raise ConfigError(f"plant.preset = {preset!r}: must be one of {sorted(PRESETS)}")
    plant = PRESETS[preset]
    if preset == "single_mode_parametric":
        return _check(ExperimentConfig(name=preset, preset=preset, plant=plant,
                                       action=ActionConfig(scale=plant.drive_max / 10),
                                       policy=PolicyConfig(hidden=(60, 60)), train=TrainConfig(lr=8e-5)))
    if preset == "thermalization":
        return _check(ExperimentConfig(name=preset, preset=preset, plant=plant,
                                       policy=PolicyConfig(hidden=(60, 60)), train=TrainConfig(lr=8e-5)))
    return _check(ExperimentConfig(name=preset, preset=preset, plant=plant))


def config_from_dict(data: dict, where: str = "config", name: str | None = None) -> ExperimentConfig:
    data = dict(data)
    known = {"name", "plant", *_SECTIONS}
    for k in data:
        if k not in known:
            raise ConfigError(f"{where}: unknown section or key {k!r} (known: {', '.join(sorted(known))})")
    plant_d = dict(data.get("plant", {}))
    preset = plant_d.pop("preset", "four_mode_linear")
    base = default_config(preset)
    plant_kw = {k: _coerce(f"{where} [plant]", PlantConfig, k, v, getattr(base.plant, k, None))
                for k, v in plant_d.items()}
    try:
        plant = replace(base.plant, **plant_kw)
    except ValueError as e:
        raise ConfigError(f"{where} [plant]: {e}") from None
    parts = {}
    for sec, cls in _SECTIONS.items():
        cur = getattr(base, sec)
        sec_d = data.get(sec, {})
        if not isinstance(sec_d, dict):
            raise ConfigError(f"{where}: [{sec}] must be a table")
        parts[sec] = replace(cur, **{k: _coerce(f"{where} [{sec}]", cls, k, v, getattr(cur, k, None))
                                     for k, v in sec_d.items()})
    cfg = ExperimentConfig(name=data.get("name", name or preset), preset=preset, plant=plant, **parts)
    if "drive_max" not in plant_d:  # follow the action set unless given explicitly
        top = float(np.max(np.abs(cfg.drive_levels())))
        try:
            cfg = replace(cfg, plant=replace(plant, drive_max=top))
        except ValueError as e:
            raise ConfigError(f"{where} [plant]: {e}") from None
    return _check(cfg)


def parse_override(item: str) -> tuple[list[str], object]:
    """``"section.key=value"`` -> (["section", "key"], value), the value read as a TOML value.

    ``value`` is anything TOML accepts on the right of ``=`` (``2``, ``6e-4``, ``true``,
    ``[60, 60]``, ``"paper"``); a bare word that is not TOML (``paper``) is taken as a string.
    """
    key, sep, text = str(item).partition("=")
    key, text = key.strip(), text.strip()
    parts = key.split(".")
    if not sep or not key or not all(parts) or len(parts) > 2 or not text:
        raise ConfigError(f"--set {item!r}: must be section.key=value (e.g. train.epochs=2) or name=value")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if not all(c.isalnum() or c in "_-+." for c in text):
            raise ConfigError(f"--set {item!r}: {text!r} is not a TOML value (quote strings, write lists "
                              "as [a, b])") from None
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
        sec = out.setdefault(parts[0], {})
        if not isinstance(sec, dict):
            raise ConfigError(f"--set {item!r}: {parts[0]!r} is not a section")
        sec[parts[1]] = value
    return out


def load_config(path: str | Path, overrides=()) -> ExperimentConfig:
    """Load an experiment TOML file (a bare name is looked up in configs/).

    ``overrides`` ("section.key=value" strings, the CLI's ``--set``) are merged into the file's
    tables before the config is built, so they are parsed and validated exactly like the file's keys.
    """
    p = Path(path)
    if not p.exists() and (CONFIG_DIR / f"{path}.toml").exists():
        p = CONFIG_DIR / f"{path}.toml"
    if not p.exists():
        avail = ", ".join(sorted(f.stem for f in CONFIG_DIR.glob("*.toml")))
        raise ConfigError(f"config file not found: {path} (available in configs/: {avail})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: malformed TOML: {e}") from None
    overrides = list(overrides or ())
    where = f"{p} with --set" if overrides else str(p)
    return config_from_dict(apply_overrides(data, overrides), where=where, name=p.stem)


def override_config(cfg: ExperimentConfig, overrides=(), where: str = "--set") -> ExperimentConfig:
    """``cfg`` with ``section.key=value`` overrides, validated like a TOML file (see :func:`load_config`)."""
    data = cfg.to_dict()
    data["plant"] = {"preset": data.pop("preset"), **data["plant"]}
    return config_from_dict(apply_overrides(data, overrides), where=where, name=cfg.name)


def config_from_full_dict(d: dict) -> ExperimentConfig:
    """Inverse of ``ExperimentConfig.to_dict`` (used for checkpoints and run folders)."""
    try:
        plant = PlantConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["plant"].items()})
        parts = {sec: cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d[sec].items()})
                 for sec, cls in _SECTIONS.items()}
        return _check(ExperimentConfig(name=d["name"], preset=d["preset"], plant=plant, **parts))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"stored configuration does not match this optocool version: {e}") from None
