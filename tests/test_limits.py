"""The physical limits (optocool.controllers.limits) against independent computations.

* one mode: the cheap-control Riccati equation reduces to a scalar quadratic (closed form below);
* uncoupled modes keep the thermal energy;
* the LQ costs decrease monotonically to the bound as the control weight rho -> 0;
* long FMU simulations of the limit laws (LQR on the true state, LQG on the Kalman estimate;
  two-sided, unbounded, continuous drive) reproduce the Riccati/Lyapunov values within their
  standard errors, and are resolved from each other.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from optocool import cli
from optocool.config import ConfigError
from optocool.controllers.baselines import LinearFeedback
from optocool.controllers.limits import (
    equilibrium,
    full_state_bound,
    limits,
    observation_bound,
    parametric_bound,
    state_space,
)
from optocool.loading import config_from_dict, load_config
from optocool.rollout import rollout
from optocool.studies.evaluate import mean_se
from test_baselines import TimeAveraged
from theory import parametric_floor, parametric_rate_sampled


def one_mode(gamma=1e-3, g=0.5, nbar=100.0, dt=0.05):
    return config_from_dict(
        {"plant": {"preset": "thermalization", "gamma": [gamma], "g": [g], "nbar": [nbar], "dt": dt}}
    )


def cheap_control_one_mode(plant) -> float:
    """J = tr(S Sigma) for one mode at rho = 0, from a scalar equation (no matrix Riccati solver).

    In 2D, S - S b b^T S/(b^T S b) = kappa b_perp b_perp^T with kappa = det S / (b^T S b), so the
    Riccati equation is S = Q + kappa a a^T with a = Phi^T b_perp, Q = 1/2. Inserting det S and
    b^T S b gives (a.b)^2 kappa^2 + (|b|^2 - |a|^2) kappa / 2 - 1/4 = 0 (positive root)."""
    Phi, b, Sig = state_space(plant)
    Phi, Sig = Phi[0], Sig[0]
    a = Phi.T @ np.array([-b[1], b[0]])
    A2, B2, AB = a @ a, b @ b, a @ b
    hb = (B2 - A2) / 2
    kappa = (-hb + math.sqrt(hb * hb + AB * AB)) / (2 * AB * AB)
    return 0.5 * np.trace(Sig) + kappa * a @ Sig @ a


@pytest.mark.parametrize("gamma, g, dt", [(1e-3, 0.5, 0.05), (4e-5, 0.3, 0.05), (1e-2, 1.0, 0.2)])
def test_one_mode_bound_closed_form(gamma, g, dt):
    plant = one_mode(gamma, g, dt=dt).plant
    b = full_state_bound(plant)
    exact = cheap_control_one_mode(plant)
    assert b.total == pytest.approx(exact, rel=1e-9)
    assert b.cost == pytest.approx(b.total, rel=1e-9)  # Riccati value = Lyapunov energy at rho = 0
    # at least the noise of one step survives, and far below thermal
    Sig = state_space(plant)[2][0]
    assert 0.5 * np.trace(Sig) < b.total < 1e-2 * (plant.nbar[0] + 0.5)
    # for one mode (q, qdot) is the full state: the observation costs nothing
    o = observation_bound(plant)
    assert o.total == pytest.approx(b.total, rel=1e-6) and o.information < 1e-6 * b.total


def test_uncoupled_modes_stay_thermal():
    cfg = load_config("four_mode_linear")
    off = config_from_dict({"plant": {"preset": "four_mode_linear", "g": [0.0] * 4}})
    thermal = [n + 0.5 for n in cfg.plant.nbar]
    for bound in (full_state_bound(off.plant), observation_bound(off.plant)):
        np.testing.assert_allclose(bound.per_mode, thermal, rtol=1e-7)
    part = config_from_dict({"plant": {"preset": "four_mode_linear", "g": [0.3, 0.0, 0.4, 0.3]}})
    f, o = full_state_bound(part.plant), observation_bound(part.plant)
    for bound in (f, o):
        assert bound.per_mode[1] == pytest.approx(thermal[1], rel=1e-7)
        assert max(bound.per_mode[j] for j in (0, 2, 3)) < 0.1
    assert f.gain[1] == 0 and f.gain[5] == 0


def test_bounds_decrease_monotonically_as_rho_goes_to_zero():
    plant = load_config("four_mode_linear").plant
    rhos = [10.0, 1.0, 0.1, 1e-2, 1e-3, 1e-4, 1e-6, 0.0]
    f = [full_state_bound(plant, rho=r) for r in rhos]
    o = [observation_bound(plant, rho=r) for r in rhos]
    for seq in (f, o):
        for attr in ("cost", "total"):
            v = [getattr(x, attr) for x in seq]
            assert all(a > b for a, b in zip(v, v[1:])), (attr, v)
        # the bound argument: every law's energy is >= J(0), so E(rho) = J(rho) - rho U(rho) >= J(0);
        # and the rho = 0 law is admissible at rho: J(rho) <= J(0) + rho U(0)  (U = <u^2>)
        u0 = seq[-1].drive_rms ** 2
        for x in seq[:-1]:
            d = x.cost - seq[-1].cost
            assert x.rho * x.drive_rms**2 * (1 - 1e-9) <= d <= x.rho * u0 * (1 + 1e-9), (x.rho, d)
            assert x.total >= seq[-1].total
        for x in seq:
            assert x.total <= x.cost * (1 + 1e-12)
            assert sum(x.per_mode) == pytest.approx(x.total, rel=1e-12)
    for a, b in zip(f, o):
        assert b.total > a.total and b.information > 0
        assert b.estimation + b.control == pytest.approx(b.total, rel=1e-12)
    # the full-state observation is the full-state bound
    full_obs = observation_bound(plant, observation="full")
    assert full_obs.total == pytest.approx(f[-1].total, rel=1e-9) and full_obs.estimation == 0


def test_equilibrium_offset_and_linear_feedback_checks():
    cfg = load_config("four_mode_linear")
    x = equilibrium(cfg.plant, 2.0)
    g, w = np.asarray(cfg.plant.g), np.asarray(cfg.plant.omega)
    np.testing.assert_allclose(x[:4], -g * 2.0 / w, rtol=1e-9)
    np.testing.assert_allclose(x[4:], 0.0, atol=1e-9)
    with pytest.raises(ConfigError, match="offset = -1"):
        LinearFeedback(cfg, offset=-1.0)
    with pytest.raises(ConfigError, match="linear"):
        LinearFeedback(load_config("single_mode_parametric"))
    with pytest.raises(ConfigError, match="rho = -1"):
        LinearFeedback(cfg, rho=-1.0)


def test_parametric_bound_below_the_achieved_floor():
    cfg = load_config("single_mode_parametric")
    pb = parametric_bound(cfg.plant)
    p = cfg.plant
    eps = 2 * p.g2[0] * p.drive_max / p.omega[0]
    assert pb["total"] == pytest.approx(p.gamma[0] * (p.nbar[0] + 0.5) / (eps + 2 * p.gamma[0]))
    # bang-bang reaches parametric_floor (docs/theory.md section 3): the bound must lie below it
    assert pb["total"] < parametric_floor(p.gamma[0], p.nbar[0], parametric_rate_sampled(eps, 1.0, p.dt))
    with pytest.raises(ConfigError, match="linear"):
        full_state_bound(p)


def test_limits_cli(capsys, tmp_path):
    assert cli.main(["limits", "four_mode_linear"]) == 0
    out = capsys.readouterr().out
    lim = limits(load_config("four_mode_linear"))
    assert f"{lim['full_state']['total']:.5g}" in out and f"{lim['observation']['total']:.5g}" in out
    f = tmp_path / "cav.toml"
    f.write_text("[plant]\ncavity = true\n")
    assert cli.main(["limits", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: limits: needs plant.cavity = false")


# ----------------------------------------------------------------------------- simulation
def _limit_cfg():
    """four_mode_linear with a two-sided drive range wide enough never to clip the limit laws."""
    return config_from_dict(
        {"plant": {"preset": "four_mode_linear", "two_sided": True, "drive_max": 1e3}, "action": {"scale": 1.0}}
    )


@pytest.mark.parametrize("oracle", [True, False], ids=["lqr_full_state", "lqg_observation"])
def test_limit_laws_attain_the_bounds(fmu_b64, oracle):
    """The rho = 0 LQR (true state) / LQG (Kalman estimate) law, unbounded two-sided continuous drive,
    through the FMU. Closed-loop relaxation: slowest pole 0.9948 per step (190 steps); the Kalman
    filter converges in a few beat periods 2 pi / 0.2 ~ 30 (600 steps). Start thermal, average each
    trajectory's energy over steps [2000, 6000] (2000 steps = 10 amplitude time constants: the
    initial excess of 400 quanta decays by e^-20), 128 trajectories; tolerance 3.5 SE (SE ~ 2 %)."""
    cfg = _limit_cfg()
    ctrl = TimeAveraged(
        LinearFeedback(cfg, rho=0.0, offset=0.0, oracle=oracle, quantised=False), start=2000, total=6000
    )
    rollout(cfg, ctrl, 128, 6000, 64, seed=7, fmu_path=fmu_b64, progress=False, record_every=1000)
    m, se = mean_se(np.concatenate(ctrl.samples))
    f, o = full_state_bound(cfg.plant), observation_bound(cfg.plant)
    target, other = (f, o) if oracle else (o, f)
    assert abs(m - target.total) < 3.5 * se, (m, se, target.total)
    assert abs(m - other.total) > 5 * se, (m, se, other.total)  # the two bounds are resolved
    assert se / m < 0.04


def test_linear_feedback_acts_around_its_offset(fmu_b64):
    """At the offset's equilibrium the LQR law sends u0 (the nearest level when quantised); a
    displacement along the gain moves the drive by -K dx, clipped to the actuator range."""
    from optocool.env import CoolingEnv

    cfg = load_config("four_mode_linear")
    u0 = 3.0
    x = equilibrium(cfg.plant, u0)
    env = CoolingEnv(cfg, 64, seed=0, fmu_path=fmu_b64)
    try:
        ctrl = LinearFeedback(cfg, rho=0.1, offset=u0, oracle=True, quantised=False)
        dx = np.outer(np.linspace(-0.2, 0.2, 64), ctrl.K) / (ctrl.K @ ctrl.K)  # -K dx in [-0.2, 0.2]
        q0, p0 = x[None, :4] + dx[:, :4], x[None, 4:] + dx[:, 4:]
        obs, _ = env.reset(q0, p0)
        ctrl.reset(env, obs)
        np.testing.assert_allclose(ctrl.act(obs, env), u0 - np.linspace(-0.2, 0.2, 64), atol=1e-9)
        ctrl_q = LinearFeedback(cfg, rho=0.1, offset=u0, oracle=True)
        np.testing.assert_array_equal(ctrl_q.act(obs, env), np.full(64, 3))
        big = LinearFeedback(cfg, rho=0.1, offset=u0, oracle=True, quantised=False)
        env.reset(q0 * 50, p0 * 50)
        u = big.act(obs, env)
        assert u.min() >= 0 and u.max() <= cfg.plant.drive_max and ((u == 0).any() or (u == 10).any())
    finally:
        env.close()


def test_limits_table_has_a_header_over_every_column():
    """issue 22.12: `optocool limits` printed the total column without a header."""
    from optocool.controllers.limits import format_limits, limits
    from optocool.loading import load_config

    lines = format_limits(limits(load_config("four_mode_linear"))).splitlines()
    head = next(line for line in lines if "mode 1" in line)
    row = next(line for line in lines if line.strip().startswith("full state (LQR"))
    # every number ends where its column's header ends
    ends = [m.end() for m in re.finditer(r"total|mode \d", head)]
    assert len(ends) == 5 and ends == [m.end() for m in re.finditer(r"\d(?=\s|$)", row)][-5:]


# ----------------------------------------------------------------------------- issue 31
def _membrane(n: int, *more: str):
    return load_config("four_mode_linear", ["plant.preset='membrane'", f"plant.modes={n}", *more])


def test_many_modes_print_as_a_table_of_a_row_per_mode():
    """issue 31.5: at N = 128 every bound was one 1454-character line; from LIMITS_WIDE_MODES modes
    the table is transposed (a row per mode, a column per bound), its lines as short at any N."""
    from optocool.controllers.limits import LIMITS_WIDE_MODES, format_limits

    cfg = _membrane(3 * LIMITS_WIDE_MODES)
    lim = limits(cfg)
    lines = format_limits(lim).splitlines()
    assert max(map(len, lines)) <= 200
    rows = {int(m[1]): m[2].split() for line in lines if (m := re.match(r"\s+(\d+)\s+(\S.*)$", line))}
    assert sorted(rows) == list(range(1, cfg.plant.n_modes + 1))
    col = [float(rows[j][0]) for j in sorted(rows)]  # column 1: the full-state bound per mode
    np.testing.assert_allclose(col, lim["full_state"]["per_mode"], rtol=1e-3)
    assert any("mode 4" in line for line in format_limits(limits(_membrane(4))).splitlines())  # few: as before


def test_limits_refuses_more_modes_than_it_can_solve_and_dp_check_where_there_is_no_dp():
    from optocool.controllers.limits import LIMITS_MODES_MAX

    with pytest.raises(ConfigError, match=rf"limits: {LIMITS_MODES_MAX + 1} modes, at most {LIMITS_MODES_MAX}: "):
        limits(_membrane(LIMITS_MODES_MAX + 1))
    with pytest.raises(ConfigError, match="--dp-check: the DP optimum is solved for one parametric mode"):
        limits(load_config("four_mode_linear"), dp=True, dp_check=True)


def test_the_dp_is_not_reported_below_its_own_bound():
    """issue 31 hostile 6: with g2 = [0] the drive does nothing (every policy: the thermal 100.5), yet
    the DP 'optimum' read 0.5172, below the energy-balance bound 50.25: its grid holds the floor's
    energies only. Such a task gets the reason instead of a number."""
    lim = limits(load_config("single_mode_parametric", ["plant.g2=[0.0]"]), dp=True)
    assert "dp_optimum" not in lim and lim["parametric"]["total"] == pytest.approx(100.5 / 2)
    assert "energy-balance bound" in lim["dp_not_applicable"]


def test_limits_set_and_nested_membrane_keys(capsys, tmp_path):
    """issue 31.4: `optocool limits` takes --set, and --set reaches a sub-table's key
    (plant.membrane.aspect) like the TOML file's [plant.membrane] table."""
    f = tmp_path / "m.toml"
    f.write_text("[plant]\npreset = 'membrane'\nmodes = 6\n[plant.membrane]\naspect = 1.3\n")
    want = load_config(f).plant
    got = _membrane(6, "plant.membrane.aspect=1.3").plant
    assert got == want and got.omega != _membrane(6).plant.omega
    assert cli.main(["limits", "four_mode_linear", "--set", "plant.g=[0.5, 0.5, 0.5, 0.5]"]) == 0
    out = capsys.readouterr().out
    assert (
        f"{limits(load_config('four_mode_linear', ['plant.g=[0.5, 0.5, 0.5, 0.5]']))['full_state']['total']:.5g}" in out
    )


def test_long_limits_report_progress_and_stop_at_once_on_ctrl_c():
    """issue 31 hostile 6: N = 256 ran 196 s silently and ignored SIGINT and SIGTERM (a long LAPACK
    call). From LIMITS_PROGRESS_MODES modes each stage is reported; Ctrl-C ends it within seconds."""
    import signal
    import subprocess
    import sys
    import time

    argv = [sys.executable, "-m", "optocool.cli", "limits", "four_mode_linear"]
    argv += ["--set", "plant.preset='membrane'", "--set", "plant.modes=128"]
    proc = subprocess.Popen(
        argv,
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        # Ctrl-C live in the child, as from a terminal (a suite started with & passes SIGINT on ignored,
        # and Python then keeps it ignored: the run finished with status 0)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        first = proc.stderr.readline()
        assert first.startswith("limits: 128 modes (256 states), 1/2: full-state bound (LQR) ..."), first
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        rest = proc.communicate(timeout=30)[1]
        waited = time.monotonic() - t0
    finally:
        proc.kill()
    assert proc.returncode == 130 and rest.strip().startswith("interrupted"), rest
    assert waited < 5 and "quanta" not in rest  # before the first stage (~10 s or more) had finished


def test_the_committed_limits_are_what_optocool_limits_prints():
    """docs/results/limits.txt (issue 31.9: it lacked the parametric DP line) is the output of
    `optocool limits four_mode_linear` and `optocool limits single_mode_parametric`, line by line."""
    from pathlib import Path

    from optocool.controllers.limits import format_limits, limits
    from optocool.loading import load_config

    got = "".join(
        format_limits(limits(load_config(c), dp=True)) + "\n" for c in ("four_mode_linear", "single_mode_parametric")
    )
    committed = (Path(__file__).resolve().parents[1] / "docs" / "results" / "limits.txt").read_text()
    # the words equal, the numbers to their printed digits (another CPU may round a last digit otherwise)
    number = r"(-?\d+(?:\.\d+)?(?:e[-+]?\d+)?)"
    assert re.split(number, committed)[::2] == re.split(number, got)[::2]
    np.testing.assert_allclose(
        [float(x) for x in re.findall(number, committed)], [float(x) for x in re.findall(number, got)], rtol=2e-4
    )
    assert "optimal policy of the discretised problem (dynamic programming" in got
