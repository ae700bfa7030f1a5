"""Physics through the FMU, against closed-form results written independently here:
thermalisation of a cold mode (mean energy and Boltzmann histogram), noise-free damped motion under
a held force or spring shift, the cavity's exponential response, exact vs RK4, and bit-for-bit
agreement of the FMU with the NumPy core for the same normals.

Every test runs against both FMI libraries (``binary`` = native, stock), so the native library's
outputs are checked against the same closed forms and bit for bit against the core as pythonfmu's.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import solve_ivp

from optocool_plant import core
from optocool_plant.params import PRESETS

from conftest import B_BATCH, B_PARAM, BINARIES, four_mode, one_mode
from test_core import expm_references


@pytest.fixture(scope="module", params=BINARIES)
def binary(request) -> str:
    return request.param


pytestmark = pytest.mark.usefixtures("binary")  # also for FMU fixtures taken by getfixturevalue


@pytest.fixture(scope="module")
def fmu_b64(build_fmu, binary):
    return build_fmu("four_mode_linear", B_BATCH, binary)


@pytest.fixture(scope="module")
def fmu_param(build_fmu, binary):
    return build_fmu("single_mode_parametric", B_PARAM, binary)


def damped(x0, v0, w2, gamma, t):
    """x'' + gamma x' + w2 x = 0: (x(t), x'(t)) for x(0) = x0, x'(0) = v0 (underdamped)."""
    a = 0.5 * gamma
    W = np.sqrt(w2 - a * a)
    e, c, s = np.exp(-a * t), np.cos(W * t), np.sin(W * t)
    x = e * (x0 * c + (v0 + a * x0) / W * s)
    v = e * (v0 * c - (a * v0 + w2 * x0) / W * s)
    return x, v


def held_linear(q0, p0, w, gamma, g, I, t):
    """dq = w p dt, dp = (-w q - gamma p - g I) dt: q = q_eq + x with q_eq = -g I / w and x damped
    (x'' + gamma x' + w^2 x = 0, x' = w p)."""
    q_eq = -g * I / w
    x, v = damped(q0 - q_eq, w * p0, w * w, gamma, t)
    return q_eq + x, v / w


def held_quadratic(q0, p0, w, gamma, D, t):
    """dp = (-(w + D) q - gamma p) dt: x'' + gamma x' + w (w + D) x = 0 with x = q, x' = w p."""
    x, v = damped(q0, w * p0, w * (w + D), gamma, t)
    return x, v / w


# ---------------------------------------------------------------------------- (a) thermalisation
@pytest.mark.parametrize("nbar", [100.0, 2.0])
def test_cold_mode_thermalises(fmu_param, open_fmu, nbar):
    """A cold mode (q = p = 0) thermalises: <E(t)> = (nbar + 1/2)(1 - e^{-gamma t}), and the
    stationary energy is exponential (Boltzmann) with mean nbar + 1/2.

    4000 trajectories (8 seeds of the internal source x B = 500), exact integrator with
    communication steps of 1e3 to 5e5 (exact for any step). Reference: the exact mean energy
    (Sqq + Spp)/2 from a Van Loan matrix exponential (scipy.linalg.expm), itself within
    (nbar + 1/2) gamma / omega of the closed form above. Tolerance 5 standard errors of the mean.
    nbar = 2 resolves the zero-point 1/2 (it is 25 SE there); nbar = 100 is the paper's case.
    """
    gamma = 4e-5
    cfg = one_mode(gamma=(gamma,), nbar=(nbar,))
    times = np.array([0.05, 0.25, 0.5, 1.0, 2.0, 4.0, 25.0]) / gamma
    plant = open_fmu(fmu_param, cfg, noise_source="internal")
    E = []
    for seed in range(8):
        plant.seed = 100 + seed
        plant.reset(0.0, 0.0)
        row, t = [], 0.0
        for tk in times:
            plant.step(0.0, h=tk - t)
            t = tk
            row.append(plant.energy()[:, 0])
        E.append(np.array(row))
    E = np.concatenate(E, axis=1)  # (times, 4000)
    n = E.shape[1]
    Ebar = nbar + 0.5
    for k, t in enumerate(times):
        _, _, S = expm_references(1.0, gamma, 0.0, nbar, t)
        ref = 0.5 * (S[0, 0] + S[1, 1])
        closed = Ebar * -math.expm1(-gamma * t)
        assert abs(ref - closed) <= Ebar * gamma, (t, ref, closed)
        mean, se = E[k].mean(), E[k].std(ddof=1) / math.sqrt(n)
        assert abs(mean - ref) < 5 * se, f"t = {t}: <E> = {mean} +- {se}, expected {ref}"
    # stationary (t = 25/gamma): Boltzmann, E / Ebar ~ Exp(1); KS at significance 1e-6
    Es = E[-1] / Ebar
    d_crit = math.sqrt(-math.log(1e-6 / 2) / 2) / math.sqrt(n)
    assert stats.kstest(Es, "expon").statistic < d_crit
    # and its spread: std(E) = <E> for an exponential (SE of the std of Exp(1) is ~ 1/sqrt(n))
    assert abs(Es.std(ddof=1) - 1.0) < 5 * math.sqrt(2.0 / n)


# ---------------------------------------------------------------------------- (b) noise-free
STEPS = [0.05] * 10 + [0.3, 1.0, 3.7, 10.0]


def _noise_free_run(plant, drives_per_segment, q0, p0, alpha0=None):
    """Reset, then for each (drive, steps) segment step through its step sizes; returns the list
    of (t, q, p, alpha) after every step (alpha read from the FMU)."""
    plant.reset(q0, p0, alpha0)
    out, t = [], 0.0
    for drive, steps in drives_per_segment:
        for h in steps:
            plant.step(drive, h=h)
            t += h
            q, p = plant.state()
            out.append((t, q, p, plant.fmu.get_real(plant.fmu.vrs("alpha"), np.empty(plant.batch))))
    return out


def test_noise_free_linear_matches_damped_solution(fmu_b64, open_fmu):
    """Linear coupling, held intensity I: each mode oscillates about q_eq = -g I / w with
    amplitude decaying as e^{-gamma t / 2}; two segments with different held drives."""
    cfg = four_mode(gamma=(0.05, 0.1, 0.02, 0.3))
    plant = open_fmu(fmu_b64, cfg, noise_source="off")
    rng = np.random.default_rng(7)
    q0, p0 = rng.normal(0, 5, (B_BATCH, 4)), rng.normal(0, 5, (B_BATCH, 4))
    I1, I2 = rng.uniform(0, 10, B_BATCH), rng.uniform(0, 10, B_BATCH)
    run = _noise_free_run(plant, [(I1, STEPS), (I2, STEPS)], q0, p0)
    w, gm, g = (np.array(getattr(cfg, k)) for k in ("omega", "gamma", "g"))
    t_switch = sum(STEPS)
    q1, p1 = held_linear(q0, p0, w, gm, g, I1[:, None], t_switch)
    scale = np.abs(q0).max() + np.abs(p0).max() + 10 * g.max() / w.min()
    for t, q, p, _ in run:
        if t <= t_switch + 1e-12:
            qr, pr = held_linear(q0, p0, w, gm, g, I1[:, None], t)
        else:
            qr, pr = held_linear(q1, p1, w, gm, g, I2[:, None], t - t_switch)
        np.testing.assert_allclose(q, qr, rtol=0, atol=1e-11 * scale, err_msg=f"t = {t}")
        np.testing.assert_allclose(p, pr, rtol=0, atol=1e-11 * scale, err_msg=f"t = {t}")
    # the check is sensitive to both effects: without the force, or without damping, the
    # first segment's end state would be far off
    for alt in (held_linear(q0, p0, w, gm, g, 0.0, t_switch), held_linear(q0, p0, w, 0 * gm, g, I1[:, None], t_switch)):
        assert np.abs(alt[0] - q1).max() > 0.1


def test_noise_free_quadratic_matches_shifted_frequency(fmu_param, open_fmu):
    """Quadratic coupling, held drive: the mode rings at sqrt(w (w + 2 g2 I) - gamma^2/4)
    (the paper's parametric preset: 2 g2 I_max = 0.1 w)."""
    cfg = replace(PRESETS["single_mode_parametric"], gamma=(0.01,))
    plant = open_fmu(fmu_param, cfg, noise_source="off")
    rng = np.random.default_rng(8)
    q0, p0 = rng.normal(0, 5, (B_PARAM, 1)), rng.normal(0, 5, (B_PARAM, 1))
    levels = np.array([0.0, 0.25, 0.5, 1.0]) * cfg.drive_max
    I = levels[rng.integers(0, 4, B_PARAM)]
    run = _noise_free_run(plant, [(I, STEPS)], q0, p0)
    D = 2 * cfg.g2[0] * I[:, None]
    scale = np.abs(q0).max() + np.abs(p0).max()
    for t, q, p, _ in run:
        qr, pr = held_quadratic(q0, p0, cfg.omega[0], cfg.gamma[0], D, t)
        np.testing.assert_allclose(q, qr, rtol=0, atol=1e-11 * scale, err_msg=f"t = {t}")
        np.testing.assert_allclose(p, pr, rtol=0, atol=1e-11 * scale, err_msg=f"t = {t}")
    # the shift matters: the unshifted solution is far off by the end
    q_unshifted, _ = held_quadratic(q0, p0, cfg.omega[0], cfg.gamma[0], 0.0, run[-1][0])
    assert np.abs(run[-1][1] - q_unshifted)[I > 0].max() > 0.1 * scale


def test_noise_free_cavity_matches_ode(fmu_b64, open_fmu):
    """Finite cavity, linear coupling: alpha(t) = E/kappa + (alpha0 - E/kappa) e^{-kappa t} in
    closed form, and (q, p) match a DOP853 integration (rtol 1e-12) of the full ODE
    q' = w p, p' = -w q - gamma p - g alpha^2, alpha' = -kappa alpha + E."""
    kappa = 0.7
    cfg = four_mode(gamma=(0.05, 0.1, 0.02, 0.3), cavity=True, kappa=kappa)
    plant = open_fmu(fmu_b64, cfg, noise_source="off")
    rng = np.random.default_rng(9)
    B = B_BATCH
    q0, p0 = rng.normal(0, 5, (B, 4)), rng.normal(0, 5, (B, 4))
    a0, drive = rng.uniform(0, 5, B), rng.uniform(0, 10, B)
    run = _noise_free_run(plant, [(drive, STEPS)], q0, p0, a0)
    w, gm, g = (np.array(getattr(cfg, k)) for k in ("omega", "gamma", "g"))

    def rhs(t, y):
        q, p, a = y[: 4 * B].reshape(B, 4), y[4 * B : 8 * B].reshape(B, 4), y[8 * B :]
        dq = w * p
        dp = -w * q - gm * p - g * (a * a)[:, None]
        return np.concatenate([dq.ravel(), dp.ravel(), -kappa * a + drive])

    ts = [t for t, *_ in run]
    sol = solve_ivp(
        rhs,
        (0, ts[-1]),
        np.concatenate([q0.ravel(), p0.ravel(), a0]),
        method="DOP853",
        t_eval=ts,
        rtol=1e-12,
        atol=1e-12,
    )
    assert sol.success
    scale = np.abs(sol.y[: 8 * B]).max()
    for k, (t, q, p, alpha) in enumerate(run):
        a_ref = drive / kappa + (a0 - drive / kappa) * math.exp(-kappa * t)
        np.testing.assert_allclose(alpha, a_ref, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(q.ravel(), sol.y[: 4 * B, k], rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(p.ravel(), sol.y[4 * B : 8 * B, k], rtol=0, atol=1e-8 * scale)
    # the intensity output is alpha^2 with a cavity
    inten = plant.fmu.get_real(plant.fmu.vrs("intensity"), np.empty(B))
    np.testing.assert_allclose(inten, run[-1][3] ** 2, rtol=1e-15)


# ---------------------------------------------------------------------------- (c) exact vs RK4
def test_exact_and_rk4_agree_without_noise(fmu_b64, open_fmu):
    """Noise off, random piecewise-constant drives, 400 steps of 0.05: RK4 with 10 sub-steps
    (drift error ~ t h^4 / 120, measured 2.5e-10) agrees with the exact integrator to 1e-9."""
    cfg = four_mode()
    ex = open_fmu(fmu_b64, cfg, noise_source="off", instance_name="exact")
    rk = open_fmu(fmu_b64, replace(cfg, integrator="rk4", rk4_substeps=10), noise_source="off", instance_name="rk4")
    rng = np.random.default_rng(10)
    q0, p0 = rng.normal(0, 10, (B_BATCH, 4)), rng.normal(0, 10, (B_BATCH, 4))
    ex.reset(q0, p0)
    rk.reset(q0, p0)
    for _ in range(400):
        d = rng.uniform(0, 10, B_BATCH)
        ex.step(d)
        rk.step(d)
    x, y = np.concatenate(ex.state()), np.concatenate(rk.state())
    assert np.abs(x - y).max() < 1e-9 * np.abs(x).max()
    # with a single sub-step (the paper's scheme) the drift error is visible but small
    rk1 = open_fmu(fmu_b64, replace(cfg, integrator="rk4"), noise_source="off", instance_name="rk1")
    rk1.reset(q0, p0)
    rng = np.random.default_rng(10)
    rng.normal(0, 10, (2, B_BATCH, 4))
    for _ in range(400):
        rk1.step(rng.uniform(0, 10, B_BATCH))
    err1 = np.abs(x - np.concatenate(rk1.state())).max() / np.abs(x).max()
    assert 1e-8 < err1 < 1e-4


def test_exact_and_rk4_agree_pathwise(fmu_param, open_fmu):
    """Same normals, h = 0.05, t = 100, the paper's mode (gamma = 4e-5, nbar = 100), thermal
    start: the paths differ only by the q-part of the exact noise (RK4 puts all noise on p), whose
    per-step variance is sigma^2 w^2 h^3 / 3, so <|x_exact - x_rk4|^2> = sigma^2 w^2 h^2 t / 3
    (RK4's own drift error is ~1e-4 of that). Check within 5 standard errors, and that the gap is
    small next to the noise's own displacement sigma^2 t."""
    cfg = one_mode()
    h, T = 0.05, 100.0
    steps = int(round(T / h))
    ex = open_fmu(fmu_param, cfg, instance_name="exact")
    rk = open_fmu(fmu_param, replace(cfg, integrator="rk4"), instance_name="rk4")
    rng = np.random.default_rng(12)
    q0, p0 = core.thermal_state(rng.standard_normal((B_PARAM, 1, 2)), core.stationary_energy(cfg))
    ex.reset(q0, p0)
    rk.reset(q0, p0)
    for _ in range(steps):
        xi = rng.standard_normal((B_PARAM, 1, 2))
        ex.step(0.0, xi)
        rk.step(0.0, xi)
    (qe, pe), (qr, pr) = ex.state(), rk.state()
    d2 = ((qe - qr) ** 2 + (pe - pr) ** 2).ravel()
    sig2 = (2 * cfg.nbar[0] + 1) * cfg.gamma[0]
    V = sig2 * cfg.omega[0] ** 2 * h * h * T / 3
    se = d2.std(ddof=1) / math.sqrt(d2.size)
    assert abs(d2.mean() - V) < 5 * se, (d2.mean(), V, se)
    assert d2.mean() < 1e-2 * sig2 * T


# ---------------------------------------------------------------------------- (d) FMU == core
CORE_CASES = {
    "linear-exact": ("fmu_b64", four_mode()),
    "linear-rk4": ("fmu_b64", four_mode(integrator="rk4", rk4_substeps=2)),
    "two-sided": ("fmu_b64", four_mode(two_sided=True)),
    "quadratic-exact": ("fmu_param", PRESETS["single_mode_parametric"]),
    "quadratic-rk4": ("fmu_param", replace(PRESETS["single_mode_parametric"], integrator="rk4")),
    "cavity-linear-exact": ("fmu_b64", four_mode(cavity=True, kappa=2.0)),
    "cavity-linear-rk4": ("fmu_b64", four_mode(cavity=True, kappa=2.0, integrator="rk4")),
    "cavity-quadratic-rk4": (
        "fmu_param",
        replace(PRESETS["single_mode_parametric"], cavity=True, kappa=10.0, drive_max=1e4, integrator="rk4"),
    ),
}


@pytest.mark.parametrize("case", list(CORE_CASES))
def test_fmu_equals_core_bit_for_bit(case, request, open_fmu):
    """Same start state, drives and normals: the FMU's q, p, alpha, Q, Qdot and energies equal
    the NumPy core's exactly (np.array_equal) after every step."""
    fixture, cfg = CORE_CASES[case]
    plant = open_fmu(request.getfixturevalue(fixture), cfg)
    B, N = plant.batch, plant.n_modes
    rng = np.random.default_rng(13)
    q0, p0 = core.thermal_state(rng.standard_normal((B, N, 2)), core.stationary_energy(cfg))
    a0 = rng.uniform(0, 1, B) if cfg.cavity else None
    ref = core.Plant(cfg, B)
    ref.set_state(q0, p0, a0)
    plant.reset(q0, p0, a0)
    if cfg.coupling == "quadratic" and not cfg.cavity:
        levels = np.linspace(0, cfg.drive_max, 6)  # a discrete action set, like the agent's
    else:
        levels = None
    for k in range(25):
        if levels is not None:
            d = levels[rng.integers(0, levels.size, B)]
        else:
            d = rng.uniform(cfg.drive_min, cfg.drive_max, B)
        xi = rng.standard_normal((B, N, 2))
        Q, Qd, Et = plant.step(d, xi, with_energy=True)
        ref.step(d, xi)
        q, p = plant.state()
        assert np.array_equal(q, ref.q) and np.array_equal(p, ref.p), f"step {k}"
        Qr, Qdr = ref.observe()
        assert np.array_equal(Q, Qr) and np.array_equal(Qd, Qdr), f"step {k}"
        assert np.array_equal(plant.energy(), ref.energy())
        assert np.array_equal(Et, ref.energy().sum(axis=1))
        alpha = plant.fmu.get_real(plant.fmu.vrs("alpha"), np.empty(B))
        assert np.array_equal(alpha, ref.alpha)
    assert np.abs(ref.q - q0).max() > 0


def test_internal_source_equals_core_with_pcg64(fmu_b64, open_fmu):
    """initial_state = 'thermal' and noise_source = 'internal': the FMU draws the thermal start
    and then each step's normals from PCG64(seed), in that order, exactly as the core would."""
    cfg = four_mode()
    seed = 2024
    inst = open_fmu(fmu_b64)
    inst.set_parameters(cfg, noise_source="internal", initial_state="thermal", seed=seed)
    inst.initialise(0.0)
    inst.exit_initialisation()
    rng = np.random.Generator(np.random.PCG64(seed))
    ref = core.Plant(cfg, B_BATCH)
    ref.set_state(*core.thermal_state(rng.standard_normal((B_BATCH, 4, 2)), core.stationary_energy(cfg)))
    vq, vp, vd = inst.vrs("q"), inst.vrs("p"), inst.vrs("drive")
    q = inst.get_real(vq, np.empty(vq.size)).reshape(B_BATCH, 4)
    assert np.array_equal(q, ref.q)
    d_rng = np.random.default_rng(14)
    for k in range(10):
        d = d_rng.uniform(0, 10, B_BATCH)
        inst.set_real(vd, d)
        inst.do_step(0.05 * k, 0.05)
        ref.step(d, rng.standard_normal((B_BATCH, 4, 2)))
        assert np.array_equal(inst.get_real(vq, np.empty(vq.size)).reshape(B_BATCH, 4), ref.q)
        assert np.array_equal(inst.get_real(vp, np.empty(vp.size)).reshape(B_BATCH, 4), ref.p)
