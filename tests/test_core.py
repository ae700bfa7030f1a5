"""The NumPy core against independent references: scipy.linalg.expm (transition matrix, held-input
response through an augmented matrix, Van Loan's noise covariance), the Lyapunov equation, the
exponential (Boltzmann) energy law, and PlantConfig's validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
from scipy import stats

from optocool_plant import core
from optocool_plant.params import PRESETS, PlantConfig

EPS = np.finfo(float).eps


def drift_matrix(w, gamma, D):
    """A of dx = (A x + b) dt + sigma e_p dW, x = (q, p)."""
    return np.array([[0.0, w], [-(w + D), -gamma]])


def expm_references(w, gamma, D, nbar, h, k=0.0):
    """(Phi, u, Sigma) from matrix exponentials alone.

    Phi = expm(A h). u = response at h to a force e^{-k s} on p, from the augmented system
    (x, f) with f' = -k f, f(0) = 1. Sigma = Van Loan: expm([[-A, B B^T], [0, A^T]] h) =
    [[., F12], [0, F22]], Phi = F22^T, Sigma = F22^T F12.
    """
    A = drift_matrix(w, gamma, D)
    Phi = sla.expm(A * h)
    M = np.zeros((3, 3))
    M[:2, :2] = A
    M[1, 2] = 1.0
    M[2, 2] = -k
    u = sla.expm(M * h)[:2, 2]
    C = np.zeros((4, 4))
    C[:2, :2] = -A
    C[1, 3] = (2 * nbar + 1) * gamma  # B B^T = sigma^2 e_p e_p^T
    C[2:, 2:] = A.T
    F = sla.expm(C * h)
    Sigma = F[2:, 2:].T @ F[:2, 2:]
    return Phi, u, Sigma


# (w, gamma, D, nbar, h): paper values at the control step, strong damping, a spring shift of
# either sign, and long steps (thousands to tens of thousands of periods)
CASES = [
    (1.0, 4e-5, 0.0, 100.0, 0.05),
    (0.8, 0.3, 0.1, 2.0, 0.5),
    (1.2, 0.05, -0.2, 10.0, 7.3),
    (1.0, 1.9, 0.0, 0.0, 3.0),  # close to critical damping (gamma < 2 w)
    (0.6, 2e-5, 0.0, 100.0, 1e3),
    (1.0, 0.1, 0.0, 1.0, 200.0),
    (1.0, 4e-5, 1e-3, 100.0, 5e4),  # gamma h = 2
]


def _tol(w, h):
    # the expm references lose ~eps per unit of phase w h (scaling and squaring); measured errors
    # are below 0.2 of this bound for every case
    return 1e-12 + 1e-14 * w * h


@pytest.mark.parametrize("w,gamma,D,nbar,h", CASES)
def test_exact_coefficients_match_expm(w, gamma, D, nbar, h):
    kappa = 3.0
    c = core.exact_coefficients(w, gamma, D, nbar, h, decay_rates=(0.0, kappa, 2 * kappa))
    Phi, u0, Sigma = expm_references(w, gamma, D, nbar, h)
    tol = _tol(w, h)
    got = np.array([[c["phi11"], c["phi12"]], [c["phi21"], c["phi22"]]], dtype=float)
    np.testing.assert_allclose(got, Phi, rtol=0, atol=tol * max(1.0, np.abs(Phi).max()))
    for i, k in enumerate((0.0, kappa, 2 * kappa)):
        u = u0 if k == 0 else expm_references(w, gamma, D, nbar, h, k)[1]
        got_u = np.array([c["uq"][i], c["up"][i]], dtype=float)
        np.testing.assert_allclose(
            got_u, u, rtol=0, atol=tol * max(1.0, np.abs(u).max()), err_msg=f"forced response, decay rate {k}"
        )
    got_S = np.array([[c["Sqq"], c["Sqp"]], [c["Sqp"], c["Spp"]]], dtype=float)
    scale = np.abs(Sigma).max()
    np.testing.assert_allclose(got_S, Sigma, rtol=0, atol=tol * scale if scale > 0 else 1e-300)
    # the Cholesky factor in (p, q) order: p <- lpp xi1, q <- lqp xi1 + lqq xi2
    L = np.array([[c["lqp"], c["lqq"]], [c["lpp"], 0.0]], dtype=float)
    np.testing.assert_allclose(L @ L.T, got_S, rtol=0, atol=1e-12 * max(scale, 1e-300))


@pytest.mark.parametrize("w,gamma,D,nbar", [(1.0, 4e-5, 0.0, 100.0), (0.7, 0.2, 0.3, 3.0)])
def test_noise_covariance_tends_to_lyapunov_solution(w, gamma, D, nbar):
    """For h >> 1/gamma the step covariance is the stationary one: A S + S A^T + B B^T = 0,
    i.e. Spp = sigma^2 / (2 gamma), Sqq = w Spp / (w + D), Sqp = 0 (D = 0: E = nbar + 1/2)."""
    h = 400.0 / gamma
    c = core.exact_coefficients(w, gamma, D, nbar, h)
    A = drift_matrix(w, gamma, D)
    BBt = np.diag([0.0, (2 * nbar + 1) * gamma])
    S = sla.solve_continuous_lyapunov(A, -BBt)
    got = np.array([[c["Sqq"], c["Sqp"]], [c["Sqp"], c["Spp"]]], dtype=float)
    np.testing.assert_allclose(got, S, rtol=1e-10, atol=1e-10 * np.abs(S).max())
    if D == 0:
        assert 0.5 * (c["Sqq"] + c["Spp"]) == pytest.approx(nbar + 0.5, rel=1e-10)
    # and the transition matrix has decayed to e^{-200}
    assert max(abs(float(c[k])) for k in ("phi11", "phi12", "phi21", "phi22")) < 1e-80


def test_zero_damping_has_no_noise_and_is_a_rotation():
    c = core.exact_coefficients(1.3, 0.0, 0.0, 100.0, 2.0)
    assert float(c["Spp"]) == 0 and float(c["Sqq"]) == 0 and float(c["lqq"]) == 0
    Phi = np.array([[c["phi11"], c["phi12"]], [c["phi21"], c["phi22"]]], dtype=float)
    np.testing.assert_allclose(Phi, sla.expm(drift_matrix(1.3, 0.0, 0.0) * 2.0), atol=1e-14)


def test_exact_solver_semigroup_and_noise_statistics():
    """Two exact half steps equal one full step in distribution: the one-step covariance from the
    solver's own draws matches Phi S(h/2) Phi^T + S(h/2) (sample covariance, 5 standard errors)."""
    cfg = PlantConfig(omega=(1.0, 0.6), gamma=(0.05, 0.2), nbar=(3.0, 1.0), g=(0.0, 0.0), g2=(0.0, 0.0))
    B, h = 40000, 1.7
    rng = np.random.default_rng(11)
    plant = core.Plant(cfg, B)
    plant.step(0.0, rng.standard_normal((B, 2, 2)), h=h)
    plant.step(0.0, rng.standard_normal((B, 2, 2)), h=h)
    for j in range(2):
        c = core.exact_coefficients(cfg.omega[j], cfg.gamma[j], 0.0, cfg.nbar[j], 2 * h)
        x = np.stack([plant.q[:, j], plant.p[:, j]])
        S = np.cov(x, bias=True)
        ref = np.array([[c["Sqq"], c["Sqp"]], [c["Sqp"], c["Spp"]]], dtype=float)
        # SE of a (co)variance estimate of Gaussians: sqrt((S_ab^2 + S_aa S_bb) / B)
        se = np.sqrt((ref**2 + np.outer(np.diag(ref), np.diag(ref))) / B)
        assert np.all(np.abs(S - ref) < 5 * se), (j, S, ref)


def test_thermal_state_is_boltzmann():
    """E_j = (q^2 + p^2)/2 is exponential with mean Ebar_j: means within 5 SE, KS test."""
    B = 20000
    Ebar = np.array([100.5, 2.5, 0.5])
    rng = np.random.default_rng(5)
    q, p = core.thermal_state(rng.standard_normal((B, 3, 2)), Ebar)
    E = core.energy(q, p)
    assert E.shape == (B, 3)
    mean = E.mean(axis=0)
    se = E.std(axis=0, ddof=1) / math.sqrt(B)
    assert np.all(np.abs(mean - Ebar) < 5 * se), (mean, Ebar, se)
    # exponential: std = mean (Boltzmann), and the whole distribution (KS, alpha = 1e-6)
    d_crit = math.sqrt(-math.log(1e-6 / 2) / 2) / math.sqrt(B)
    for j in range(3):
        d = stats.kstest(E[:, j] / Ebar[j], "expon").statistic
        assert d < d_crit, (j, d, d_crit)
    # uniform phase: q and p uncorrelated with equal variance Ebar
    np.testing.assert_allclose(q.var(axis=0), Ebar, rtol=5 * math.sqrt(2 / B))
    np.testing.assert_allclose(p.var(axis=0), Ebar, rtol=5 * math.sqrt(2 / B))
    assert np.all(np.abs((q * p).mean(axis=0)) < 5 * Ebar / math.sqrt(B))


def test_observe_and_energy():
    q = np.array([[1.0, 2.0], [3.0, -1.0]])
    p = np.array([[0.5, -1.0], [0.0, 2.0]])
    Q, Qd = core.observe(q, p, (1.0, 0.5))
    np.testing.assert_array_equal(Q, [3.0, 2.0])
    np.testing.assert_array_equal(Qd, [0.0, 1.0])
    np.testing.assert_array_equal(core.energy(q, p), 0.5 * (q**2 + p**2))


def test_rk4_substeps_follow_dt():
    """rk4_substeps counts sub-steps per dt, so a step of k dt equals k steps of dt (noise off)."""
    cfg = PlantConfig(integrator="rk4", rk4_substeps=2, dt=0.05)
    q0 = np.array([[1.0, -2.0, 0.5, 3.0]])
    a, b = core.Plant(cfg, 1), core.Plant(cfg, 1)
    a.set_state(q0, -q0)
    b.set_state(q0, -q0)
    a.step(4.0, h=1.0)
    for _ in range(20):
        b.step(4.0)
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(a.p, b.p, rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------- PlantConfig
def test_presets_are_valid():
    for name, cfg in PRESETS.items():
        assert cfg.problems() == [], name
        assert PlantConfig(**cfg.to_dict()) == cfg


BAD = [
    (dict(omega=(0.0, 0.8, 1.2, 0.6)), "omega[1]"),
    (dict(omega=(1.0, float("nan"), 1.2, 0.6)), "omega[2]"),
    (dict(gamma=(4e-5, -1e-5, 5e-5, 2e-5)), "gamma[2]"),
    (dict(gamma=(4e-5, 3e-5, 2.4, 2e-5)), "gamma[3]"),  # overdamped: >= 2 omega
    (dict(gamma=(4e-5, 3e-5)), "gamma: has 2 entries"),
    (dict(nbar=(100.0, 100.0, 100.0, -1.0)), "nbar[4]"),
    (dict(g=(0.3, float("inf"), 0.4, 0.3)), "g[2]"),
    (dict(coupling="cubic"), "coupling"),
    (dict(integrator="euler"), "integrator"),
    (dict(cavity=True, kappa=0.0), "kappa"),
    (dict(cavity=True, two_sided=True), "two_sided"),
    (dict(drive_max=0.0), "drive_max"),
    (dict(dt=-0.05), "dt"),
    (dict(dt=float("inf")), "dt"),
    (dict(rk4_substeps=0), "rk4_substeps"),
    (dict(coupling="quadratic", g2=(-0.1, 1e-8, 1e-8, 1e-8), drive_max=10.0), "g2[1]"),
    (dict(coupling="quadratic", cavity=True), "integrator = 'exact' with cavity"),
]


@pytest.mark.parametrize("changes,name", BAD, ids=[b[1] for b in BAD])
def test_plant_config_rejects_bad_values(changes, name):
    with pytest.raises(ValueError) as e:
        PlantConfig(**{**PRESETS["four_mode_linear"].to_dict(), **changes})
    assert name in str(e.value)


def test_plant_config_reports_every_problem():
    with pytest.raises(ValueError) as e:
        PlantConfig(omega=(1.0,), gamma=(-1.0,), nbar=(-2.0,), g=(0.0,), g2=(0.0,), dt=0.0)
    msg = str(e.value)
    for name in ("gamma[1]", "nbar[1]", "dt"):
        assert name in msg


@pytest.mark.parametrize("n_modes", [1, 2, 4, 7, 8, 11])
def test_mode_sums_are_numpys_reduction_bit_for_bit(n_modes):
    """core.mode_sum (column by column below 8 modes) equals np.add.reduce(x, axis=1) exactly, and
    observe/energy/total_energy give the same bits with and without ``out`` arrays."""
    rng = np.random.default_rng(n_modes)
    B = 1000
    q = rng.standard_normal((B, n_modes)) * 10.0 ** rng.uniform(-8, 8, (B, n_modes))
    p = rng.standard_normal((B, n_modes))
    w = rng.uniform(0.5, 2.0, n_modes)
    assert np.array_equal(core.mode_sum(q), np.add.reduce(q, axis=1))
    Q, Qd = core.observe(q, p, w)
    assert np.array_equal(Q, np.add.reduce(q, axis=1)) and np.array_equal(Qd, p @ w)
    out = (np.empty(B), np.empty(B))
    core.observe(q, p, w, out=out)
    assert np.array_equal(out[0], Q) and np.array_equal(out[1], Qd)
    e = np.empty((B, n_modes))
    core.energy(q, p, out=e)
    assert np.array_equal(e, 0.5 * (q * q + p * p))
    t = np.empty(B)
    core.total_energy(e, out=t)
    assert np.array_equal(t, np.add.reduce(e, axis=1))
