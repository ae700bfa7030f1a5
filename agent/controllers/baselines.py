r"""Baseline controllers, their tuning sweeps, and the closed-form theory they are checked against.

Every controller here is a :class:`optocool.controllers.rollout.Controller`: it is stepped through the same FMU
by the same :func:`optocool.controllers.rollout.rollout` engine as the learned policy, and (unless stated) acts
with the same ``action.n_actions`` drive levels ``I_a = s a`` (one-sided; ``s (a - (n-1)/2)`` with
``plant.two_sided``). Observations arrive as the policy sees them, ``(Q, Qdot) / scale`` (float32);
the controllers multiply by ``env.scale`` to get the measurement in physical units. Units: time
1/omega_1, energy in quanta, drive in intensity units (F_j = -g_j I linear; D_j = 2 g2_j I quadratic).

Controllers
    :class:`NoFeedback`     a = 0 always (the thermal reference).
    :class:`BangBang`       linear: the largest level when Qdot > 0 (then F_j = -g_j I opposes the
                            collective velocity), else the smallest (0 one-sided); quadratic: the
                            largest level (stiffest spring) when q qdot > 0, else the smallest.
    :class:`ColdDamping`    linear: I = G Qdot; quadratic (parametric feedback): I = G Q Qdot (with
                            ``policy.observation = 'signal'``: Qdot = (y_k - y_{k-1}) / dt);
                            clipped to the actuator range, quantised to the nearest level (or a real
                            drive with ``quantised=False``). G from :func:`tune_cold_damping`.
    :class:`ModelBased`     a Kalman filter on (Q, Qdot) over the full state (all q_j, p_j), built from
                            the physics core's exact discretisation
                            (:func:`optocool_plant.core.exact_coefficients`), and a per-step optimal
                            choice among the levels (one-step lookahead, below). rho from
                            :func:`tune_model_based`.
    :class:`Oracle`         the same decision rule on the true state (``env.state()``): the limit of
                            what perfect information gives with this rule.
    :func:`learned_controller`  a trained run's greedy policy (``PolicyController``).

Kalman filter (:class:`ModelBased`). State x = (q_1..q_N, p_1..p_N). Over one step with the level
I held, x' = Phi(D) x + b I + w with w ~ N(0, Sigma(D)), D = 0 (linear) or D_j = 2 g2_j I (quadratic),
b_j = -g_j (uq_j, up_j) (linear) or 0 (quadratic); Phi, u, Sigma are the core's closed forms for the
communication step dt; Sigma includes the detector's backaction noise S_F (``plant.backaction``).
Measurement y = H x = (sum_j c_j q_j, sum_j c_j w_j p_j) (c_j = ``plant.detect``), or with
``policy.observation = 'signal'`` the detector signal y = sum_j c_j q_j + noise of variance S/dt
(``plant.imprecision``), which the filter adds to R. The collective measurement is noiseless;
the filter uses R = r^2 1 with r = ``meas_sd`` = 1e-5 as a regulariser (it keeps the
innovation covariance invertible; it is above the float32 rounding of the observation, <= 1.2e-6 at
thermal amplitudes, and far below the per-step process noise in Qdot, ~0.04). Initial prior: the
thermal state, mean 0 and covariance (nbar_j + 1/2) 1, which is exactly how the test set is drawn,
so the filter is the exact Bayes posterior (linear-Gaussian plant, known inputs). The update uses the
Joseph form. With linear coupling the covariance does not depend on the data or the actions and is
shared by the batch; with quadratic coupling Phi depends on the chosen level and each trajectory
carries its own covariance.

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

Theory (checked in ``tests/test_baselines.py``, derived in ``docs/theory.md``)
    :func:`cold_damping_energy`           (nbar + 1/2) gamma / (gamma + G), F = -G p continuous;
    :func:`cold_damping_energy_discrete`  the same with the drive held over dt (exact, Lyapunov);
    :func:`parametric_rate`               Gamma = eps w / pi (averaged, leading order);
    :func:`parametric_rate_switching`     exact per-cycle rate of ideal quadrant switching;
    :func:`parametric_rate_sampled`       the same with the switch decided once per control step;
    :func:`parametric_floor`              E_inf = gamma (nbar + 1/2) / (gamma + Gamma).
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

from optocool_plant.core import exact_coefficients

from optocool.config import ConfigError, ExperimentConfig
from optocool.controllers.limits import equilibrium, lqr, measurement_noise, observation_matrix, state_space
from optocool.controllers.rollout import Controller, PolicyController, rollout
from optocool.env import CoolingEnv
from optocool.training.checkpoint import CheckpointError, load_policy

#: Seed of the tuning sweeps' trajectories ("training seeds"). The comparison's test set uses
#: ``cfg.eval.seed`` (12345 by default); tuning refuses to run on that seed.
TUNE_SEED = 2024

#: Default cold-damping gains of the linear sweep, G [intensity per unit Qdot]. On mode j the
#: collective feedback I = G Qdot gives a damping rate ~ g_j G w_j (halved by the one-sided clip).
COLD_GAINS_LINEAR = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0)

#: Default cold-damping gains of the quadratic sweep, in units of I_max / (w_1 (nbar_1 + 1/2)) (the
#: gain that asks for the top level at the thermal scale of Q Qdot).
COLD_GAINS_QUADRATIC = (1.0, 10.0, 100.0, 1e3, 1e4)

#: Default LQR control costs of the linear model-based sweep, in units of 1/s^2 (s = action.scale)
#: [quanta per (intensity unit)^2 per step]. The quadratic task has rho = 0 only (energy descent).
LQR_RHOS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)

#: Default control weights of the LQR/LQG-with-offset sweep (:func:`tune_linear_feedback`), in units
#: of 1/s^2; 0 is the cheap-control gain of the bounds (optocool.controllers.limits).
LQR_LAW_RHOS = (0.0, 0.01, 0.1, 1.0, 10.0)

#: Default drive offsets u0 of that sweep, as fractions of drive_max (one-sided drive). 0 is the
#: physical end (no bias); the reduced-size comparison at s = 1 put the optimum at the old lower edge
#: 0.02, so the grid reaches down to it.
LQR_OFFSETS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4)


# ============================================================================ helpers
def measurement(obs: np.ndarray, env: CoolingEnv) -> tuple[np.ndarray, np.ndarray]:
    """(Q, Qdot) in physical units (float64, (B,) each) from an observation as the policy sees it
    (with ``policy.observation = 'signal'`` Qdot is not measured: use :func:`measured_vector`)."""
    if getattr(env, "signal", False):
        raise ConfigError("this controller needs (Q, Qdot); policy.observation = 'signal' gives only y")
    x = np.asarray(obs, dtype=float) * env.scale
    if env.full:  # (q_1..q_N, w_1 p_1..w_N p_N)
        n = env.n_modes
        return x[:, :n].sum(1), x[:, n:].sum(1)
    return x[:, 0], x[:, 1]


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
    s > 0, else the smallest (0 one-sided, -max two-sided). Linear: F_j = -g_j I_max opposes Qdot > 0.
    Quadratic: dE/dt = -D q p, so stiffening while q p > 0 takes energy out (docs/theory.md).
    """

    name = "bang-bang"

    def __init__(self, cfg: ExperimentConfig):
        self.quadratic = cfg.plant.coupling == "quadratic"
        self.top = cfg.action.n_actions - 1

    def act(self, obs, env):
        Q, Qd = measurement(obs, env)
        s = Q * Qd if self.quadratic else Qd
        return np.where(s > 0, self.top, 0).astype(np.int64)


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
        if getattr(env, "signal", False):
            # only the noisy signal y_k: the velocity is its backward difference (y_k - y_{k-1}) / dt
            # (0 at the first step); docs/theory.md section 8 gives the floor this leaves
            Q = np.asarray(obs[:, 0], dtype=float) * env.scale
            prev = getattr(self, "_y_prev", None)
            Qd = np.zeros_like(Q) if prev is None else (Q - prev) / self.dt
            self._y_prev = Q
        else:
            Q, Qd = measurement(obs, env)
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
        meas_sd: float = 1e-5,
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
        # --- the core's exact one-step model, one (Phi, Sigma) per level (linear: all equal)
        D = None if self.linear else 2 * np.asarray(p.g2)[None, :] * self.levels[:, None]  # (L, N)
        Phi, self.b, Sig = state_space(p, p.dt, D)
        n = self.n
        if self.linear:
            self.Phi, self.Sigma = Phi[0], Sig[0]
        else:
            self.Phi_tab, self.Sigma_tab = Phi, Sig
        obs_kind = "signal" if cfg.policy.observation == "signal" else "collective"
        self.H = observation_matrix(p, obs_kind)
        self.R = measurement_noise(p, obs_kind, meas_sd)  # + the imprecision S/dt for 'signal'
        self.P0 = np.diag(np.concatenate([np.asarray(p.nbar) + 0.5] * 2))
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
        self.m = None
        self.P = None

    # ------------------------------------------------------------------ filter
    def reset(self, env, obs):
        self.m = np.zeros((env.batch, self.n))
        self.P = self.P0.copy() if self.linear else np.broadcast_to(self.P0, (env.batch, self.n, self.n)).copy()
        self._update(obs, env)

    def _update(self, obs, env):
        y = measured_vector(obs, env)
        H, P = self.H, self.P
        PHt = P @ H.T  # (..., n, 2)
        Sinn = H @ PHt + self.R  # (..., m, m)
        K = np.linalg.solve(Sinn, np.swapaxes(PHt, -1, -2))  # S^-1 (P H^T)^T = K^T
        K = np.swapaxes(K, -1, -2)  # (..., n, 2)
        innov = y - self.m @ H.T
        if K.ndim == 2:
            self.m = self.m + innov @ K.T
        else:
            self.m = self.m + np.einsum("bij,bj->bi", K, innov)
        A = np.eye(self.n) - K @ H
        P = A @ P @ np.swapaxes(A, -1, -2) + K @ self.R @ np.swapaxes(K, -1, -2)
        self.P = 0.5 * (P + np.swapaxes(P, -1, -2))

    def observe(self, obs, actions, env):
        if self.oracle:
            return
        if self.linear:  # the applied drive: the action's level, or the drive itself (not quantised)
            u = self.levels[np.asarray(actions, dtype=np.int64)] if self.quantised else np.asarray(actions, float)
            self.m = self.m @ self.Phi.T + u[:, None] * self.b
            self.P = self.Phi @ self.P @ self.Phi.T + self.Sigma
        else:
            a = np.asarray(actions, dtype=np.int64)
            Phi = self.Phi_tab[a]
            self.m = np.einsum("bij,bj->bi", Phi, self.m)
            self.P = Phi @ self.P @ np.swapaxes(Phi, -1, -2) + self.Sigma_tab[a]
        self._update(obs, env)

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

    u = u0 - K (x - x_eq(u0)), K the discrete LQR gain for the stage cost x^T x/2 + rho u^2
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
        meas_sd: float = 1e-5,
        name: str | None = None,
    ):
        if cfg.plant.coupling != "linear":
            raise ConfigError("LQR/LQG controller: needs plant.coupling = 'linear'")
        if not (math.isfinite(offset) and cfg.plant.drive_min <= offset <= cfg.plant.drive_max):
            raise ConfigError(
                f"offset = {offset!r}: must be in the drive range [{cfg.plant.drive_min:g}, {cfg.plant.drive_max:g}]"
            )
        super().__init__(cfg, rho=0.0, meas_sd=meas_sd, oracle=oracle, name="")
        self.rho = float(rho)
        _, self.K = lqr(cfg.plant, self.rho)
        self.offset = float(offset)
        self.x_eq = equilibrium(cfg.plant, self.offset)
        self.quantised = bool(quantised)
        self.lo, self.hi = cfg.plant.drive_min, cfg.plant.drive_max
        kind = "LQR (full state)" if oracle else "LQG (Kalman + LQR)"
        self.name = name or (
            f"{kind} rho = {self.rho:.3g}, u0 = {self.offset:.3g}" + ("" if self.quantised else ", continuous drive")
        )

    def drive(self, env) -> np.ndarray:
        """The clipped real drive (B,) from the current state or estimate."""
        m, _ = self.estimate(env)
        return np.clip(self.offset - (m - self.x_eq) @ self.K, self.lo, self.hi)

    def act(self, obs, env):
        u = self.drive(env)
        return nearest_level(self.levels, u) if self.quantised else u


# ============================================================================ learned policy
def _differences(a, b, prefix: str) -> list[str]:
    return [f"{prefix}.{f.name}" for f in fields(a) if getattr(a, f.name) != getattr(b, f.name)]


def learned_controller(run: str | Path, cfg: ExperimentConfig) -> tuple[PolicyController, ExperimentConfig]:
    """(deterministic PolicyController with the run's ``eval.readout``, the run's config) for a
    trained run folder (or checkpoint file).

    The run's plant and action set must equal ``cfg``'s (same task, same drive levels); otherwise
    :class:`CheckpointError` names the differing keys. The policy is rolled out with the run's own
    config so its observation scaling is the one it was trained with.
    """
    pcfg, policy, _ = load_policy(run)
    diff = _differences(pcfg.plant, cfg.plant, "plant") + _differences(pcfg.action, cfg.action, "action")
    if diff:
        raise CheckpointError(
            f"{run}: policy trained for config {pcfg.name!r}, which differs from "
            f"{cfg.name!r} in {', '.join(diff)}; pass a run trained on this task"
        )
    readout = pcfg.eval.readout  # the run's own deterministic readout (argmax: the paper's)
    name = "learned policy" if readout == "argmax" else f"learned policy ({readout} readout)"
    return PolicyController(policy, seed=cfg.eval.seed, readout=readout, name=name), pcfg


# ============================================================================ tuning sweeps
def _tuning_sizes(cfg, trajectories, steps, batch, seed):
    batch = cfg.eval.batch if batch is None else int(batch)
    trajectories = batch if trajectories is None else int(trajectories)
    steps = cfg.eval.steps if steps is None else int(steps)
    if seed == cfg.eval.seed:
        raise ConfigError(
            f"tuning seed = {seed}: equals eval.seed, the comparison's test set; tune on other (training) seeds"
        )
    if steps < 1 or trajectories < 1 or trajectories % batch:
        raise ConfigError(
            f"tuning: trajectories = {trajectories} must be a positive multiple of "
            f"batch = {batch}, steps = {steps} >= 1"
        )
    return trajectories, steps, batch


def sweep(
    cfg: ExperimentConfig,
    make,
    values,
    trajectories: int | None = None,
    steps: int | None = None,
    batch: int | None = None,
    seed: int = TUNE_SEED,
    fmu_path=None,
    progress: bool = True,
    label: str = "value",
) -> tuple[float, list[dict]]:
    """Roll out ``make(v)`` for each v on the tuning seed; pick the lowest final mean total energy.

    Returns (best v, table); each table row has the value, the mean total energy at the end of the
    run and at its midpoint with standard errors [quanta]. Ties keep the first. A single value is
    returned as is with an empty table (no rollout).
    """
    trajectories, steps, batch = _tuning_sizes(cfg, trajectories, steps, batch, seed)
    values = list(values)
    if len(values) == 1:  # nothing to choose
        return float(values[0]), []
    env = CoolingEnv(cfg, batch, seed=0, fmu_path=fmu_path, instance_name="tune")
    table = []
    try:
        for v in values:
            r = rollout(
                cfg,
                make(v),
                trajectories,
                steps,
                batch,
                seed,
                record_every=max(1, steps // 100),
                env=env,
                progress=progress,
                examples=0,
            )
            mid = r.energy_at(r.times[-1] / 2)
            table.append(
                {
                    label: float(v),
                    "final": float(r.mean_total[-1]),
                    "final_se": float(r.se_total[-1]),
                    "mid": mid[0],
                    "mid_se": mid[1],
                    "time_final": float(r.times[-1]),
                }
            )
    finally:
        env.close()
    best = min(range(len(table)), key=lambda i: table[i]["final"])
    return table[best][label], table


def tune_cold_damping(
    cfg: ExperimentConfig,
    gains=None,
    trajectories: int | None = None,
    steps: int | None = None,
    batch: int | None = None,
    seed: int = TUNE_SEED,
    fmu_path=None,
    progress: bool = True,
) -> tuple[float, list[dict]]:
    """Sweep the cold-damping gain G on training seeds; return (best G, sweep table).

    ``gains`` default: :data:`COLD_GAINS_LINEAR` (linear), or :data:`COLD_GAINS_QUADRATIC` times
    I_max / (w_1 (nbar_1 + 1/2)) (quadratic). Sizes default to one FMU batch (``eval.batch``
    trajectories) of ``eval.steps`` steps; the score is the mean total energy at the end of the run
    (lowest wins). ``seed`` must differ from ``cfg.eval.seed`` (the comparison's test set).
    """
    if gains is None:
        if cfg.plant.coupling == "quadratic":
            ref = cfg.plant.drive_max / (cfg.plant.omega[0] * (cfg.plant.nbar[0] + 0.5))
            gains = [x * ref for x in COLD_GAINS_QUADRATIC]
        else:
            gains = COLD_GAINS_LINEAR
    return sweep(
        cfg, lambda G: ColdDamping(cfg, G), gains, trajectories, steps, batch, seed, fmu_path, progress, label="gain"
    )


def model_based_rule(cfg: ExperimentConfig) -> str:
    """The decision rule the comparison uses: 'lqr' for linear coupling, 'energy' for quadratic."""
    return "lqr" if cfg.plant.coupling == "linear" else "energy"


def tune_model_based(
    cfg: ExperimentConfig,
    rhos=None,
    trajectories: int | None = None,
    steps: int | None = None,
    batch: int | None = None,
    seed: int = TUNE_SEED,
    fmu_path=None,
    progress: bool = True,
    rule: str | None = None,
) -> tuple[float, list[dict]]:
    """Sweep the Kalman controller's control cost rho on training seeds; return (best rho, table).

    ``rule`` default :func:`model_based_rule`; ``rhos`` default :data:`LQR_RHOS` / s^2 for 'lqr',
    (0,) for 'energy' on the quadratic task. Sizes and score as :func:`tune_cold_damping`.
    """
    rule = rule or model_based_rule(cfg)
    if rhos is None:
        if rule == "lqr":
            rhos = [x / cfg.action.scale**2 for x in LQR_RHOS]
        else:
            rhos = (0.0,) if cfg.plant.coupling == "quadratic" else (0.0, 1e-3, 3e-3, 1e-2)
    return sweep(
        cfg,
        lambda r: ModelBased(cfg, rho=r, rule=rule),
        rhos,
        trajectories,
        steps,
        batch,
        seed,
        fmu_path,
        progress,
        label="rho",
    )


def lqr_grids(cfg: ExperimentConfig) -> tuple[list[float], list[float]]:
    """Default (rho, u0) grids of :func:`tune_linear_feedback`.

    rho in :data:`LQR_LAW_RHOS` / s^2 (s = action.scale; 0 = the cheap-control gain of the bounds);
    u0 in :data:`LQR_OFFSETS` times drive_max (one-sided), or 0 only (two-sided: no bias needed)."""
    s = cfg.action.scale
    rhos = [x / s**2 for x in LQR_LAW_RHOS]
    offsets = [0.0] if cfg.plant.two_sided else [x * cfg.plant.drive_max for x in LQR_OFFSETS]
    return rhos, offsets


def tune_linear_feedback(
    cfg: ExperimentConfig,
    oracle: bool,
    rhos=None,
    offsets=None,
    trajectories: int | None = None,
    steps: int | None = None,
    batch: int | None = None,
    seed: int = TUNE_SEED,
    fmu_path=None,
    progress: bool = True,
    quantised: bool = True,
) -> tuple[tuple[float, float], dict]:
    """Tune :class:`LinearFeedback` (LQR ``oracle=True`` / LQG) over the control weight and the offset.

    Coordinate search on the training seed: rho over ``rhos`` at the middle offset, then u0 over
    ``offsets`` at the best rho (grids default :func:`lqr_grids`). Returns ((rho, u0), info) with the
    two sweep tables and ``edge``: which chosen values sit at an end of their grid (an optimum at an
    edge may lie outside the grid; rho = 0 and u0 = drive_min are physical ends and do not count). Sizes and score as :func:`tune_cold_damping`.
    """
    d_rhos, d_offsets = lqr_grids(cfg)
    rhos = list(d_rhos if rhos is None else np.atleast_1d(rhos))
    offsets = list(d_offsets if offsets is None else np.atleast_1d(offsets))
    kw = dict(trajectories=trajectories, steps=steps, batch=batch, seed=seed, fmu_path=fmu_path, progress=progress)
    u_mid = offsets[len(offsets) // 2]
    rho, t_rho = sweep(cfg, lambda r: LinearFeedback(cfg, r, u_mid, oracle, quantised), rhos, label="rho", **kw)
    u0, t_off = sweep(cfg, lambda u: LinearFeedback(cfg, rho, u, oracle, quantised), offsets, label="offset", **kw)
    for r in t_rho:
        r["offset"] = u_mid
    for r in t_off:
        r["rho"] = rho
    # an optimum at a grid end may lie outside the grid, except at the physical ends rho = 0, u0 = drive_min
    edge = [
        name
        for name, v, grid, end in (("rho", rho, rhos, 0.0), ("offset", u0, offsets, cfg.plant.drive_min))
        if len(grid) > 1 and v in (min(grid), max(grid)) and v != end
    ]
    return (float(rho), float(u0)), {
        "rho_grid": [float(x) for x in rhos],
        "offset_grid": [float(x) for x in offsets],
        "rho_table": t_rho,
        "offset_table": t_off,
        "edge": edge,
    }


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


# ============================================================================ theory
def cold_damping_energy(nbar: float, gamma: float, G: float) -> float:
    """Stationary mean energy under F = -G p (continuous, ideal): (nbar + 1/2) gamma / (gamma + G)."""
    return (nbar + 0.5) * gamma / (gamma + G)


def cold_damping_energy_discrete(w: float, gamma: float, nbar: float, G: float, dt: float) -> float:
    """Stationary mean energy of one mode when F = -G p(t_k) is held over [t_k, t_k + dt).

    With the core's exact coefficients the step is x' = (Phi - G u e_p^T) x + noise(Sigma); the
    stationary covariance C solves C = A C A^T + Sigma (discrete Lyapunov) and <E> = tr(C)/2.
    """
    c = exact_coefficients(w, gamma, 0.0, nbar, dt)
    A = np.array([[c["phi11"], c["phi12"]], [c["phi21"], c["phi22"]]], dtype=float)
    A[:, 1] -= G * np.array([c["uq"][0], c["up"][0]], dtype=float)
    Sig = np.array([[c["Sqq"], c["Sqp"]], [c["Sqp"], c["Spp"]]], dtype=float)
    return float(np.trace(solve_discrete_lyapunov(A, Sig)) / 2)


def parametric_rate(eps: float, w: float = 1.0) -> float:
    """Averaged energy cooling rate of parametric bang-bang (D = eps w when q qdot > 0): eps w / pi."""
    return eps * w / math.pi


def parametric_rate_switching(eps: float, w: float = 1.0) -> float:
    """Exact rate of ideal (continuous-time) quadrant switching, no noise, no damping.

    Each stiff quadrant maps the turning amplitude A^2 -> A^2 / (1 + eps) (conservation of
    (w + D) q^2 + w p^2 inside it, of q^2 + p^2 outside); a cycle takes pi/w (1 + (1 + eps)^-1/2).
    Rate = 2 ln(1 + eps) / period = (eps w / pi) (1 - eps/4 + O(eps^2)).
    """
    return 2 * w * math.log1p(eps) / (math.pi * (1 + 1 / math.sqrt(1 + eps)))


def parametric_rate_sampled(eps: float, w: float = 1.0, dt: float = 0.05) -> float:
    """:func:`parametric_rate_switching` with the switching decided from the state at the start of
    each control step and held over dt: each switch lags the quadrant boundary by tau uniform in
    [0, dt), which multiplies the energy taken per quadrant by <cos 2 w tau> = sin(2 w dt)/(2 w dt)
    (to leading order in eps; docs/theory.md)."""
    x = 2 * w * dt
    return parametric_rate_switching(eps, w) * (math.sin(x) / x if x > 0 else 1.0)


def parametric_floor(gamma: float, nbar: float, rate: float) -> float:
    """Stationary mean energy with cooling rate Gamma and bath (gamma, nbar): gamma (nbar+1/2)/(gamma+Gamma)."""
    return gamma * (nbar + 0.5) / (gamma + rate)


def cold_damping_energy_imprecision(
    nbar: float, gamma: float, rate: float, S: float, S_F: float = 0.0, w: float = 1.0, dt: float = 0.0
) -> float:
    """Stationary energy of one mode (detect 1) under cold damping of rate Gamma = g G w whose velocity
    is the backward difference of a signal with imprecision S (and backaction S_F), high-Q limit:

        E = [gamma (nbar + 1/2) + S_F / 2 + Gamma^2 S / 2] / (gamma + Gamma) + Gamma^2 S / (2 w^2 dt)

    The first term is the resonant part (the force noise g G d(noise)/dt has density Gamma^2 S at
    w); the second the out-of-band kick of the latest sample, seen at the sampling times (dt = 0:
    a band-limited velocity estimate, no such term). docs/theory.md, section 8."""
    out = (gamma * (nbar + 0.5) + 0.5 * S_F + 0.5 * rate * rate * S) / (gamma + rate)
    return out + (rate * rate * S / (2 * w * w * dt) if dt > 0 else 0.0)


def cold_damping_optimal_rate(
    nbar: float, gamma: float, S: float, S_F: float = 0.0, w: float = 1.0, dt: float = 0.0
) -> tuple[float, float]:
    """(Gamma*, E*) minimising :func:`cold_damping_energy_imprecision` over Gamma > 0. dt = 0:
    Gamma* = -gamma + sqrt(gamma^2 + (2 gamma (nbar + 1/2) + S_F) / S), E* = S Gamma*
    (~ sqrt(2 gamma (nbar + 1/2) S) at small S); dt > 0: the root of the cubic dE/dGamma = 0."""
    if not S > 0:
        return math.inf, 0.0
    if dt <= 0:
        r = -gamma + math.sqrt(gamma * gamma + (2 * gamma * (nbar + 0.5) + S_F) / S)
        return r, S * r
    a, b, c = gamma * (nbar + 0.5) + 0.5 * S_F, 0.5 * S, S / (2 * w * w * dt)
    # d/dG [(a + b G^2)/(gamma + G) + c G^2] = 0  <=>  b G^2 + 2 b gamma G - a + 2 c G (gamma + G)^2 = 0
    roots = np.roots([2 * c, 4 * c * gamma + b, 2 * c * gamma * gamma + 2 * b * gamma, -a])
    r = min((float(x.real) for x in roots if abs(x.imag) < 1e-12 and x.real > 0), default=math.inf)
    return r, cold_damping_energy_imprecision(nbar, gamma, r, S, S_F, w, dt)


def cold_damping_energy_signal_discrete(
    w: float, gamma: float, nbar: float, g: float, G: float, dt: float, S: float, S_F: float = 0.0
) -> float:
    """Exact stationary mean energy at the sampling times of one mode (detect 1) under the
    ``ColdDamping`` law on the signal: I_k = G (y_k - y_{k-1}) / dt, y_k = q_k + sqrt(S/dt) n_k,
    force -g I_k held over the step (two-sided, unclipped). Augmented state z = (q_k, p_k, q_{k-1},
    n_{k-1}); its covariance from the discrete Lyapunov equation with the core's exact coefficients."""
    from dataclasses import replace as _replace

    from optocool_plant.params import PlantConfig

    plant = PlantConfig(omega=(w,), gamma=(gamma,), nbar=(nbar,), g=(g,), g2=(0.0,), dt=dt, backaction=S_F)
    Phi, b, Sig = state_space(_replace(plant, dt=dt), dt)
    Phi, Sig = Phi[0], Sig[0]
    s = math.sqrt(S / dt)
    k = G / dt
    A = np.zeros((4, 4))
    A[:2, :2] = Phi
    A[:2, 0] += b * k
    A[:2, 2] = -b * k
    A[:2, 3] = -b * k * s
    A[2, 0] = 1.0
    v = np.array([b[0] * k * s, b[1] * k * s, 0.0, 1.0])
    Qz = np.zeros((4, 4))
    Qz[:2, :2] = Sig
    Qz += np.outer(v, v)
    C = solve_discrete_lyapunov(A, Qz)
    return float(0.5 * (C[0, 0] + C[1, 1]))
