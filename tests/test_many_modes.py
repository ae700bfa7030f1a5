"""Many modes (issue 24): N as a build and config option, the membrane preset, and the defaults'
trajectories unchanged (stored values, at a tolerance that holds on any CPU)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from optocool_plant import core
from optocool_plant.build import BuildError, fmu_path
from optocool_plant.build import build_fmu as plant_build
from optocool_plant.params import MODES_MAX, PRESETS, MembraneSpec, membrane_modes, membrane_plant, preset_plant

from optocool.config import ConfigError
from optocool.loading import config_from_dict

GOLDEN_FILE = Path(__file__).parent / "data" / "golden_trajectories.json"
GOLDEN_EVERY, GOLDEN_STEPS = 50, 300
#: |got - stored| <= GOLDEN_RTOL * (the row's largest |value|): see the golden test's docstring
GOLDEN_RTOL = 1e-11


def _trajectory(cfg, steps=GOLDEN_STEPS, B=3, every=GOLDEN_EVERY) -> dict[str, np.ndarray]:
    """q, p, Q, Qdot (one flat row) after every ``every``-th step of a seeded core run (thermal start,
    random drive levels); keys: the step number as a string."""
    rng = np.random.Generator(np.random.PCG64(7))
    pl = core.Plant(cfg, B)
    q, p = core.thermal_state(rng.standard_normal((B, cfg.n_modes, 2)), core.stationary_energy(cfg))
    pl.set_state(q, p)
    rows = {}
    for t in range(1, steps + 1):
        d = rng.integers(0, 11, B) * cfg.drive_max / 10
        pl.step(d, rng.standard_normal((B, cfg.n_modes, 2)))
        if t % every == 0:
            Q, Qd = pl.observe()
            rows[str(t)] = np.concatenate([np.ravel(a) for a in (pl.q, pl.p, Q, Qd)])
    return rows


def _golden_mismatch(cfg, stored: dict) -> str | None:
    """The first stored row the core run misses by more than GOLDEN_RTOL of the row's scale (None: all hold)."""
    got = _trajectory(cfg)
    for t, want in stored.items():
        want = np.concatenate([np.ravel(want[k]) for k in ("q", "p", "Q", "Qdot")])
        scale = np.abs(want).max()
        err = np.abs(got[t] - want).max() / scale
        if not err <= GOLDEN_RTOL:
            return f"step {t}: max |got - stored| = {err:.3g} x the row's scale {scale:.4g} (> {GOLDEN_RTOL:g})"
    return None


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN_FILE.read_text())


@pytest.mark.parametrize("preset", ["four_mode_linear", "single_mode_parametric"])
def test_default_plants_keep_their_trajectories(preset, golden):
    """The default four-mode and one-mode core trajectories are those of the code before issue 24
    (commit e5a5862; tests/data/golden_trajectories.json: q, p, Q, Qdot every 50 of 300 steps).

    Stored values at a tolerance, not a hash: the last bits of exp/sin/cos/expm1 (libm) and of NumPy's
    SIMD kernels differ between CPUs (a SHA-256 of these trajectories held on one machine only, issue 31).
    How far such a difference grows here: perturbing every coefficient, the initial state and every
    noise normal by a random -1/0/+1 ulp (20 draws) moves the rows by at most 9e-14 (four modes) and
    2.4e-14 (one mode) of the row's largest |value| after 300 steps, growing linearly (a phase error),
    not exponentially (the plants are damped). GOLDEN_RTOL = 1e-11 leaves a factor 100 for honest
    CPUs, while a real change misses it many times over (test_golden_check_sees_a_real_change): omega_1
    moved by a relative 1e-9 is off by 7e-10 of the scale at step 50 already, nbar_1 by 1e-9 by 1.4e-10,
    gamma_1 by 1e-6 by 2e-9."""
    assert _golden_mismatch(PRESETS[preset], golden[preset]) is None


@pytest.mark.parametrize(
    "preset, key, factor",
    [
        ("four_mode_linear", "omega", 1 + 1e-9),
        ("four_mode_linear", "gamma", 1 + 1e-6),
        ("four_mode_linear", "nbar", 1 + 1e-9),
        ("single_mode_parametric", "omega", 1 + 1e-9),
    ],
)
def test_golden_check_sees_a_real_change(preset, key, factor, golden):
    """The golden comparison can fail: a parameter of the first mode moved by a relative 1e-9 (omega,
    nbar) or 1e-6 (gamma: its effect over 300 steps is of order the change x gamma t) misses the rows."""
    cfg = PRESETS[preset]
    values = list(getattr(cfg, key))
    values[0] *= factor
    moved = dataclasses.replace(cfg, **{key: tuple(values)})
    assert _golden_mismatch(moved, golden[preset]) is not None


# ---------------------------------------------------------------------------- the membrane
def test_membrane_spectrum_against_hand_values():
    """omega_mn = sqrt(m^2 + (n a)^2) / sqrt(1 + a^2): square (1,1) 1, (1,2) = (2,1) sqrt(5/2),
    (2,2) 2, (1,3) = (3,1) sqrt(5); a = 2: (1,1) 1, (2,1) sqrt(8/5), (3,1) sqrt(13/5), (1,2) sqrt(17/5)."""
    sq = membrane_modes(6)
    assert [(m, n) for m, n, _ in sq] == [(1, 1), (1, 2), (2, 1), (2, 2), (1, 3), (3, 1)]
    np.testing.assert_allclose([w for *_, w in sq], [1, math.sqrt(2.5), math.sqrt(2.5), 2, math.sqrt(5), math.sqrt(5)])
    assert sq[1][2] == sq[2][2]  # exactly degenerate
    r = membrane_modes(4, aspect=2.0)
    assert [(m, n) for m, n, _ in r] == [(1, 1), (2, 1), (3, 1), (1, 2)]
    np.testing.assert_allclose([w for *_, w in r], np.sqrt([1, 8 / 5, 13 / 5, 17 / 5]))
    # the N lowest: no mode below the last one is left out
    big = membrane_modes(64, aspect=1.3)
    w = [x for *_, x in big]
    assert w == sorted(w) and len({(m, n) for m, n, _ in big}) == 64
    assert all(
        math.sqrt(m * m + (n * 1.3) ** 2) / math.sqrt(1 + 1.69) > w[-1] - 1e-12
        for m in range(1, 30)
        for n in range(1, 30)
        if (m, n) not in {(a, b) for a, b, _ in big}
    )


def test_membrane_couplings_against_hand_values():
    """g_j = g0 phi_j z_j (linear), g2_j = g2_0 (phi_j z_j)^2 (quadratic), detect c_j = phi_j(detection
    spot) z_j, with phi_j = sin(m pi x) sin(n pi y) and the zero-point factor z_j = (omega_1/omega_j)^(1/2)
    (omega_mn = sqrt((m^2 + n^2)/2) on the square); zero_point = false: z_j = 1; gamma_j = omega_j / Q,
    nbar_j = nbar1 / omega_j."""
    s = MembraneSpec(drive_x=0.3, drive_y=0.2, detect_x=0.6, detect_y=0.7, quality=1000.0, nbar1=50.0, g0=2.0)
    p = membrane_plant(3, s)
    phi = [math.sin(math.pi * 0.3) * math.sin(math.pi * 0.2), math.sin(math.pi * 0.3) * math.sin(2 * math.pi * 0.2)]
    phi.append(math.sin(2 * math.pi * 0.3) * math.sin(math.pi * 0.2))
    z = np.array([1.0, (2 / 5) ** 0.25, (2 / 5) ** 0.25])  # (omega_1 / omega_j)^(1/2), omega_12 = sqrt(5/2)
    np.testing.assert_allclose(p.omega, [1.0, 2.5**0.5, 2.5**0.5], rtol=1e-14)
    np.testing.assert_allclose(p.g, 2.0 * np.array(phi) * z, rtol=1e-14)
    det = [
        math.sin(math.pi * 0.6) * math.sin(math.pi * 0.7),
        math.sin(math.pi * 0.6) * math.sin(2 * math.pi * 0.7),
        math.sin(2 * math.pi * 0.6) * math.sin(math.pi * 0.7),
    ]
    np.testing.assert_allclose(p.detect, np.array(det) * z, rtol=1e-14)
    np.testing.assert_allclose(p.gamma, np.array(p.omega) / 1000.0)
    np.testing.assert_allclose(p.nbar, 50.0 / np.array(p.omega))
    q = membrane_plant(3, MembraneSpec(drive_x=0.3, drive_y=0.2, coupling="quadratic", g2_0=1e-6))
    np.testing.assert_allclose(q.g2, 1e-6 * (np.array(phi) * z) ** 2, rtol=1e-14)
    assert q.g == (0.0, 0.0, 0.0) and q.coupling == "quadratic"
    # the mode shape alone (the weights before the zero-point factor)
    bare = membrane_plant(3, replace(s, zero_point=False))
    np.testing.assert_allclose(bare.g, 2.0 * np.array(phi), rtol=1e-14)
    np.testing.assert_allclose(bare.detect, det, rtol=1e-14)
    # a disorder splits the degenerate pair, reproducibly, and keeps omega_1 = 1
    d = membrane_plant(3, MembraneSpec(disorder=0.01))
    assert d.omega[0] == 1.0 and d.omega[1] != d.omega[2]
    assert d == membrane_plant(3, MembraneSpec(disorder=0.01))
    assert (
        membrane_plant(3, MembraneSpec(aspect=1.01)).omega[1] != membrane_plant(3, MembraneSpec(aspect=1.01)).omega[2]
    )


def test_membrane_zero_point_weights_at_four_modes_by_hand():
    """N = 4 at aspect a = 1.1, drive and detection at (0.37, 0.23): modes (1,1), (2,1), (1,2), (2,2)
    (omega_mn = sqrt(m^2 + (1.1 n)^2) / sqrt(1 + 1.21): 1, 1.5166, 1.6271, 2), g_j = 0.5 phi_j
    (omega_1 / omega_j)^(1/2), c_j = phi_j (omega_1 / omega_j)^(1/2): numbers worked out by hand."""
    p = membrane_plant(4, MembraneSpec(aspect=1.1))
    s37, s74 = math.sin(0.37 * math.pi), math.sin(0.74 * math.pi)
    s23, s46 = math.sin(0.23 * math.pi), math.sin(0.46 * math.pi)
    norm = math.sqrt(1 + 1.21)
    w = [1.0, math.sqrt(4 + 1.21) / norm, math.sqrt(1 + 4.84) / norm, math.sqrt(4 + 4.84) / norm]
    assert w[3] == pytest.approx(2.0, rel=1e-14)
    phi = [s37 * s23, s74 * s23, s37 * s46, s74 * s46]
    np.testing.assert_allclose(p.omega, w, rtol=1e-14)
    np.testing.assert_allclose(p.g, [0.5 * f / math.sqrt(om) for f, om in zip(phi, w)], rtol=1e-14)
    np.testing.assert_allclose(p.detect, [f / math.sqrt(om) for f, om in zip(phi, w)], rtol=1e-14)
    # (2, 2) at omega = 2: its weight is phi / sqrt(2)
    assert p.g[3] == pytest.approx(0.5 * s74 * s46 / math.sqrt(2), rel=1e-14)


# ---------------------------------------------------------------------------- N as an option
def test_bad_mode_counts_give_one_line_errors(tmp_path):
    for bad in (0, -3, MODES_MAX + 1):
        with pytest.raises(ValueError, match=rf"modes = {bad}: must be an integer in \[1, {MODES_MAX}\]"):
            preset_plant("membrane", bad)
        with pytest.raises(BuildError, match=rf"\[1, {MODES_MAX}\]"):
            plant_build("membrane", 1, out=tmp_path, quiet=True, modes=bad)
    with pytest.raises(ValueError, match=r"preset 'four_mode_linear' has 4 mode\(s\), so modes must be in \[1, 4\]"):
        preset_plant("four_mode_linear", 5)
    with pytest.raises(BuildError, match="batch x modes = 100000 x 64"):
        plant_build("membrane", 100000, out=tmp_path, quiet=True, modes=64)
    with pytest.raises(ConfigError, match=r"plant.modes = 0: must be an integer in \[1, 1024\]"):
        config_from_dict({"plant": {"preset": "membrane", "modes": 0}})
    with pytest.raises(ConfigError, match="use preset = 'membrane' with modes = 5"):
        config_from_dict(
            {"plant": {"omega": [1, 2, 3, 4, 5], "gamma": [1e-4] * 5, "nbar": [1] * 5, "g": [1] * 5, "g2": [0] * 5}}
        )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "optocool.cli",
            "build-fmu",
            "--preset",
            "membrane",
            "--modes",
            "0",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "[1, 1024]" in r.stderr
    assert not list(tmp_path.glob("*.fmu"))


def test_config_modes_and_membrane_table():
    cfg = config_from_dict({"plant": {"preset": "membrane", "modes": 12, "membrane": {"aspect": 1.05, "quality": 5e4}}})
    assert cfg.plant == membrane_plant(12, MembraneSpec(aspect=1.05, quality=5e4))
    assert cfg.fmu_path(8).name == "MembraneCavity_membrane_n12_b8.fmu"
    assert config_from_dict({}).fmu_path(8) == fmu_path("four_mode_linear", 8)  # the default name is kept
    assert fmu_path("four_mode_linear", 8).name == "MembraneCavity_four_mode_linear_b8.fmu"
    with pytest.raises(ConfigError, match=r"plant.membrane.*unknown key 'aspekt'"):
        config_from_dict({"plant": {"preset": "membrane", "membrane": {"aspekt": 1.0}}})
    with pytest.raises(ConfigError, match=r"membrane.aspect = -1.0: must be finite and > 0"):
        config_from_dict({"plant": {"preset": "membrane", "membrane": {"aspect": -1.0}}})


@pytest.mark.parametrize("modes, coupling", [(1, "linear"), (16, "linear"), (4, "quadratic")])
def test_n_mode_fmu_equals_core_bit_for_bit(build_fmu, open_fmu, modes, coupling):
    """A membrane FMU built with --modes N steps exactly like the core (q, p, Q, Qdot); quadratic:
    with the cross terms (coupled modes)."""
    cfg = membrane_plant(modes, MembraneSpec(coupling=coupling))
    assert cfg.cross_terms == (coupling == "quadratic")
    plant = open_fmu(build_fmu("membrane", 3, modes=modes), cfg)
    assert plant.n_modes == modes
    B = plant.batch
    rng = np.random.default_rng(5)
    q0, p0 = core.thermal_state(rng.standard_normal((B, modes, 2)), core.stationary_energy(cfg))
    ref = core.Plant(cfg, B)
    ref.set_state(q0, p0)
    plant.reset(q0, p0)
    for k in range(20):
        if coupling == "linear":
            d = rng.uniform(0, cfg.drive_max, B)
        else:  # the 11 levels: the cross terms' per-level propagators
            d = rng.integers(0, 11, B) * (cfg.drive_max / 10)
        xi = rng.standard_normal((B, modes, 2))
        Q, Qd = plant.step(d, xi)
        ref.step(d, xi)
        q, p = plant.state()
        assert np.array_equal(q, ref.q) and np.array_equal(p, ref.p), k
        Qr, Qdr = ref.observe()
        assert np.array_equal(Q, Qr) and np.array_equal(Qd, Qdr), k


# ---------------------------------------------------------------------------- quadratic cross terms
def _membrane_shapes(modes, spec):
    """phi_j z_j at the drive spot, from the mode labels (not from the plant's g2 or g2_sign): the mode
    shape times the zero-point amplitude z_j = (omega_1 / omega_j)^(1/2), since the membrane couples
    to the local displacement sum_j phi_j x_zpf,j q_j."""
    from optocool_plant.params import mode_shape

    return np.array(
        [mode_shape(m, n, spec.drive_x, spec.drive_y) * w**-0.5 for m, n, w in membrane_modes(modes, spec.aspect)]
    )


def _independent_drift_matrix(cfg, phi, g2_0, level):
    """INDEPENDENT CHECK, not product code: A of dx = A x dt for x = (q, p), written from the
    membrane-in-the-middle Hamiltonian H = sum_j w_j (q_j^2 + p_j^2)/2 + I g2_0 (sum_j phi_j q_j)^2
    (docs/theory.md section 7): dq_j = w_j p_j, dp_j = -w_j q_j - 2 I g2_0 phi_j (phi . q) - gamma_j p_j."""
    w, gm = np.array(cfg.omega), np.array(cfg.gamma)
    N = len(w)
    A = np.zeros((2 * N, 2 * N))
    for j in range(N):
        A[j, N + j] = w[j]
        A[N + j, j] = -w[j]
        A[N + j, N + j] = -gm[j]
        for k in range(N):
            A[N + j, k] -= 2 * level * g2_0 * phi[j] * phi[k]
    return A


def test_cross_terms_against_an_independent_fine_step_integrator():
    """Square membrane, quadratic coupling with cross terms, noise-free, random levels per trajectory:
    the core's exact step equals a fine-step RK4 of the Hamiltonian's equations (written in the test,
    400 sub-steps per step) to 1e-9, while the per-mode form is far off; and a single mode is the
    per-mode form to rounding."""
    from dataclasses import replace

    spec = MembraneSpec(coupling="quadratic")
    cfg = membrane_plant(4, spec)
    phi = _membrane_shapes(4, spec)
    B, N, steps, sub = 3, 4, 40, 400
    rng = np.random.default_rng(21)
    x0 = rng.standard_normal((B, 2 * N)) * 10
    levels = rng.integers(0, 11, (steps, B)) * (cfg.drive_max / 10)
    x = x0.copy()
    for k in range(steps):
        for b in range(B):
            A = _independent_drift_matrix(cfg, phi, spec.g2_0, levels[k, b])
            hs = cfg.dt / sub
            y = x[b]
            for _ in range(sub):
                k1 = A @ y
                k2 = A @ (y + 0.5 * hs * k1)
                k3 = A @ (y + 0.5 * hs * k2)
                k4 = A @ (y + hs * k3)
                y = y + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            x[b] = y
    runs = {}
    for name, c in (("cross", cfg), ("per-mode", replace(cfg, cross_terms=False))):
        pl = core.Plant(c, B)
        pl.set_state(x0[:, :N], x0[:, N:])
        for k in range(steps):
            pl.step(levels[k])
        runs[name] = np.concatenate([pl.q, pl.p], 1)
    scale = np.abs(x).max()
    assert np.abs(runs["cross"] - x).max() < 1e-9 * scale
    assert np.abs(runs["per-mode"] - x).max() > 1e-2 * scale  # the cross terms matter: the test can tell
    one = PRESETS["single_mode_parametric"]
    a, b = core.Plant(one, B), core.Plant(replace(one, cross_terms=True), B)
    for pl in (a, b):
        pl.set_state(x0[:, :1], x0[:, N : N + 1])
        for k in range(steps):
            pl.step(levels[k] / cfg.drive_max * one.drive_max, rng.standard_normal((B, 1, 2)) * 0 + 0.5)
    np.testing.assert_allclose(b.q, a.q, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.p, a.p, rtol=1e-12, atol=1e-12)


def test_cross_terms_step_noise_against_independent_quadrature():
    """The coupled step's transition Phi = exp(A h) (scipy) and noise covariance L L^T against
    int_0^h exp(A s) Q exp(A s)^T ds by 40-point Gauss-Legendre quadrature (scipy's expm): the
    independent route agrees to 1e-12 relative, and the noise does couple the modes."""
    from scipy.linalg import expm

    spec = MembraneSpec(coupling="quadratic", aspect=1.1)
    cfg = membrane_plant(5, spec)
    phi = _membrane_shapes(5, spec)
    N, h, level = 5, 0.7, cfg.drive_max
    Phi, L = core.cross_propagator(cfg, h, level)
    A = _independent_drift_matrix(cfg, phi, spec.g2_0, level)
    np.testing.assert_allclose(Phi, expm(A * h), rtol=0, atol=1e-13)
    Qn = np.zeros((2 * N, 2 * N))
    Qn[N:, N:] = np.diag((2 * np.array(cfg.nbar) + 1) * np.array(cfg.gamma))
    xs, ws = np.polynomial.legendre.leggauss(40)
    S = sum(0.5 * h * wk * expm(A * s) @ Qn @ expm(A * s).T for s, wk in zip(0.5 * h * (xs + 1), ws))
    C = L @ L.T
    np.testing.assert_allclose(C, S, rtol=0, atol=1e-12 * np.abs(S).max())
    assert abs(C[N, N + 1]) > 1e-6 * np.sqrt(C[N, N] * C[N + 1, N + 1])  # p_1, p_2 correlated


def test_dark_pair_combination_stays_thermal_with_cross_terms(build_fmu):
    """Square membrane, quadratic coupling with cross terms: the combination of the degenerate pair
    (1,2), (2,1) orthogonal to the coupling amplitudes never enters (sum_j phi_j q_j)^2, so under
    bang-bang it keeps nbar + 1/2 within SE, while the pair's bright combination cools (the test
    can tell)."""
    from optocool.controllers.baselines import BangBang

    B = 200
    cfg = config_from_dict({"plant": {"preset": "membrane", "modes": 3, "membrane": {"coupling": "quadratic"}}})
    p = cfg.plant
    u = _membrane_shapes(3, MembraneSpec())
    dark = np.array([0.0, u[2], -u[1]]) / math.hypot(u[1], u[2])
    bright = np.array([0.0, u[1], u[2]]) / math.hypot(u[1], u[2])
    np.testing.assert_allclose(dark @ (np.array(p.g2_sign) * np.sqrt(p.g2)), 0.0, atol=1e-18)
    _, _, r = _rollout_energy(cfg, BangBang(cfg), build_fmu("membrane", B, modes=3), B, warm=3000, spaced=1, snaps=1)
    q, pp = r.final[:, :, 0], r.final[:, :, 1]
    thermal = p.nbar[1] + 0.5
    e = 0.5 * ((q @ dark) ** 2 + (pp @ dark) ** 2)
    assert abs(e.mean() - thermal) < 3.5 * e.std() / math.sqrt(B), (e.mean(), thermal)
    e = 0.5 * ((q @ bright) ** 2 + (pp @ bright) ** 2)
    assert e.mean() < thermal - 5 * e.std() / math.sqrt(B), (e.mean(), thermal)


# ---------------------------------------------------------------------------- the detector
def _detector_plant(modes=16, **kw):
    from dataclasses import replace

    return replace(preset_plant("membrane", modes), imprecision=0.02, backaction=3e-3, **kw)


def test_detector_fmu_equals_core_bit_for_bit(build_fmu, open_fmu):
    """Detection weights, imprecision and backaction as FMU inputs: q, p, Q, Qdot and y equal the
    core's with the same normals."""
    from conftest import get, put

    cfg = _detector_plant()
    inst = open_fmu(build_fmu("membrane", 3, modes=16))
    B, N, K = 3, 16, core.BACKACTION_NORMALS
    rng = np.random.default_rng(8)
    q0, p0 = core.thermal_state(rng.standard_normal((B, N, 2)), core.stationary_energy(cfg))
    inst.set_parameters(cfg, noise_source="input")
    inst.initialise(0.0)
    put(inst, "q", q0.ravel())
    put(inst, "p", p0.ravel())
    xy = rng.standard_normal(B)
    put(inst, "xi_y", xy)
    inst.exit_initialisation()
    ref = core.Plant(cfg, B)
    ref.set_state(q0, p0)
    assert np.array_equal(get(inst, "y"), ref.signal(xy))
    for k in range(15):
        d = rng.uniform(0, cfg.drive_max, B)
        xi, xf, xy = rng.standard_normal((B, N, 2)), rng.standard_normal((B, K)), rng.standard_normal(B)
        for name, v in (("drive", d), ("xi", xi), ("xi_F", xf), ("xi_y", xy)):
            put(inst, name, v.ravel())
        inst.do_step(0.05 * k, 0.05)
        ref.step(d, xi, backaction=xf)
        assert np.array_equal(get(inst, "q"), ref.q.ravel()) and np.array_equal(get(inst, "p"), ref.p.ravel())
        Q, Qd = ref.observe()
        assert np.array_equal(get(inst, "Q"), Q) and np.array_equal(get(inst, "Qdot"), Qd)
        assert np.array_equal(get(inst, "y"), ref.signal(xy))
    # the weights enter: Q = sum_j c_j q_j, Qdot = sum_j c_j w_j p_j (not the plain sums)
    c, w = np.array(cfg.detect), np.array(cfg.omega)
    np.testing.assert_allclose(Q, ref.q @ c, rtol=1e-13)
    np.testing.assert_allclose(Qd, ref.p @ (c * w), rtol=1e-13)
    assert not np.allclose(Q, ref.q.sum(1))


def test_internal_source_draws_detector_noise_in_the_documented_order(build_fmu, open_fmu):
    """noise_source = 'internal': thermal start, y(0)'s xi_y, then per step the thermal normals,
    xi_F, xi_y from PCG64(seed)."""
    from conftest import get

    cfg = _detector_plant(4)
    inst = open_fmu(build_fmu("membrane", 2, modes=4))
    B, N, K = 2, 4, core.BACKACTION_NORMALS
    inst.set_parameters(cfg, noise_source="internal", initial_state="thermal", seed=77)
    inst.initialise(0.0)
    inst.exit_initialisation()
    rng = np.random.Generator(np.random.PCG64(77))
    ref = core.Plant(cfg, B)
    ref.set_state(*core.thermal_state(rng.standard_normal((B, N, 2)), core.stationary_energy(cfg)))
    assert np.array_equal(get(inst, "y"), ref.signal(rng.standard_normal(B)))
    for k in range(5):
        inst.do_step(0.05 * k, 0.05)
        xi = rng.standard_normal((B, N, 2))
        ref.step(0.0, xi, backaction=rng.standard_normal((B, K)))
        assert np.array_equal(get(inst, "q"), ref.q.ravel())
        assert np.array_equal(get(inst, "y"), ref.signal(rng.standard_normal(B)))


def test_backaction_correlates_the_modes_as_the_closed_form():
    """Undamped, cold modes driven only by the backaction c_j sqrt(S_F) dW_F: after a time t,
    <p_i p_j> = c_i c_j S_F int_0^t cos(w_i u) cos(w_j u) du (one common force), within SE."""
    from dataclasses import replace

    cfg = replace(preset_plant("membrane", 3), gamma=(0.0,) * 3, nbar=(0.0,) * 3, backaction=0.5, g=(0.0,) * 3)
    B, steps = 4000, 40
    rng = np.random.default_rng(3)
    pl = core.Plant(cfg, B)
    for _ in range(steps):
        pl.step(0.0, None, backaction=rng.standard_normal((B, core.BACKACTION_NORMALS)))
    t = steps * cfg.dt
    w, c = np.array(cfg.omega), np.array(cfg.detect)
    for i, j in ((0, 0), (0, 1), (1, 2), (2, 2)):
        wi, wj = w[i], w[j]

        def sinc_int(a):  # int_0^t cos(a u) du
            return t if a == 0 else math.sin(a * t) / a

        want = c[i] * c[j] * cfg.backaction * 0.5 * (sinc_int(wi - wj) + sinc_int(wi + wj))
        x = pl.p[:, i] * pl.p[:, j]
        assert abs(x.mean() - want) < 4 * x.std() / math.sqrt(B), (i, j, x.mean(), want)
    # per step the K = 4 normals carry all but a negligible share of the noise
    assert core.backaction_factor(replace(preset_plant("membrane", 64), backaction=1.0), 0.05)[1] < 1e-12


def test_bad_detector_values_give_one_line_errors(build_fmu, open_fmu):
    cases = {
        "imprecision": (-1.0, r"imprecision = -1.0: must be finite and >= 0"),
        "backaction": (-2.0, r"backaction = -2.0: must be finite and >= 0"),
        "detect": ([1.0, 2.0], r"detect: has 2 entries, expected 4"),
    }
    for key, (v, msg) in cases.items():
        with pytest.raises(ConfigError, match=msg) as e:
            config_from_dict({"plant": {key: v}})
        assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="backaction > 0 with coupling = 'quadratic' and integrator = 'exact'"):
        config_from_dict({"plant": {"preset": "single_mode_parametric", "backaction": 1e-3}})
    with pytest.raises(ConfigError, match="measurement_strength = -1: must be finite and > 0"):
        config_from_dict({"plant": {"measurement_strength": -1}})
    with pytest.raises(ConfigError, match="policy.observation = 'y'"):
        config_from_dict({"policy": {"observation": "y"}})
    cfg = config_from_dict({"plant": {"measurement_strength": 0.5}})
    assert cfg.plant.imprecision == 0.25 and cfg.plant.backaction == 1.0  # S S_F = 1/4
    # a step too long for the backaction's normals is refused (fmi2Discard), the state kept
    from conftest import get
    from optocool.fmi import FMUError

    inst = open_fmu(build_fmu("membrane", 3, modes=16))
    inst.set_parameters(_detector_plant(), noise_source="internal")
    inst.initialise(0.0)
    inst.exit_initialisation()
    q = get(inst, "q")
    with pytest.raises(FMUError, match="backaction: a step of 5.0 is too long"):
        inst.do_step(0.0, 5.0)
    assert np.array_equal(get(inst, "q"), q)


def test_signal_observation_sees_only_the_noisy_signal(build_fmu):
    from optocool.env import CoolingEnv

    cfg = config_from_dict(
        {"plant": {"preset": "membrane", "modes": 4, "imprecision": 0.5}, "policy": {"observation": "signal"}}
    )
    with CoolingEnv(cfg, 2, seed=1, fmu_path=build_fmu("membrane", 2, modes=4)) as env:
        obs, _ = env.reset()
        assert obs.shape == (2, 1) and env.obs_dim == 1
        for _ in range(3):
            obs, _ = env.step(np.zeros(2, np.int64))
        q, p = env.state()
        Q = q @ np.array(cfg.plant.detect)
        noise = obs[:, 0].astype(float) * env.scale - Q
        assert np.all(np.abs(noise) > 1e-3)  # the imprecision noise is there: sqrt(S/dt) ~ 3


def test_detector_noise_with_fmu_workers_is_bit_identical_to_one_process(build_fmu):
    """train.workers = 2 with imprecision and backaction: each worker steps its half of the batch
    with the detector normals the caller drew for the whole batch, so observations (the signal y),
    energies and states equal those of one process bit for bit."""
    from optocool.env import CoolingEnv

    cfg = config_from_dict(
        {
            "plant": {"preset": "membrane", "modes": 4, "imprecision": 0.5, "backaction": 2e-3},
            "policy": {"observation": "signal"},
        }
    )
    acts = np.random.default_rng(2).integers(0, 11, size=(30, 4))
    runs = []
    for workers in (1, 2):
        fmu = build_fmu("membrane", 4 // workers, modes=4)
        with CoolingEnv(cfg, 4, seed=5, fmu_path=fmu, workers=workers) as env:
            obs, e = env.reset()
            out = [obs.copy(), e.copy()]
            for a in acts:
                obs, e = env.step(a)
                out += [obs.copy(), e]
            out += list(env.state())
        runs.append(out)
    assert all(np.array_equal(x, y) for x, y in zip(*runs))
    assert not np.array_equal(runs[0][0], runs[0][2])  # the signal moves (and carries the noise)


def test_bang_bang_and_cold_damping_on_the_signal_use_its_backward_difference():
    """From the detector signal alone, both laws take Qdot = (y_k - y_{k-1}) / dt (0 at the first
    step, and again after a reset); bang-bang refused the signal observation before."""
    from types import SimpleNamespace

    from optocool.controllers.baselines import BangBang, ColdDamping

    cfg = config_from_dict(
        {"plant": {"preset": "membrane", "modes": 4, "imprecision": 0.5}, "policy": {"observation": "signal"}}
    )
    env = SimpleNamespace(signal=True, scale=2.0)
    ys = [np.array([[0.5], [0.5]]), np.array([[0.6], [0.4]]), np.array([[0.6], [0.3]])]
    top = cfg.action.n_actions - 1
    for threshold, want in ((0.0, [[0, 0], [top, 0], [0, 0]]), (1.0, [[0, 0], [top, 0], [0, 0]])):
        bb = BangBang(cfg, threshold)
        for _ in range(2):  # the second pass after a reset: the same (no velocity at the first step)
            bb.reset(env, ys[0])
            assert [bb.act(y, env).tolist() for y in ys] == want
    cd = ColdDamping(cfg, gain=0.1)
    cd.reset(env, ys[0])
    drives = [cd.drive(y, env) for y in ys]
    qd = 2.0 * (0.6 - 0.5) / cfg.plant.dt
    assert np.allclose(drives[0], 0) and np.allclose(drives[1], [min(0.1 * qd, cfg.plant.drive_max), 0])
    # the switching law's cold-damping part forgets the last episode's signal at a reset too
    from optocool.controllers.baselines import SwitchingFeedback

    sw = SwitchingFeedback(cfg)
    sw.cool.drive(ys[1], env)
    sw.reset(SimpleNamespace(signal=True, scale=2.0, batch=2), ys[0])
    assert sw.cool._y_prev is None


# ---------------------------------------------------------------------------- controllers and bounds
def _rollout_energy(cfg, controller, fmu, B, warm, spaced, snaps, seed=4):
    """Mean total energy over ``snaps`` recordings ``spaced`` steps apart after ``warm`` steps, and
    its SE (the snapshots are further apart than the correlation time: independent)."""
    from optocool.rollout import rollout

    r = rollout(
        cfg,
        controller,
        B,
        warm + spaced * (snaps - 1),
        B,
        seed,
        record_every=spaced,
        examples=0,
        fmu_path=fmu,
        progress=False,
    )
    idx = [int(np.argmin(np.abs(r.times / cfg.plant.dt - (warm + spaced * i)))) for i in range(snaps)]
    return float(np.mean(r.mean_total[idx])), float(np.sqrt(np.sum(r.se_total[idx] ** 2)) / snaps), r


def test_imprecision_cold_damping_floor_against_its_closed_form(build_fmu):
    """One mode, cold damping on the backward-difference velocity of the noisy signal, at the
    closed form's optimal gain: the simulated floor equals the exact discrete value within SE, and
    the high-Q closed form agrees with that to 1%."""
    from optocool.controllers.baselines import ColdDamping
    from theory import (
        cold_damping_energy_imprecision,
        cold_damping_energy_signal_discrete,
        cold_damping_optimal_rate,
    )

    S = 0.5
    cfg = config_from_dict(
        {
            "plant": {"preset": "thermalization", "g": [1.0], "two_sided": True, "drive_max": 1e4, "imprecision": S},
            "action": {"scale": 1e3},
            "policy": {"observation": "signal"},
        }
    )
    p = cfg.plant
    rate, e_star = cold_damping_optimal_rate(p.nbar[0], p.gamma[0], S, w=1.0, dt=p.dt)
    exact = cold_damping_energy_signal_discrete(1.0, p.gamma[0], p.nbar[0], 1.0, rate, p.dt, S)
    assert abs(e_star / exact - 1) < 0.01
    assert e_star < cold_damping_energy_imprecision(p.nbar[0], p.gamma[0], 1.3 * rate, S, w=1.0, dt=p.dt)
    assert e_star < cold_damping_energy_imprecision(p.nbar[0], p.gamma[0], 0.7 * rate, S, w=1.0, dt=p.dt)
    B = 200
    ctl = ColdDamping(cfg, rate, quantised=False)  # Gamma = g G w with g = w = 1
    mean, se, _ = _rollout_energy(cfg, ctl, build_fmu("thermalization", B), B, warm=2400, spaced=800, snaps=4)
    assert abs(mean - exact) < 3.5 * se, (mean, se, exact)
    assert se < 0.05 * exact  # the test can tell


def test_lqg_bound_with_imprecision_against_kalman_lqr_simulation(build_fmu):
    """The observation-limited bound for the noisy signal (imprecision and backaction) against a
    brute-force rollout of the Kalman filter + cheap-control LQR law (two-sided, unclipped) within SE."""
    from optocool.controllers.baselines import LinearFeedback
    from optocool.controllers.limits import full_state_bound, observation_bound

    cfg = config_from_dict(
        {
            "plant": {
                "preset": "membrane",
                "modes": 3,
                "membrane": {"aspect": 1.1},
                "two_sided": True,
                "drive_max": 1e5,
                "imprecision": 0.01,
                "backaction": 2e-3,
            },
            "action": {"scale": 1e4},
            "policy": {"observation": "signal"},
        }
    )
    bound = observation_bound(cfg.plant, observation="signal")
    full = full_state_bound(cfg.plant)
    assert bound.total > 1.5 * full.total  # the imprecision costs: the bound can tell
    B = 200
    ctl = LinearFeedback(cfg, rho=0.0, offset=0.0, oracle=False, quantised=False)
    mean, se, _ = _rollout_energy(cfg, ctl, build_fmu("membrane", B, modes=3), B, warm=3000, spaced=100, snaps=6)
    assert abs(mean - bound.total) < 3.5 * se, (mean, se, bound.total)


def test_dark_mode_of_a_square_membrane_stays_thermal(build_fmu):
    """Square membrane, modes (1,2) and (2,1) degenerate: one combination is undriven and unobserved.
    The bound keeps it thermal exactly; under cold damping, the Kalman controller and the LQR law on
    the true state its energy stays nbar + 1/2 within SE, while a split pair (aspect 1.05) has none."""
    from optocool.controllers.baselines import ColdDamping, LinearFeedback, ModelBased
    from optocool.controllers.limits import dark_modes, full_state_bound, limits

    cfg = config_from_dict({"plant": {"preset": "membrane", "modes": 3}})
    p = cfg.plant
    dm = dark_modes(p)
    assert dm["dark"] == 1 and dm["undriven"] == 1
    d = np.array(dm["directions"][0])
    np.testing.assert_allclose(d @ np.array(p.g), 0.0, atol=1e-14)
    np.testing.assert_allclose(d @ np.array(p.detect), 0.0, atol=1e-14)
    thermal = p.nbar[1] + 0.5
    assert dm["dark_thermal"] == pytest.approx(thermal) and dm["dark_share"] == pytest.approx(
        thermal / sum(n + 0.5 for n in p.nbar)
    )
    C = full_state_bound(p).covariance
    N = p.n_modes
    e_dark = 0.5 * (d @ C[:N, :N] @ d + d @ C[N:, N:] @ d)
    assert e_dark == pytest.approx(thermal, rel=1e-6)
    assert limits(cfg)["full_state"]["total"] > thermal
    assert (
        dark_modes(config_from_dict({"plant": {"preset": "membrane", "modes": 3, "membrane": {"aspect": 1.05}}}).plant)[
            "dark"
        ]
        == 0
    )
    B = 200
    fmu = build_fmu("membrane", B, modes=3)
    for ctl in (
        ColdDamping(cfg, 1.0),
        ModelBased(cfg, rho=1e-3, rule="lqr"),
        LinearFeedback(cfg, 0.0, 5.0, oracle=True),
    ):
        _, _, r = _rollout_energy(cfg, ctl, fmu, B, warm=400, spaced=400, snaps=1)
        q, pp = r.final[:, :, 0], r.final[:, :, 1]
        e = 0.5 * ((q @ d) ** 2 + (pp @ d) ** 2)
        assert abs(e.mean() - thermal) < 3.5 * e.std() / math.sqrt(B), (ctl.name, e.mean(), thermal)
        bright = 0.5 * ((q @ np.array(p.g)) ** 2) / (np.array(p.g) @ np.array(p.g))
        assert bright.mean() < 0.5 * thermal  # the controller does cool what it can reach


def test_n16_membrane_thermalises_every_mode():
    """An N = 16 membrane plant (default preset, no drive) started at rest: every mode's mean energy
    follows (nbar_j + 1/2)(1 - exp(-gamma_j t)) within SE, at t = 1/gamma_1 (mid-way) and
    t = 12/gamma_1 (thermal: nbar_j + 1/2), and <q_j^2> = <p_j^2>, <q_j p_j> = 0 there. The exact
    solver takes long steps, h = 1/(4 gamma_1); the FMU steps as the core bit for bit at N = 16
    (test_n_mode_fmu_equals_core_bit_for_bit)."""
    cfg = preset_plant("membrane", 16)
    B, N = 2000, 16
    plant = core.Plant(cfg, B)
    rng = np.random.Generator(np.random.PCG64(16))
    gamma, want_inf = np.array(cfg.gamma), np.array(cfg.nbar) + 0.5
    h = 0.25 / gamma[0]
    t = 0.0
    for t_check in (1 / gamma[0], 12 / gamma[0]):
        while t < t_check * (1 - 1e-12):
            plant.step(0.0, rng.standard_normal((B, N, 2)), h=h)
            t += h
        q, p = plant.q, plant.p
        e = 0.5 * (q * q + p * p)
        want = want_inf * -np.expm1(-gamma * t)
        se = e.std(0, ddof=1) / math.sqrt(B)
        assert np.all(np.abs(e.mean(0) - want) < 4 * se), (t, (e.mean(0) - want) / se)
        assert np.all(se < 0.05 * want)  # the test can tell a 20% error in any mode
    se_qq = np.sqrt(((q * q - p * p) ** 2).mean(0) / B)
    assert np.all(np.abs((q * q - p * p).mean(0)) < 4 * se_qq)
    se_qp = np.sqrt(((q * p) ** 2).mean(0) / B)
    assert np.all(np.abs((q * p).mean(0)) < 4 * se_qp)


def test_variable_index_agrees_with_the_model_description(build_fmu):
    """The index optocool's agent reads instead of the model description (resources/, written at
    build) gives every variable's value reference as fmpy's parse of the model description does."""
    import zipfile

    from fmpy import read_model_description

    from optocool_plant.build import INDEX_NAME

    from optocool.fmi import FMUInstance

    path = build_fmu("membrane", 3, modes=4)
    with zipfile.ZipFile(path) as z:
        assert INDEX_NAME in z.namelist()
    md = read_model_description(str(path))
    inst = FMUInstance(path)
    try:
        fams = {}
        for v in md.modelVariables:
            fams.setdefault(v.name.partition("[")[0], []).append(v)
        assert set(fams) == set(inst._vr)
        for fam, vs in fams.items():
            by_name = {v.name: v.valueReference for v in vs}
            vr = inst.vrs(fam)
            assert [md.modelVariables[int(r)].name for r in vr] == sorted(
                by_name, key=lambda n: tuple(int(i) for i in n.partition("[")[2].rstrip("]").split(",") if i)
            )
        assert (inst.n_modes, inst.batch) == (4, 3)
    finally:
        inst.close()
