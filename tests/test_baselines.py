"""Baselines against closed-form theory, the Kalman filter's consistency, and the comparison tool.

Theory checks run through the FMU with the rollout engine (dt = 0.05 control steps) and compare with
the closed forms of tests/theory.py (derived in docs/theory.md). Tolerances are k standard
errors from independent trajectories (fixed seeds) plus a stated bound on the neglected theory terms.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from optocool.config import ConfigError
from optocool.controllers.baselines import (
    BangBang,
    ColdDamping,
    ModelBased,
    NoFeedback,
    Oracle,
    scaled_config,
)
from optocool.controllers.registry import CONTROLLERS
from optocool.controllers.tuning import Param, tune
from optocool.env import CoolingEnv
from optocool.loading import config_from_dict, load_config
from optocool.policy import make_policy
from optocool.rollout import Controller, rollout
from optocool.studies.compare import compare
from optocool.studies.evaluate import mean_se, ratio_with_error
from optocool.training.checkpoint import CheckpointError, learned_controller, save_checkpoint
from theory import (
    cold_damping_energy,
    cold_damping_energy_discrete,
    parametric_floor,
    parametric_rate,
    parametric_rate_sampled,
    parametric_rate_switching,
)

G2 = 1e-8  # single_mode_parametric preset: D = 2 g2 I
DT = 0.05


class TimeAveraged(Controller):
    """Wraps a controller; records each trajectory's total energy averaged over steps >= ``start``
    (every ``every`` steps), so stationary means get independent per-trajectory samples."""

    def __init__(self, inner: Controller, start: int, total: int, every: int = 10):
        self.inner, self.start, self.total, self.every = inner, start, total, every
        self.name, self.quantised = inner.name, inner.quantised
        self.samples: list[np.ndarray] = []

    def reset(self, env, obs):
        self.k, self.n, self.acc = 0, 0, np.zeros(env.batch)
        self.inner.reset(env, obs)

    def act(self, obs, env):
        return self.inner.act(obs, env)

    def observe(self, obs, actions, env):
        self.inner.observe(obs, actions, env)
        self.k += 1
        if self.k >= self.start and (self.k - self.start) % self.every == 0:
            self.acc += env.energies().sum(1)
            self.n += 1
        if self.k == self.total:
            self.samples.append(self.acc / self.n)


def parametric_cfg(eps: float, gamma: float):
    """single_mode_parametric with the top level giving D = eps w exactly (w = 1)."""
    return config_from_dict(
        {"plant": {"preset": "single_mode_parametric", "gamma": [gamma]}, "action": {"scale": eps / (2 * G2 * 10)}}
    )


# ----------------------------------------------------------------------------- cold damping
def test_cold_damping_theory_discrete_vs_continuous():
    # held-drive (discrete) result -> continuous formula as dt -> 0; differs at O(G dt) for big steps
    for G in (1e-2, 3e-2, 0.3):
        cont = cold_damping_energy(100, 1e-2, G)
        assert cold_damping_energy_discrete(1.0, 1e-2, 100, G, 1e-4) == pytest.approx(cont, rel=1e-3)
    # no feedback: the thermal value exactly
    assert cold_damping_energy_discrete(1.0, 1e-2, 100, 0.0, DT) == pytest.approx(100.5, rel=1e-9)
    assert abs(cold_damping_energy_discrete(1.0, 1e-2, 100, 3.0, 0.5) / cold_damping_energy(100, 1e-2, 3.0) - 1) > 0.1


def test_cold_damping_stationary_energy(build_fmu):
    """F = -G p, ideal two-sided continuous drive on one mode: <E> = (nbar + 1/2) gamma / (gamma + G).

    gamma = 1e-2, G = 3e-2 (G dt = 1.5e-3: the held-drive correction is 7e-4 relative, computed
    exactly by cold_damping_energy_discrete). Relaxation rate gamma + G = 0.04: after t = 150 (7.5
    e-folds of the initial excess 75 quanta -> < 0.05) each trajectory's energy is averaged over
    t in [150, 300]; 1000 independent trajectories; tolerance 3.5 SE (SE ~ 1.7 %).
    """
    B, gamma, G = 1000, 1e-2, 3e-2
    cfg = config_from_dict(
        {"plant": {"preset": "thermalization", "gamma": [gamma], "g": [1.0], "two_sided": True, "drive_max": 1e3}}
    )
    fmu = build_fmu("thermalization", B)
    ctrl = TimeAveraged(ColdDamping(cfg, gain=G / (1.0 * 1.0), quantised=False), start=3000, total=6000)
    rollout(cfg, ctrl, B, 6000, B, seed=11, fmu_path=fmu, progress=False, record_every=1000)
    m, se = mean_se(np.concatenate(ctrl.samples))
    exact = cold_damping_energy_discrete(1.0, gamma, 100.0, G, DT)
    assert exact == pytest.approx(cold_damping_energy(100.0, gamma, G), rel=2e-3)
    assert abs(m - exact) < 3.5 * se, (m, se, exact)
    assert se / m < 0.025


# ----------------------------------------------------------------------------- parametric bang-bang
@pytest.mark.parametrize("eps", [0.01, 0.02])
def test_parametric_bang_bang_rate(fmu_param, eps):
    """D = eps w while q qdot > 0: energy decays at Gamma = eps w / pi (leading order).

    gamma = 0 (no bath: the initial thermal energy only decays), 500 trajectories, t = 100. Estimate
    Gamma = ln(<E(0)>/<E(T)>)/T with the paired standard error. References: the exact rate of ideal
    quadrant switching times the control-step lag factor sin(2 w dt)/(2 w dt) (tolerance 3 SE + 2e-4
    relative for the neglected O(eps (w dt)^2) and initial-phase terms), and the leading order
    eps w / pi (tolerance eps/4 + (w dt)^2 + 3 SE, the size of the corrections).
    """
    cfg = parametric_cfg(eps, 0.0)
    assert 2 * G2 * cfg.drive_levels()[-1] == pytest.approx(eps)
    B = 500
    r = rollout(cfg, BangBang(cfg), B, 2000, B, seed=11, fmu_path=fmu_param, progress=False)
    e0 = 0.5 * (r.initial**2).sum((1, 2))
    ef = 0.5 * (r.final**2).sum((1, 2))
    c, c_se = ratio_with_error(e0, ef)
    T = r.times[-1]
    rate, rel_se = math.log(c) / T, c_se / c / math.log(c)
    refined = parametric_rate_sampled(eps, 1.0, DT)
    assert abs(rate / refined - 1) < 3 * rel_se + 2e-4, (rate, refined, rel_se)
    assert abs(rate / parametric_rate(eps) - 1) < eps / 4 + DT**2 + 3 * rel_se
    # the O(eps) relative correction is real and resolved: the sampled rate is below eps w / pi
    assert rate < parametric_rate(eps) * (1 - eps / 8)


def test_parametric_rate_expansion():
    for eps in (1e-3, 1e-2, 0.1):
        exact = parametric_rate_switching(eps)
        assert exact == pytest.approx(parametric_rate(eps) * (1 - eps / 4), rel=eps * eps)


def test_parametric_bang_bang_floor(fmu_param):
    """Stationary energy E_inf = gamma (nbar + 1/2) / (gamma + Gamma) with Gamma = eps w / pi.

    eps = 0.02, gamma = Gamma (E_inf ~ 50, relaxation rate 2 Gamma = 0.0127: t = 400 is 5 e-folds,
    leaving < 0.4 of the initial excess), per-trajectory averages over t in [400, 800], 500
    trajectories. Tolerance 3 SE (SE ~ 2.6 %) + eps E_inf (the averaged theory's O(eps) terms).
    """
    eps = 0.02
    gamma = parametric_rate(eps)
    cfg = parametric_cfg(eps, gamma)
    ctrl = TimeAveraged(BangBang(cfg), start=8000, total=16000)
    rollout(cfg, ctrl, 500, 16000, 500, seed=11, fmu_path=fmu_param, progress=False, record_every=1000)
    m, se = mean_se(np.concatenate(ctrl.samples))
    theory = parametric_floor(gamma, 100.0, parametric_rate_sampled(eps, 1.0, DT))
    assert abs(m - theory) < 3 * se + eps * theory, (m, se, theory)
    # a rate off by a factor 1.5 either way would be excluded
    for wrong in (1.5, 1 / 1.5):
        assert abs(m - parametric_floor(gamma, 100.0, wrong * parametric_rate(eps))) > 3 * se + eps * theory


# ----------------------------------------------------------------------------- Kalman filter
def _run_filter(cfg, fmu, batch, steps, seed=3, check_every=50):
    """Kalman filter beside random actions; yields (step, true state, estimate, covariance)."""
    env = CoolingEnv(cfg, batch, seed=seed, fmu_path=fmu)
    kf = ModelBased(cfg)
    rng = np.random.default_rng(seed)
    out = []
    try:
        obs, _ = env.reset()
        kf.reset(env, obs)
        for k in range(1, steps + 1):
            a = rng.integers(0, cfg.action.n_actions, batch)
            obs, _ = env.step(a)
            kf.observe(obs, a, env)
            if k % check_every == 0:
                q, p = env.state()
                out.append((k, np.concatenate([q, p], 1), kf.m.copy(), kf.P.copy()))
    finally:
        env.close()
    return out


def test_kalman_filter_consistent(fmu_b64):
    """Normalised estimation error squared e^T P^-1 e: chi^2 with 2N - 2 degrees of freedom.

    (The two measured combinations have error ~0 since the plant's measurement is noiseless, the
    other 2N - 2 directions are Gaussian with covariance P if the filter's model is the plant's.)
    Per-trajectory mean over 8 check times, 64 trajectories; tolerance 3.5 SE.
    """
    cfg = load_config("four_mode_linear")
    recs = _run_filter(cfg, fmu_b64, 64, 400)
    nees = np.mean([np.einsum("bi,ij,bj->b", x - m, np.linalg.inv(P), x - m) for _, x, m, P in recs], axis=0)
    mu, se = mean_se(nees)
    assert abs(mu - (2 * cfg.plant.n_modes - 2)) < 3.5 * se, (mu, se)
    # and the filter learns the state: by t = 20 the rms error is far below the thermal 10
    err = np.sqrt(np.mean((recs[-1][1] - recs[-1][2]) ** 2))
    assert err < 0.5


@pytest.mark.parametrize("preset", ["four_mode_linear", "single_mode_parametric"])
def test_kalman_tracks_noise_free_plant(build_fmu, preset):
    """Without a bath (gamma = 0) the filter's model must predict the FMU exactly: the estimate
    converges to the true state (linear: through the input response b; quadratic: through the
    per-level spring-shifted transition matrices)."""
    cfg = load_config(preset)
    cfg = config_from_dict(
        {"plant": {"preset": preset, "gamma": [0.0] * cfg.plant.n_modes}, "action": {"scale": cfg.action.scale}}
    )
    recs = _run_filter(cfg, build_fmu(preset, 8), 8, 600, check_every=600)
    _, x, m, _ = recs[-1]
    assert np.max(np.abs(x - m)) < 1e-3 * np.max(np.abs(x)), np.max(np.abs(x - m))


def test_model_based_rejects_bad_options():
    cfg = load_config("single_mode_parametric")
    with pytest.raises(ConfigError, match="rule = 'lqr'"):
        ModelBased(cfg, rho=1.0, rule="lqr")
    with pytest.raises(ConfigError, match="meas_sd"):
        ModelBased(load_config("four_mode_linear"), meas_sd=0.0)
    with pytest.raises(ConfigError, match="cavity"):
        ModelBased(config_from_dict({"plant": {"preset": "four_mode_linear", "cavity": True}}))


# ----------------------------------------------------------------------------- the controllers
def test_controllers_cool_on_common_random_numbers(fmu_b64):
    """Four modes, s = 1, t = 50: every feedback cools by > 3x, no feedback stays thermal; all see
    the same initial states (common random numbers)."""
    cfg = load_config("four_mode_linear")
    ctrls = [
        NoFeedback(cfg),
        BangBang(cfg),
        ColdDamping(cfg, 1.0),
        ModelBased(cfg, rho=0.1, rule="lqr"),
        Oracle(cfg, rho=0.1, rule="lqr"),
    ]
    res = [rollout(cfg, c, 64, 1000, 64, seed=5, fmu_path=fmu_b64, progress=False) for c in ctrls]
    for r in res[1:]:
        np.testing.assert_array_equal(r.initial, res[0].initial)
    e0 = res[0].mean_total[0]
    assert abs(res[0].mean_total[-1] - e0) < 0.03 * e0  # gamma t = 2e-3: the thermal state stays
    for r in res[1:]:
        assert r.mean_total[-1] < e0 / 3, (r.name, r.mean_total[-1])


def test_cold_damping_quantisation_and_clip(fmu_b64):
    cfg = load_config("four_mode_linear")
    c = ColdDamping(cfg, 2.0)
    env = CoolingEnv(cfg, 64, seed=0, fmu_path=fmu_b64)
    try:
        obs, _ = env.reset()
        a = c.act(obs, env)
        qd = obs[:, 1].astype(float) * env.scale
        np.testing.assert_array_equal(a, np.clip(np.rint(2.0 * qd), 0, 10).astype(int))
    finally:
        env.close()
    with pytest.raises(ConfigError, match="gain"):
        ColdDamping(cfg, -1.0)


def test_tune_cold_damping_picks_best_on_training_seed(fmu_b64):
    cfg = load_config("four_mode_linear")
    make = CONTROLLERS["cold_damping"].make
    with pytest.raises(ConfigError, match="eval.seed"):
        tune(cfg, lambda **p: make(cfg, **p), (Param("gain", (0.1, 1.0)),), trajectories=64, time=1.0, batch=64,
             seed=cfg.eval.seed, fmu_path=fmu_b64)  # fmt: skip
    res = tune(
        cfg, lambda **p: make(cfg, **p), (Param("gain", (0.01, 1.0), hi=1.0),), trajectories=64, time=30.0,
        window=5.0, batch=64, fmu_path=fmu_b64, rounds=1,
    )  # fmt: skip
    rows = {r["gain"]: r for r in res.table}
    assert res.best == {"gain": 1.0} and set(rows) == {0.01, 1.0}  # the start: the grid's middle, 1.0
    assert rows[1.0]["score"] < rows[0.01]["score"] - 3 * (rows[0.01]["se"] + rows[1.0]["se"])
    assert res.edges == {"gain": "physical upper end"}


# ----------------------------------------------------------------------------- compare
def test_compare_outputs_and_policy_check(fmu_b64, tmp_path):
    cfg = load_config("four_mode_linear")
    # a policy trained (here: initialised) for another task is refused with a one-line error
    other = scaled_config(cfg, 0.5)
    save_checkpoint(
        tmp_path / "other" / "checkpoint.pt",
        {"config": other.to_dict(), "epoch": 0, "policy": make_policy(other, 2).state_dict()},
    )
    with pytest.raises(CheckpointError, match=r"action\.scale"):
        learned_controller(tmp_path / "other", cfg)
    with pytest.raises(CheckpointError):
        compare(
            cfg,
            policy_run=tmp_path / "other",
            out_dir=tmp_path / "x",
            trajectories=64,
            steps=10,
            fmu_path=fmu_b64,
            batch=64,
            progress=False,
        )
    save_checkpoint(
        tmp_path / "mine" / "checkpoint.pt",
        {"config": cfg.to_dict(), "epoch": 0, "policy": make_policy(cfg, 2).state_dict()},
    )
    fixed = {
        "bang_bang": {"threshold": 0.0},
        "cold_damping": {"gain": 1.0},
        "kalman_lookahead": {"rho": 0.1},
        "lqr": {"rho": 0.01, "offset": 0.5, "gain": 1.0},
        "lqg": {"rho": 0.01, "offset": 0.5, "gain": 1.0},
        "lqr_switching": {"rho": 0.01, "offset": 0.5, "gain": 1.0, "e_switch": 3.0},
        "lqg_switching": {"rho": 0.01, "offset": 0.5, "gain": 1.0, "e_switch": 3.0},
    }
    out = compare(
        cfg,
        policy_run=tmp_path / "mine",
        out_dir=tmp_path / "cmp",
        trajectories=64,
        steps=200,
        fmu_path=fmu_b64,
        batch=64,
        scales=(0.1, 1.0),
        fixed=fixed,
        progress=False,
        workers=1,
    )
    assert [t["scale"] for t in out["tasks"]] == [0.1, 1.0]
    names = [list(t["controllers"]) for t in out["tasks"]]
    assert "learned policy" in names[1] and "learned policy" not in names[0]
    assert len(names[0]) == 11 and "LQG (Kalman + LQR) rho = 0.01, u0 = 0.5" in names[0]
    assert "LQR (full state) rho = 0.01, u0 = 0.5, continuous drive" in names[0]
    # the learned policy is set against the best baseline that sees what it sees
    v = out["tasks"][1]["verdicts"]["learned policy"]
    best = out["tasks"][1]["best"]["observation"]
    assert v["against"] == best["name"] and v["verdict"] in ("win", "tie", "loss")
    obs = {
        k: m
        for k, m in out["tasks"][1]["controllers"].items()
        if m["information"] == "observation" and not m.get("learned")
    }
    assert best["E"] == min(m["final"]["total"] for m in obs.values())
    for t in out["tasks"]:
        m = t["controllers"]["no feedback"]
        e0 = [mm["initial"]["total"] for mm in t["controllers"].values()]
        assert max(e0) == min(e0)  # common random numbers
        assert m["energy_at"]["200"] is None and m["final_time"] == pytest.approx(10.0)
        for f in t["figures"]:
            assert (tmp_path / "cmp" / f).stat().st_size > 1000
    data = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert data["settings"]["test_seed"] == cfg.eval.seed != data["settings"]["tune_seed"]
    md = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "| oracle (full state) + LQR rho = 0.1 |" in md and "kick scale s = 0.1" in md
    # the physical limits: in the JSON, the tables ("x above the bound") and the figure legends
    lim = data["limits"]
    assert 0 < lim["full_state"]["total"] < lim["observation"]["total"] < 1
    assert f"| full state (LQR, rho -> 0) | {lim['full_state']['total']:.4g} |" in md
    assert "E(t_final) vs observation-limited bound (collective)" in md
    assert "| LQG, observation | " in md and "Cost of the actuator's constraints" in md
    assert "(full-state bound) |" in md  # the oracle-type controllers are measured against the full-state bound


def test_an_interrupted_compare_keeps_its_results_and_resumes(fmu_b64, tmp_path, monkeypatch):
    """issue 22.10: a long compare wrote nothing until the end. Each tuning and each controller's
    result is written as it finishes (partial.json); the same command then reruns only the rest, and
    ends with the uninterrupted result."""
    from optocool.rollout import rollouts
    from optocool.studies import compare as compare_mod

    cfg = load_config("four_mode_linear")
    only = ["no_feedback", "bang_bang", "cold_damping", "lqg"]
    kw = dict(
        trajectories=64, steps=40, fmu_path=fmu_b64, batch=64, progress=False, figures=False, workers=1, only=only,
        tune_trajectories=64, tune_time=1.0,
        fixed={"bang_bang": {"threshold": 0.0}, "lqg": {"rho": 0.01, "offset": 0.5, "gain": 1.0}},
    )  # fmt: skip
    full = compare(cfg, out_dir=tmp_path / "full", **kw)
    calls = []

    def stop_at_the_third(jobs, *a, **k):
        calls.append(jobs[0][1].name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return rollouts(jobs, *a, **k)

    # the test rollouts go through compare's rollouts (the tuning's through tuning's): stop at the third
    monkeypatch.setattr(compare_mod, "rollouts", stop_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        compare(cfg, out_dir=tmp_path / "cut", **kw)
    partial = json.loads((tmp_path / "cut" / compare_mod.PARTIAL).read_text())
    kept = partial["tasks"]["task"]
    assert [m["controller"] for m in kept["controllers"].values()] == calls[:2]
    assert set(kept["tuning"]) == {"bang_bang", "cold_damping", "lqg"}  # every tuning was saved first
    tuned = []
    monkeypatch.setattr(
        compare_mod, "rollouts", lambda jobs, *a, **k: calls.append(jobs[0][1].name) or rollouts(jobs, *a, **k)
    )
    monkeypatch.setattr(compare_mod, "tune", lambda *a, **k: tuned.append(1))
    resumed = compare(cfg, out_dir=tmp_path / "cut", **kw)
    assert not tuned and calls[3:] == list(full["tasks"][0]["controllers"])[2:]  # only the rest ran

    def strip(out):  # the results without their wall times
        return [
            {n: {**m, "settings": {**m["settings"], "wall_time_s": None}} for n, m in t["controllers"].items()}
            for t in out["tasks"]
        ]

    assert strip(resumed) == strip(full)
    for t in (full, resumed):  # the tuning tables as stored (wall times aside)
        for v in t["tasks"][0]["tuning"].values():
            v.pop("wall_time_s", None)
    assert json.loads(json.dumps(resumed["tasks"][0]["tuning"])) == json.loads(json.dumps(full["tasks"][0]["tuning"]))


def test_compare_figure_legend_leaves_the_curves_and_bounds_free():
    """issue 22.12: the energy figure's legend covered the bound lines' labels near the floor."""
    from optocool.controllers.limits import limits
    from optocool.studies.compare import energy_figure

    t = np.linspace(0, 1000, 51)
    curve = {"times": list(t), "mean_total": list(402 * np.exp(-t / 50) + 0.2), "se_total": [1.0] * 51}
    task = {"controllers": {f"c{k}": {"curve": curve, "thermal_energy": [100.5] * 4} for k in range(6)}}
    fig = energy_figure(task, "title", limits(load_config("four_mode_linear")))
    fig.canvas.draw()
    ax = fig.axes[0]
    leg = ax.get_legend().get_window_extent()
    assert len(ax.get_legend().get_texts()) == 6 + 1 + 2  # controllers, thermal line, two bounds
    assert leg.y1 <= ax.get_window_extent().y0  # below the axes: it covers no line
    assert leg.y0 >= 0  # and inside the figure
