"""Configuration in one place: frozen dataclasses with documented fields, loadable from TOML.

An experiment file (``agent/optocool/configs/*.toml``) has the sections ``[plant]``, ``[action]``, ``[policy]``,
``[train]``, ``[eval]``; every key is optional and defaults to the values below (the paper's).
``[plant] preset = "..."`` picks the plant defaults (``four_mode_linear``,
``single_mode_parametric``, ``thermalization``, ``membrane``) that the other ``[plant]`` keys then
override; ``modes = N`` its number of modes, ``[plant.membrane]`` the membrane's parameters
(:class:`optocool_plant.params.MembraneSpec`) and ``measurement_strength = k`` a quantum-limited
detector (imprecision 1/(8k), backaction 2k).
Unknown sections or keys, and values of the wrong type or range, raise :class:`ConfigError` with a
one-line message naming the key. Every float must be finite (TOML's ``inf``/``nan`` are refused) and
within the range its field documents. The shipped files are package data (``optocool/configs``, a
symlink to the top-level ``configs/``) and load by name; a path loads the user's own TOML file, or a
run's ``config.json``.

Machine limits (:func:`check_machine_limits`, applied to files and dicts the user gives, not to the
config stored in a checkpoint, which another machine may have written): ``train.threads`` at most
:data:`THREADS_PER_CPU` x cpu count, and the training's buffers and networks
(:func:`training_memory_bytes`) at most half the machine's memory.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from optocool_plant.build import fmu_path as plant_fmu_path
from optocool_plant.params import (
    PRESET_MODES,
    PRESETS,
    MembraneSpec,
    PlantConfig,
    preset_max_modes,
    preset_plant,
    quantum_limited_detector,
)

from optocool.observations import OBSERVATIONS
from optocool.observations import names as observation_names
from optocool.training.algorithms import ALGORITHMS, CHUNK

#: the shipped experiment files: package data (agent/optocool/configs/ in a checkout)
CONFIG_DIR = Path(str(importlib.resources.files("optocool") / "configs"))

#: train.threads may be at most this many times the cpu count (torch crashes with 1e5 threads)
THREADS_PER_CPU = 4
#: largest plant.nbar_j [quanta]: the returns and advantages are float32 (max ~3e38) sums over
#: up to ~1e7 steps of energy drops ~nbar, and the squared energies of the statistics are float64
NBAR_MAX = 1e12
#: train.lr at most this (Adam steps are ~lr per weight; 1 already destroys any network)
LR_MAX = 1.0
#: |train.reward_scale| at most this
REWARD_SCALE_MAX = 1e6
#: seeds (train.seed, eval.seed, train.validate_seed) at most this: torch's generators take 64-bit
#: seeds, and the FMU worker w of a training is seeded with train.seed + w
SEED_MAX = 2**63 - 1
#: every integer key at most this in magnitude (NumPy's int64, the FMU's and torch's integer range)
INT_MAX = 2**63 - 1
#: train.epochs at most this (the learning curve holds a row per epoch)
EPOCHS_MAX = 10**6
#: network widths (policy.hidden, ppo.critic_hidden): at most this many layers of at most this width
LAYERS_MAX, WIDTH_MAX = 64, 65536
#: policy.obs_scale, when given, within these factors of the thermal rms: observations are float32,
#: and a far smaller scale overflows them (inf, then NaN in the network), a far larger one zeroes them
OBS_SCALE_FACTOR = (1e-6, 1e6)
#: bytes per network weight while training: the weight, its gradient, Adam's two moments (float32)
#: and its copy in the checkpoint being written
BYTES_PER_WEIGHT = 4 * 4 + 4 + 8
#: a run name: one plain folder name (see :func:`run_name_problem`)
RUN_NAME = re.compile(r"[^/\\\x00-\x1f.][^/\\\x00-\x1f]{0,127}")


class ConfigError(ValueError):
    """A bad configuration file or value (one-line message naming the key and the fix)."""


def run_name_problem(name) -> str | None:
    """Why ``name`` is not a run name, or None if it is one plain folder name (1-128 characters, no
    '/', '\\' or control characters, not starting with '.', so neither '..' nor a hidden folder)."""
    if not isinstance(name, str):
        return f"name = {name!r}: must be a string (the run folder's name)"
    if not RUN_NAME.fullmatch(name):
        return (
            f"name = {name!r}: must be one plain folder name of 1-128 characters, "
            "without '/', '\\' or control characters and not starting with '.'"
        )
    return None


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
    """'collective': (Q, Qdot) (paper); 'full': every (q_j, w_j p_j), for comparison; 'signal': the
    detector's noisy y_k = Q + sqrt(S/dt) xi_k only (plant.imprecision S; Qdot not measured);
    'filter': the Kalman filter's estimate of every (q_j, w_j p_j) from (Q, Qdot) and the drives."""
    obs_scale: float = 0.0
    """Divide observations by this fixed scale; 0 means the thermal rms sqrt(sum_j (nbar_j+1/2))."""
    kind: str = "mlp"
    """'mlp': the current observation only (paper); 'history': a window of past observations and
    actions (memory for the partial observation; optocool.policy)."""
    history: int = 16
    """kind = 'history': number k of (observation, previous action) rows in the window."""
    stride: int = 4
    """kind = 'history': steps between the window's rows (the window spans (k-1)*stride+1 steps)."""
    normalize: str = "window"
    """kind = 'history': 'window' divides the window's observations by their rms and appends its
    log (scale-free input); 'fixed' feeds them as they are."""
    head: str = "softmax"
    """'softmax': free logits over the levels (paper); 'gaussian': a discretised Gaussian over the
    ordered levels (unimodal, so the greedy argmax is the policy's centre; optocool.policy)."""


@dataclass(frozen=True)
class TrainConfig:
    """Training through the FMU: the shared part (REINFORCE: paper Methods C, Table A1)."""

    @property
    def worker_batch(self) -> int:
        """Trajectories each FMU worker process steps: batch / workers (the size of its FMU)."""
        return self.batch // self.workers

    algorithm: str = "reinforce"
    """'reinforce': the paper's policy gradient; 'ppo': PPO with GAE and a critic ([ppo])."""
    epochs: int = 400
    """Number of policy updates (one per batch)."""
    batch: int = 80
    """Trajectories per epoch (one batched FMU instance)."""
    steps: int = 4000
    """Control steps per trajectory (dt each)."""
    lr: float = 6e-4
    """Adam learning rate, in (0, 1] (paper: 8e-5 one mode, 6e-4 four modes)."""
    lr_final_factor: float = 1.0
    """Learning-rate schedule: the rate falls linearly from train.lr in epoch 1 to
    lr_final_factor x train.lr in the last epoch (train.epochs); in (0, 1], 1: constant (paper)."""
    seed: int = 0
    """Seed (>= 0) of the agent's generator: initial states, noise normals, action sampling, weights."""
    device: str = "cpu"
    """Torch device for the policy ('cpu' or e.g. 'cuda')."""
    reward: str = "paper"
    """'paper': R_t = (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}); 'energy_drop': R_t = E_t - E_{t+dt};
    'log_energy': R_t = ln E_t - ln E_{t+dt} (scale-free: sums to ln of the cooling factor)."""
    gamma: float = 1.0
    """Discount per step (REINFORCE: paper 1; PPO: horizon 1/(1-gamma) steps)."""
    reward_to_go: bool = False
    """Weight log pi(a_t|s_t) by the return from t on instead of the whole trajectory's return."""
    return_baseline: str = "paper"
    """REINFORCE's return baseline b, subtracted from the returns: 'paper': mean of earlier epochs'
    average returns; 'batch': this batch's mean; 'none'. (Formerly ``baseline``, still read: see
    :data:`RENAMED_KEYS`. Not the baseline *controllers* of optocool.controllers.baselines.)"""
    normalize_advantages: bool = False
    """Divide advantages by their batch standard deviation (after subtracting the return baseline)."""
    reward_scale: float = 1.0
    """Multiply rewards by this; nonzero, |reward_scale| <= 1e6 (paper: 1.0)."""
    checkpoint_every: int = 10
    """Write a checkpoint every this many epochs (and at the end)."""
    displaced_starts: float = 0.0
    """Share of each epoch's training trajectories that start in a displaced state (linear free-space
    plants): at the equilibrium of a random held kick level, with thermal fluctuations scaled by
    10^U(-3, 0) in energy (CoolingEnv.displaced_states). Teaches the policy to leave the states a
    greedy policy gets stuck in (a held maximal kick); 0: all thermal (paper). Evaluation always
    starts thermal."""
    cooled_starts: float = 0.0
    """Share of each epoch's training trajectories that start already cooled: the thermal state with
    every mode's energy scaled by one factor 10^U(-4, 0) per trajectory (CoolingEnv.displaced_states),
    so short episodes train the floor and every stage of the cool-down. 0: all thermal (paper).
    With displaced_starts, the two shares together are at most 1. Evaluation always starts thermal."""
    validate_every: int = 0
    """Every this many epochs (0: never), run the *greedy* policy on a fixed validation set of
    train.batch thermal trajectories x train.steps steps (seed train.validate_seed, distinct from
    the training and test seeds) and keep the policy with the lowest mean energy over the second
    half of those episodes in RUN/best.pt, which ``optocool evaluate`` then tests. Model
    selection on held-out data: it catches greedy failure modes (e.g. a stuck maximal kick) that
    the sampled training rollouts do not show. Does not change the training itself. Every epoch's
    score comes with its SE (``validation_se``: the per-trajectory scores' std / sqrt(B)) and,
    against the best so far on the same trajectories (common random numbers), the difference and
    its paired SE (``validation_vs_best``, ``validation_vs_best_se``; history and TensorBoard)."""
    validate_seed: int = 99991
    """Seed of the validation set (initial states and noise)."""
    validate_steps: int = 0
    """Steps of each validation episode (0: train.steps); the score is the mean energy over its
    second half, so a slow task (parametric cooling) validates on the long-time floor."""
    teacher: str = ""
    """Behaviour-cloning warm start (optocool.training.warmstart): '' (off, the default) or the key
    of a quantised baseline controller of optocool.controllers.registry (e.g. 'lqg_switching').
    Before epoch 1 the teacher runs a rollout of train.batch x train.steps through the training
    env (same start mix, the run's env rng), and the actor is fitted to its actions (cross-entropy
    on the features the policy sees), the PPO critic to the discounted returns (train.teacher_rollouts:
    further DAgger rounds); then the algorithm trains as usual. A resumed run does not repeat it."""
    teacher_params: str = ""
    """Where the teacher's parameters come from: '' (the registry's make() defaults, untuned), the
    parameters themselves as a JSON object ('{"gain": 1.7}'), or the path of an ``optocool compare``
    comparison.json (relative to the working directory): the parameters tuned there for
    train.teacher on the task of this action.scale."""
    teacher_rollouts: int = 1
    """Rounds of the warm start, one rollout of train.batch x train.steps each: the first with the
    teacher acting, every later one with the warm-started policy acting and the teacher labelling
    the states it visits (DAgger); one tenth of the trajectories is held out to measure the
    agreement. In [1, 100]."""
    teacher_dagger: bool = True
    """The rounds after the first (train.teacher_rollouts > 1): true: DAgger, the actor is refitted
    to the teacher's labels of the policy's states (and the critic on all rounds' returns); false:
    a value warm-up, only the critic is refitted, to the returns of the policy's own rollouts."""
    teacher_updates: int = 300
    """Minibatch steps per round (ppo.minibatch transitions each, Adam at train.teacher_lr, on all
    rounds' data so far); in [1, 1e6]."""
    teacher_lr: float = 1e-3
    """Adam learning rate of the warm start, in (0, 1]."""
    workers: int = 1
    """FMU worker processes stepping the batch (results do not depend on it)."""
    threads: int = 0
    """Torch threads for the batched policy update (0: min(cpu count, 4) when steps*batch >= 65536,
    else 1). The per-step rollout always runs on one thread: its ops are tiny and thread
    synchronisation would cost more. On a busy shared machine 1 can be faster. Results agree to
    float rounding across thread counts, bit for bit only at the same count. At most 4 x cpu count."""


@dataclass(frozen=True)
class PPOConfig:
    """PPO with GAE (train.algorithm = 'ppo'): clipped surrogate, value loss, entropy bonus.

    The critic sees the full plant state (q_j, p_j) during training (asymmetric actor-critic); the
    actor sees only the task's observation (policy.observation, policy.kind).
    """

    gae_lambda: float = 0.95
    """GAE lambda (0: one-step TD advantages, 1: Monte-Carlo returns)."""
    clip: float = 0.2
    """Clip range epsilon of the probability ratio."""
    update_epochs: int = 4
    """Passes over the sampled transitions per rollout."""
    minibatch: int = 4096
    """Transitions per gradient step."""
    sample_fraction: float = 0.25
    """Share of the rollout's T*B transitions used for the update (drawn afresh each rollout;
    consecutive steps are strongly correlated, so a subsample loses little)."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    entropy_coef: float = 0.001
    """Weight of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Clip the global gradient norm to this."""
    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the critic."""
    anchor: float = 0.0
    """Weight w_0 of the anchor to the policy PPO starts from (the warm start): the loss adds
    w_k mean_x KL(pi_0(.|x) || pi_theta(.|x)) in update k = 0, 1, ..; 0 = off (bit-identical)."""
    anchor_decay: float = 0.95
    """Annealing of the anchor's weight per update: w_k = anchor * anchor_decay^k, in (0, 1]."""


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of a trained policy (paper: 4000 fresh thermal trajectories, 20000 steps)."""

    trajectories: int = 4000
    steps: int = 20000
    batch: int = 1000
    """Trajectories per FMU instance: trajectories must be a multiple, or fewer than batch (then one
    instance holds them all and batch becomes trajectories, as with ``evaluate --trajectories``)."""
    greedy: bool = True
    """Act deterministically (readout); false samples from the policy."""
    readout: str = "argmax"
    """Deterministic readout of the softmax policy: 'argmax' (the paper's greedy test), 'mean'
    (the action nearest the policy's mean action) or 'dither' (error-diffusion quantisation of the
    mean action: the levels follow it on average; optocool.policy.Readout). Training
    validation (train.validate_every) uses the same readout."""
    seed: int = 12345
    """Seed (>= 0) for the test set's initial states and noise (distinct from training)."""
    record_every: int = 20
    """Record mean energies every this many steps."""
    workers: int = 1
    """Processes for the evaluation rollout: the chunks of ``batch`` trajectories run in parallel,
    each with its own FMU instance (bit-identical to 1; deterministic readouts only)."""


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "four_mode_linear"
    """Run name: the default run folder runs/<name>; one plain folder name (no '/', no leading '.')."""
    preset: str = "four_mode_linear"
    """Plant preset the [plant] keys override; also names the FMU build used."""
    plant: PlantConfig = field(default_factory=PlantConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    # ----------------------------------------------------------------- derived
    @property
    def obs_dim(self) -> int:
        """Entries of one observation (optocool.observations): 2N for 'full', 1 for 'signal' (y), 2 for (Q, Qdot)."""
        return OBSERVATIONS[self.policy.observation].entries(self.plant.n_modes)

    @property
    def max_drive(self) -> float:
        """The largest |drive| of the action set (:meth:`drive_levels`)."""
        return float(np.max(np.abs(self.drive_levels())))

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
        return thermal_rms(self.plant)

    def fmu_path(self, batch: int) -> Path:
        """The default (native-binary) FMU of this config's preset for ``batch`` trajectories
        (:func:`optocool_plant.build.fmu_path`)."""
        return plant_fmu_path(self.preset, batch, modes=self.plant.n_modes)

    def to_dict(self) -> dict:
        def conv(x):
            if dataclasses.is_dataclass(x):
                return {f.name: conv(getattr(x, f.name)) for f in fields(x)}
            if isinstance(x, tuple):
                return list(x)
            return x

        return conv(self)


_SECTIONS = {"action": ActionConfig, "policy": PolicyConfig, "train": TrainConfig, "ppo": PPOConfig, "eval": EvalConfig}

#: the paper's agent settings per plant preset where they differ from the fields' defaults (which
#: are the four-mode task's), section -> key -> value (paper Table A1: one mode (60, 60) and 8e-5)
PRESET_DEFAULTS: dict[str, dict[str, dict]] = {
    "single_mode_parametric": {
        "action": {"scale": PRESETS["single_mode_parametric"].drive_max / 10},  # I_max / (n_actions - 1)
        "policy": {"hidden": (60, 60)},
        "train": {"lr": 8e-5},
    },
    "thermalization": {"policy": {"hidden": (60, 60)}, "train": {"lr": 8e-5}},
}

#: keys renamed since runs were written, per section: old name -> new name. The old name is still
#: read (TOML files, --set, a run's config.json, checkpoints); giving both is an error.
RENAMED_KEYS = {"train": {"baseline": "return_baseline"}}


def _renamed(sec: str, d: dict, where: str) -> dict:
    """``d`` (a section's table) with the old names of :data:`RENAMED_KEYS` replaced by the new ones."""
    for old, new in RENAMED_KEYS.get(sec, {}).items():
        if old in d:
            if new in d:
                raise ConfigError(
                    f"{where} [{sec}]: both {old!r} and {new!r} given ({old!r} is the old "
                    f"name of {new!r}; keep only {new!r})"
                )
            d = {new if k == old else k: v for k, v in d.items()}
    return d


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
        if key.endswith("seed"):  # the range named in the message of :func:`_check`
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


def _one_of(names) -> str:
    """``'a', 'b' or 'c'``"""
    names = [repr(n) for n in names]
    return ", ".join(names[:-1]) + " or " + names[-1] if len(names) > 1 else names[0]


def _finite_in(x, lo: float, hi: float, lo_open: bool = False) -> bool:
    """x is a finite number in [lo, hi] (or (lo, hi] with lo_open)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return False
    return (x > lo if lo_open else x >= lo) and x <= hi


def _int_in(x, lo: int, hi: int) -> bool:
    """x is an integer (not a bool) in [lo, hi]."""
    return isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi


def _widths(key: str, widths) -> tuple[bool, str]:
    """The rule of a list of layer widths (policy.hidden, ppo.critic_hidden)."""
    ok = 1 <= len(widths) <= LAYERS_MAX and all(_int_in(h, 1, WIDTH_MAX) for h in widths)
    return ok, f"{key} = {list(widths)!r}: must be a list of 1 to {LAYERS_MAX} widths in [1, {WIDTH_MAX}]"


def thermal_rms(plant: PlantConfig) -> float:
    """sqrt(sum_j (nbar_j + 1/2)): the observations' scale when policy.obs_scale = 0."""
    return float(math.sqrt(sum(n + 0.5 for n in plant.nbar)))


def _check_action(a: ActionConfig) -> None:
    """The action set on its own (checked before plant.drive_max is derived from it)."""
    if isinstance(a.n_actions, bool) or not isinstance(a.n_actions, int) or a.n_actions < 2:
        raise ConfigError(
            f"action.n_actions = {a.n_actions!r}: must be an integer >= 2 (a policy needs "
            "at least two actions to choose from)"
        )
    if not _finite_in(a.scale, 0.0, math.inf, lo_open=True):
        raise ConfigError(f"action.scale = {a.scale!r}: must be a finite number > 0")


def _check(cfg: ExperimentConfig) -> ExperimentConfig:
    t, e, a, p, o = cfg.train, cfg.eval, cfg.action, cfg.policy, cfg.ppo
    problem = run_name_problem(cfg.name)
    if problem:
        raise ConfigError(problem)
    _check_action(a)
    rules = [
        (1 <= t.epochs <= EPOCHS_MAX, f"train.epochs = {t.epochs}: must be in [1, {EPOCHS_MAX}]"),
        (t.batch >= 1, "train.batch must be >= 1"),
        (t.steps >= 1, "train.steps must be >= 1"),
        (
            _finite_in(t.lr, 0.0, LR_MAX, lo_open=True),
            f"train.lr = {t.lr!r}: must be a finite number in (0, {LR_MAX:g}]",
        ),
        (
            _finite_in(t.lr_final_factor, 0.0, 1.0, lo_open=True),
            f"train.lr_final_factor = {t.lr_final_factor!r}: must be a finite number in (0, 1]",
        ),
        (
            _finite_in(abs(t.reward_scale), 0.0, REWARD_SCALE_MAX, lo_open=True),
            f"train.reward_scale = {t.reward_scale!r}: must be a finite nonzero number with "
            f"|reward_scale| <= {REWARD_SCALE_MAX:g}",
        ),
        *(
            (_int_in(seed, 0, SEED_MAX), f"{key} = {seed!r}: must be an integer in [0, 2**63 - 1]")
            for key, seed in (("train.seed", t.seed), ("eval.seed", e.seed), ("train.validate_seed", t.validate_seed))
        ),
        (
            0 <= t.validate_every <= 10**6 and 0 <= t.validate_steps <= 10**7,
            f"train.validate_every = {t.validate_every}, validate_steps = {t.validate_steps}: "
            "must be in [0, 1e6] and [0, 1e7]",
        ),
        (0 <= t.displaced_starts <= 1, f"train.displaced_starts = {t.displaced_starts}: must be in [0, 1]"),
        (
            0 <= t.cooled_starts <= 1 and t.displaced_starts + t.cooled_starts <= 1,
            f"train.cooled_starts = {t.cooled_starts}: must be in [0, 1 - train.displaced_starts]",
        ),
        (
            _int_in(t.teacher_rollouts, 1, 100) and _int_in(t.teacher_updates, 1, 10**6),
            f"train.teacher_rollouts = {t.teacher_rollouts}, teacher_updates = {t.teacher_updates}: "
            "must be in [1, 100] and [1, 1e6]",
        ),
        (
            _finite_in(t.teacher_lr, 0.0, LR_MAX, lo_open=True),
            f"train.teacher_lr = {t.teacher_lr!r}: must be a finite number in (0, {LR_MAX:g}]",
        ),
        (
            t.teacher or not t.teacher_params,
            f"train.teacher_params = {t.teacher_params!r}: needs a train.teacher (or set it to '')",
        ),
        (
            t.displaced_starts == 0 or (cfg.plant.coupling == "linear" and not cfg.plant.cavity),
            "train.displaced_starts needs plant.coupling = 'linear' and cavity = false (set it to 0)",
        ),
        (
            e.readout in ("argmax", "mean", "dither"),
            f"eval.readout = {e.readout!r}: must be 'argmax', 'mean' or 'dither'",
        ),
        (t.algorithm in ALGORITHMS, f"train.algorithm = {t.algorithm!r}: must be {_one_of(ALGORITHMS)}"),
        (
            t.reward in ("paper", "energy_drop", "log_energy"),
            f"train.reward = {t.reward!r}: must be 'paper', 'energy_drop' or 'log_energy'",
        ),
        (0 < t.gamma <= 1, f"train.gamma = {t.gamma}: must be in (0, 1]"),
        (p.kind in ("mlp", "history"), f"policy.kind = {p.kind!r}: must be 'mlp' or 'history'"),
        (1 <= p.history <= 1024, f"policy.history = {p.history}: must be in [1, 1024]"),
        (1 <= p.stride <= 1000, f"policy.stride = {p.stride}: must be in [1, 1000]"),
        (p.normalize in ("fixed", "window"), f"policy.normalize = {p.normalize!r}: must be 'fixed' or 'window'"),
        (p.head in ("softmax", "gaussian"), f"policy.head = {p.head!r}: must be 'softmax' or 'gaussian'"),
        (0 <= o.gae_lambda <= 1, f"ppo.gae_lambda = {o.gae_lambda}: must be in [0, 1]"),
        (0 < o.clip < 1, f"ppo.clip = {o.clip}: must be in (0, 1)"),
        (1 <= o.update_epochs <= 100, f"ppo.update_epochs = {o.update_epochs}: must be in [1, 100]"),
        (o.minibatch >= 1, f"ppo.minibatch = {o.minibatch}: must be >= 1"),
        (0 < o.sample_fraction <= 1, f"ppo.sample_fraction = {o.sample_fraction}: must be in (0, 1]"),
        (0 <= o.value_coef < 1e6, f"ppo.value_coef = {o.value_coef}: must be in [0, 1e6)"),
        (0 <= o.entropy_coef < 1e3, f"ppo.entropy_coef = {o.entropy_coef}: must be in [0, 1e3)"),
        (0 < o.max_grad_norm < 1e6, f"ppo.max_grad_norm = {o.max_grad_norm}: must be in (0, 1e6)"),
        (0 <= o.anchor < 1e6, f"ppo.anchor = {o.anchor}: must be in [0, 1e6)"),
        (0 < o.anchor_decay <= 1, f"ppo.anchor_decay = {o.anchor_decay}: must be in (0, 1]"),
        _widths("ppo.critic_hidden", o.critic_hidden),
        (
            t.return_baseline in ("paper", "batch", "none"),
            f"train.return_baseline = {t.return_baseline!r}: must be 'paper', 'batch' or 'none'",
        ),
        (t.checkpoint_every >= 1, "train.checkpoint_every must be >= 1"),
        (t.threads >= 0, "train.threads must be >= 0 (0 = min(cpu count, 4))"),
        (
            t.workers >= 1 and t.batch % t.workers == 0,
            f"train.workers = {t.workers}: must be >= 1 and divide train.batch",
        ),
        (
            e.trajectories >= 1 and e.batch >= 1 and e.trajectories % e.batch == 0,
            f"eval.trajectories = {e.trajectories} must be a positive multiple of eval.batch = {e.batch}",
        ),
        (e.steps >= 1 and e.record_every >= 1, "eval.steps and eval.record_every must be >= 1"),
        (e.workers >= 1, f"eval.workers = {e.workers}: must be >= 1"),
        (
            p.observation in OBSERVATIONS,
            f"policy.observation = {p.observation!r}: must be {observation_names()}",
        ),
        (
            not (p.observation in OBSERVATIONS and OBSERVATIONS[p.observation].filtered)
            or (cfg.plant.coupling == "linear" and not cfg.plant.cavity),
            f"policy.observation = {p.observation!r}: the Kalman filter's model needs "
            "plant.coupling = 'linear' and plant.cavity = false",
        ),
        _widths("policy.hidden", p.hidden),
    ]

    rules += [
        (
            _finite_in(n, 0.0, NBAR_MAX),
            f"plant.nbar[{j + 1}] = {n!r}: must be in [0, {NBAR_MAX:g}] (the agent's float32 returns overflow beyond)",
        )
        for j, n in enumerate(cfg.plant.nbar)
    ]
    for ok, msg in rules:
        if not ok:
            raise ConfigError(msg)
    rms = thermal_rms(cfg.plant)  # the nbar are checked
    lo, hi = (f * rms for f in OBS_SCALE_FACTOR)
    if not (p.obs_scale == 0 or _finite_in(p.obs_scale, lo, hi)):
        raise ConfigError(
            f"policy.obs_scale = {p.obs_scale!r}: must be 0 (the thermal rms, {rms:.4g}) or in "
            f"[{lo:.4g}, {hi:.4g}] ({OBS_SCALE_FACTOR[0]:g} to {OBS_SCALE_FACTOR[1]:g} times it; "
            "the observations are float32)"
        )
    top = cfg.max_drive
    if top > cfg.plant.drive_max * (1 + 1e-12):
        raise ConfigError(
            f"action.scale = {a.scale}: the largest drive {top} exceeds plant.drive_max = "
            f"{cfg.plant.drive_max}; raise plant.drive_max or lower action.scale"
        )
    return cfg


def cpu_count() -> int:
    """CPUs this process may use (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def memory_bytes() -> int | None:
    """Physical memory of the machine [bytes], or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def training_buffer_bytes(cfg: ExperimentConfig) -> int:
    """Memory [bytes] of one epoch's training buffers, allocated up front for T = train.steps steps of
    B = train.batch trajectories, with D observation entries, A actions and N modes::

        T*B*(4 D        observations, float32
             + 8        actions, int64
             + 4 A      Gumbel noise for the action sampling, float32
             + 8        energies E_t, float64
             + 3*8      rewards, returns, advantages, float64
             + 4        policy-gradient weights, float32
             + 8 F      policy.kind = 'history': every step's window of F features and its parts
             + PPO's    train.algorithm = 'ppo': 32 N + 4 A + 72, the full states (8 N) and the
                        critic's features of them (with their parts, 8 (3 N + 1)), the old
                        log-probabilities (4 A + 4), values (12), GAE advantages and targets
                        (float64 and float32, 24) and the sample's permutations (24))

    (the networks, their activations and the chunked recomputations: :func:`network_bytes`).
    """
    N, A = cfg.plant.n_modes, cfg.action.n_actions
    per = 4 * cfg.obs_dim + 8 + 4 * A + 8 + 3 * 8 + 4
    if cfg.policy.kind == "history":
        per += 8 * policy_input_width(cfg)
    if cfg.train.algorithm == "ppo":
        per += 32 * N + 4 * A + 72
    return int(cfg.train.steps) * int(cfg.train.batch) * per


def policy_input_width(cfg: ExperimentConfig) -> int:
    """Inputs of the policy network: the observation, or (policy.kind = 'history') its window of
    k rows (observation and previous action), with the window's log rms when normalized."""
    p, D = cfg.policy, cfg.obs_dim
    if p.kind == "history":
        return p.history * (D + 1) + (1 if p.normalize == "window" else 0)
    return D


def network_weights(width_in: int, hidden, width_out: int) -> int:
    """Weights and biases of a dense network (width_in, *hidden, width_out)."""
    w = [int(width_in), *(int(h) for h in hidden), int(width_out)]
    return sum((a + 1) * b for a, b in zip(w, w[1:]))


def network_bytes(weights: int, hidden, rows: int) -> int:
    """Memory [bytes] of a network being trained: :data:`BYTES_PER_WEIGHT` per weight, and the
    activations and their gradients (float32) of ``rows`` inputs at once in its hidden layers."""
    return BYTES_PER_WEIGHT * weights + 2 * 4 * rows * sum(int(h) for h in hidden)


def training_networks(cfg: ExperimentConfig) -> dict[str, tuple[int, int]]:
    """{config key of the widths: (weights, memory [bytes])} of the networks a training builds: the
    policy (policy.hidden) and with PPO the critic (ppo.critic_hidden). A batched recomputation
    runs CHUNK rows at once (REINFORCE's gradient), a PPO gradient step ppo.minibatch rows."""
    rows = min(CHUNK, cfg.train.steps * cfg.train.batch)
    out_width = cfg.action.n_actions if cfg.policy.head == "softmax" else 2
    w = network_weights(policy_input_width(cfg), cfg.policy.hidden, out_width)
    out = {"policy.hidden": (w, network_bytes(w, cfg.policy.hidden, rows))}
    if cfg.train.algorithm == "ppo":
        w = network_weights(3 * cfg.plant.n_modes + 1, cfg.ppo.critic_hidden, 1)
        out["ppo.critic_hidden"] = (w, network_bytes(w, cfg.ppo.critic_hidden, rows))
    return out


def training_memory_bytes(cfg: ExperimentConfig) -> int:
    """What a training needs [bytes]: its buffers and its networks."""
    return training_buffer_bytes(cfg) + sum(b for _, b in training_networks(cfg).values())


def evaluation_buffer_bytes(
    cfg: ExperimentConfig,
    trajectories: int | None = None,
    steps: int | None = None,
    batch: int | None = None,
    examples: int = 2,
) -> int:
    """Memory [bytes] of an evaluation's recording arrays (float64; M trajectories, S steps, N modes,
    K = min(examples, batch) example trajectories, R = S/eval.record_every + 2 recording times)::

        8*((S+1)*K*N*2 + S*K      every step of the example trajectories and their actions
           + R*(2 N + 2)          running sums of the recorded energies
           + M*N*4)               initial and final (q, p) of every trajectory
    """
    e = cfg.eval
    M = e.trajectories if trajectories is None else int(trajectories)
    S = e.steps if steps is None else int(steps)
    K = min(examples, e.batch if batch is None else int(batch))
    N = cfg.plant.n_modes
    R = S // e.record_every + 2
    return 8 * ((S + 1) * K * N * 2 + S * K + R * (2 * N + 2) + M * N * 4)


def check_memory(need: int, what: str, fix: str, memory: int | None = None) -> None:
    """Refuse (ConfigError) ``need`` bytes above half of ``memory`` (default: this machine's)."""
    memory = memory_bytes() if memory is None else memory
    if memory and need > memory // 2:
        raise ConfigError(
            f"{what}: needs {need / 2**30:.3g} GiB, more than half of this machine's {memory / 2**30:.3g} GiB; {fix}"
        )


def check_machine_limits(cfg: ExperimentConfig, memory: int | None = None, cpus: int | None = None) -> None:
    """Refuse (ConfigError) a thread count above THREADS_PER_CPU x cpus, or training buffers or
    evaluation arrays above half of ``memory`` (defaults: this machine's cpu count and memory)."""
    cpus = cpu_count() if cpus is None else cpus
    limit = THREADS_PER_CPU * cpus
    if cfg.train.threads > limit:
        raise ConfigError(
            f"train.threads = {cfg.train.threads}: must be in [0, {limit}] ({THREADS_PER_CPU} x "
            f"{cpus} cpus; 0 = automatic)"
        )
    if not 1 <= cfg.eval.workers <= limit:
        raise ConfigError(
            f"eval.workers = {cfg.eval.workers}: must be in [1, {limit}] ({THREADS_PER_CPU} x {cpus} cpus)"
        )
    t, e = cfg.train, cfg.eval
    for key, (weights, need) in training_networks(cfg).items():
        widths = list(cfg.policy.hidden if key == "policy.hidden" else cfg.ppo.critic_hidden)
        what = "the policy network" if key == "policy.hidden" else "the critic network"
        check_memory(need, f"{key} = {widths}: {what} ({weights:.2g} weights)", "use narrower layers", memory)
    check_memory(
        training_memory_bytes(cfg),
        f"train.steps = {t.steps} x train.batch = {t.batch}: the training buffers"
        + (" (PPO's included)" if t.algorithm == "ppo" else ""),
        "lower train.steps or train.batch",
        memory,
    )
    check_memory(
        evaluation_buffer_bytes(cfg),
        f"eval.steps = {e.steps}, eval.trajectories = {e.trajectories}: the evaluation's arrays",
        "lower eval.steps or eval.trajectories",
        memory,
    )


def default_config(
    preset: str = "four_mode_linear", modes: int | None = None, membrane: MembraneSpec | None = None
) -> ExperimentConfig:
    """The paper's settings for a preset (used when a TOML file leaves keys out): the plant preset
    (:func:`optocool_plant.params.preset_plant` with ``modes`` and ``membrane``) with the agent
    keys of :data:`PRESET_DEFAULTS` (a quadratic membrane: its levels span its drive_max)."""
    if preset not in PRESETS:
        raise ConfigError(f"plant.preset = {preset!r}: must be one of {sorted(PRESETS)}")
    try:
        plant = preset_plant(preset, modes, membrane)
    except ValueError as e:
        raise ConfigError(f"plant.{e}") from None
    own = PRESET_DEFAULTS.get(preset, {})
    if preset == "membrane" and plant.coupling == "quadratic":
        own = {**own, "action": {"scale": plant.drive_max / 10}}
    parts = {sec: cls(**own.get(sec, {})) for sec, cls in _SECTIONS.items()}
    return _check(ExperimentConfig(name=preset, preset=preset, plant=plant, **parts))


def config_from_dict(data: dict, where: str = "config", name: str | None = None) -> ExperimentConfig:
    """An ExperimentConfig from a TOML-shaped dict (every key optional), validated, machine limits
    included (:func:`check_machine_limits`)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a table of sections, not a {type(data).__name__}")
    data = dict(data)
    known = {"name", "plant", *_SECTIONS}
    for k in data:
        if k not in known:
            raise ConfigError(f"{where}: unknown section or key {k!r} (known: {', '.join(sorted(known))})")
    if "name" in data and not isinstance(data["name"], str):
        raise ConfigError(f"{where}: name = {data['name']!r}: must be a string (the run folder's name)")
    for sec in ("plant", *_SECTIONS):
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
    for sec, cls in _SECTIONS.items():
        cur = getattr(base, sec)
        sec_d = data.get(sec, {})
        if not isinstance(sec_d, dict):
            raise ConfigError(f"{where}: [{sec}] must be a table")
        sec_d = _renamed(sec, sec_d, where)
        parts[sec] = replace(
            cur, **{k: _coerce(f"{where} [{sec}]", cls, k, v, getattr(cur, k, None)) for k, v in sec_d.items()}
        )
    e = parts["eval"]
    if 1 <= e.trajectories < e.batch:  # one FMU instance holds them all (the rule of `evaluate --trajectories`)
        parts["eval"] = replace(e, batch=e.trajectories)
    cfg = ExperimentConfig(name=data.get("name", name or preset), preset=preset, plant=plant, **parts)
    _check_action(cfg.action)
    if "drive_max" not in plant_d:  # follow the action set unless given explicitly
        try:
            cfg = replace(cfg, plant=replace(plant, drive_max=cfg.max_drive))
        except ValueError as e:
            raise ConfigError(f"{where} [plant]: {e}") from None
    cfg = _check(cfg)
    check_machine_limits(cfg)
    return cfg


def _from_run_json(data, where: str, overrides=()) -> ExperimentConfig:
    """A run's config.json (ExperimentConfig.to_dict()) through the same checks as a TOML file, with
    ``overrides`` (``--set``) merged in like a TOML file's."""
    if not isinstance(data, dict) or not isinstance(data.get("plant"), dict):
        raise ConfigError(
            f"{where}: not a run's config.json (expected the sections name, preset, plant, {', '.join(_SECTIONS)})"
        )
    d = {k: v for k, v in data.items() if k != "preset"}
    d["plant"] = {"preset": data.get("preset", "four_mode_linear"), **data["plant"]}
    return config_from_dict(apply_overrides(d, overrides), where=where)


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
        sec = out.setdefault(parts[0], {})
        if not isinstance(sec, dict):
            raise ConfigError(f"--set {item!r}: {parts[0]!r} is not a section")
        sec[parts[1]] = value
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
    for sec in _SECTIONS:
        lines += ["", f"[{sec}]", *(f"{k} = {toml_value(v)}" for k, v in d[sec].items())]
    return "\n".join(lines)


def overrides_between(base: ExperimentConfig, cfg: ExperimentConfig) -> list[str] | None:
    """The ``section.key=value`` overrides that turn ``base`` into ``cfg`` (``load_config(base_name,
    overrides) == cfg``), or None when no overrides can (another plant preset)."""
    if base.preset != cfg.preset:
        return None
    a, b = base.to_dict(), cfg.to_dict()
    out = [f"name={toml_value(b['name'])}"] if a["name"] != b["name"] else []
    for sec in ("plant", *_SECTIONS):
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


def config_from_full_dict(d: dict) -> ExperimentConfig:
    """Inverse of ``ExperimentConfig.to_dict`` (used for checkpoints and run folders)."""
    try:
        plant = PlantConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["plant"].items()})
        # sections and keys added since a run was written take their defaults
        parts = {
            sec: cls(
                **{
                    k: tuple(v) if isinstance(v, list) else v
                    for k, v in _renamed(sec, d.get(sec, {}), "stored configuration").items()
                }
            )
            for sec, cls in _SECTIONS.items()
        }
        return _check(ExperimentConfig(name=d["name"], preset=d["preset"], plant=plant, **parts))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"stored configuration does not match this optocool version: {e}") from None
