"""The tuner (coordinate search that refines and leaves its grid), the controller registry, and the
one-mode DP optimum (optocool.controllers.tuning, .registry, .dp)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from optocool.config import ConfigError
from optocool.controllers import dp
from optocool.controllers.registry import CONTROLLERS, specs_for
from optocool.controllers.tuning import Param, coordinate_search
from optocool.loading import load_config


def _bowl(x0, y0, noise=0.0, seed=0):
    """A smooth objective with its minimum at (x0, y0) (x on a log scale), optionally noisy."""
    rng = np.random.default_rng(seed)
    calls = []

    def evaluate(points):
        calls.append(len(points))
        return [
            ((math.log(p["x"] / x0)) ** 2 + 3 * (p.get("y", y0) - y0) ** 2 + noise * rng.standard_normal(), 0.0)
            for p in points
        ]

    return evaluate, calls


@pytest.mark.parametrize("x0, y0", [(0.3, 0.4), (30.0, 0.4), (0.002, 2.6)])
def test_search_finds_the_optimum_inside_and_outside_the_grid(x0, y0):
    params = (Param("x", (0.1, 0.3, 1.0)), Param("y", (0.0, 0.5, 1.0), lo=-5, hi=5, log=False))
    evaluate, calls = _bowl(x0, y0)
    res = coordinate_search(evaluate, params, rounds=4, max_extend=8)
    # within the last round's spacing: a factor 3^(1/8) in x, 0.5/8 in y
    assert abs(math.log(res.best["x"] / x0)) < math.log(3) / 8 + 1e-9
    assert abs(res.best["y"] - y0) < 0.5 / 8 + 1e-9
    assert res.edges == {}  # found inside what was explored
    assert len(calls) <= 40 and len(res.table) == len({tuple(sorted(r.items())) for r in res.table})


def test_search_reports_a_physical_end():
    params = (Param("x", (0.1, 0.3, 1.0), lo=0.05), Param("y", (0.0, 0.5, 1.0), lo=0.0, hi=5, log=False))
    evaluate, _ = _bowl(1e-4, -1.0)  # both optima beyond the physical range
    res = coordinate_search(evaluate, params, rounds=2, max_extend=8)
    assert res.best == {"x": 0.05, "y": 0.0}
    assert res.edges == {"x": "physical lower end", "y": "physical lower end"}


def test_search_with_noise_keeps_the_best_seen_and_never_repeats_a_point():
    params = (Param("x", (0.1, 1.0, 10.0)),)
    evaluate, _ = _bowl(1.0, 0.0, noise=0.01, seed=3)
    res = coordinate_search(evaluate, params, rounds=3)
    best_row = min(res.table, key=lambda r: r["score"])
    assert res.score == best_row["score"] and res.best["x"] == best_row["x"]


def test_param_checks_its_grid():
    with pytest.raises(ConfigError, match="ascending"):
        Param("rho", (1.0, 0.1))
    with pytest.raises(ConfigError, match="leaves its range"):
        Param("u0", (-1.0, 1.0), lo=0.0, log=False)


def test_registry_lists_each_task_its_controllers():
    lin = [s.key for s in specs_for(load_config("four_mode_linear"))]
    quad = [s.key for s in specs_for(load_config("single_mode_parametric"))]
    assert {"lqg", "lqg_switching", "lqr_switching", "cold_damping"} <= set(lin) and "phase_switch" not in lin
    assert {"phase_switch", "dp_optimal", "bang_bang"} <= set(quad) and "lqg" not in quad
    # every copied spec comes after the one it copies (its parameters are tuned first)
    for keys in (lin, quad):
        for k in keys:
            src = CONTROLLERS[k].copy_from
            assert src is None or keys.index(src) < keys.index(k)
    short = [s.key for s in specs_for(load_config("four_mode_linear"), short=True)]
    assert short == ["no_feedback", "cold_damping", "lqg_switching"]
    with pytest.raises(ConfigError, match="unknown"):
        specs_for(load_config("four_mode_linear"), only=["lqg", "nope"])


# ----------------------------------------------------------------------------- DP, one parametric mode
def test_dp_policy_switches_between_the_extreme_levels_on_the_sign_of_qp():
    """dE/dt = -D q p: the optimal policy stiffens the spring (top level) where q p > 0 and leaves
    it soft where q p < 0; intermediate levels never pay (the cost is linear in D within a step)."""
    cfg = load_config("single_mode_parametric")
    sol = dp.solve(cfg, 101)
    g, pol = sol["grid"], sol["policy"]
    Q, P = np.meshgrid(g, g, indexing="ij")
    E = 0.5 * (Q * Q + P * P)
    s2 = np.sin(2 * np.arctan2(P, Q))  # q p / E
    inner = (E > 0.02) & (E < 0.5)
    assert np.isin(pol[inner], [0, cfg.action.n_actions - 1]).mean() > 0.99
    assert (pol[inner & (s2 > 0.3)] == cfg.action.n_actions - 1).mean() > 0.99
    assert (pol[inner & (s2 < -0.3)] == 0).mean() > 0.99
    assert sol["lambda"] > 0


@pytest.mark.slow
def test_dp_value_converges_as_the_grid_is_refined():
    cfg = load_config("single_mode_parametric")
    lam = [dp.solve(cfg, n)["lambda"] for n in (101, 141, 201)]
    assert abs(lam[2] - lam[1]) < abs(lam[1] - lam[0]) or abs(lam[2] - lam[1]) < 0.002
    assert 0.1 < lam[2] < 0.14  # bang-bang reaches 0.125 in simulation (docs/results)


def test_dp_refuses_other_tasks():
    with pytest.raises(ConfigError, match="one mode"):
        dp.solve(load_config("four_mode_linear"))
    with pytest.raises(ConfigError, match="odd integer"):
        dp.solve(load_config("single_mode_parametric"), 100)


# ----------------------------------------------------------------------------- the tuned LQG (slow)
@pytest.mark.slow
def test_tuned_switching_lqg_cools_to_the_floor_from_a_thermal_start(build_fmu):
    """The tuning pipeline of optocool compare (cold damping, the LQG law, then the switching law,
    each tuned on the training seed) gives a law that reaches <= 0.197 quanta at t = 1000 on 1000
    training-seed trajectories (within 2 SE) and never heats: the mean energy stays below its
    thermal start at every recorded time and falls through the cool-down."""
    from optocool.controllers.tuning import TUNE_SEED, tune
    from optocool.rollout import ChunkPool, rollout

    cfg = load_config("four_mode_linear")
    fmu = build_fmu("four_mode_linear", 1000)
    tuned = {}
    with ChunkPool(2) as pool:
        for key in ("cold_damping", "lqg", "lqg_switching"):
            spec = CONTROLLERS[key]
            extra = spec.fixed(cfg, tuned) if spec.fixed else {}
            res = tune(
                cfg,
                lambda **pt: spec.make(cfg, **pt, **extra),  # noqa: B023 (used within the iteration)
                spec.params(cfg),
                start=spec.start(cfg, tuned) if spec.start else None,
                batch=1000,
                fmu_path=fmu,
                pool=pool,
            )
            tuned[key] = {**res.best, **extra}
        r = rollout(
            cfg, CONTROLLERS["lqg_switching"].make(cfg, **tuned["lqg_switching"]), 1000, 20000, 1000, TUNE_SEED,
            record_every=200, examples=0, fmu_path=fmu, pool=pool,
        )  # fmt: skip
    assert r.mean_total[-1] <= 0.197 + 2 * r.se_total[-1]
    assert np.all(r.mean_total[1:] < r.mean_total[0])
    assert np.all(np.diff(r.mean_total[: np.searchsorted(r.times, 50.0)]) < 0)
