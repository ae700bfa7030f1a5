r"""The optimal policy of one parametrically driven mode, by dynamic programming (average cost).

The problem (free space, quadratic coupling, one mode; docs/theory.md section 7): the state x = (q, p)
at the sampling times evolves with the level a held over dt as x' = Phi_a x + w, w ~ N(0, Sigma_a),
Phi_a and Sigma_a the core's exact closed forms (:func:`optocool_plant.core.exact_coefficients`) with
the spring shift D_a = 2 g2 I_a of level a. The cost per step is the energy at the sampling time,
E(x) = (q^2 + p^2)/2 [quanta]; the policy minimising its long-run average lambda over all policies
that see x (for one mode (q, qdot) is the state) solves the average-cost Bellman equation

    h(x) + lambda = E(x) + min_a  E_w[ h(Phi_a x + w) ].

It is solved on a square grid of n x n points over [-L, L]^2 (L = ``extent`` in units of the
thermal amplitude at the floor is not needed: the floor's energies are ~0.1 quanta, so L = 2
leaves out states of probability < e^-16) with the expectation over w by 3 x 3 Gauss-Hermite
quadrature and h between grid points by bilinear interpolation (points outside the grid are moved
to its edge), by policy iteration: evaluate the policy exactly (a sparse linear solve of
(I - P_pi) h + lambda 1 = E with h at the centre fixed at 0), improve it greedily, until it does not
change. lambda is the steady-state energy of the optimal policy of the discretised problem; its grid
error is estimated by solving again with half the spacing (:func:`grid_error`).

:class:`DPController` applies the policy table (nearest grid point) through the FMU like any
baseline, so its simulated energy can be set beside lambda.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from optocool_plant.core import exact_coefficients

from optocool.config import ConfigError, ExperimentConfig
from optocool.rollout import Controller

#: Default grid: points per side and half-width [sqrt(quanta)] (spacing 0.02).
DP_POINTS = 141
DP_EXTENT = 1.4


def _check(cfg: ExperimentConfig):
    p = cfg.plant
    if p.coupling != "quadratic" or p.n_modes != 1 or p.cavity:
        raise ConfigError("DP optimum: needs one mode, plant.coupling = 'quadratic' and plant.cavity = false")


def _levels(cfg: ExperimentConfig) -> np.ndarray:
    a = np.arange(cfg.action.n_actions, dtype=float)
    off = (cfg.action.n_actions - 1) / 2 if cfg.plant.two_sided else 0.0
    return cfg.action.scale * (a - off)


def _transition(c: dict, grid: np.ndarray) -> sp.csr_matrix:
    """Sparse (n^2, n^2) transition matrix of one level on the grid (module docstring).

    The noise enters p (std lpp per step) and, correlated with it, q (lqp; the residual lqq is
    below 1e-3 of the spacing and left out). p' is put on the grid points within 5 standard
    deviations of its mean with the Gaussian's weights (normalised): the discrete distribution has
    the exact mean and, for a spacing below the standard deviation, its variance to a relative
    1e-8 (Poisson summation). q' given p' is split between its two neighbouring grid points
    (linear: exact mean, variance too large by t (1 - t) h^2 with t the fractional position, h^2 / 6
    on average), and the p kernel's variance is lowered by h^2 / 6 to keep the energy input; what is
    left of the grid error (the position dependence of t) is measured by :func:`grid_error`.
    """
    n = len(grid)
    h = grid[1] - grid[0]
    Q, P = np.meshgrid(grid, grid, indexing="ij")
    q, p = Q.ravel(), P.ravel()
    mq = c["phi11"] * q + c["phi12"] * p
    mp = c["phi21"] * q + c["phi22"] * p
    # the linear split in q adds t (1 - t) h^2 of variance per step, h^2 / 6 on average; the rotation
    # mixes q and p within a period (far shorter than the floor's relaxation), so the p kernel gives
    # up that much variance and the noise's energy input per step stays the plant's
    sd2 = float(c["lpp"]) ** 2 - h * h / 6
    if sd2 <= 0:
        raise ConfigError(
            f"DP grid spacing {h:.3g}: too coarse for the noise (needs < {math.sqrt(6) * float(c['lpp']):.3g})"
        )
    sd = math.sqrt(sd2)
    K = max(1, int(math.ceil(5 * sd / h)))
    j0 = np.rint((mp - grid[0]) / h).astype(np.int64)
    k = np.arange(-K, K + 1)
    jp = j0[:, None] + k[None, :]  # (n^2, 2K+1)
    pk = grid[0] + jp * h
    wk = np.exp(-0.5 * ((pk - mp[:, None]) / sd) ** 2)
    wk /= wk.sum(axis=1, keepdims=True)
    jp = np.clip(jp, 0, n - 1)  # beyond the edge: onto the edge
    qk = mq[:, None] + (c["lqp"] / float(c["lpp"])) * (pk - mp[:, None])
    fq = np.clip((qk - grid[0]) / h, 0, n - 1 - 1e-12)
    iq = np.floor(fq).astype(np.int64)
    tq = fq - iq
    rows = np.broadcast_to(np.arange(n * n)[:, None], jp.shape)
    r = np.concatenate([rows.ravel(), rows.ravel()])
    cidx = np.concatenate([(iq * n + jp).ravel(), ((iq + 1) * n + jp).ravel()])
    v = np.concatenate([(wk * (1 - tq)).ravel(), (wk * tq).ravel()])
    return sp.csr_matrix((v, (r, cidx)), shape=(n * n, n * n))


@functools.lru_cache(maxsize=8)
def _solve(key: tuple, points: int, extent: float) -> dict:
    w, gamma, g2, nbar, dt, levels = key
    n = int(points)
    grid = np.linspace(-extent, extent, n)
    Q, P = np.meshgrid(grid, grid, indexing="ij")
    q, p = Q.ravel(), P.ravel()
    cost = 0.5 * (q * q + p * p)
    mats = [_transition(exact_coefficients(w, gamma, 2 * g2 * I, nbar, dt), grid) for I in levels]
    ref = (n // 2) * n + n // 2
    eye = sp.identity(n * n, format="csr")
    policy = np.zeros(n * n, dtype=np.int64)  # start: no drive
    lam, h = math.nan, np.zeros(n * n)
    stacked = sp.vstack(mats, format="csr")  # row a n^2 + i: action a from grid point i
    iterations = 0
    for iterations in range(1, 101):  # noqa: B007 (reported)
        Ppi = stacked[policy * (n * n) + np.arange(n * n)]
        A = (eye - Ppi).tolil()
        A[:, ref] = 1.0  # h[ref] = 0: its column carries lambda
        y = splu(A.tocsc()).solve(cost)
        lam = float(y[ref])
        h = y.copy()
        h[ref] = 0.0
        Qa = np.stack([m @ h for m in mats], axis=1)  # (n^2, L)
        cur = Qa[np.arange(n * n), policy]
        best = np.argmin(Qa, axis=1)
        improve = Qa[np.arange(n * n), best] < cur - 1e-12 * (1 + np.abs(cur))
        if not improve.any():
            break
        policy = np.where(improve, best, policy)
    return {
        "lambda": lam,
        "grid": grid,
        "policy": policy.reshape(n, n),
        "h": h.reshape(n, n),
        "iterations": iterations,
        "points": n,
        "extent": float(extent),
    }


def solve(cfg: ExperimentConfig, points: int = DP_POINTS, extent: float = DP_EXTENT) -> dict:
    """The optimal average-cost policy of the discretised one-mode problem (module docstring).

    Returns {"lambda": optimal steady-state energy [quanta], "grid": (n,) axis values, "policy":
    (n, n) level index per (q, p) grid point, "h": relative values, "iterations", "points", "extent"}.
    Solutions are cached per task and grid in the process."""
    _check(cfg)
    if not (isinstance(points, int) and 11 <= points <= 801 and points % 2 == 1):
        raise ConfigError(f"DP grid points = {points!r}: must be an odd integer in [11, 801]")
    if not (math.isfinite(extent) and extent > 0):
        raise ConfigError(f"DP extent = {extent!r}: must be finite and > 0")
    p = cfg.plant
    key = (p.omega[0], p.gamma[0], p.g2[0], p.nbar[0], p.dt, tuple(float(x) for x in _levels(cfg)))
    return _solve(key, points, float(extent))


def grid_error(cfg: ExperimentConfig, points: int = DP_POINTS, extent: float = DP_EXTENT) -> dict:
    """lambda on the grid and on the grid of half the spacing: {"lambda", "lambda_fine", "change"}."""
    a = solve(cfg, points, extent)
    b = solve(cfg, 2 * points - 1, extent)
    return {
        "lambda": a["lambda"],
        "lambda_fine": b["lambda"],
        "change": b["lambda"] - a["lambda"],
        "points": points,
        "points_fine": 2 * points - 1,
        "extent": extent,
    }


class DPController(Controller):
    """The DP policy table applied to the observed (q, qdot) (nearest grid point; one mode).

    Outside the grid (the cool-down from a thermal start, E up to ~1000 quanta) it stiffens the
    spring while q p > 0 (the energy balance's rule, which the table itself follows inside)."""

    information = "full state"

    def __init__(self, cfg: ExperimentConfig, points: int = DP_POINTS, extent: float = DP_EXTENT):
        sol = solve(cfg, points, extent)
        self.grid, self.table = sol["grid"], sol["policy"]
        self.lam = sol["lambda"]
        self.w = float(cfg.plant.omega[0])
        self.name = f"DP optimum (grid {sol['points']}^2, lambda = {self.lam:.4g})"

    def act(self, obs, env):
        x = np.asarray(obs, dtype=float) * env.scale
        q, p = x[:, 0], x[:, 1] / self.w
        g, n = self.grid, len(self.grid)
        h = g[1] - g[0]
        iq = np.clip(np.rint((q - g[0]) / h), 0, n - 1).astype(np.int64)
        ip = np.clip(np.rint((p - g[0]) / h), 0, n - 1).astype(np.int64)
        inside = (np.abs(q) < g[-1] - 2 * h) & (np.abs(p) < g[-1] - 2 * h)
        top = self.table.max()
        return np.where(inside, self.table[iq, ip], np.where(q * p > 0, top, 0)).astype(np.int64)
