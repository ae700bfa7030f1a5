r"""Physical limits of feedback cooling: exact lower bounds on the mean steady-state energy.

For the linear plants (linear coupling F_j = -g_j I, free space, Gaussian bath) the dynamics over one
control step with the drive u held is exactly linear-Gaussian (the core's zero-order-hold
discretisation, :func:`optocool_plant.core.exact_coefficients`)::

    x_{k+1} = Phi x_k + b u_k + w_k,    w_k ~ N(0, Sigma),    x = (q_1..q_N, p_1..p_N)
    y_k = H x_k    (collective: H x = (sum_j q_j, sum_j w_j p_j), noiseless; full: every q_j, w_j p_j)

and the energy at the sampling times is the quadratic form E_k = x_k^T Q x_k with Q = 1/2. The
linear-quadratic (LQ) optimum over *all* policies (any function of the information, linear or not)
of the average cost E + rho u^2 is then known exactly (docs/theory.md, section 6):

full-state bound (:func:`full_state_bound`)
    u_k may depend on x_0..x_k. Average cost J(rho) = tr(S Sigma), S the stabilising solution of the
    discrete algebraic Riccati equation (DARE) S = Q + Phi^T S Phi - Phi^T S b (b^T S b + rho)^-1
    b^T S Phi; the optimal law u = -K x, K = (b^T S b + rho)^-1 b^T S Phi. The bound is the limit
    rho -> 0 (free, unbounded, two-sided, continuous drive): since Q > 0, b^T S b > 0 and the DARE
    with rho = 0 is regular, so the limit is its value (J is continuous and decreasing in rho).
observation-limited bound (:func:`observation_bound`)
    u_k may depend on y_0..y_k and u_0..u_{k-1}. The Kalman filter's steady state (prior M, posterior
    P, from the dual DARE with measurement noise R = meas_sd^2, 0 = the plant's noiseless
    measurement) and the separation principle give J = tr(Q P) + tr(S (M - P)): the energy of the
    estimation error (``estimation``) plus the cost of controlling the estimate (``control``), whose
    innovations have covariance M - P. J - tr(S Sigma) = (b^T S b + rho) K P K^T >= 0 is the price of
    seeing only y (``information``).

Per-mode parts are the diagonal blocks of the stationary covariances (closed loop A = Phi - b K):
C = A C A^T + Sigma (full state), P and C_hat = A C_hat A^T + (M - P) (observation-limited), E_j =
(C_{q_j q_j} + C_{p_j p_j})/2. With rho = 0 they sum to the bound (checked: tr(Q C) = tr(S Sigma)).
Modes with g_j = 0 are uncontrollable: they keep their thermal energy nbar_j + 1/2 (their Riccati
block is the Lyapunov solution, they are handled separately so the DARE sees only controllable modes).

Quadratic coupling (D_j = 2 g2_j I) is not linear in the drive: :func:`parametric_bound` gives a
simpler, rigorous but loose bound from the energy balance instead. A finite cavity (intensity alpha^2
with a continuous-time response within the step) is outside both: :func:`limits` refuses it.

Units: time 1/omega_1, energy in quanta, drive in intensity units, rho in quanta per (intensity unit)^2
per step.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

from optocool_plant.params import PlantConfig

from optocool.config import ConfigError
from optocool.env import equilibrium_state
from optocool.kalman import measurement_noise, observation_matrix, state_space
from optocool.observations import OBSERVATIONS


# ============================================================================ the linear model
# (its matrices: optocool.kalman.state_space, observation_matrix, measurement_noise)
def dark_modes(plant: PlantConfig, observation: str = "collective") -> dict:
    """The mode combinations no controller can cool: ``undriven`` ones (orthogonal to the drive's
    g within a group of exactly degenerate modes, equal (w, gamma, nbar), or a lone mode with
    g_j = 0) keep their thermal energy under any policy; ``dark`` ones are also unobserved
    (orthogonal to the detection weights c too; with 'full' observation nothing is unobserved).
    A square membrane's pairs (m, n), (n, m) give one dark combination each (docs/theory.md).

    Returns counts, their thermal energy [quanta], its share of the thermal total and the unit
    directions (N,) of the dark combinations."""
    w, gm, nb = plant.omega, plant.gamma, plant.nbar
    g, c = np.asarray(plant.g, float), np.asarray(plant.detect, float)
    if plant.coupling != "linear":
        g = np.asarray(plant.g2, float)
    groups: dict = {}
    for j in range(plant.n_modes):
        groups.setdefault((w[j], gm[j], nb[j]), []).append(j)
    und = dark = 0
    e_und = e_dark = 0.0
    dirs = []
    for (_, _, n), idx in groups.items():
        k = len(idx)
        gv = g[idx][:, None]
        r_g = int(np.linalg.matrix_rank(gv, tol=1e-12 * max(1.0, float(np.abs(g).max()))))
        both = (
            np.concatenate([gv, c[idx][:, None]], axis=1)
            if OBSERVATIONS[observation].information != "full state"
            else np.eye(k)
        )
        r_b = int(np.linalg.matrix_rank(both, tol=1e-12 * max(1.0, float(np.abs(both).max()))))
        und += k - r_g
        e_und += (k - r_g) * (n + 0.5)
        if r_b < k:
            dark += k - r_b
            e_dark += (k - r_b) * (n + 0.5)
            _, _, vt = np.linalg.svd(both.T)
            for v in vt[r_b:]:
                d = np.zeros(plant.n_modes)
                d[idx] = v
                dirs.append(d)
    thermal = float(sum(n + 0.5 for n in nb))
    return {
        "undriven": und,
        "undriven_thermal": e_und,
        "dark": dark,
        "dark_thermal": e_dark,
        "dark_share": e_dark / thermal if thermal else 0.0,
        "directions": [list(map(float, d)) for d in dirs],
    }


def equilibrium(plant: PlantConfig, u0: float, dt: float | None = None) -> np.ndarray:
    """Fixed point x_eq of the held drive u0: x_eq = Phi x_eq + b u0, (2N,).

    From the core's discretisation (:func:`optocool.env.equilibrium_state`); it is the continuous
    equilibrium q_j = -g_j u0 / w_j, p_j = 0."""
    return np.concatenate(equilibrium_state(plant, u0, dt))


def _linear_only(plant: PlantConfig, what: str):
    if plant.coupling != "linear":
        raise ConfigError(
            f"{what}: needs plant.coupling = 'linear' (the LQ bound needs a drive that "
            "enters linearly); for quadratic coupling see parametric_bound"
        )
    if plant.cavity:
        raise ConfigError(
            f"{what}: needs plant.cavity = false (with a finite cavity the intensity "
            "alpha^2 is not a held linear input)"
        )


def _check_rho(rho):
    if not (isinstance(rho, (int, float)) and math.isfinite(rho) and rho >= 0):
        raise ConfigError(f"rho = {rho!r}: must be finite and >= 0")


# ============================================================================ Riccati / Lyapunov
def lqr(plant: PlantConfig, rho: float = 0.0, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(S (2N, 2N), K (2N,)): cost-to-go and gain of the discrete LQR with stage cost x^T x/2 + rho u^2.

    rho = 0 is the cheap-control limit. Uncoupled modes (g_j = 0) get the Lyapunov block and zero gain.
    """
    _linear_only(plant, "lqr")
    _check_rho(rho)
    Phi, b, _ = state_space(plant, dt)
    Phi = Phi[0]
    N = plant.n_modes
    on = np.asarray(plant.g) != 0
    c = np.concatenate([on, on])
    u = ~c
    S = np.zeros_like(Phi)
    K = np.zeros(2 * N)
    if u.any():
        S[np.ix_(u, u)] = solve_discrete_lyapunov(Phi[np.ix_(u, u)].T, 0.5 * np.eye(int(u.sum())))
    if c.any():
        Pc, bc = Phi[np.ix_(c, c)], b[c]
        try:
            Sc = solve_discrete_are(Pc, bc[:, None], 0.5 * np.eye(int(c.sum())), np.array([[float(rho)]]))
        except (ValueError, np.linalg.LinAlgError) as e:
            raise _no_riccati(plant, e) from None
        Sc = 0.5 * (Sc + Sc.T)
        S[np.ix_(c, c)] = Sc
        with np.errstate(all="ignore"):
            K[c] = (bc @ Sc @ Pc) / (bc @ Sc @ bc + rho)
        if not (np.isfinite(Sc).all() and np.isfinite(K).all()):
            # LAPACK may return a solution that overflows (dt = 1e-300: b ~ 0) on one CPU and fail on another
            raise _no_riccati(plant, "its solution or gain is not finite")
    return S, K


def _no_riccati(plant: PlantConfig, why) -> ConfigError:
    return ConfigError(
        f"lqr: the Riccati equation has no stabilising solution for this plant (two coupled modes "
        f"degenerate, or scales beyond double precision: dt = {plant.dt:g}, max g = "
        f"{max(map(abs, plant.g)):g}): {why}"
    )


def kalman(
    plant: PlantConfig, observation: str = "collective", meas_sd: float = 0.0, dt: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman covariances (M prior, P posterior), each (2N, 2N), for y = H x + N(0, R)
    (R = :func:`measurement_noise`: meas_sd^2, plus the detector's imprecision S/dt for 'signal').

    meas_sd = 0: the plant's noiseless measurement (the innovation covariance H M H^T is positive
    definite because the step noise Sigma is, so the filter is regular). A full-rank H gives P = 0.
    """
    if not (isinstance(meas_sd, (int, float)) and math.isfinite(meas_sd) and meas_sd >= 0):
        raise ConfigError(f"meas_sd = {meas_sd!r}: must be finite and >= 0")
    Phi, _, Sig = state_space(plant, dt)
    Phi, Sig = Phi[0], Sig[0]
    H = observation_matrix(plant, observation)
    R = measurement_noise(plant, observation, meas_sd)
    if np.linalg.matrix_rank(H) == H.shape[1] and not R.any():
        return Sig.copy(), np.zeros_like(Sig)
    try:
        M = solve_discrete_are(Phi.T, H.T, Sig, R)
    except (ValueError, np.linalg.LinAlgError) as e:
        raise ConfigError(f"kalman: the filter Riccati equation has no solution for this plant: {e}") from None
    M = 0.5 * (M + M.T)
    P = M - M @ H.T @ np.linalg.solve(H @ M @ H.T + R, H @ M)
    return M, 0.5 * (P + P.T)


def _mode_energy(C: np.ndarray) -> np.ndarray:
    d = np.diag(C)
    N = len(d) // 2
    return 0.5 * (d[:N] + d[N:])


# ============================================================================ the bounds
@dataclass(frozen=True)
class Bound:
    """A lower bound on the mean steady-state total energy [quanta] and its parts.

    ``total`` = sum of ``per_mode`` = ``estimation`` + ``control``; ``cost`` the LQ average cost
    E + rho <u^2> (= total at rho = 0); ``information`` what the observation costs over the full-state
    bound (0 for the full-state bound); ``drive_rms`` sqrt(<u^2>) of the law reaching it
    [intensity units]; ``gain`` K of u = -K x (or of the estimate).
    """

    kind: str
    rho: float
    dt: float
    total: float
    cost: float
    per_mode: tuple[float, ...]
    estimation: float = 0.0
    control: float = 0.0
    per_mode_estimation: tuple[float, ...] = ()
    per_mode_control: tuple[float, ...] = ()
    information: float = 0.0
    drive_rms: float = 0.0
    observation: str = "full state"
    gain: tuple[float, ...] = field(default=(), repr=False)
    covariance: np.ndarray | None = field(default=None, repr=False, compare=False)
    """The stationary covariance (2N, 2N) of the state x = (q, p) under the law reaching the bound."""

    def to_dict(self) -> dict:
        return {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in self.__dict__.items()
            if k not in ("gain", "covariance")
        }


def full_state_bound(plant: PlantConfig, dt: float | None = None, rho: float = 0.0) -> Bound:
    """Lowest mean steady-state energy of any policy that knows the whole state (rho = 0: free drive).

    J = tr(S Sigma); per mode from the closed-loop Lyapunov covariance C = A C A^T + Sigma."""
    dt = plant.dt if dt is None else float(dt)
    S, K = lqr(plant, rho, dt)
    Phi, b, Sig = state_space(plant, dt)
    A = Phi[0] - np.outer(b, K)
    C = solve_discrete_lyapunov(A, Sig[0])
    pm = _mode_energy(C)
    return Bound(
        kind="full_state",
        rho=float(rho),
        dt=dt,
        total=float(pm.sum()),
        cost=float(np.trace(S @ Sig[0])),
        per_mode=tuple(map(float, pm)),
        estimation=0.0,
        control=float(pm.sum()),
        per_mode_estimation=tuple(0.0 for _ in pm),
        per_mode_control=tuple(map(float, pm)),
        information=0.0,
        drive_rms=float(np.sqrt(max(K @ C @ K, 0.0))),
        observation="full state",
        gain=tuple(map(float, K)),
        covariance=C,
    )


def observation_bound(
    plant: PlantConfig, dt: float | None = None, observation: str = "collective", rho: float = 0.0, meas_sd: float = 0.0
) -> Bound:
    """Lowest mean steady-state energy of any policy that sees only y_0..y_k and its own actions (LQG).

    J = tr(Q P) + tr(S (M - P)); estimation part per mode from P, control part from the estimate's
    stationary covariance C_hat = A C_hat A^T + (M - P)."""
    dt = plant.dt if dt is None else float(dt)
    S, K = lqr(plant, rho, dt)
    M, P = kalman(plant, observation, meas_sd, dt)
    Phi, b, Sig = state_space(plant, dt)
    A = Phi[0] - np.outer(b, K)
    Ch = solve_discrete_lyapunov(A, M - P)
    est, ctl = _mode_energy(P), _mode_energy(Ch)
    full = float(np.trace(S @ Sig[0]))
    cost = float(0.5 * np.trace(P) + np.trace(S @ (M - P)))
    return Bound(
        kind="observation",
        rho=float(rho),
        dt=dt,
        total=float(est.sum() + ctl.sum()),
        cost=cost,
        per_mode=tuple(map(float, est + ctl)),
        estimation=float(est.sum()),
        control=float(ctl.sum()),
        per_mode_estimation=tuple(map(float, est)),
        per_mode_control=tuple(map(float, ctl)),
        information=cost - full,
        drive_rms=float(np.sqrt(max(K @ Ch @ K, 0.0))),
        observation=observation,
        gain=tuple(map(float, K)),
        covariance=P + Ch,
    )


def parametric_bound(plant: PlantConfig) -> dict:
    r"""A rigorous (loose) bound for quadratic coupling, any policy, any information.

    From dE_j = [-D_j q_j p_j - gamma_j p_j^2 + gamma_j (nbar_j + 1/2)] dt + noise with |D_j| <= D_max,j
    = 2 |g2_j| max |I| and |q p| <= E, p^2 <= 2E: in steady state 0 >= -(D_max,j + 2 gamma_j) <E_j> +
    gamma_j (nbar_j + 1/2), so <E_j> >= gamma_j (nbar_j + 1/2) / (D_max,j + 2 gamma_j)."""
    if plant.coupling != "quadratic":
        raise ConfigError("parametric_bound: needs plant.coupling = 'quadratic'")
    imax = max(abs(plant.drive_min), plant.drive_max)
    if plant.cavity:
        imax = (plant.drive_max / plant.kappa) ** 2
    pm = [
        gm * (nb + 0.5) / (2 * abs(g2) * imax + 2 * gm) if gm > 0 else 0.0
        for gm, nb, g2 in zip(plant.gamma, plant.nbar, plant.g2)
    ]
    return {
        "kind": "parametric",
        "total": float(sum(pm)),
        "per_mode": [float(x) for x in pm],
        "D_max": [2 * abs(g2) * imax for g2 in plant.g2],
    }


#: the most modes :func:`limits` takes: the Riccati and Lyapunov solutions cost O(N^3) time (2N states;
#: ~30 s at N = 128 on one core, ~3 min at 256, hours at 1024) and O(N^2) memory
LIMITS_MODES_MAX = 256
#: from this many modes :func:`limits` reports each stage (``progress``)
LIMITS_PROGRESS_MODES = 32


def _finite_model(p: PlantConfig, observation: str) -> None:
    """ConfigError unless the plant's one-step model (Phi, b, Sigma, R) is finite in double precision."""
    Phi, b, Sig = state_space(p)
    R = measurement_noise(p, observation)
    bad = [
        n
        for n, a in (
            ("the transition matrix", Phi),
            ("the drive's response", b),
            ("the step noise", Sig),
            ("the measurement noise", R),
        )
        if not np.isfinite(a).all()
    ]
    if bad or not np.isfinite(Phi @ b).all():
        raise ConfigError(
            f"limits: {(bad or ['the model'])[0]} of this plant is not finite in double precision (dt = {p.dt:g}, "
            f"max g = {max(map(abs, p.g)):g}, imprecision = {p.imprecision:g}): no bound; give values "
            "of physical size"
        )


def limits(cfg, dp: bool = False, dp_check: bool = False, progress=None) -> dict:
    """All bounds that apply to an experiment config (JSON-ready dict).

    Linear coupling, free space: ``full_state`` and ``observation`` (the task's own observation,
    ``cfg.policy.observation``) and, if that is 'full', the two coincide; plus ``collective`` when the
    task observes the full state, so both are always listed. Quadratic coupling: ``parametric`` and,
    with ``dp`` for one mode, ``dp_optimum``: the optimal policy's steady-state energy of the
    discretised problem (:mod:`optocool.controllers.dp`; tens of seconds), with ``dp_check`` also on
    the grid of half the spacing (its grid error; minutes). A finite cavity, more than
    :data:`LIMITS_MODES_MAX` modes or a model that is not finite in double precision: ConfigError
    (no bound). ``progress(line)`` (from :data:`LIMITS_PROGRESS_MODES` modes) hears of each stage.
    NumPy's and SciPy's RuntimeWarnings are silenced: what they warn of ends as a ConfigError.
    """
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        return _limits(cfg, dp, dp_check, progress)


def _dp_refused(lower: float) -> str | None:
    """Why the DP optimum is not solved for a task no policy cools below ``lower`` quanta (None: it is):
    its grid (:data:`optocool.controllers.dp.DP_EXTENT`) holds the floor's energies, ~0.1 quanta."""
    from optocool.controllers.dp import DP_EXTENT

    if lower > DP_EXTENT**2 / 16:
        return (
            f"no policy gets below {lower:.4g} quanta (the energy-balance bound), and the DP grid "
            f"[-{DP_EXTENT:g}, {DP_EXTENT:g}]^2 holds energies up to ~{DP_EXTENT**2 / 16:.3g} only "
            "(is plant.g2 near 0?)"
        )
    return None


def _limits(cfg, dp: bool, dp_check: bool, progress) -> dict:
    p = cfg.plant
    if dp_check and not (p.coupling == "quadratic" and p.n_modes == 1 and not p.cavity):
        raise ConfigError(
            f"--dp-check: the DP optimum is solved for one parametric mode (quadratic coupling, no cavity); "
            f"{cfg.name} has {p.n_modes} mode(s) with {p.coupling} coupling" + (" and a cavity" if p.cavity else "")
        )
    if p.n_modes > LIMITS_MODES_MAX:
        raise ConfigError(
            f"limits: {p.n_modes} modes, at most {LIMITS_MODES_MAX}: the Riccati solutions cost O(N^3) "
            "(~3 min at 256 modes, hours at 1024)"
        )
    if p.n_modes < LIMITS_PROGRESS_MODES:
        progress = None
    out = {
        "config": cfg.name,
        "coupling": p.coupling,
        "dt": p.dt,
        "thermal": float(sum(n + 0.5 for n in p.nbar)),
        "thermal_per_mode": [n + 0.5 for n in p.nbar],
    }
    if p.coupling == "quadratic":
        out["parametric"] = parametric_bound(p)
        reason = _dp_refused(out["parametric"]["total"]) if dp and p.n_modes == 1 and not p.cavity else None
        if reason:
            out["dp_not_applicable"] = reason
        elif dp and p.n_modes == 1 and not p.cavity:
            from optocool.controllers import dp as dp_mod

            sol = dp_mod.solve(cfg)
            if sol["lambda"] < out["parametric"]["total"]:
                raise ConfigError(
                    f"limits: the DP optimum {sol['lambda']:.4g} lies below the energy-balance bound "
                    f"{out['parametric']['total']:.4g}: its grid does not hold this problem's states"
                )
            d = {"total": sol["lambda"], "points": sol["points"], "extent": sol["extent"]}
            d["spacing"] = 2 * sol["extent"] / (sol["points"] - 1)
            if dp_check:
                g = dp_mod.grid_error(cfg)
                d.update(total_fine=g["lambda_fine"], grid_change=g["change"], points_fine=g["points_fine"])
            out["dp_optimum"] = d
        return out
    _linear_only(p, "limits")
    _finite_model(p, cfg.policy.observation)
    stages = [("full_state", "full-state bound (LQR)", lambda: full_state_bound(p))]
    stages.append(
        (
            "observation",
            f"{cfg.policy.observation} observation (LQG)",
            lambda: observation_bound(p, observation=cfg.policy.observation),
        )
    )
    if cfg.policy.observation != "collective":
        stages.append(
            ("collective", "collective observation (LQG)", lambda: observation_bound(p, observation="collective"))
        )
    out["dark_modes"] = dark_modes(p, cfg.policy.observation)
    for i, (key, label, solve) in enumerate(stages):
        t0 = time.perf_counter()
        if progress:
            progress(f"limits: {p.n_modes} modes ({2 * p.n_modes} states), {i + 1}/{len(stages)}: {label} ...")
        bound = solve()
        if not all(math.isfinite(x) for x in (bound.total, *bound.per_mode)):
            raise ConfigError(
                f"limits: the {label} is not finite for this plant (dt = {p.dt:g}, max g = "
                f"{max(map(abs, p.g)):g}): its scales are beyond double precision; give values of physical size"
            )
        out[key] = bound.to_dict()
        if progress:
            progress(f"limits: {label}: {bound.total:.5g} quanta ({time.perf_counter() - t0:.0f} s)")
    return out


def limits_or_reason(cfg) -> dict:
    """:func:`limits`, or ``{"config": ..., "not_applicable": reason}`` where no bound is implemented."""
    try:
        return limits(cfg)
    except ConfigError as e:
        return {"config": cfg.name, "not_applicable": str(e)}


def reference_bound(lim: dict) -> tuple[str, float] | None:
    """The bound a controller of this task is measured against: the observation-limited bound of the
    task's own observation (linear), the energy-balance bound (quadratic), or None."""
    if "observation" in lim:
        return f"observation-limited bound ({lim['observation']['observation']})", lim["observation"]["total"]
    if "parametric" in lim:
        return "energy-balance bound", lim["parametric"]["total"]
    return None


def above(energy: float, bound: float) -> str:
    """'x % above' (or 'x times') the bound, for tables."""
    r = energy / bound
    return f"{100 * (r - 1):.0f} % above" if r < 10 else f"{r:.3g}x"


def bound_lines(lim: dict) -> list[tuple[str, float]]:
    """(label, value) of the bounds in a :func:`limits` dict, for tables and figure lines."""
    out = []
    if "full_state" in lim:
        out.append(("full-state bound (LQR, free drive)", lim["full_state"]["total"]))
        o = lim["observation"]
        out.append((f"observation-limited bound (LQG, {o['observation']})", o["total"]))
        if "collective" in lim:
            out.append(("observation-limited bound (LQG, collective)", lim["collective"]["total"]))
    if "parametric" in lim:
        out.append(("energy-balance bound (any policy)", lim["parametric"]["total"]))
    if "dp_optimum" in lim:
        out.append(("DP optimum (one mode, the 11 levels)", lim["dp_optimum"]["total"]))
    return out


#: from this many modes ``optocool limits`` prints one row per mode (a bound per column)
LIMITS_WIDE_MODES = 8


def _bound_table(rows: list[tuple[str, float, list]], n: int) -> list[str]:
    """The bounds' lines: (label, total, per-mode values) one row each with a column per mode, or,
    from :data:`LIMITS_WIDE_MODES` modes, transposed (a row per mode, a column per bound; its
    totals row first) so that lines stay ~100 characters at any N."""
    if n < LIMITS_WIDE_MODES:
        head = "  " + " " * 32 + f"{'total':>12}" + "".join(f"{'mode ' + str(j + 1):>11}" for j in range(n))
        return [head] + [f"  {lab:<32}{tot:>12.5g}" + "".join(f"{x:>11.4g}" for x in pm) for lab, tot, pm in rows]
    cols, parent = [], ""
    for j, (lab, _, _) in enumerate(rows):
        parent = parent if lab.startswith(" ") else lab.split(" (")[0]
        cols.append(f"  {j + 1}. {parent + ': ' if lab.startswith(' ') else ''}{lab.strip()}")
    out = ["  per mode (columns):", *cols, "  " + f"{'mode':>6}" + "".join(f"{j + 1:>11}" for j in range(len(rows)))]
    out.append("  " + f"{'total':>6}" + "".join(f"{tot:>11.5g}" for _, tot, _ in rows))
    out += ["  " + f"{m + 1:>6}" + "".join(f"{pm[m]:>11.4g}" for _, _, pm in rows) for m in range(n)]
    return out


def format_limits(lim: dict) -> str:
    """Human-readable report of a :func:`limits` dict (what ``optocool limits`` prints)."""
    n = len(lim["thermal_per_mode"])
    L = [
        f"physical limits for {lim['config']} ({lim['coupling']} coupling, dt = {lim['dt']:g}); "
        "mean steady-state energy at the control steps [quanta]",
        f"  thermal (no feedback): {lim['thermal']:.6g}",
    ]
    if lim.get("dark_modes", {}).get("undriven"):
        d = lim["dark_modes"]
        L.append(
            f"  uncoolable: {d['undriven']} undriven mode combination(s) (thermal {d['undriven_thermal']:.5g}), "
            f"{d['dark']} of them dark (undriven and unobserved; thermal {d['dark_thermal']:.5g}, "
            f"{100 * d['dark_share']:.3g}% of the thermal energy); every bound below includes them"
        )
    if "full_state" in lim:
        f = lim["full_state"]
        rows = [("full state (LQR, rho -> 0)", f["total"], f["per_mode"])]
        info = []
        for key in ("observation", "collective"):
            if key not in lim:
                continue
            o = lim[key]
            rows += [
                (f"{o['observation']} obs. (LQG)", o["total"], o["per_mode"]),
                ("  estimation (filter error)", o["estimation"], o["per_mode_estimation"]),
                ("  control (of the estimate)", o["control"], o["per_mode_control"]),
            ]
            info.append(
                f"  {'  information cost':<32}{o['information']:>12.5g}   (LQG - full state, {o['observation']})"
            )
        L += _bound_table(rows, n) + info
        L.append(
            f"  drive rms of the limit laws [intensity units]: full state {f['drive_rms']:.4g}, "
            f"observation-limited {lim['observation']['drive_rms']:.4g} (two-sided, unbounded, "
            "continuous)"
        )
    if "parametric" in lim:
        pb = lim["parametric"]
        L.append(
            f"  energy-balance bound (quadratic coupling, any policy): {pb['total']:.5g} "
            f"(per mode {', '.join(f'{x:.4g}' for x in pb['per_mode'])}; "
            f"D_max = {', '.join(f'{x:.4g}' for x in pb['D_max'])}); LQ bounds do not apply"
        )
    if "dp_not_applicable" in lim:
        L.append(
            f"  optimal policy of the discretised problem (dynamic programming): not solved: {lim['dp_not_applicable']}"
        )
    if "dp_optimum" in lim:
        d = lim["dp_optimum"]
        L.append(
            f"  optimal policy of the discretised problem (dynamic programming, the action levels, full "
            f"state): {d['total']:.5g} (grid {d['points']}^2, spacing {d['spacing']:.3g})"
            + (
                f"; on the grid of half the spacing ({d['points_fine']}^2): {d['total_fine']:.5g} "
                f"(grid error {d['grid_change']:+.2g})"
                if "total_fine" in d
                else "; grid error: optocool limits CONFIG --dp-check"
            )
        )
    return "\n".join(L)
