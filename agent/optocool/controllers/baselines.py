r"""Baseline controllers: the physicist's feedback laws (tuned in optocool.controllers.tuning, listed in
optocool.controllers.registry; their closed-form theory is docs/theory.md, checked by tests/theory.py).

Every controller here is a :class:`optocool.rollout.Controller`: it is stepped through the same FMU
by the same :func:`optocool.rollout.rollout` engine as the learned policy, and (unless stated) acts
with the same ``action.n_actions`` drive levels ``I_a = s a`` (one-sided; ``s (a - (n-1)/2)`` with
``plant.two_sided``). Observations arrive as the policy sees them, ``(Q, Qdot) / scale`` (float32);
the controllers multiply by ``env.scale`` to get the measurement in physical units. Units: time
1/omega_1, energy in quanta, drive in intensity units (F_j = -g_j I linear; D_j = 2 g2_j I quadratic).

Controllers
    :class:`NoFeedback`     a = 0 always (the thermal reference).
    :class:`BangBang`       linear: the largest level when Qdot > threshold (then F_j = -g_j I opposes
                            the collective velocity), else the smallest (0 one-sided); quadratic: the
                            largest level (stiffest spring) when q qdot > threshold, else the smallest.
    :class:`ColdDamping`    linear: I = G Qdot; quadratic (parametric feedback): I = G Q Qdot (with
                            ``policy.observation = 'signal'``: Qdot = (y_k - y_{k-1}) / dt);
                            clipped to the actuator range, quantised to the nearest level (or a real
                            drive with ``quantised=False``). G tuned (registry).
    :class:`ModelBased`     a Kalman filter on (Q, Qdot) over the full state (all q_j, p_j), built from
                            the physics core's exact discretisation
                            (:func:`optocool_plant.core.exact_coefficients`), and a per-step optimal
                            choice among the levels (one-step lookahead, below). rho from
                            the registry's tuning.
    :class:`Oracle`         the same decision rule on the true state (``env.state()``): the limit of
                            what perfect information gives with this rule.
    :class:`LinearFeedback` the LQR law around a drive offset u0, u = u0 - k K (x - x_eq), on the
                            true state (LQR) or the Kalman estimate (LQG); rho, u0, k tuned.
    :class:`SwitchingFeedback`  cold damping until the estimated energy is below e_switch, then
                            :class:`LinearFeedback` (hysteresis 2x): the high-gain law without
                            its saturation during the cool-down.
    :class:`PhaseSwitch`    quadratic: the stiffest spring while q p > threshold E, from the state
                            advanced by a phase lead (bang-bang with lead 0, threshold 0).

Kalman filter (:class:`ModelBased`): :class:`optocool.kalman.KalmanFilter`, the one filter of the
plant's model (its equations, prior and regulariser ``meas_sd`` = 1e-5 are documented there), fed
the measurement (Q, Qdot), or with ``policy.observation = 'signal'`` the detector signal y (its
imprecision S/dt added to R), and the applied levels. It is the exact Bayes posterior of the
linear-Gaussian plant with known inputs (the prior is how the test set is drawn). With linear
coupling its covariance is shared by the batch; with quadratic coupling each trajectory carries its own.

Decision (one-step lookahead). With posterior mean m and covariance P, choose the level minimising
    J(I) = E[x'^T S x' | m, P] + rho I^2
        = (Phi m + b I)^T S (Phi m + b I) + tr(S Phi P Phi^T) + tr(S Sigma) + rho I^2.
``rule = 'energy'``: S = 1/2, the expected total energy after the step (rho = 0: greedy energy
descent, a dead-beat gain that is myopic on several modes; rho > 0 a tunable passive feedback).
``rule = 'lqr'`` (linear only, rho > 0): S is the cost-to-go of the discrete LQR with stage cost
x^T x / 2 + rho I^2 (scipy's DARE), so the one-step choice under the actuator constraint (one-sided,
saturating, quantised) looks beyond the next step; rho [quanta per (intensity unit)^2 per step]. In
the linear case J is quadratic in I and the best level is the one nearest to the clipped
unconstrained minimiser. In the quadratic case each level has its own Phi and Sigma and J is
evaluated for each. The comparison uses 'lqr' (linear) and 'energy' with rho = 0 (quadratic).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.linalg import solve_discrete_are

from optocool.config import ConfigError, ExperimentConfig
from optocool.controllers.limits import equilibrium, lqr
from optocool.env import CoolingEnv
from optocool.kalman import MEAS_SD, KalmanFilter
from optocool.rollout import Controller


# ============================================================================ helpers
def measurement(obs: np.ndarray, env: CoolingEnv) -> tuple[np.ndarray, np.ndarray]:
    """(Q, Qdot) in physical units (float64, (B,) each) from an observation as the policy sees it
    (with ``policy.observation = 'signal'`` Qdot is not measured: use :func:`measured_vector`; with
    'filter' the policy sees the env's estimate, and this is the measurement ``env.measured``)."""
    if getattr(env, "signal", False):
        raise ConfigError("this controller needs (Q, Qdot); policy.observation = 'signal' gives only y")
    if getattr(env, "filter", None) is not None:  # 'filter': obs is the env's estimate; decode what it measured
        obs = env.measured
    x = np.asarray(obs, dtype=float) * env.scale
    if env.full:  # (q_1..q_N, w_1 p_1..w_N p_N)
        n = env.n_modes
        return x[:, :n].sum(1), x[:, n:].sum(1)
    return x[:, 0], x[:, 1]


def observed_motion(ctrl, obs: np.ndarray, env: CoolingEnv, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Q, Qdot) as a signal-based controller sees them: :func:`measurement`, or, from the detector
    signal alone (``policy.observation = 'signal'``), y_k and its backward difference
    (y_k - y_{k-1}) / dt (0 at the first step; y_{k-1} is kept on ``ctrl``, whose ``reset`` clears
    ``ctrl._y_prev``). docs/theory.md section 8 gives the floor this leaves for cold damping."""
    if not getattr(env, "signal", False):
        return measurement(obs, env)
    Q = np.asarray(obs[:, 0], dtype=float) * env.scale
    prev = getattr(ctrl, "_y_prev", None)
    Qd = np.zeros_like(Q) if prev is None else (Q - prev) / dt
    ctrl._y_prev = Q
    return Q, Qd


def measured_vector(obs: np.ndarray, env: CoolingEnv) -> np.ndarray:
    """The measurement y_k the Kalman filter sees, (B, m) float64: (Q, Qdot) (collective, full) or
    the detector signal y (signal, (B, 1))."""
    if getattr(env, "signal", False):
        return np.asarray(obs, dtype=float) * env.scale
    return np.stack(measurement(obs, env), axis=1)


def intensity_levels(cfg: ExperimentConfig) -> np.ndarray:
    """Intensity I of each action (free space: the drive itself), sorted ascending, (n_actions,)."""
    a = np.arange(cfg.action.n_actions, dtype=float)
    off = (cfg.action.n_actions - 1) / 2 if cfg.plant.two_sided else 0.0
    return cfg.action.scale * (a - off)


def nearest_level(levels: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Index of the level nearest to each u (levels uniformly spaced, ascending); clips to the ends."""
    step = levels[1] - levels[0]
    return np.clip(np.rint((np.asarray(u, float) - levels[0]) / step), 0, len(levels) - 1).astype(np.int64)


def _free_space(cfg: ExperimentConfig, what: str):
    if cfg.plant.cavity:
        raise ConfigError(
            f"{what}: needs plant.cavity = false (the drive must be the intensity); "
            "the cavity's own dynamics are not part of this baseline"
        )


# ============================================================================ simple controllers
class NoFeedback(Controller):
    """Zero drive always: action 0 one-sided (with ``plant.two_sided`` the middle, zero-drive level)."""

    name = "no feedback"

    def __init__(self, cfg: ExperimentConfig):
        self.a0 = int(nearest_level(intensity_levels(cfg), 0.0))

    def act(self, obs, env):
        return np.full(env.batch, self.a0, dtype=np.int64)


class BangBang(Controller):
    """Bang-bang on the observed signal (quantised to the extreme levels).

    linear: s = Qdot; quadratic: s = Q Qdot (= q qdot for one mode). Action: the largest level when
    s > ``threshold``, else the smallest (0 one-sided, -max two-sided). Linear: F_j = -g_j I_max
    opposes Qdot > 0. Quadratic: dE/dt = -D q p, so stiffening while q p > 0 takes energy out
    (docs/theory.md). ``threshold`` (>= 0, units of s: Qdot, or Q Qdot) makes a dead band that
    leaves small signals alone; 0 is the plain rule. From the detector signal alone
    (``policy.observation = 'signal'``) Qdot is its backward difference, as for cold damping.
    """

    def __init__(self, cfg: ExperimentConfig, threshold: float = 0.0):
        if not (math.isfinite(threshold) and threshold >= 0):
            raise ConfigError(f"bang-bang threshold = {threshold!r}: must be finite and >= 0")
        self.quadratic = cfg.plant.coupling == "quadratic"
        self.top = cfg.action.n_actions - 1
        self.threshold = float(threshold)
        self.dt = cfg.plant.dt
        self.name = "bang-bang" if self.threshold == 0 else f"bang-bang (threshold {self.threshold:.3g})"

    def reset(self, env, obs):
        self._y_prev = None

    def act(self, obs, env):
        Q, Qd = observed_motion(self, obs, env, self.dt)  # 'signal': Qdot from the backward difference
        s = Q * Qd if self.quadratic else Qd
        return np.where(s > self.threshold, self.top, 0).astype(np.int64)


class PhaseSwitch(Controller):
    r"""Parametric (quadratic) cooling by the phase of the motion, with a phase lead and a dead band.

    From the collective signal, x = Q and p = Qdot / omega_1 (one mode: its (q, p)); the state is
    advanced by the phase ``lead`` [rad] of free motion, (x', p') = (x cos phi + p sin phi,
    -x sin phi + p cos phi), to compensate for the drive being held over the step; the largest
    level (stiffest spring) is sent when x' p' > ``threshold`` (x'^2 + p'^2)/2, else the smallest.
    dE/dt = -D q p (docs/theory.md): stiffening while q p > 0 takes energy out, so lead = 0,
    threshold = 0 is :class:`BangBang`; threshold in [-1, 1] (x'p'/E' = sin 2 theta).
    """

    def __init__(self, cfg: ExperimentConfig, lead: float = 0.0, threshold: float = 0.0):
        if cfg.plant.coupling != "quadratic":
            raise ConfigError("phase switching: needs plant.coupling = 'quadratic'")
        if not (math.isfinite(lead) and abs(lead) <= math.pi / 2):
            raise ConfigError(f"phase lead = {lead!r}: must be in [-pi/2, pi/2]")
        if not (math.isfinite(threshold) and -1 <= threshold <= 1):
            raise ConfigError(f"phase threshold = {threshold!r}: must be in [-1, 1]")
        self.lead, self.threshold = float(lead), float(threshold)
        self.w1 = float(cfg.plant.omega[0])
        self.top = cfg.action.n_actions - 1
        self.name = f"phase switching (lead {self.lead:.3g} rad, threshold {self.threshold:.3g})"

    def act(self, obs, env):
        Q, Qd = measurement(obs, env)
        x, p = Q, Qd / self.w1
        c, s = math.cos(self.lead), math.sin(self.lead)
        x, p = x * c + p * s, -x * s + p * c
        return np.where(x * p > self.threshold * 0.5 * (x * x + p * p), self.top, 0).astype(np.int64)


class ColdDamping(Controller):
    """Drive proportional to the observed signal: I = G Qdot (linear) or I = G Q Qdot (quadratic).

    Clipped to the actuator range [drive_min, drive_max] ([0, max] one-sided) and quantised to the
    nearest of the action levels; with ``quantised=False`` the clipped real drive is sent instead
    (``env.step_drive``; free space only). Units of G: intensity per unit Qdot (linear), per unit
    Q Qdot (quadratic). On one mode with ideal two-sided drive, F = -g I = -(g G w) p: a viscous
    damping of rate g G w (:func:`cold_damping_energy`).
    """

    def __init__(self, cfg: ExperimentConfig, gain: float, quantised: bool = True, name: str | None = None):
        if not (math.isfinite(gain) and gain >= 0):
            raise ConfigError(f"cold damping gain = {gain!r}: must be finite and >= 0")
        if not quantised:
            _free_space(cfg, "cold damping with quantised = False")
        self.gain = float(gain)
        self.quantised = bool(quantised)
        self.quadratic = cfg.plant.coupling == "quadratic"
        self.levels = intensity_levels(cfg)
        self.lo, self.hi = cfg.plant.drive_min, cfg.plant.drive_max
        self.dt = cfg.plant.dt
        self.name = name or f"cold damping (G = {self.gain:.3g})"

    def reset(self, env, obs):
        self._y_prev = None

    def drive(self, obs, env) -> np.ndarray:
        Q, Qd = observed_motion(self, obs, env, self.dt)  # 'signal': Qdot from the backward difference
        return np.clip(self.gain * (Q * Qd if self.quadratic else Qd), self.lo, self.hi)

    def act(self, obs, env):
        u = self.drive(obs, env)
        return nearest_level(self.levels, u) if self.quantised else u


# ============================================================================ model-based
class ModelBased(Controller):
    """Kalman filter on (Q, Qdot) + one-step-lookahead level choice (module docstring).

    Parameters: ``rho`` control cost (0 = greedy energy descent; > 0 = LQR cost-to-go, linear only),
    ``meas_sd`` measurement regulariser r, ``oracle`` use the true state from ``env.state()``.
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        rho: float = 0.0,
        meas_sd: float = MEAS_SD,
        oracle: bool = False,
        name: str | None = None,
        rule: str = "energy",
    ):
        _free_space(cfg, "model-based controller")
        p = cfg.plant
        if not (math.isfinite(rho) and rho >= 0):
            raise ConfigError(f"rho = {rho!r}: must be finite and >= 0")
        if not (math.isfinite(meas_sd) and meas_sd > 0):
            raise ConfigError(f"meas_sd = {meas_sd!r}: must be finite and > 0")
        self.linear = p.coupling == "linear"
        if rule not in ("energy", "lqr"):
            raise ConfigError(f"rule = {rule!r}: must be 'energy' or 'lqr'")
        if rule == "lqr" and not (self.linear and rho > 0):
            raise ConfigError("rule = 'lqr': needs linear coupling and rho > 0")
        self.rho, self.meas_sd, self.oracle = float(rho), float(meas_sd), bool(oracle)
        kind = "oracle (full state)" if oracle else "Kalman"
        what = (
            f"LQR rho = {rho:.3g}"
            if rule == "lqr"
            else "energy descent"
            if rho == 0
            else f"energy descent rho = {rho:.3g}"
        )
        self.name = name or f"{kind} + {what}"
        N = p.n_modes
        self.N, self.n = N, 2 * N
        self.levels = intensity_levels(cfg)
        # --- the Kalman filter of the core's exact one-step model (optocool.kalman; linear: one Phi, Sigma)
        obs_kind = "signal" if cfg.policy.observation == "signal" else "collective"
        self.kf = KalmanFilter(p, obs_kind, meas_sd, levels=self.levels)  # + the imprecision S/dt for 'signal'
        self.b = self.kf.b
        n = self.n
        if self.linear:
            self.Phi = self.kf.Phi
        else:
            Phi, Sig = self.kf.Phi_tab, self.kf.Sigma_tab
        # --- decision cost
        if rule == "lqr":
            self.S = solve_discrete_are(self.Phi, self.b[:, None], 0.5 * np.eye(n), np.array([[rho]]))
        else:
            self.S = 0.5 * np.eye(n)
        if self.linear:
            self._sb = self.S @ self.b
            self._quad = float(self.b @ self._sb + rho)
        else:
            self._M = np.einsum("aji,jk,akl->ail", Phi, self.S, Phi)  # Phi^T S Phi
            self._trS = np.einsum("jk,akj->a", self.S, Sig)  # tr(S Sigma)

    # ------------------------------------------------------------------ filter
    @property
    def m(self) -> np.ndarray | None:
        """The filter's posterior mean (B, 2N)."""
        return self.kf.m

    @property
    def P(self) -> np.ndarray | None:
        """The filter's posterior covariance."""
        return self.kf.P

    def reset(self, env, obs):
        self.kf.reset(measured_vector(obs, env))

    def observe(self, obs, actions, env):
        if self.oracle:
            return
        if self.linear:  # the applied drive: the action's level, or the drive itself (not quantised)
            u = self.levels[np.asarray(actions, dtype=np.int64)] if self.quantised else np.asarray(actions, float)
            self.kf.predict(u)
        else:
            self.kf.predict_levels(actions)
        self.kf.update(measured_vector(obs, env))

    # ------------------------------------------------------------------ decision
    def estimate(self, env) -> tuple[np.ndarray, np.ndarray | float]:
        """(mean state (B, 2N), covariance) the decision uses: the filter's, or the truth for the oracle."""
        if self.oracle:
            q, p = env.state()
            return np.concatenate([q, p], axis=1), 0.0
        return self.m, self.P

    def costs(self, m: np.ndarray, P) -> np.ndarray:
        """J(level) for every trajectory and level, (B, L), up to a level-independent constant."""
        I = self.levels
        if self.linear:
            lin = (m @ self.Phi.T) @ self._sb  # (Phi m)^T S b
            return 2 * lin[:, None] * I[None, :] + self._quad * (I * I)[None, :]
        J = np.einsum("bi,ail,bl->ba", m, self._M, m) + self._trS[None, :]
        if np.ndim(P) > 0:
            J = J + np.einsum("ail,bli->ba", self._M, P)
        return J

    def act(self, obs, env):
        m, P = self.estimate(env)
        if self.linear:  # quadratic in I: nearest level to the clipped minimiser
            lin = (m @ self.Phi.T) @ self._sb
            return nearest_level(self.levels, -lin / self._quad)
        return np.argmin(self.costs(m, P), axis=1).astype(np.int64)


class Oracle(ModelBased):
    """:class:`ModelBased`'s decision rule on the true state (``env.state()``): the information limit."""

    def __init__(self, cfg: ExperimentConfig, rho: float = 0.0, name: str | None = None, rule: str = "energy"):
        super().__init__(cfg, rho=rho, oracle=True, name=name, rule=rule)


class LinearFeedback(ModelBased):
    r"""Infinite-horizon LQR law around a constant drive offset, on the true state or the Kalman estimate.

    u = u0 - k K (x - x_eq(u0)), k = ``gain`` (a factor on the gain, default 1), K the discrete LQR gain for the stage cost x^T x/2 + rho u^2
    (:func:`optocool.controllers.limits.lqr`, rho = 0: the cheap-control limit law) and x_eq the
    fixed point of the held drive u0 (q_j = -g_j u0 / w_j, p_j = 0; the one-sided drive needs the
    bias u0 > 0 to push both ways). x is ``env.state()`` (``oracle=True``, "LQR") or the Kalman
    filter's estimate (:class:`ModelBased`'s filter, "LQG"). The drive is clipped to
    [drive_min, drive_max] and, with ``quantised`` (default), sent as the nearest action level;
    ``quantised=False`` sends the clipped real drive (free space). With ``plant.two_sided``, a large
    drive_max and u0 = 0, rho = 0 it is the law that attains the bounds of
    :mod:`optocool.controllers.limits`. Linear coupling, free space only.
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        rho: float = 0.0,
        offset: float = 0.0,
        oracle: bool = False,
        quantised: bool = True,
        meas_sd: float = MEAS_SD,
        name: str | None = None,
        gain: float = 1.0,
    ):
        if cfg.plant.coupling != "linear":
            raise ConfigError("LQR/LQG controller: needs plant.coupling = 'linear'")
        if not (math.isfinite(gain) and gain >= 0):
            raise ConfigError(f"gain factor = {gain!r}: must be finite and >= 0")
        if not (math.isfinite(offset) and cfg.plant.drive_min <= offset <= cfg.plant.drive_max):
            raise ConfigError(
                f"offset = {offset!r}: must be in the drive range [{cfg.plant.drive_min:g}, {cfg.plant.drive_max:g}]"
            )
        super().__init__(cfg, rho=0.0, meas_sd=meas_sd, oracle=oracle, name="")
        self.rho, self.gain = float(rho), float(gain)
        _, K = lqr(cfg.plant, self.rho)
        self.K = self.gain * K
        self.offset = float(offset)
        self.x_eq = equilibrium(cfg.plant, self.offset)
        self.quantised = bool(quantised)
        self.lo, self.hi = cfg.plant.drive_min, cfg.plant.drive_max
        kind = "LQR (full state)" if oracle else "LQG (Kalman + LQR)"
        self.name = name or (
            f"{kind} rho = {self.rho:.3g}, u0 = {self.offset:.3g}"
            + ("" if self.gain == 1 else f", K x {self.gain:.3g}")
            + ("" if self.quantised else ", continuous drive")
        )

    def drive(self, env) -> np.ndarray:
        """The clipped real drive (B,) from the current state or estimate."""
        m, _ = self.estimate(env)
        return np.clip(self.offset - (m - self.x_eq) @ self.K, self.lo, self.hi)

    def act(self, obs, env):
        u = self.drive(env)
        return nearest_level(self.levels, u) if self.quantised else u


class SwitchingFeedback(LinearFeedback):
    r"""Cool down with cold damping, then hand over to the LQR/LQG law near the floor.

    A high-gain LQ law saturates the one-sided drive far from its offset and can heat a thermal
    start; cold damping (I = G Qdot, clipped and quantised) cools from any energy. Per trajectory,
    the law acts once the posterior mean energy E_est = |m|^2/2 + tr(P)/2 (Kalman mean m and
    covariance P; the true energy for the oracle) falls below ``e_switch`` [quanta], and cold
    damping again if E_est rises above ``2 e_switch`` (hysteresis). The filter runs throughout on
    the applied levels. Parameters: those of :class:`LinearFeedback` plus ``cool_gain`` G
    (:class:`ColdDamping`'s units) and ``e_switch``.
    """

    def __init__(
        self, cfg: ExperimentConfig, cool_gain: float = 1.0, e_switch: float = 5.0, name: str | None = None, **law
    ):
        """``law``: :class:`LinearFeedback`'s parameters (rho, offset, oracle, quantised, meas_sd, gain)."""
        super().__init__(cfg, name="", **law)
        if not (math.isfinite(e_switch) and e_switch > 0):
            raise ConfigError(f"switching energy = {e_switch!r}: must be finite and > 0 [quanta]")
        self.cool = ColdDamping(cfg, cool_gain, quantised=self.quantised)
        self.e_switch = float(e_switch)
        self.near = None
        kind = "LQR (full state)" if self.oracle else "LQG (Kalman + LQR)"
        self.name = name or (
            f"cold damping -> {kind} below {self.e_switch:.3g} quanta (G = {self.cool.gain:.3g}, "
            f"rho = {self.rho:.3g}, u0 = {self.offset:.3g}, K x {self.gain:.3g})"
            + ("" if self.quantised else ", continuous drive")
        )

    def reset(self, env, obs):
        super().reset(env, obs)
        self.cool.reset(env, obs)  # 'signal': no velocity carried over from the previous episode
        self.near = np.zeros(env.batch, dtype=bool)

    def act(self, obs, env):
        if self.near is None or len(self.near) != len(obs):
            self.near = np.zeros(len(obs), dtype=bool)
        m, P = self.estimate(env)
        e = 0.5 * np.einsum("bi,bi->b", m, m) + (0.5 * np.trace(P) if np.ndim(P) else 0.0)
        self.near = np.where(self.near, e < 2 * self.e_switch, e < self.e_switch)
        u = np.where(self.near, LinearFeedback.drive(self, env), self.cool.drive(obs, env))
        return nearest_level(self.levels, u) if self.quantised else u


def scaled_config(cfg: ExperimentConfig, scale: float) -> ExperimentConfig:
    """The config with kick scale s = ``scale`` (F_j = -g_j s a); plant.drive_max follows."""
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"scale = {scale!r}: must be finite and > 0")
    a = replace(cfg.action, scale=float(scale))
    top = float(scale) * (a.n_actions - 1) / (2 if cfg.plant.two_sided else 1)
    try:
        return replace(cfg, action=a, plant=replace(cfg.plant, drive_max=top))
    except ValueError as e:
        raise ConfigError(f"scale = {scale}: {e}") from None
