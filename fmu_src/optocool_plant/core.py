r"""The physics core: one NumPy implementation of the plant's equations, batch-first.

State arrays are shaped ``(batch, modes)`` (``q``, ``p``) and ``(batch,)`` (cavity amplitude
``alpha``, drive). Noise is an argument: every step takes its standard normals from the caller,
shaped ``(batch, modes, 2)``, so the same normals give the same trajectory bit for bit wherever the
core runs (in-process, inside the FMU, in the tests).

Model (dimensionless; time in 1/omega_1, energy in quanta), for mode j::

    dq_j = w_j p_j dt
    dp_j = (-(w_j + D_j) q_j - gamma_j p_j + F_j) dt + sigma_j dW_j,   sigma_j^2 = (2 nbar_j + 1) gamma_j
    linear:    F_j = -g_j I,  D_j = 0          quadratic:  D_j = 2 g2_j I,  F_j = 0
    I = drive (free space / bad-cavity limit)  or  I = alpha^2 with alpha' = -kappa alpha + drive
    quadratic with cross terms (``cross_terms``): -D_j q_j -> -2 I u_j (u . q), u_j = g2_sign_j sqrt(g2_j)

Solvers (small classes that declare their order):

``ExactSolver`` (default)
    Over a step of length h with the drive held, x = (q, p) obeys dx = (A x + b) dt + sigma e_p dW with
    A = [[0, w], [-(w + D), -gamma]]. Its exact solution is x(h) = Phi x(0) + u F + L xi with
    Phi = exp(A h) = e^{-gamma h/2} [cos(W h) 1 + sin(W h)/W (A + gamma/2)],  W = sqrt(w(w+D) - gamma^2/4),
    u = int_0^h Phi(s) e_p ds (closed form via G = int_0^h e^{z s} ds, z = -gamma/2 + i W), and
    L the Cholesky factor of Sigma = sigma^2 int_0^h Phi(s) e_p e_p^T Phi(s)^T ds (closed form).
    With a finite cavity and linear coupling the intensity alpha(s)^2 is a sum of three exponentials
    and the forced response is integrated exactly as well. With cross terms the modes are coupled
    while the drive is on: the step is the exact propagator of the 2N-dimensional linear SDE,
    x(h) = Phi_I x(0) + L_I xi with Phi_I = exp(A_I h) and L_I L_I^T its noise covariance (Van Loan's
    block exponential, :func:`cross_propagator`), one pair per distinct drive level, cached: O(N^2)
    per trajectory-step.
``RK4Solver``
    The paper's scheme: classical RK4 on the drift (``rk4_substeps`` sub-steps per ``dt``; a longer
    communication step h takes ceil(h/dt) times as many, so no drift sub-step exceeds dt)
    followed by the additive Wiener increment p += sigma sqrt(h) xi_1. Drift order 4, strong order 1.

Cholesky ordering is (p, q): p takes xi_1 (as RK4 does) and q the correlated rest, so the exact and
RK4 paths agree pathwise at small steps.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from .params import PlantConfig


# ---------------------------------------------------------------------------- observables
def mode_sum(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Sum over the last (mode) axis of a (batch, modes) array, bit for bit ``np.add.reduce(x, axis=1)``.

    Below 8 modes NumPy adds the terms in sequence, ((x_1 + x_2) + x_3) + ..., and so does this, one
    column at a time (at B = 1000, four modes: 8 us against NumPy's 28 us, whose per-row loop is
    slow for short rows); from 8 terms on NumPy sums pairwise and is used as it is. ``out``: a
    (batch,) array to write into.
    """
    n = x.shape[-1]
    if x.ndim != 2 or n >= 8 or n == 0:
        return np.add.reduce(x, axis=-1, out=out)
    if out is None:
        out = x[:, 0].copy()
    else:
        np.copyto(out, x[:, 0])
    for j in range(1, n):
        out += x[:, j]
    return out


def energy(q: np.ndarray, p: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Per-mode energy E_j = (q_j^2 + p_j^2)/2 in quanta, shape like q (written into ``out`` if given)."""
    if out is None:
        return 0.5 * (q * q + p * p)
    pp = p * p
    np.multiply(q, q, out=out)
    out += pp
    out *= 0.5
    return out


def total_energy(e: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """E = sum_j E_j (batch,) from the per-mode energies (batch, modes)."""
    return mode_sum(e, out)


def observe(q: np.ndarray, p: np.ndarray, omega, out=None, detect=None) -> tuple[np.ndarray, np.ndarray]:
    """Collective observation: Q = sum_j c_j q_j and Qdot = sum_j c_j w_j p_j, each shaped (batch,).

    ``detect``: the detection weights c_j (None or all 1: Q = sum_j q_j, summed as :func:`mode_sum`,
    the paper's observation). ``out``: a pair of (batch,) arrays to write (Q, Qdot) into."""
    w = np.asarray(omega, dtype=float)
    if detect is not None and not np.all(np.asarray(detect) == 1.0):
        c = np.asarray(detect, dtype=float)
        if out is None:
            return q @ c, p @ (c * w)
        return np.matmul(q, c, out=out[0]), np.matmul(p, c * w, out=out[1])
    if out is None:
        return mode_sum(q), p @ w
    return mode_sum(q, out[0]), np.matmul(p, w, out=out[1])


def signal(Q: np.ndarray, xi_y, imprecision: float, dt: float, out: np.ndarray | None = None) -> np.ndarray:
    """The detector's sampled signal y_k = Q(t_k) + sqrt(S/dt) xi_k (S = ``imprecision``, dt the
    sampling interval = the control step), (batch,); S = 0: y = Q exactly."""
    if out is None:
        out = np.empty_like(Q)
    if imprecision > 0:
        np.multiply(xi_y, math.sqrt(imprecision / dt), out=out)
        out += Q
    else:
        np.copyto(out, Q)
    return out


#: standard normals per trajectory and step that carry the backaction force noise (exact solver)
BACKACTION_NORMALS = 4
#: the largest share of the backaction noise covariance (trace) the BACKACTION_NORMALS may leave
#: out before a step is refused as too long
BACKACTION_TOL = 1e-9


def backaction_factor(cfg: PlantConfig, h: float, D=None) -> tuple[np.ndarray, float]:
    """(U (2N, K), residual share): the backaction noise of one step h as U xi_F, xi_F ~ N(0, 1_K).

    The detector's force noise c_j sqrt(S_F) dW_F(s) (one Wiener process, all modes) adds to x =
    (q, p) after a step the Gaussian vector v = int_0^h Phi(h - s) e_p c sqrt(S_F) dW_F(s), whose
    covariance C = S_F int_0^h f(u) f(u)^T du with f_j(u) = c_j Phi_j(u) e_p couples the modes.
    C is computed by Gauss-Legendre quadrature (exact to rounding for the smooth integrand) and
    factored by an SVD; the K = BACKACTION_NORMALS leading directions carry it, the residual share
    (neglected trace / trace) is returned (< 1e-12 at dt = 0.05 for omega h <~ 1). Mode ordering
    (q_1..q_N, p_1..p_N)."""
    F = _backaction_responses(cfg, h, D)
    U, sv, _ = np.linalg.svd(F, full_matrices=False)
    K = min(BACKACTION_NORMALS, len(sv))
    tot = float(np.sum(sv * sv))
    resid = float(np.sum(sv[K:] ** 2) / tot) if tot > 0 else 0.0
    out = np.zeros((F.shape[0], BACKACTION_NORMALS))
    out[:, :K] = U[:, :K] * sv[:K]
    return out, resid


def backaction_covariance(cfg: PlantConfig, h: float) -> np.ndarray:
    """The full (2N, 2N) covariance of one step's backaction noise (:func:`backaction_factor`)."""
    F = _backaction_responses(cfg, h)
    return F @ F.T


def _backaction_responses(cfg: PlantConfig, h: float, D=None) -> np.ndarray:
    """F (2N, M) with C = F F^T: the responses sqrt(S_F wt_m) c_j Phi_j(u_m) e_p at the quadrature nodes."""
    w = np.asarray(cfg.omega, dtype=float)
    N = len(w)
    c = np.asarray(cfg.detect, dtype=float)
    M = 24 + int(2 * float(np.max(w)) * h)
    x, wt = np.polynomial.legendre.leggauss(M)
    u = 0.5 * h * (x + 1.0)
    co = exact_coefficients(w[None, :], np.asarray(cfg.gamma)[None, :], 0.0 if D is None else D, 0.0, u[:, None])
    F = np.empty((2 * N, M))
    sw = np.sqrt(0.5 * h * wt) * math.sqrt(cfg.backaction)
    F[:N] = (c[None, :] * co["phi12"] * sw[:, None]).T
    F[N:] = (c[None, :] * co["phi22"] * sw[:, None]).T
    return F


def expm(M: np.ndarray) -> np.ndarray:
    """exp(M) of a square matrix: scaling and squaring of the Taylor series (norm scaled to <= 1/4,
    20 terms: truncation below 1e-30 relative). NumPy only (the core runs inside the FMU)."""
    nrm = float(np.max(np.sum(np.abs(M), axis=0))) if M.size else 0.0
    s = max(0, math.ceil(math.log2(nrm / 0.25))) if nrm > 0.25 else 0
    X = M / 2.0**s
    E = np.eye(len(M))
    T = np.eye(len(M))
    for k in range(1, 21):
        T = T @ X / k
        E = E + T
    for _ in range(s):
        E = E @ E
    return E


def coupling_amplitudes(cfg: PlantConfig) -> np.ndarray:
    """u_j = g2_sign_j sqrt(g2_j): the quadratic coupling with cross terms is D = 2 I u u^T."""
    return np.asarray(cfg.g2_sign, dtype=float) * np.sqrt(np.asarray(cfg.g2, dtype=float))


def cross_propagator(cfg: PlantConfig, h: float, level: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, L), each (2N, 2N) in the ordering (q_1..q_N, p_1..p_N): one exact step h of the coupled
    linear SDE dx = A x dt + e_p sigma dW with A = [[0, W], [-(W + 2 I u u^T), -Gamma]] at the held
    intensity I = ``level`` (quadratic coupling with cross terms, free space).

    Phi = exp(A h); the noise covariance Sigma = int_0^h exp(A s) Q exp(A^T s) ds (Q = diag(0,
    sigma^2)) is Phi F12 with F = exp([[-A, Q], [0, A^T]] h) (Van Loan). L maps the step's normals
    xi (N, 2) flattened (xi_j1, xi_j2 per mode) to (q, p): the Cholesky factor of Sigma in the order
    (p_1, q_1, p_2, q_2, ...), so p_j takes xi_j1 first, as the per-mode solvers do (at I = 0 the
    blocks are the per-mode factors). A singular Sigma (a mode without noise) is factored by its
    eigen-decomposition instead."""
    w = np.asarray(cfg.omega, dtype=float)
    gm = np.asarray(cfg.gamma, dtype=float)
    N = len(w)
    u = coupling_amplitudes(cfg)
    A = np.zeros((2 * N, 2 * N))
    A[:N, N:] = np.diag(w)
    A[N:, :N] = -(np.diag(w) + 2.0 * level * np.outer(u, u))
    A[N:, N:] = -np.diag(gm)
    M = np.zeros((4 * N, 4 * N))
    M[: 2 * N, : 2 * N] = -A
    M[N : 2 * N, 3 * N :] = np.diag((2 * np.asarray(cfg.nbar, dtype=float) + 1) * gm)
    M[2 * N :, 2 * N :] = A.T
    F = expm(M * h)
    Phi = F[2 * N :, 2 * N :].T
    S = Phi @ F[: 2 * N, 2 * N :]
    perm = np.empty(2 * N, dtype=int)
    perm[0::2], perm[1::2] = np.arange(N, 2 * N), np.arange(N)
    Sp = 0.5 * (S + S.T)[np.ix_(perm, perm)]
    try:
        Lp = np.linalg.cholesky(Sp)
    except np.linalg.LinAlgError:
        ev, V = np.linalg.eigh(Sp)
        Lp = V * np.sqrt(np.maximum(ev, 0.0))
    L = np.empty_like(Lp)
    L[perm] = Lp
    return Phi, L


def stationary_energy(cfg: PlantConfig) -> np.ndarray:
    """Mean energy per mode of the undriven plant in steady state: nbar_j + 1/2 [quanta]."""
    return np.asarray(cfg.nbar) + 0.5


def thermal_state(normals: np.ndarray, mean_energy) -> tuple[np.ndarray, np.ndarray]:
    """Thermal (Boltzmann) initial state from standard normals shaped (batch, modes, 2).

    The paper (Methods A) draws E_j = -Ebar_j ln(1 - b) with b uniform and a uniform phase phi, then
    q = sqrt(2E) cos(2 pi phi), p = sqrt(2E) sin(2 pi phi). That is exactly the distribution of
    q, p independent Gaussians of variance Ebar_j (Box-Muller), which is what this computes:
    q = sqrt(Ebar) xi_1, p = sqrt(Ebar) xi_2, so E_j is exponential with mean Ebar_j.
    """
    s = np.sqrt(np.asarray(mean_energy, dtype=float))
    return s * normals[..., 0], s * normals[..., 1]


# ---------------------------------------------------------------------------- exact coefficients
def exact_coefficients(w, gamma, D, nbar, h: float, decay_rates=(0.0,)) -> dict[str, np.ndarray]:
    """Closed-form one-step coefficients of the linear SDE for held D (all arrays broadcast).

    Returns a dict with the transition matrix entries ``phi11 phi12 phi21 phi22``, the response
    ``uq[k], up[k]`` to a unit force e^{-k s} (one entry per decay rate k in ``decay_rates``; k = 0 is
    a held force) and the Cholesky factor ``lpp lqp lqq`` of the step's noise covariance.
    """
    w = np.asarray(w, dtype=float)
    gm = np.asarray(gamma, dtype=float)
    D = np.asarray(D, dtype=float)
    k2 = w * (w + D)
    Om = np.sqrt(k2 - 0.25 * gm * gm)
    e = np.exp(-0.5 * gm * h)
    c = np.cos(Om * h)
    s = np.sin(Om * h) / Om
    out = {
        "phi11": e * (c + 0.5 * gm * s),
        "phi12": e * w * s,
        "phi21": -e * (w + D) * s,
        "phi22": e * (c - 0.5 * gm * s),
    }
    z = -0.5 * gm + 1j * Om
    ezh = np.exp(z * h)
    uq, up = [], []
    for k in decay_rates:
        G = (ezh - np.exp(-k * h)) / (z + k)  # int_0^h e^{z u} e^{-k (h-u)} du
        gi = G.imag / Om
        uq.append(w * gi)
        up.append(G.real - 0.5 * gm * gi)
    out["uq"], out["up"] = uq, up
    # noise covariance: int_0^h e^{-gamma u} {S^2, SC, C^2} du with S = sin(W u)/W, C = cos(W u)
    gh = gm * h
    K0 = np.where(gm > 0, -np.expm1(-gh) / np.where(gm > 0, gm, 1.0), h)
    z2 = -gm + 2j * Om
    K = np.expm1(z2 * h) / z2
    Iss = (K0 - K.real) / (2 * Om * Om)
    Icc = 0.5 * (K0 + K.real)
    Isc = K.imag / (2 * Om)
    sig2 = (2 * np.asarray(nbar, dtype=float) + 1) * gm
    Sqq = sig2 * w * w * Iss
    Sqp = sig2 * w * (Isc - 0.5 * gm * Iss)
    Spp = sig2 * (Icc - gm * Isc + 0.25 * gm * gm * Iss)
    lpp = np.sqrt(Spp)
    safe = np.where(lpp > 0, lpp, 1.0)
    lqp = np.where(lpp > 0, Sqp / safe, 0.0)
    lqq = np.sqrt(np.maximum(Sqq - lqp * lqp, 0.0))
    out.update(lpp=lpp, lqp=lqp, lqq=lqq, Sqq=Sqq, Sqp=Sqp, Spp=Spp)
    return out


def held_fixed_point(c: dict[str, np.ndarray], force) -> tuple[np.ndarray, np.ndarray]:
    """Fixed point (q_j, p_j) of the one-step map of :func:`exact_coefficients` ``c`` under a held
    force F_j (``force``, broadcast per mode): x = Phi x + (uq, up) F, solved per mode's 2 x 2 block
    (the continuous equilibrium q_j = F_j / omega_j, p_j = 0 to O(gamma))."""
    F = np.asarray(force, dtype=float)
    a, b = 1.0 - c["phi11"], -c["phi12"]
    d, e = -c["phi21"], 1.0 - c["phi22"]
    rq, rp = c["uq"][0] * F, c["up"][0] * F
    det = a * e - b * d
    return (e * rq - b * rp) / det, (a * rp - d * rq) / det


# ---------------------------------------------------------------------------- solvers
class Solver:
    """Base: advance (q, p, alpha) by one communication step h with the drive held."""

    name = "base"

    def __init__(self, cfg: PlantConfig):
        self.cfg = cfg
        self.omega = np.asarray(cfg.omega, dtype=float)
        self.gamma = np.asarray(cfg.gamma, dtype=float)
        self.nbar = np.asarray(cfg.nbar, dtype=float)
        self.g = np.asarray(cfg.g, dtype=float)
        self.g2 = np.asarray(cfg.g2, dtype=float)
        self.sigma = np.sqrt((2 * self.nbar + 1) * self.gamma)
        self.linear = cfg.coupling == "linear"
        self.cross = cfg.cross_terms and not self.linear
        self.u = coupling_amplitudes(cfg)
        self.detect = np.asarray(cfg.detect, dtype=float)

    def step(self, q, p, alpha, drive, normals, h: float, backaction=None):
        """Return (q, p, alpha) after a step h. ``normals`` (batch, modes, 2) or None (no noise);
        ``backaction`` (batch, BACKACTION_NORMALS) standard normals of the detector's force noise
        (used when cfg.backaction > 0; None: none)."""
        raise NotImplementedError

    def backaction_problem(self, h: float) -> str | None:
        """Why a step h cannot carry the backaction noise (None: it can)."""
        return None


_QUAD_KEYS = ("phi11", "phi12", "phi21", "phi22", "lpp", "lqp", "lqq")


class ExactSolver(Solver):
    """Exact discretisation of the linear SDE over the step (any h, drive held)."""

    name = "exact"

    def __init__(self, cfg: PlantConfig):
        super().__init__(cfg)
        self._cache: dict = {}

    def _coeffs(self, h: float, D=None):
        if D is None:  # linear coupling: one set per step size
            key = ("lin", h)
            c = self._cache.get(key)
            if c is None:
                rates = (0.0, self.cfg.kappa, 2 * self.cfg.kappa) if self.cfg.cavity else (0.0,)
                c = exact_coefficients(self.omega, self.gamma, 0.0, self.nbar, h, rates)
                if len(self._cache) > 256:
                    self._cache.clear()
                self._cache[key] = c
            return c
        return exact_coefficients(self.omega, self.gamma, D, self.nbar, h)

    def _quad_row(self, h: float, level: float) -> np.ndarray:
        key = ("quad", h, level)
        row = self._cache.get(key)
        if row is None:
            c = self._coeffs(h, 2 * self.g2 * level)
            row = np.stack([c[k] for k in _QUAD_KEYS])
            if len(self._cache) > 4096:
                self._cache.clear()
            self._cache[key] = row
        return row

    def _backaction(self, h: float) -> tuple[np.ndarray, float]:
        key = ("ba", h)
        f = self._cache.get(key)
        if f is None:
            f = backaction_factor(self.cfg, h)
            self._cache[key] = f
        return f

    def backaction_problem(self, h: float) -> str | None:
        if self.cfg.backaction <= 0:
            return None
        resid = self._backaction(h)[1]
        if resid > BACKACTION_TOL:
            return (
                f"backaction: a step of {h!r} is too long for its {BACKACTION_NORMALS}-normal representation "
                f"(it leaves out {resid:.3g} of the noise, at most {BACKACTION_TOL:g}); use shorter "
                "communication steps (e.g. plant dt) or integrator = 'rk4'"
            )
        return None

    def _cross(self, h: float, level: float):
        key = ("cross", h, level)
        f = self._cache.get(key)
        if f is None:
            f = cross_propagator(self.cfg, h, level)
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = f
        return f

    def _step_cross(self, q, p, drive, normals, h: float):
        """Cross terms: per distinct drive level, x' = Phi x + L xi on that level's trajectories."""
        n = q.shape[-1]
        x = np.concatenate([q, p], axis=1)
        z = None if normals is None else normals.reshape(len(x), 2 * n)
        levels, inv = np.unique(drive, return_inverse=True)
        out = np.empty_like(x)
        for k, level in enumerate(levels):
            Phi, L = self._cross(h, float(level))
            rows = slice(None) if len(levels) == 1 else np.flatnonzero(inv == k)
            y = x[rows] @ Phi.T
            if z is not None:
                y += z[rows] @ L.T
            out[rows] = y
        return out[:, :n], out[:, n:]

    def step(self, q, p, alpha, drive, normals, h: float, backaction=None):
        cfg = self.cfg
        drive = np.asarray(drive, dtype=float)
        if self.cross:
            qn, pn = self._step_cross(q, p, drive, normals, h)
            return qn, pn, alpha
        if self.linear:
            c = self._coeffs(h)
            qn = c["phi11"] * q + c["phi12"] * p
            pn = c["phi21"] * q + c["phi22"] * p
            if cfg.cavity:
                k = cfg.kappa
                a_inf = drive / k
                delta = alpha - a_inf
                amp = (a_inf * a_inf, 2 * a_inf * delta, delta * delta)  # I(s) = sum amp_i e^{-k_i s}
                for i in range(3):
                    f = -self.g * amp[i][:, None]
                    qn += c["uq"][i] * f
                    pn += c["up"][i] * f
                alpha = a_inf + delta * np.exp(-k * h)
            else:
                f = -self.g * drive[:, None]
                qn += c["uq"][0] * f
                pn += c["up"][0] * f
        else:
            # quadratic coupling: coefficients depend on the drive; one cached row per level
            levels, inv = np.unique(drive, return_inverse=True)
            tab = np.stack([self._quad_row(h, float(v)) for v in levels])[inv]  # (B, 7, N)
            c = dict(zip(_QUAD_KEYS, np.moveaxis(tab, 1, 0)))
            qn = c["phi11"] * q + c["phi12"] * p
            pn = c["phi21"] * q + c["phi22"] * p
        if normals is not None:
            x1 = normals[..., 0]
            pn += c["lpp"] * x1
            qn += c["lqp"] * x1 + c["lqq"] * normals[..., 1]
        if backaction is not None and cfg.backaction > 0:
            U = self._backaction(h)[0]
            n = q.shape[-1]
            qn += backaction @ U[:n].T
            pn += backaction @ U[n:].T
        return qn, pn, alpha


class RK4Solver(Solver):
    """The paper's RK4 on the drift plus an additive Wiener increment on p (operator splitting):
    order 4 in h for the drift, strong order 1 for the noise."""

    name = "rk4"

    def _drift(self, q, p, a, drive):
        if self.cfg.cavity:
            inten = a * a
            da = -self.cfg.kappa * a + drive
        else:
            inten = drive
            da = np.zeros_like(a)
        if self.linear:
            dp = -self.omega * q - self.gamma * p - self.g * inten[:, None]
        elif self.cross:
            dp = -self.omega * q - (2 * inten * (q @ self.u))[:, None] * self.u - self.gamma * p
        else:
            dp = -(self.omega + 2 * self.g2 * inten[:, None]) * q - self.gamma * p
        return self.omega * p, dp, da

    def step(self, q, p, alpha, drive, normals, h: float, backaction=None):
        drive = np.asarray(drive, dtype=float)
        # rk4_substeps per dt: a step longer than dt is cut so that no drift sub-step exceeds
        # dt / rk4_substeps (the FMU's dt is documented as the largest RK4 drift step)
        n = self.cfg.rk4_substeps * max(1, math.ceil(h / self.cfg.dt * (1 - 1e-12)))
        hs = h / n
        a = alpha
        for _ in range(n):
            k1 = self._drift(q, p, a, drive)
            k2 = self._drift(q + 0.5 * hs * k1[0], p + 0.5 * hs * k1[1], a + 0.5 * hs * k1[2], drive)
            k3 = self._drift(q + 0.5 * hs * k2[0], p + 0.5 * hs * k2[1], a + 0.5 * hs * k2[2], drive)
            k4 = self._drift(q + hs * k3[0], p + hs * k3[1], a + hs * k3[2], drive)
            q = q + hs / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            p = p + hs / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            a = a + hs / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        if normals is not None:
            p = p + self.sigma * np.sqrt(h) * normals[..., 0]
        if backaction is not None and self.cfg.backaction > 0:  # the first normal: dW_F / sqrt(h)
            p = p + self.detect * (math.sqrt(self.cfg.backaction * h) * backaction[:, :1])
        return q, p, a


SOLVERS = {cls.name: cls for cls in (ExactSolver, RK4Solver)}


def make_solver(cfg: PlantConfig) -> Solver:
    return SOLVERS[cfg.integrator](cfg)


# ---------------------------------------------------------------------------- batched plant
class Plant:
    """A batch of B independent plants (state (B, N)), stepped by the configured solver.

    ``step(drive, normals)`` advances by ``cfg.dt`` (or ``h``); ``normals`` (B, N, 2) standard
    normals, or None for a noise-free step. Everything else that needs the dynamics calls this.
    """

    def __init__(self, cfg: PlantConfig, batch: int):
        self.cfg = cfg
        self.batch = int(batch)
        self.solver = make_solver(cfg)
        n = cfg.n_modes
        self.q = np.zeros((self.batch, n))
        self.p = np.zeros((self.batch, n))
        self.alpha = np.zeros(self.batch)
        self.time = 0.0

    def set_state(self, q, p, alpha=None):
        self.q = np.array(q, dtype=float).reshape(self.batch, self.cfg.n_modes)
        self.p = np.array(p, dtype=float).reshape(self.batch, self.cfg.n_modes)
        self.alpha = np.zeros(self.batch) if alpha is None else np.array(alpha, dtype=float)

    def step(self, drive, normals=None, h: float | None = None, backaction=None):
        """``backaction``: (B, BACKACTION_NORMALS) normals of the detector's force noise (or None)."""
        h = self.cfg.dt if h is None else h
        drive = np.broadcast_to(np.asarray(drive, dtype=float), (self.batch,))
        self.q, self.p, self.alpha = self.solver.step(self.q, self.p, self.alpha, drive, normals, h, backaction)
        self.time += h

    def observe(self):
        """(Q, Qdot) with the detection weights."""
        return observe(self.q, self.p, self.cfg.omega, detect=self.cfg.detect)

    def signal(self, xi_y=None) -> np.ndarray:
        """The detector signal y = Q + sqrt(S/dt) xi_y of the current state (xi_y (B,) or None: y = Q)."""
        Q = self.observe()[0]
        return Q if xi_y is None else signal(Q, xi_y, self.cfg.imprecision, self.cfg.dt)

    def energy(self):
        return energy(self.q, self.p)

    def energy_total(self):
        return total_energy(energy(self.q, self.p))


def core_source_hash(folder: str | Path | None = None) -> str:
    """SHA-256 (first 16 hex digits) of the physics sources; recorded in every built FMU.

    ``folder``: a copy of the ``optocool_plant`` sources to hash (default: this module's folder).
    """
    here = Path(__file__).parent if folder is None else Path(folder)
    h = hashlib.sha256()
    for name in ("params.py", "core.py", "variables.py", "state.py", "slave.py"):
        f = here / name
        if f.exists():
            h.update(name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]
