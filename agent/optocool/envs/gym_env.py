"""Gymnasium environments over the plant FMU: one trajectory (``gymnasium.Env``) or a whole batch in
one batched FMU instance (``gymnasium.vector.VectorEnv``).

Registered ids (on ``import optocool.envs``, which imports this module; see :func:`register_envs`)::

    optocool/FourModeCooling-v0            four modes, linear one-sided kicks, observes (Q, Qdot)
    optocool/FourModeCoolingFullState-v0   the same plant, observes every (q_j, w_j p_j)
    optocool/ParametricCooling-v0          one mode, quadratic (spring-shift) coupling, (q, qdot)

Each id has ``entry_point`` (:class:`CoolingGymEnv`, wrapped by Gymnasium in ``TimeLimit`` with the
paper's 4000 steps) and ``vector_entry_point`` (:class:`CoolingVectorEnv`, ``num_envs`` trajectories
in one FMU instance), so both of these work::

    env = gymnasium.make("optocool/FourModeCooling-v0", max_episode_steps=500)
    envs = gymnasium.make_vec("optocool/FourModeCooling-v0", num_envs=64)

(With one mode, (q, qdot) is already the full state, so ParametricCooling has no FullState twin.)

Both classes step the FMU through :class:`optocool.env.CoolingEnv` (no raw FMI calls here) and take
the reward from :func:`optocool.returns.step_rewards`, the one definition of the paper's reward.
Unless ``fmu_path`` is given, the FMU is ``cfg.fmu_path(B)`` in the FMU folder
(:func:`optocool_plant.build.fmu_dir`: build/fmus/ of a source checkout, else the per-user cache), built there on first
use (and rebuilt if it is stale) so that ``gymnasium.make`` just works.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from optocool_plant.core import energy as core_energy
from optocool_plant.core import stationary_energy, thermal_state, total_energy

from optocool.config import ConfigError, ExperimentConfig, config_from_full_dict
from optocool.loading import load_config
from optocool.returns import REWARDS, step_rewards

#: the paper's episode length (training: 80 trajectories x 4000 steps of dt = 0.05)
PAPER_EPISODE_STEPS = 4000
#: frames per second of rendered videos (one frame per step: 1.5 / omega_1 of plant time per second)
RENDER_FPS = 30

ENV_IDS = {
    "optocool/FourModeCooling-v0": {"config": "four_mode_linear"},
    "optocool/FourModeCoolingFullState-v0": {"config": "four_mode_linear", "observation": "full"},
    "optocool/ParametricCooling-v0": {"config": "single_mode_parametric"},
}


# ---------------------------------------------------------------------------------------- helpers
def resolve_config(
    config: str | Path | ExperimentConfig = "four_mode_linear",
    observation: str | None = None,
    action_scale: float | None = None,
) -> ExperimentConfig:
    """The experiment config an environment runs: a name in configs/, a TOML path or a config,
    with the observation ('collective' or 'full') and the action scale optionally replaced.

    A new ``action_scale`` moves ``plant.drive_max`` to the largest drive of the new action set,
    as a TOML file without an explicit ``drive_max`` does.
    """
    cfg = config if isinstance(config, ExperimentConfig) else load_config(config)
    if observation is None and action_scale is None:
        return cfg
    d = cfg.to_dict()
    if observation is not None:
        if observation not in ("collective", "full"):
            raise ConfigError(f"observation = {observation!r}: must be 'collective' or 'full'")
        d["policy"]["observation"] = observation
    if action_scale is not None:
        if not (isinstance(action_scale, (int, float)) and np.isfinite(action_scale) and action_scale > 0):
            raise ConfigError(f"action_scale = {action_scale!r}: must be a finite number > 0")
        d["action"]["scale"] = float(action_scale)
        d["plant"]["drive_max"] = replace(cfg, action=replace(cfg.action, scale=float(action_scale))).max_drive
    return config_from_full_dict(d)


def _open_cooling_env(cfg: ExperimentConfig, batch: int, fmu_path: str | Path | None):
    """A CoolingEnv on ``fmu_path``, or on the FMU folder's FMU for (preset, batch), built if missing or
    unusable (stale core, truncated file; :func:`optocool.env.fmu_for`). An explicit ``fmu_path`` is
    never rebuilt."""
    from optocool.env import CoolingEnv, fmu_for

    return CoolingEnv(cfg, batch, fmu_path=fmu_for(cfg, batch, fmu_path, quiet=True))


class _Episodes:
    """B cooling episodes in one CoolingEnv: thermal starts, rewards, per-row restarts.

    The generator that draws initial states and noise is ``self.env.rng``; the Gymnasium classes
    point it at their ``np_random`` so that ``reset(seed=...)`` fixes everything.
    """

    def __init__(self, cfg: ExperimentConfig, batch: int, fmu_path, reward: str | None, reward_scale: float | None):
        reward = cfg.train.reward if reward is None else reward
        scale = cfg.train.reward_scale if reward_scale is None else reward_scale
        if reward not in REWARDS:
            raise ConfigError(f"reward = {reward!r}: must be one of {REWARDS}")
        if not (isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0):
            raise ConfigError(f"reward_scale = {scale!r}: must be a finite number > 0")
        self.cfg, self.batch = cfg, int(batch)
        self.reward, self.reward_scale = reward, float(scale)
        self.env = _open_cooling_env(cfg, self.batch, fmu_path)
        self.n_modes = cfg.plant.n_modes
        self.n_actions = cfg.action.n_actions
        self.obs_dim = self.env.obs_dim
        self.dt = cfg.plant.dt
        self.ebar = stationary_energy(cfg.plant)
        self.e0 = np.zeros(self.batch)  # E_0 of each row's episode
        self.e = np.zeros(self.batch)  # E_t, the latest total energy
        self.t = np.zeros(self.batch, dtype=np.int64)  # steps since each row's start
        self.frames: FrameRenderer | None = None  # set by the Gymnasium classes when rendering

    def start(self, mask: np.ndarray | None = None, q0=None, p0=None) -> np.ndarray:
        """(Re)start the rows in ``mask`` (all rows if None) from a thermal state, or from the
        given (q0, p0) (N,) or (B, N); the other rows continue from their current state.

        A partial restart re-initialises the FMU with every row's state (the others' carried over,
        cavity field included; restarted rows get an empty cavity, as after a full reset): the
        plant is time-invariant, so restarting the FMU clock is exact.
        """
        env, B, N = self.env, self.batch, self.n_modes
        if q0 is not None or p0 is not None:
            try:
                q0 = np.broadcast_to(np.asarray(0.0 if q0 is None else q0, float), (B, N))
                p0 = np.broadcast_to(np.asarray(0.0 if p0 is None else p0, float), (B, N))
            except ValueError:
                raise ValueError(f"q0, p0: must be arrays of {N} values (one per mode) or ({B}, {N})") from None
        if mask is None or mask.all():
            obs, e0 = env.reset(q0, p0) if q0 is not None else env.reset()
            self.e0[:], self.e[:], self.t[:] = e0, e0, 0
            if self.frames is not None:
                self.frames.restart(None, *env.state())
            return obs
        rows = np.flatnonzero(mask)
        q, p = env.state()
        if q0 is not None:
            q[rows], p[rows] = q0[rows], p0[rows]
        else:
            q[rows], p[rows] = thermal_state(env.rng.standard_normal((rows.size, N, 2)), self.ebar)
        alpha = None
        if self.cfg.plant.cavity:
            fmu = env.plant.fmu
            alpha = fmu.get_real(fmu.vrs("alpha"), np.zeros(B)).copy()
            alpha[rows] = 0.0  # a new episode starts with an empty cavity
        obs, e = env.reset(q, p, alpha0=alpha)
        self.e0[rows] = self.e[rows] = e[rows]
        self.t[rows] = 0
        if self.frames is not None:
            self.frames.restart(mask, q, p)
        return obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One dt for every row. Returns (obs (B, d), rewards (B,))."""
        obs, e_new = self.env.step(actions)
        # step_rewards on the 3-row sequence (E_0, E_t, E_t+dt): its last row is this step's reward
        r = step_rewards(np.stack([self.e0, self.e, e_new]), self.reward, self.reward_scale)[-1]
        self.e = e_new
        self.t += 1
        if self.frames is not None:
            self.frames.record(*self.env.state(), actions)
        return obs, r

    def info(self) -> dict[str, np.ndarray]:
        """Per-row diagnostics: mode energies (B, N), total energy, E_0 [quanta], time [1/omega_1]."""
        return {
            "energies": self.env.energies(),
            "energy_total": self.e.copy(),
            "E0": self.e0.copy(),
            "time": self.t * self.dt,
        }

    def check_actions(self, actions) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self.batch,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(
                f"actions: got shape {a.shape} dtype {a.dtype}, expected {self.batch} "
                f"integers in [0, {self.n_actions - 1}]"
            )
        if a.min() < 0 or a.max() >= self.n_actions:
            bad = a[(a < 0) | (a >= self.n_actions)][0]
            raise ValueError(f"action = {bad}: must be an integer in [0, {self.n_actions - 1}]")
        return a

    def close(self):
        self.env.close()


def _observation_space(dim: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)


# -------------------------------------------------------------------------------------- rendering
#: colours (RGB) of the frames
_BG, _AXIS, _RING, _TRAIL, _DOT = (250, 250, 250), (200, 200, 200), (225, 225, 235), (70, 110, 200), (200, 40, 40)
_BAR, _BAR_TOTAL, _BAR_ACTION, _MARK = (70, 160, 90), (60, 60, 60), (230, 140, 20), (120, 120, 120)


class FrameRenderer:
    """RGB frames of B trajectories for ``render_mode="rgb_array"`` (pure NumPy, no plotting library).

    A frame (``uint8`` array (H, W, 3)) has one phase-space panel per mode, (q_j, p_j) in units of
    the thermal rms sqrt(nbar_j + 1/2) (axes span +-3 rms; the grey ring is 1 rms), with the
    trajectory's last ``trail`` steps as blue dots and the current point as a red disk; right of
    them vertical bars: each mode's energy E_j / (nbar_j + 1/2) (green; full height = 3, the tick
    at 1 is the thermal mean), the total E_t / E_0 of the episode (dark; full height = 1.5, tick at
    1) and the current action a / (n_actions - 1) (orange). Panels are ``panel`` pixels square.

    :meth:`restart` and :meth:`record` are called by the environments at each (re)start and step
    (only when rendering is on: an environment with ``render_mode=None`` has no renderer).
    """

    def __init__(self, cfg: ExperimentConfig, batch: int, trail: int = 128, panel: int = 96):
        self.n_modes, self.batch, self.trail, self.panel = cfg.plant.n_modes, int(batch), int(trail), int(panel)
        self.n_actions = cfg.action.n_actions
        self.rms = np.sqrt(stationary_energy(cfg.plant))  # thermal rms of q_j and p_j
        self.ebar = stationary_energy(cfg.plant)
        self.cols = min(self.n_modes, 2 if self.n_modes == 4 else 4)
        self.rows = -(-self.n_modes // self.cols)
        self.bar_w = 14
        self.height = self.rows * self.panel
        self.width = self.cols * self.panel + (self.n_modes + 2) * (self.bar_w + 6) + 6
        self._hist = np.zeros((self.batch, self.trail, self.n_modes, 2))  # ring buffer of (q, p)
        self._n = np.zeros(self.batch, dtype=np.int64)  # points recorded per row
        self._e0 = np.ones(self.batch)
        self._action = np.zeros(self.batch, dtype=np.int64)
        self._background = self._draw_background()

    def restart(self, rows: np.ndarray | None, q: np.ndarray, p: np.ndarray) -> None:
        """Rows ``rows`` (a bool mask; None: all) start a new episode at state (q, p) (B, N)."""
        m = np.ones(self.batch, bool) if rows is None else np.asarray(rows, bool)
        self._n[m] = 0
        self._action[m] = 0
        self._e0[m] = np.maximum(total_energy(core_energy(q[m], p[m])), 1e-12)
        self._push(m, q, p)

    def record(self, q: np.ndarray, p: np.ndarray, actions: np.ndarray) -> None:
        """Every row made one step with ``actions`` (B,) and is now at (q, p)."""
        self._action[:] = actions
        self._push(np.ones(self.batch, bool), q, p)

    def _push(self, m, q, p):
        slot = self._n[m] % self.trail
        self._hist[np.flatnonzero(m), slot, :, 0] = q[m]
        self._hist[np.flatnonzero(m), slot, :, 1] = p[m]
        self._n[m] += 1

    def _draw_background(self) -> np.ndarray:
        img = np.empty((self.height, self.width, 3), np.uint8)
        img[...] = _BG
        P = self.panel
        yy, xx = np.mgrid[0:P, 0:P]
        r = np.hypot(xx - P / 2, yy - P / 2) / (P / 2 - 2) * 3  # in rms units
        for j in range(self.n_modes):
            y0, x0 = (j // self.cols) * P, (j % self.cols) * P
            tile = img[y0 : y0 + P, x0 : x0 + P]
            tile[np.abs(r - 1) < 0.04] = _RING
            tile[P // 2, :], tile[:, P // 2] = _AXIS, _AXIS
            tile[[0, -1], :], tile[:, [0, -1]] = _AXIS, _AXIS
        for k, (top, tick) in enumerate(self._bar_scales()):
            x = self._bar_x(k)
            img[-1, x : x + self.bar_w] = _AXIS
            if tick is not None:
                y = self.height - 1 - int(round(tick / top * (self.height - 4)))
                img[y, x - 2 : x + self.bar_w + 2] = _MARK
        return img

    def _bar_scales(self):
        """(full-scale value, tick) of each bar: modes, total, action."""
        return [(3.0, 1.0)] * self.n_modes + [(1.5, 1.0), (1.0, None)]

    def _bar_x(self, k: int) -> int:
        return self.cols * self.panel + 6 + k * (self.bar_w + 6)

    def frame(self, row: int = 0) -> np.ndarray:
        """The frame of trajectory ``row``: uint8 (H, W, 3)."""
        img = self._background.copy()
        P, n = self.panel, int(min(self._n[row], self.trail))
        if n == 0:
            return img
        order = np.arange(self._n[row] - n, self._n[row]) % self.trail
        pts = self._hist[row, order] / self.rms[None, :, None]  # (n, N, 2) in rms units
        pix = np.clip(np.rint(P / 2 + pts / 3 * (P / 2 - 2)), 2, P - 3).astype(np.intp)  # disk stays inside
        for j in range(self.n_modes):
            y0, x0 = (j // self.cols) * P, (j % self.cols) * P
            xs, ys = x0 + pix[:, j, 0], y0 + (P - 1 - pix[:, j, 1])  # p up
            img[ys[:-1], xs[:-1]] = _TRAIL
            cy, cx = ys[-1], xs[-1]
            img[cy - 2 : cy + 3, cx - 2 : cx + 3] = _DOT
        q, p = self._hist[row, order[-1], :, 0], self._hist[row, order[-1], :, 1]
        e = core_energy(q[None], p[None])[0]
        values = list(e / self.ebar) + [e.sum() / self._e0[row], self._action[row] / max(self.n_actions - 1, 1)]
        colours = [_BAR] * self.n_modes + [_BAR_TOTAL, _BAR_ACTION]
        for k, ((top, _), v, c) in enumerate(zip(self._bar_scales(), values, colours)):
            h = int(round(min(max(v, 0.0), top) / top * (self.height - 4)))
            if h:
                x = self._bar_x(k)
                img[self.height - 1 - h : self.height - 1, x : x + self.bar_w] = c
        return img


def check_render_mode(render_mode) -> str | None:
    """``render_mode`` if it is one the environments support, else a ValueError naming them."""
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode = {render_mode!r}: must be None or 'rgb_array'")
    return render_mode


# ------------------------------------------------------------------------------ single trajectory
class CoolingGymEnv(gymnasium.Env):
    """Feedback cooling of the mechanical modes of a membrane, observing one collective signal.

    ## Description

    The plant (paper: Model; :class:`optocool_plant.params.PlantConfig`) is N thermal mechanical
    modes q_j, p_j with frequencies w_j, damping gamma_j and bath occupancy nbar_j, integrated
    exactly over each control step dt = 0.05 / omega_1 inside an FMI 2.0 FMU (pythonfmu, stepped
    through fmpy). The agent picks one of ``n_actions`` laser intensities each step, held for the
    step. With the linear (radiation-pressure) coupling of ``optocool/FourModeCooling-v0`` the
    intensity kicks every mode, F_j = -g_j s a (one-sided); with the quadratic coupling of
    ``optocool/ParametricCooling-v0`` it shifts the spring, D = 2 g2 I with I = (I_max/10) a.
    The goal is to lower the total energy E = sum_j (q_j^2 + p_j^2)/2 [quanta] while seeing only
    the collective (Q, Qdot) the cavity output carries.

    ## Action Space

    ``Discrete(n_actions)`` (the paper: 11). Action a is the drive level ``s * a`` with the kick
    scale s = ``action_scale`` (default 1 for four modes, 0.5e6 intensity units for the parametric
    task); see :meth:`optocool.config.ExperimentConfig.drive_levels`.

    ## Observation Space

    ``Box(-inf, inf, (2,), float32)``: (Q, Qdot) / sigma with Q = sum_j q_j, Qdot = sum_j w_j p_j
    (for one mode: (q, qdot)). With ``observation='full'`` (``...FullState-v0``):
    ``Box(-inf, inf, (2N,), float32)`` = (q_1..q_N, w_1 p_1..w_N p_N) / sigma. sigma is fixed:
    the config's ``obs_scale()``, by default the thermal rms sqrt(sum_j (nbar_j + 1/2)) (20.05 for
    four modes, 10.02 for one), so thermal observations are of order one.

    ## Rewards

    The paper's reward R_t = c (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}) (theta(x) = 1 for x > 0 else 0):
    rewarded only on steps that lower the energy, by how far it is below the episode's start.
    ``reward='energy_drop'`` gives R_t = c (E_t - E_{t+dt}) instead (its sum is the energy removed).
    c = ``reward_scale``, default 1 (the paper's Table A1). Thermal energies are ~400 quanta for four
    modes, so rewards reach hundreds per step; methods with a value function learn faster with
    c = 1/sum_j (nbar_j + 1/2) (``env.unwrapped.thermal_energy``), which makes them of order one.

    ## Starting State

    Thermal: q_j, p_j independent Gaussians of variance nbar_j + 1/2 (E_j exponential with mean
    nbar_j + 1/2, uniform phase; paper Methods A), drawn from ``np_random``. ``reset(options=
    {"q0": ..., "p0": ...})`` starts from a given state instead (arrays of N values).

    ## Episode End

    No terminal state. Truncation by the ``TimeLimit`` wrapper that ``gymnasium.make`` adds:
    the paper's 4000 steps (200 / omega_1) unless ``max_episode_steps`` is given.

    ## Info

    ``energies`` (N,) mode energies E_j, ``energy_total`` E_t, ``E0`` the episode's E_0 [quanta],
    ``time`` since the episode's start [1/omega_1].

    ## Arguments

    ``gymnasium.make("optocool/FourModeCooling-v0", **kwargs)`` with kwargs:

    * ``config``: experiment name in configs/, a TOML path or an ``ExperimentConfig``
      (plant, action set, observation, reward defaults).
    * ``observation``: 'collective' (Q, Qdot) or 'full'; default from the config.
    * ``action_scale``: kick scale s (drive per action unit); ``plant.drive_max`` follows.
    * ``reward``: 'paper' or 'energy_drop'; ``reward_scale``: c > 0 (defaults: the config's).
    * ``fmu_path``: the FMU (a B = 1 build of the config's preset); default in the FMU folder, built on
      first use.
    * ``max_episode_steps``: the time limit (a ``gymnasium.make`` argument).

    Seeding: ``reset(seed=k)`` reseeds the generator of the initial state and of every step's noise,
    so the same seed and actions give the same trajectory, bit for bit.

    ## Rendering

    ``render_mode="rgb_array"``: :meth:`render` returns a uint8 (H, W, 3) frame (one phase-space
    panel per mode with its recent trail, energy bars, the current action; see
    :class:`FrameRenderer`), so ``gymnasium.wrappers.RecordVideo`` and SB3's ``make_vec_env``
    defaults work. With ``render_mode=None`` (the default) nothing is recorded. For a window, wrap
    the rgb_array env in ``gymnasium.wrappers.HumanRendering`` (needs pygame).

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(
        self,
        config: str | Path | ExperimentConfig = "four_mode_linear",
        observation: str | None = None,
        action_scale: float | None = None,
        reward: str | None = None,
        reward_scale: float | None = None,
        fmu_path: str | Path | None = None,
        render_mode: str | None = None,
    ):
        self.render_mode = check_render_mode(render_mode)
        self.cfg = resolve_config(config, observation, action_scale)
        self._ep = _Episodes(self.cfg, 1, fmu_path, reward, reward_scale)
        if self.render_mode is not None:
            self._ep.frames = FrameRenderer(self.cfg, 1)
        self.action_space = spaces.Discrete(self._ep.n_actions)
        self.observation_space = _observation_space(self._ep.obs_dim)
        self.thermal_energy = float(self._ep.ebar.sum())
        self.obs_scale = self._ep.env.scale
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._ep.env.rng = self.np_random
        options = dict(options or {})
        q0, p0 = options.pop("q0", None), options.pop("p0", None)
        if options:
            raise ValueError(f"reset options: unknown {sorted(options)} (known: 'q0', 'p0')")
        obs = self._ep.start(q0=q0, p0=p0)
        self._started = True
        return obs[0], self._info()

    def step(self, action):
        if not self._started:
            raise RuntimeError("step() before reset(): call reset() first")
        if not self.action_space.contains(action):
            raise ValueError(f"action = {action!r}: must be an integer in [0, {self._ep.n_actions - 1}]")
        obs, r = self._ep.step(np.array([int(action)]))
        return obs[0], float(r[0]), False, False, self._info()

    def render(self):
        """The current frame (``render_mode="rgb_array"``; see :class:`FrameRenderer`), else None."""
        if self._ep.frames is None:
            return None
        return self._ep.frames.frame(0)

    def _info(self) -> dict[str, Any]:
        i = self._ep.info()
        return {
            "energies": i["energies"][0],
            "energy_total": float(i["energy_total"][0]),
            "E0": float(i["E0"][0]),
            "time": float(i["time"][0]),
        }

    def close(self):
        if hasattr(self, "_ep"):
            self._ep.close()


# --------------------------------------------------------------------------- batch in one FMU
class CoolingVectorEnv(VectorEnv):
    """``num_envs`` cooling episodes in one batched FMU instance (Gymnasium 1.x ``VectorEnv``).

    The same task as :class:`CoolingGymEnv` (see it for the spaces, reward and start state), with
    every step of all ``num_envs`` trajectories one ``fmi2DoStep``: much faster than a
    ``SyncVectorEnv`` of single environments (one FMU call per trajectory).

    * ``single_action_space`` = ``Discrete(n_actions)``, ``action_space`` = ``MultiDiscrete``;
      ``single_observation_space`` = ``Box((d,))``, ``observation_space`` = ``Box((num_envs, d))``.
    * ``max_episode_steps`` (default the paper's 4000; None for no limit): each trajectory is
      truncated after that many steps of its episode. There is no termination.
    * ``autoreset_mode`` (``metadata["autoreset_mode"]``), Gymnasium 1.x semantics:
      ``NEXT_STEP`` (default): the step after a truncation restarts that trajectory, ignores its
      action and returns its fresh observation with reward 0 (all trajectories truncate together
      when they started together, and then that step costs no doStep). ``SAME_STEP``: the
      truncating step returns the fresh observation, the last one in ``info["final_obs"]``
      and its info in ``info["final_info"]``. ``DISABLED``: call
      ``reset(options={"reset_mask": mask})`` yourself; stepping an ended trajectory raises.
    * Seeding: ``reset(seed=k)`` reseeds the one generator that draws every trajectory's initial
      state and noise, so the whole batch is reproducible from k (trajectory i does not equal a
      single environment seeded with k + i).
    * ``info``: ``energies`` (num_envs, N), ``energy_total``, ``E0``, ``time`` (num_envs,) with the
      boolean masks ``_energies`` ... that Gymnasium's vector info convention uses.
    * ``render_mode="rgb_array"``: :meth:`render` returns a tuple of one frame per trajectory
      (as ``SyncVectorEnv`` does); recording costs one state read per step, so leave it off in training.

    Other arguments as :class:`CoolingGymEnv`; ``fmu_path`` must be a batch-``num_envs`` build.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 80,
        config: str | Path | ExperimentConfig = "four_mode_linear",
        observation: str | None = None,
        action_scale: float | None = None,
        reward: str | None = None,
        reward_scale: float | None = None,
        max_episode_steps: int | None = PAPER_EPISODE_STEPS,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        fmu_path: str | Path | None = None,
        render_mode: str | None = None,
    ):
        self.render_mode = check_render_mode(render_mode)
        if not (isinstance(num_envs, (int, np.integer)) and 1 <= num_envs <= 100000):
            raise ValueError(f"num_envs = {num_envs!r}: must be an integer in [1, 100000]")
        if max_episode_steps is not None and not (
            isinstance(max_episode_steps, (int, np.integer)) and max_episode_steps >= 1
        ):
            raise ValueError(f"max_episode_steps = {max_episode_steps!r}: must be an integer >= 1 or None")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(
                f"autoreset_mode = {autoreset_mode!r}: must be one of {[m.value for m in AutoresetMode]}"
            ) from None
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.cfg = resolve_config(config, observation, action_scale)
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self._ep = _Episodes(self.cfg, self.num_envs, fmu_path, reward, reward_scale)
        if self.render_mode is not None:
            self._ep.frames = FrameRenderer(self.cfg, self.num_envs)
        self.single_action_space = spaces.Discrete(self._ep.n_actions)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = _observation_space(self._ep.obs_dim)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.thermal_energy = float(self._ep.ebar.sum())
        self.obs_scale = self._ep.env.scale
        self._ended = np.zeros(self.num_envs, dtype=bool)  # truncated at the previous step
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start every trajectory (or those in ``options["reset_mask"]``) from a thermal state."""
        super().reset(seed=seed)
        self._ep.env.rng = self.np_random
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"reset options: unknown {sorted(options)} (known: 'reset_mask')")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(
                    f"options['reset_mask']: must be a bool array of shape ({self.num_envs},) with at least one True"
                )
            if not self._started and not mask.all():
                raise RuntimeError("reset(options={'reset_mask': ...}) before a full reset()")
        obs = self._ep.start(mask)
        self._ended[mask if mask is not None else slice(None)] = False
        self._started = True
        return obs, self._infos()

    def step(self, actions):
        if not self._started:
            raise RuntimeError("step() before reset(): call reset() first")
        a = self._ep.check_actions(actions)
        n = self.num_envs
        infos: dict[str, Any] = {}
        rewards = np.zeros(n)
        restart = self._ended if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros(n, bool)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(
                f"trajectories {np.flatnonzero(self._ended).tolist()} ended: call "
                "reset(options={'reset_mask': mask}) first (autoreset_mode=DISABLED)"
            )
        if restart.all():
            obs = self._ep.start()
        else:
            obs, rewards = self._ep.step(np.where(restart, 0, a))
            if restart.any():
                obs = self._ep.start(restart)
                rewards[restart] = 0.0
        truncated = (
            np.zeros(n, bool) if self.max_episode_steps is None else (self._ep.t >= self.max_episode_steps) & ~restart
        )
        if self.autoreset_mode == AutoresetMode.SAME_STEP and truncated.any():
            final_obs = np.full(n, None, dtype=object)
            for i in np.flatnonzero(truncated):
                final_obs[i] = obs[i].copy()
            final = self._infos(truncated)
            obs = self._ep.start(truncated)
            infos.update(
                final_obs=final_obs, _final_obs=truncated.copy(), final_info=final, _final_info=truncated.copy()
            )
        self._ended = truncated if self.autoreset_mode != AutoresetMode.SAME_STEP else np.zeros(n, bool)
        infos.update(self._infos())
        return obs, rewards, np.zeros(n, bool), truncated, infos

    def _infos(self, mask: np.ndarray | None = None) -> dict[str, Any]:
        m = np.ones(self.num_envs, bool) if mask is None else mask
        out: dict[str, Any] = {}
        for k, v in self._ep.info().items():
            out[k], out["_" + k] = v, m.copy()
        return out

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One frame per trajectory (``render_mode="rgb_array"``; see :class:`FrameRenderer`), else None."""
        if self._ep.frames is None:
            return None
        return tuple(self._ep.frames.frame(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        if hasattr(self, "_ep"):
            self._ep.close()


# ---------------------------------------------------------------------------------- registration
def register_envs() -> None:
    """Register the optocool environments with Gymnasium (idempotent)."""
    from gymnasium.envs.registration import registry

    for env_id, kwargs in ENV_IDS.items():
        if env_id in registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="optocool.envs.gym_env:CoolingGymEnv",
            vector_entry_point="optocool.envs.gym_env:CoolingVectorEnv",
            max_episode_steps=PAPER_EPISODE_STEPS,
            kwargs=dict(kwargs),
        )


register_envs()
