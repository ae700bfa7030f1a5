"""The experiment's schema: frozen dataclasses, each field documented with its rule beside it.

An experiment has the sections ``[plant]``, ``[action]``, ``[policy]``, ``[train]``, ``[ppo]``,
``[eval]``; every key is optional and defaults to the values below (the paper's).
``[plant] preset = "..."`` picks the plant defaults (``four_mode_linear``,
``single_mode_parametric``, ``thermalization``, ``membrane``) that the other ``[plant]`` keys then
override; ``modes = N`` its number of modes, ``[plant.membrane]`` the membrane's parameters
(:class:`optocool_plant.params.MembraneSpec`) and ``measurement_strength = k`` a quantum-limited
detector (imprecision 1/(8k), backaction 2k).
Values of the wrong range raise :class:`ConfigError` with a one-line message naming the key. Every
float must be finite and within the range its field documents.

Reading files and ``--set`` overrides, and writing configs back as TOML: :mod:`optocool.loading`.
What the machine allows (threads, memory): :mod:`optocool.machine`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from optocool_plant.build import fmu_path as plant_fmu_path
from optocool_plant.params import (
    PRESETS,
    MembraneSpec,
    PlantConfig,
    preset_plant,
)

from optocool.algorithms import ALGORITHMS
from optocool.observations import OBSERVATIONS
from optocool.policy_spec import DETERMINISTIC_READOUTS, HEADS, KINDS, NORMALIZE
from optocool.returns import RETURN_BASELINES, REWARDS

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


# ------------------------------------------------------------------------------------ rules
@dataclass(frozen=True)
class Rule:
    """A field's rule: ``ok(value)``; else the one-line message ``<section>.<key> = <value>: <text>``
    (``text`` may be a function of nothing, for a choice list that grows, e.g. the observations)."""

    ok: Callable[[object], bool]
    text: str | Callable[[], str]

    def message(self, key: str, value) -> str:
        text = self.text() if callable(self.text) else self.text
        return f"{key} = {list(value) if isinstance(value, tuple) else value!r}: {text}"


def setting(default, ok: Callable[[object], bool], text: str | Callable[[], str], **metadata):
    """A config field with its default and its :class:`Rule` (checked by :func:`check_config`)."""
    return field(default=default, metadata={"rule": Rule(ok, text), **metadata})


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


def choice(default: str, names):
    """A field that is one of ``names``: the owner's declaration itself (a tuple, or a registry dict
    that may grow), kept as the field's ``choices`` (tests/test_config.py checks it is the owner's)."""
    return setting(default, lambda v: v in names, lambda: f"must be {_one_of(names)}", choices=names)


def widths(default: tuple[int, ...]):
    """A list of layer widths (policy.hidden, ppo.critic_hidden)."""
    return setting(
        default,
        lambda w: 1 <= len(w) <= LAYERS_MAX and all(_int_in(h, 1, WIDTH_MAX) for h in w),
        f"must be a list of 1 to {LAYERS_MAX} widths in [1, {WIDTH_MAX}]",
    )


def integer(default: int, lo: int, hi: int, text: str | None = None):
    """An integer in [lo, hi]."""
    return setting(default, lambda v: lo <= v <= hi, text or f"must be in [{lo:g}, {hi:g}]")


def seed_field(default: int):
    """A seed: an integer in [0, SEED_MAX]."""
    return setting(default, lambda v: _int_in(v, 0, SEED_MAX), "must be an integer in [0, 2**63 - 1]")


@dataclass(frozen=True)
class ActionConfig:
    """How the agent's discrete actions map onto the FMU's real ``drive`` input.

    Level of action a (a = 0..n_actions-1): ``level = scale * (a - offset)`` with offset 0 for
    one-sided kicks and (n_actions-1)/2 with ``plant.two_sided``. In free space the drive is the
    level (the intensity). With a finite cavity the drive is the input amplitude that gives that
    intensity in steady state, ``drive = kappa * sqrt(level)``.
    Linear task: ``scale`` is the kick scale s, F_j = -g_j s a. Parametric task: ``scale = I_max/10``.
    """

    n_actions: int = setting(
        11,
        lambda v: _int_in(v, 2, INT_MAX),
        "must be an integer >= 2 (a policy needs at least two actions to choose from)",
    )
    """Number of discrete actions (the paper: 11, a in {0..10})."""
    scale: float = setting(1.0, lambda v: _finite_in(v, 0.0, math.inf, lo_open=True), "must be a finite number > 0")
    """Drive level per action unit: kick scale s (linear) or I_max/(n_actions-1) (quadratic)."""


@dataclass(frozen=True)
class PolicyConfig:
    """Dense policy network: ReLU hidden layers, softmax over the actions (paper Table A1)."""

    hidden: tuple[int, ...] = widths((100, 100))
    """Hidden layer widths: (60, 60) for one mode, (100, 100) for four in the paper."""
    observation: str = choice("collective", OBSERVATIONS)
    """'collective': (Q, Qdot) (paper); 'full': every (q_j, w_j p_j), for comparison; 'signal': the
    detector's noisy y_k = Q + sqrt(S/dt) xi_k only (plant.imprecision S; Qdot not measured);
    'filter': the Kalman filter's estimate of every (q_j, w_j p_j) from (Q, Qdot) and the drives.
    Rule (:data:`CROSS_RULES`): 'filter' needs plant.coupling = 'linear' and cavity = false."""
    obs_scale: float = 0.0
    """Divide observations by this fixed scale; 0 means the thermal rms sqrt(sum_j (nbar_j+1/2)).
    Rule (:func:`check_config`, it needs the plant): 0, or within :data:`OBS_SCALE_FACTOR` of the
    thermal rms."""
    kind: str = choice("mlp", KINDS)
    """'mlp': the current observation only (paper); 'history': a window of past observations and
    actions (memory for the partial observation; optocool.policy)."""
    history: int = integer(16, 1, 1024)
    """kind = 'history': number k of (observation, previous action) rows in the window."""
    stride: int = integer(4, 1, 1000)
    """kind = 'history': steps between the window's rows (the window spans (k-1)*stride+1 steps)."""
    normalize: str = choice("window", NORMALIZE)
    """kind = 'history': 'window' divides the window's observations by their rms and appends its
    log (scale-free input); 'fixed' feeds them as they are."""
    head: str = choice("softmax", HEADS)
    """'softmax': free logits over the levels (paper); 'gaussian': a discretised Gaussian over the
    ordered levels (unimodal, so the greedy argmax is the policy's centre; optocool.policy)."""


@dataclass(frozen=True)
class TrainConfig:
    """Training through the FMU: the shared part (REINFORCE: paper Methods C, Table A1)."""

    @property
    def worker_batch(self) -> int:
        """Trajectories each FMU worker process steps: batch / workers (the size of its FMU)."""
        return self.batch // self.workers

    algorithm: str = choice("reinforce", ALGORITHMS)
    """'reinforce': the paper's policy gradient; 'ppo': PPO with GAE and a critic ([ppo])."""
    epochs: int = integer(400, 1, EPOCHS_MAX, f"must be in [1, {EPOCHS_MAX}]")
    """Number of policy updates (one per batch)."""
    batch: int = integer(80, 1, INT_MAX, "must be >= 1")
    """Trajectories per epoch (one batched FMU instance)."""
    steps: int = integer(4000, 1, INT_MAX, "must be >= 1")
    """Control steps per trajectory (dt each)."""
    lr: float = setting(
        6e-4, lambda v: _finite_in(v, 0.0, LR_MAX, lo_open=True), f"must be a finite number in (0, {LR_MAX:g}]"
    )
    """Adam learning rate, in (0, 1] (paper: 8e-5 one mode, 6e-4 four modes)."""
    lr_final_factor: float = setting(
        1.0, lambda v: _finite_in(v, 0.0, 1.0, lo_open=True), "must be a finite number in (0, 1]"
    )
    """Learning-rate schedule: the rate falls linearly from train.lr in epoch 1 to
    lr_final_factor x train.lr in the last epoch (train.epochs); in (0, 1], 1: constant (paper)."""
    seed: int = seed_field(0)
    """Seed (>= 0) of the agent's generator: initial states, noise normals, action sampling, weights."""
    device: str = "cpu"
    """Torch device for the policy ('cpu' or e.g. 'cuda')."""
    reward: str = choice("paper", REWARDS)
    """'paper': R_t = (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}); 'energy_drop': R_t = E_t - E_{t+dt};
    'log_energy': R_t = ln E_t - ln E_{t+dt} (scale-free: sums to ln of the cooling factor)."""
    gamma: float = setting(1.0, lambda v: 0 < v <= 1, "must be in (0, 1]")
    """Discount per step (REINFORCE: paper 1; PPO: horizon 1/(1-gamma) steps)."""
    reward_to_go: bool = False
    """Weight log pi(a_t|s_t) by the return from t on instead of the whole trajectory's return."""
    return_baseline: str = choice("paper", RETURN_BASELINES)
    """REINFORCE's return baseline b, subtracted from the returns: 'paper': mean of earlier epochs'
    average returns; 'batch': this batch's mean; 'none'. (Formerly ``baseline``, still read: see
    :data:`RENAMED_KEYS`. Not the baseline *controllers* of optocool.controllers.baselines.)"""
    normalize_advantages: bool = False
    """Divide advantages by their batch standard deviation (after subtracting the return baseline)."""
    reward_scale: float = setting(
        1.0,
        lambda v: _finite_in(abs(v), 0.0, REWARD_SCALE_MAX, lo_open=True),
        f"must be a finite nonzero number with |reward_scale| <= {REWARD_SCALE_MAX:g}",
    )
    """Multiply rewards by this; nonzero, |reward_scale| <= 1e6 (paper: 1.0)."""
    checkpoint_every: int = integer(10, 1, INT_MAX, "must be >= 1")
    """Write a checkpoint every this many epochs (and at the end)."""
    displaced_starts: float = setting(0.0, lambda v: 0 <= v <= 1, "must be in [0, 1]")
    """Share of each epoch's training trajectories that start in a displaced state (linear free-space
    plants): at the equilibrium of a random held kick level, with thermal fluctuations scaled by
    10^U(-3, 0) in energy (CoolingEnv.displaced_states). Teaches the policy to leave the states a
    greedy policy gets stuck in (a held maximal kick); 0: all thermal (paper). Evaluation always
    starts thermal."""
    cooled_starts: float = setting(0.0, lambda v: 0 <= v <= 1, "must be in [0, 1 - train.displaced_starts]")
    """Share of each epoch's training trajectories that start already cooled: the thermal state with
    every mode's energy scaled by one factor 10^U(-4, 0) per trajectory (CoolingEnv.displaced_states),
    so short episodes train the floor and every stage of the cool-down. 0: all thermal (paper).
    With displaced_starts, the two shares together are at most 1. Evaluation always starts thermal."""
    validate_every: int = integer(0, 0, 10**6, "must be in [0, 1e6]")
    """Every this many epochs (0: never), run the *greedy* policy on a fixed validation set of
    train.batch thermal trajectories x train.steps steps (seed train.validate_seed, distinct from
    the training and test seeds) and keep the policy with the lowest mean energy over the second
    half of those episodes in RUN/best.pt, which ``optocool evaluate`` then tests. Model
    selection on held-out data: it catches greedy failure modes (e.g. a stuck maximal kick) that
    the sampled training rollouts do not show. Does not change the training itself. Every epoch's
    score comes with its SE (``validation_se``: the per-trajectory scores' std / sqrt(B)) and,
    against the best so far on the same trajectories (common random numbers), the difference and
    its paired SE (``validation_vs_best``, ``validation_vs_best_se``; history and TensorBoard)."""
    validate_seed: int = seed_field(99991)
    """Seed of the validation set (initial states and noise)."""
    validate_steps: int = integer(0, 0, 10**7, "must be in [0, 1e7]")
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
    train.teacher on the task of this action.scale. Rule (:data:`CROSS_RULES`): needs a train.teacher."""
    teacher_rollouts: int = setting(1, lambda v: _int_in(v, 1, 100), "must be in [1, 100]")
    """Rounds of the warm start, one rollout of train.batch x train.steps each: the first with the
    teacher acting, every later one with the warm-started policy acting and the teacher labelling
    the states it visits (DAgger); one tenth of the trajectories is held out to measure the
    agreement. In [1, 100]."""
    teacher_dagger: bool = True
    """The rounds after the first (train.teacher_rollouts > 1): true: DAgger, the actor is refitted
    to the teacher's labels of the policy's states (and the critic on all rounds' returns); false:
    a value warm-up, only the critic is refitted, to the returns of the policy's own rollouts."""
    teacher_updates: int = setting(300, lambda v: _int_in(v, 1, 10**6), "must be in [1, 1e6]")
    """Minibatch steps per round (ppo.minibatch transitions each, Adam at train.teacher_lr, on all
    rounds' data so far); in [1, 1e6]."""
    teacher_lr: float = setting(
        1e-3, lambda v: _finite_in(v, 0.0, LR_MAX, lo_open=True), f"must be a finite number in (0, {LR_MAX:g}]"
    )
    """Adam learning rate of the warm start, in (0, 1]."""
    workers: int = 1
    """FMU worker processes stepping the batch (results do not depend on it). Rule
    (:data:`CROSS_RULES`): >= 1 and a divisor of train.batch; at most 4 x cpu count (:mod:`optocool.machine`)."""
    threads: int = integer(0, 0, INT_MAX, "must be >= 0 (0 = min(cpu count, 4))")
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

    gae_lambda: float = setting(0.95, lambda v: 0 <= v <= 1, "must be in [0, 1]")
    """GAE lambda (0: one-step TD advantages, 1: Monte-Carlo returns)."""
    clip: float = setting(0.2, lambda v: 0 < v < 1, "must be in (0, 1)")
    """Clip range epsilon of the probability ratio."""
    update_epochs: int = integer(4, 1, 100)
    """Passes over the sampled transitions per rollout."""
    minibatch: int = integer(4096, 1, INT_MAX, "must be >= 1")
    """Transitions per gradient step."""
    sample_fraction: float = setting(0.25, lambda v: 0 < v <= 1, "must be in (0, 1]")
    """Share of the rollout's T*B transitions used for the update (drawn afresh each rollout;
    consecutive steps are strongly correlated, so a subsample loses little)."""
    value_coef: float = setting(0.5, lambda v: 0 <= v < 1e6, "must be in [0, 1e6)")
    """Weight of the value loss."""
    entropy_coef: float = setting(0.001, lambda v: 0 <= v < 1e3, "must be in [0, 1e3)")
    """Weight of the entropy bonus."""
    max_grad_norm: float = setting(0.5, lambda v: 0 < v < 1e6, "must be in (0, 1e6)")
    """Clip the global gradient norm to this."""
    critic_hidden: tuple[int, ...] = widths((128, 128))
    """Hidden widths of the critic."""
    anchor: float = setting(0.0, lambda v: 0 <= v < 1e6, "must be in [0, 1e6)")
    """Weight w_0 of the anchor to the policy PPO starts from (the warm start): the loss adds
    w_k mean_x KL(pi_0(.|x) || pi_theta(.|x)) in update k = 0, 1, ..; 0 = off (bit-identical)."""
    anchor_decay: float = setting(0.95, lambda v: 0 < v <= 1, "must be in (0, 1]")
    """Annealing of the anchor's weight per update: w_k = anchor * anchor_decay^k, in (0, 1]."""


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of a trained policy (paper: 4000 fresh thermal trajectories, 20000 steps)."""

    trajectories: int = 4000
    """Test trajectories. Rule (:data:`CROSS_RULES`): a positive multiple of eval.batch."""
    steps: int = integer(20000, 1, INT_MAX, "must be >= 1")
    batch: int = 1000
    """Trajectories per FMU instance: trajectories must be a multiple, or fewer than batch (then one
    instance holds them all and batch becomes trajectories, as with ``evaluate --trajectories``)."""
    greedy: bool = True
    """Act deterministically (readout); false samples from the policy."""
    readout: str = choice("argmax", DETERMINISTIC_READOUTS)
    """Deterministic readout of the softmax policy: 'argmax' (the paper's greedy test), 'mean'
    (the action nearest the policy's mean action) or 'dither' (error-diffusion quantisation of the
    mean action: the levels follow it on average; optocool.policy.Readout). Training
    validation (train.validate_every) uses the same readout."""
    seed: int = seed_field(12345)
    """Seed (>= 0) for the test set's initial states and noise (distinct from training)."""
    record_every: int = integer(20, 1, INT_MAX, "must be >= 1")
    """Record mean energies every this many steps."""
    workers: int = integer(1, 1, INT_MAX, "must be >= 1")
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

    @property
    def plant_label(self) -> str:
        """What the plant is, for titles and progress lines: "membrane, 16 modes" (:func:`plant_label`)."""
        return plant_label(self.preset, self.plant.n_modes)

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


def plant_label(preset: str, n_modes) -> str:
    """The preset and N of a plant, "membrane, 16 modes" (a run's title names what ran, not only
    its config file); ``n_modes`` None (an old metrics.json): the preset alone."""
    if n_modes is None:
        return str(preset)
    return f"{preset}, {n_modes} mode{'' if n_modes == 1 else 's'}"


SECTIONS = {"action": ActionConfig, "policy": PolicyConfig, "train": TrainConfig, "ppo": PPOConfig, "eval": EvalConfig}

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


def renamed_keys(sec: str, d: dict, where: str) -> dict:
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


def thermal_rms(plant: PlantConfig) -> float:
    """sqrt(sum_j (nbar_j + 1/2)): the observations' scale when policy.obs_scale = 0."""
    return float(math.sqrt(sum(n + 0.5 for n in plant.nbar)))


def check_section(sec: str, part) -> None:
    """Refuse (ConfigError) the first field of the section ``part`` that breaks its :class:`Rule`."""
    for f in fields(part):
        rule = f.metadata.get("rule")
        if rule is not None and not rule.ok(getattr(part, f.name)):
            raise ConfigError(rule.message(f"{sec}.{f.name}", getattr(part, f.name)))


def check_action(a: ActionConfig) -> None:
    """The action set on its own (checked before plant.drive_max is derived from it)."""
    check_section("action", a)


#: the rules that tie keys of several sections together: (ok(cfg), message(cfg)), in this order
CROSS_RULES: tuple[tuple[Callable[[ExperimentConfig], bool], Callable[[ExperimentConfig], str]], ...] = (
    (
        lambda c: c.train.displaced_starts + c.train.cooled_starts <= 1,
        lambda c: f"train.cooled_starts = {c.train.cooled_starts}: must be in [0, 1 - train.displaced_starts]",
    ),
    (
        lambda c: bool(c.train.teacher or not c.train.teacher_params),
        lambda c: f"train.teacher_params = {c.train.teacher_params!r}: needs a train.teacher (or set it to '')",
    ),
    (
        lambda c: c.train.displaced_starts == 0 or (c.plant.coupling == "linear" and not c.plant.cavity),
        lambda c: "train.displaced_starts needs plant.coupling = 'linear' and cavity = false (set it to 0)",
    ),
    (
        lambda c: (
            not OBSERVATIONS[c.policy.observation].filtered or (c.plant.coupling == "linear" and not c.plant.cavity)
        ),
        lambda c: (
            f"policy.observation = {c.policy.observation!r}: the Kalman filter's model needs "
            "plant.coupling = 'linear' and plant.cavity = false"
        ),
    ),
    (
        lambda c: c.train.workers >= 1 and c.train.batch % c.train.workers == 0,
        lambda c: f"train.workers = {c.train.workers}: must be >= 1 and divide train.batch",
    ),
    (
        lambda c: c.eval.trajectories >= 1 and c.eval.batch >= 1 and c.eval.trajectories % c.eval.batch == 0,
        lambda c: (
            f"eval.trajectories = {c.eval.trajectories} must be a positive multiple of eval.batch = {c.eval.batch}"
        ),
    ),
)


def check_config(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` if every field keeps its :class:`Rule` and the :data:`CROSS_RULES` hold, else
    ConfigError (one line) for the first that does not."""
    problem = run_name_problem(cfg.name)
    if problem:
        raise ConfigError(problem)
    for sec in SECTIONS:
        check_section(sec, getattr(cfg, sec))
    for j, n in enumerate(cfg.plant.nbar):
        if not _finite_in(n, 0.0, NBAR_MAX):
            raise ConfigError(
                f"plant.nbar[{j + 1}] = {n!r}: must be in [0, {NBAR_MAX:g}] (the agent's float32 returns overflow beyond)"
            )
    for ok, message in CROSS_RULES:
        if not ok(cfg):
            raise ConfigError(message(cfg))
    p, a = cfg.policy, cfg.action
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
    parts = {sec: cls(**own.get(sec, {})) for sec, cls in SECTIONS.items()}
    return check_config(ExperimentConfig(name=preset, preset=preset, plant=plant, **parts))


def config_from_full_dict(d: dict) -> ExperimentConfig:
    """Inverse of ``ExperimentConfig.to_dict`` (used for checkpoints and run folders)."""
    try:
        plant = PlantConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["plant"].items()})
        # sections and keys added since a run was written take their defaults
        parts = {
            sec: cls(
                **{
                    k: tuple(v) if isinstance(v, list) else v
                    for k, v in renamed_keys(sec, d.get(sec, {}), "stored configuration").items()
                }
            )
            for sec, cls in SECTIONS.items()
        }
        return check_config(ExperimentConfig(name=d["name"], preset=d["preset"], plant=plant, **parts))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"stored configuration does not match this optocool version: {e}") from None
