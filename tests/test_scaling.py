"""The scaling study (issue 26, optocool.studies.scaling): the grid as configs, the rows, the
verdicts, resuming, and (slow) one tiny point end to end."""

from __future__ import annotations

import json
import math

import pytest

from optocool.controllers.limits import dark_modes
from optocool.studies import scaling as sc

ROW_KEYS = {
    "coupling",
    "N",
    "membrane",
    "observation",
    "imprecision",
    "backaction",
    "controller",
    "E_final",
    "E_final_se",
    "t_final",
    "E_200",
    "E_200_se",
    "E_500",
    "E_500_se",
    "t_cool_10x",
    "t_cool_100x",
    "settled",
    "seeds",
    "per_mode",
    "bound_full",
    "bound_observed",
}


def _find(points, **kw):
    return [p for p in points if all(p[k] == v for k, v in kw.items())]


def test_grid_is_the_issues():
    pts = sc.grid()
    names = [sc.point_name(p) for p in pts]
    assert len(set(names)) == len(names)
    lin = _find(pts, coupling="linear", observation="collective", membrane="rectangular")
    assert sorted(p["N"] for p in lin) == [1, 2, 4, 8, 16, 32]
    assert sorted(p["N"] for p in _find(pts, coupling="linear", membrane="square")) == [8, 16]
    assert sorted(p["N"] for p in _find(pts, coupling="quadratic")) == [1, 2, 4, 8]
    for n in (4, 16):
        noisy = _find(pts, observation="signal", N=n)
        plain = sorted(p["imprecision"] for p in noisy if p["backaction"] == 0)
        assert len(plain) >= 4 and plain[-1] / plain[0] >= 1e3
        (ql,) = [p for p in noisy if p["backaction"] > 0]
        assert math.isclose(ql["imprecision"] * ql["backaction"], 0.25)  # S S_F = 1/4: the quantum limit
    assert {sc.part(p) for p in pts} == set(sc.PARTS)


@pytest.mark.parametrize("budget", ["standard", "smoke", "full"])
def test_points_land_in_the_config(budget):
    for p in sc.grid():
        cfg = sc.point_config(p, budget)
        assert cfg.preset == "membrane"
        assert cfg.plant.n_modes == p["N"]
        assert cfg.plant.coupling == p["coupling"]
        assert cfg.policy.observation == p["observation"]
        assert cfg.plant.imprecision == p["imprecision"]
        assert cfg.plant.backaction == p["backaction"]
        w = cfg.plant.omega
        degenerate = any(w[i] == w[j] for i in range(len(w)) for j in range(i))
        assert degenerate == (p["membrane"] == "square" and p["N"] >= 3)
    smoke, full = sc.point_config(sc.grid()[2], "smoke"), sc.point_config(sc.grid()[2], "full")
    assert smoke.train.epochs < full.train.epochs and smoke.eval.trajectories < full.eval.trajectories


def test_standard_budget_is_the_default_and_what_a_point_records(tmp_path, monkeypatch):
    """The standard budget's settings are the point's config (and so its stamp): the test set of
    600 x 20000 steps (t = 1000), the recipe's 64 epochs, 3 seeds; tuning 300 trajectories to t = 250
    (N <= 8) or t = 500 (N >= 16, quadratic); every registry controller of the point."""
    import inspect

    assert inspect.signature(sc.scaling).parameters["budget"].default == sc.DEFAULT_BUDGET == "standard"
    from optocool.cli import parser

    assert parser().parse_args(["study", "scaling"]).budget == "standard"
    p4 = _find(sc.grid(), coupling="linear", N=4, observation="collective")[0]
    p16 = _find(sc.grid(), coupling="linear", N=16, observation="collective", membrane="rectangular")[0]
    q2 = _find(sc.grid(), coupling="quadratic", N=2)[0]
    cfg = sc.point_config(p4, "standard")
    assert (cfg.eval.trajectories, cfg.eval.steps, cfg.eval.seed) == (600, 20000, 12345)
    assert cfg.eval.steps * cfg.plant.dt == 1000.0 and cfg.train.epochs == 64
    assert sc.BUDGETS["standard"]["seeds"] == (0, 1, 2)
    assert sc.compare_settings(cfg, "standard") == {"tune_trajectories": 300, "tune_time": 250.0}
    assert sc.compare_settings(sc.point_config(p16, "standard"), "standard")["tune_time"] == 500.0
    assert sc.compare_settings(sc.point_config(q2, "standard"), "standard")["tune_time"] == 500.0
    # the controllers: every registry key that applies, by coupling
    from optocool.controllers.registry import specs_for

    for p in (p4, q2):
        c = sc.point_config(p, "standard")
        applies = {s.key for s in specs_for(c)} - {"lqr_continuous", "lqg_continuous"}
        assert applies <= set(sc.BUDGETS["standard"]["only"]), sc.point_name(p)
    # the stamp a point.json is reused by: the resolved config (settings) and the seeds, not the code
    st = sc._stamp(p4, "standard", [0, 1, 2])
    assert st["config"]["eval"]["trajectories"] == 600 and st["seeds"] == [0, 1, 2] and st["budget"] == "standard"


def test_rect_aspect_splits_its_lowest_32_modes_as_stated():
    from optocool_plant.params import membrane_modes

    w = [om for _, _, om in membrane_modes(32, sc.RECT_ASPECT)]
    gaps = [b - a for a, b in zip(w, w[1:])]
    assert min(gaps) == pytest.approx(sc.RECT_MIN_SPLITTING, abs=5e-5)
    w11 = [om for _, _, om in membrane_modes(32, 1.1)]
    assert min(b - a for a, b in zip(w11, w11[1:])) < 0.5 * min(gaps)  # the old aspect's near-degenerate pair


def test_settled_on_a_decaying_and_a_flat_series():
    import numpy as np

    from optocool.studies.evaluate import mean_se

    rng = np.random.default_rng(3)
    t = np.linspace(0, 1000, 101)
    flat = 2.0 + 0.0 * t
    decay = 2.0 + 50 * np.exp(-t / 400)  # still cooling at t = 500
    for series, want in ((flat, True), (decay, False)):
        samples = series[None, :] * rng.exponential(1.0, (600, t.size))  # 600 trajectories
        m, se = mean_se(samples)
        curve = {"times": t.tolist(), "mean_total": m.tolist(), "se_total": se.tolist()}
        metrics = {"final_time": 1000.0, "curve": curve, "final": {"total": m[-1], "total_se": se[-1]}}
        metrics["time_to_cool"] = {"10x": None, "100x": None}
        c = sc.cooldown(metrics)
        assert c["settled"] is want
        assert c["E_500"] == pytest.approx(m[50]) and c["E_200_se"] == pytest.approx(se[20])
    assert sc.settled(None, None, 1.0, 0.1) is None


def test_square_points_have_dark_modes_rectangular_none():
    for p in _find(sc.grid(), coupling="linear", observation="collective"):
        cfg = sc.point_config(p, "smoke")
        d = dark_modes(cfg.plant, cfg.policy.observation)["dark"]
        assert (d > 0) == (p["membrane"] == "square"), sc.point_name(p)


def test_unknown_point_and_budget_are_refused():
    from optocool.config import ConfigError

    with pytest.raises(ConfigError, match="unknown point"):
        sc.select_points(["linear_N3"])
    with pytest.raises(ConfigError, match="budget"):
        sc.point_config(sc.grid()[0], "huge")


def _metrics(e, se, n):
    return {"final": {"total": e, "total_se": se, "per_mode": [e / n] * n}}


def _fake_comparison(point, energies):
    n = point["N"]
    ctrls = {}
    for key, (e, se) in energies.items():
        ctrls[f"name of {key}"] = {"key": key, "information": "full state" if "lqr" in key else "observation"}
        ctrls[f"name of {key}"].update(_metrics(e, se, n))
    return {"tasks": [{"controllers": ctrls}]}


LIMITS = {"full_state": {"total": 0.1}, "observation": {"total": 0.15}}


def test_rows_schema_names_and_mapping():
    p = _find(sc.grid(), coupling="linear", N=4, observation="collective")[0]
    comp = _fake_comparison(
        p,
        {
            "no_feedback": (300.0, 5.0),
            "bang_bang": (1.0, 0.01),
            "cold_damping": (0.25, 0.002),
            "kalman_lookahead": (0.22, 0.002),
            "lqg": (0.20, 0.002),
            "lqg_continuous": (0.15, 0.002),  # the free drive: not the real actuator, never "LQG"
            "lqg_switching": (0.19, 0.002),
            "lqr": (0.16, 0.002),
            "lqr_switching": (0.17, 0.002),
        },
    )
    learned = [
        {"seed": s, "E_final": e, "E_final_se": 0.002, "per_mode": [e / 4] * 4} for s, e in enumerate((0.2, 0.21, 0.25))
    ]
    rows = sc.point_rows(p, LIMITS, comp, learned)
    assert [r["controller"] for r in rows] == [
        "no feedback",
        "bang-bang",
        "cold damping",
        "LQG",
        "LQR oracle",
        "learned",
    ]
    for r in rows:
        assert set(r) == ROW_KEYS
        assert r["bound_full"] == 0.1 and r["bound_observed"] == 0.15 and len(r["per_mode"]) == 4
    by = {r["controller"]: r for r in rows}
    assert by["LQG"]["E_final"] == 0.19  # the best quantised observation-limited LQ law
    assert by["LQR oracle"]["E_final"] == 0.16
    assert by["learned"]["E_final"] == 0.21 and by["learned"]["seeds"] == [0.2, 0.21, 0.25]
    assert by["cold damping"]["seeds"] == []
    json.dumps(rows)


def test_quadratic_rows_have_no_lq_and_no_bounds():
    p = _find(sc.grid(), coupling="quadratic", N=2)[0]
    comp = _fake_comparison(
        p,
        {
            "no_feedback": (300.0, 5.0),
            "bang_bang": (10.0, 0.1),
            "cold_damping": (20.0, 0.2),
            "phase_switch": (9.0, 0.1),
            "kalman_lookahead": (8.0, 0.1),  # Kalman + energy descent: no LQ law, its own row
            "lqg": (7.0, 0.1),  # (a linear law: never a row of a quadratic point)
        },
    )
    rows = sc.point_rows(p, {"parametric": {"total": 1.0}}, comp, [])
    names = ["no feedback", "bang-bang", "cold damping", "phase switching", "Kalman descent"]
    assert [r["controller"] for r in rows] == names
    assert all(r["bound_full"] is None and r["bound_observed"] is None for r in rows)
    assert "lqg" not in sc.row_keys("quadratic") and "phase_switch" not in sc.row_keys("linear")
    by = {r["controller"]: r for r in rows}
    assert by["Kalman descent"]["E_final"] == 8.0 and by["phase switching"]["E_final"] == 9.0


def test_verdict_against_the_best_baseline_of_the_same_information():
    base = dict(
        coupling="linear", N=4, membrane="rectangular", observation="collective", imprecision=0.0, backaction=0.0
    )

    def rows(learned, lqg=(0.20, 0.002), lqr=(0.10, 0.001)):
        out = [{**base, "controller": "cold damping", "E_final": 0.25, "E_final_se": 0.002, "seeds": []}]
        out.append({**base, "controller": "LQG", "E_final": lqg[0], "E_final_se": lqg[1], "seeds": []})
        out.append({**base, "controller": "LQR oracle", "E_final": lqr[0], "E_final_se": lqr[1], "seeds": []})
        if learned is not None:
            out.append({**base, "controller": "learned", "E_final": learned, "E_final_se": 0.002, "seeds": [learned]})
        return out

    # the full-state oracle (0.10) is never the yardstick of an observation-limited policy
    v = sc.verdict_of(rows(0.19))
    assert v["against"] == "LQG" and v["verdict"] == "win"
    assert sc.verdict_of(rows(0.2 + 2 * math.hypot(0.002, 0.002) * 0.99))["verdict"] == "tie"
    assert sc.verdict_of(rows(0.2 + 2 * math.hypot(0.002, 0.002) * 1.01))["verdict"] == "loss"
    assert sc.verdict_of(rows(0.24, lqg=(0.30, 0.002)))["against"] == "cold damping"
    assert sc.verdict_of(rows(None)) is None


def test_a_finished_point_is_not_recomputed(tmp_path, monkeypatch):
    calls = {"bounds": 0, "baselines": 0, "learned": 0}
    points = ["linear_N1_rectangular", "linear_N2_rectangular"]
    labels = []  # what the compare's progress bar names: the point (was "four_mode_linear_fast task")

    def bounds(cfg):
        calls["bounds"] += 1
        return LIMITS

    def baselines(cfg, out_dir, budget, progress, label=None):
        calls["baselines"] += 1
        labels.append(label)
        p = {"N": cfg.plant.n_modes}
        return _fake_comparison(p, {"no_feedback": (3.0, 0.1), "cold_damping": (0.3, 0.01), "lqg": (0.2, 0.01)})

    def learned(point, budget, seeds, out_dir, address, num_cpus, progress):
        calls["learned"] += 1
        return [{"seed": s, "E_final": 0.2, "E_final_se": 0.01, "per_mode": [0.2]} for s in seeds]

    monkeypatch.setattr(sc, "compute_bounds", bounds)
    monkeypatch.setattr(sc, "compute_baselines", baselines)
    monkeypatch.setattr(sc, "compute_learned", learned)
    res = sc.scaling(tmp_path, seeds=[0, 1], points=points, budget="smoke", progress=False, figures=False)
    assert calls == {"bounds": 2, "baselines": 2, "learned": 2}
    assert labels == [
        "point linear_N1_rectangular (membrane, 1 mode)",
        "point linear_N2_rectangular (membrane, 2 modes)",
    ]
    rows = json.loads((tmp_path / sc.JSON).read_text())
    assert rows == res["rows"] and len(rows) == 2 * 4  # no feedback, cold damping, LQG, learned per point
    assert (tmp_path / sc.MARKDOWN).is_file()
    sc.scaling(tmp_path, seeds=[0, 1], points=points, budget="smoke", progress=False, figures=False)
    assert calls == {"bounds": 2, "baselines": 2, "learned": 2}  # nothing recomputed
    sc.scaling(tmp_path, seeds=[0, 1, 2], points=points[:1], budget="smoke", progress=False, figures=False)
    assert calls == {"bounds": 3, "baselines": 3, "learned": 3}  # other seeds: that point again
    # the other point's finished rows are kept in scaling.json
    assert {r["N"] for r in json.loads((tmp_path / sc.JSON).read_text())} == {1, 2}
    # a seed that failed (no record) makes the point unfinished: the next run tries it again
    monkeypatch.setattr(sc, "compute_learned", lambda point, budget, seeds, *a: learned(point, budget, seeds[:1], *a))
    sc.scaling(tmp_path, seeds=[5, 6], points=points[:1], budget="smoke", progress=False, figures=False)
    sc.scaling(tmp_path, seeds=[5, 6], points=points[:1], budget="smoke", progress=False, figures=False)
    assert calls["learned"] == 5
    monkeypatch.setattr(sc, "compute_learned", learned)
    # another budget in the same folder: its own points only, never mixed into the tables
    res = sc.scaling(tmp_path, seeds=[0], points=points[1:], budget="tiny", progress=False, figures=False)
    assert calls["baselines"] == 6 and {r["N"] for r in res["rows"]} == {2}


def test_markdown_and_figure_from_rows(tmp_path):
    p = _find(sc.grid(), coupling="linear", N=4, observation="collective")[0]
    comp = _fake_comparison(p, {"no_feedback": (300.0, 5.0), "cold_damping": (0.25, 0.002), "lqg": (0.2, 0.002)})
    learned = [{"seed": 0, "E_final": 0.18, "E_final_se": 0.002, "per_mode": [0.045] * 4}]
    rows = sc.point_rows(p, LIMITS, comp, learned)
    md = sc.markdown(rows, {sc.point_name(p): {"wall_time_s": {"total": 12.0}}}, budget="smoke", seeds=[0])
    assert "smoke" in md and "| 4 |" in md and "win" in md
    (path,) = sc.plot(rows, tmp_path)
    assert path.is_file() and path.stat().st_size > 1000


def test_cli_has_the_study_command():
    from optocool.cli import parser

    a = parser().parse_args(
        ["study", "scaling", "--out", "x", "--seeds", "0", "--budget", "smoke", "--points", "linear_N1_rectangular"]
    )
    assert a.out == "x" and a.seeds == [0] and a.budget == "smoke" and a.points == ["linear_N1_rectangular"]


@pytest.mark.slow
def test_one_tiny_point_end_to_end(tmp_path):
    """One mode, two epochs, a few trajectories, through the Ray sweep and the registry compare."""
    res = sc.scaling(tmp_path, seeds=[0], points=["linear_N1_rectangular"], budget="tiny", progress=False)
    names = [r["controller"] for r in res["rows"]]
    assert names == ["no feedback", "bang-bang", "cold damping", "LQG", "LQR oracle", "learned"]
    for r in res["rows"]:
        assert r["E_final"] > 0 and math.isfinite(r["E_final_se"])
        assert r["E_200"] is None and r["t_final"] == 20.0 and r["E_500"] is None and r["settled"] is None
    rec = json.loads((tmp_path / "points" / "linear_N1_rectangular" / sc.POINT_FILE).read_text())
    assert rec["cpu_s"]["baselines"] > 0 and rec["cpu_s"]["learned"] > 0 and rec["wall_time_s"]["total"] > 0
    assert (tmp_path / "scaling_vs_N.png").is_file()


def test_a_stamp_survives_code_changes_that_keep_the_results():
    """The stamp is the point's resolved settings and seeds: a key added since (at its default), the
    config's name and the worker counts do not invalidate a finished point; a changed setting, seed
    list or budget does."""
    p = _find(sc.grid(), coupling="linear", N=4, observation="collective")[0]
    cfg = sc.point_config(p, "standard")
    st = json.loads(json.dumps(sc._stamp(p, "standard", [0, 1, 2])))
    assert sc.same_stamp(st, st, cfg)
    older = json.loads(json.dumps(st))
    del older["config"]["train"]["lr_final_factor"]  # a key the code added later, at its default
    older["config"]["name"] = "another name"
    older["config"]["eval"]["workers"] = 7
    assert sc.same_stamp(older, st, cfg)
    changed = json.loads(json.dumps(st))
    changed["config"]["eval"]["trajectories"] = 601
    assert not sc.same_stamp(changed, st, cfg)
    assert not sc.same_stamp({**st, "seeds": [0, 1]}, st, cfg)
    assert not sc.same_stamp({**st, "budget": "full"}, st, cfg)
    assert not sc.same_stamp({**st, "config": [1, 2]}, st, cfg) and not sc.same_stamp("abc", st, cfg)


def test_hand_edited_point_files_are_ignored_not_a_traceback(tmp_path):
    """A point.json that is not the study's (a list, rows that are not rows, a row without a key)
    is not tabulated and the point counts as unfinished."""
    pdir = tmp_path / "points" / "linear_N1_rectangular"
    pdir.mkdir(parents=True)
    for text in (
        "[1, 2]",
        '{"rows": "abc", "stamp": {}}',
        '{"rows": [{"coupling": "linear"}], "stamp": {"budget": "smoke"}}',
    ):
        (pdir / sc.POINT_FILE).write_text(text)
        assert sc._finished(tmp_path, "smoke") == {}
        res = sc.write_results(tmp_path, "smoke", [0], figures=False)
        assert res["rows"] == []


def test_preconditions_before_any_work(tmp_path, monkeypatch):
    """Bad seeds, --num-cpus or a missing Ray stop the study before a bound or a baseline is computed;
    a second study on the same --out is refused while the first holds it."""
    from optocool.config import ConfigError
    from optocool.training.runfolder import RunLock

    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(sc, "compute_bounds", boom)
    for kw, msg in (({"seeds": [-1]}, "--seeds"), ({"seeds": [1, 1]}, "twice"), ({"num_cpus": 0}, "--num-cpus")):
        with pytest.raises(ConfigError, match=msg):
            sc.scaling(tmp_path / "a", budget="tiny", progress=False, figures=False, **kw)
    with RunLock(tmp_path / "c"):
        with pytest.raises(ConfigError, match="another optocool study"):
            sc.scaling(tmp_path / "c", budget="tiny", seeds=[0], progress=False, figures=False)
    # last, so that the teardown puts back the very module Ray was (deleting it and importing Ray
    # again left a second 'ray' without its submodules' attributes: Ray's atexit shutdown then
    # failed at the end of the suite with "module 'ray' has no attribute 'actor'")
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # Ray not installed
    with pytest.raises(ConfigError, match="Ray"):
        sc.scaling(tmp_path / "b", budget="tiny", progress=False, figures=False)


def test_the_warm_start_row_fine_tunes_from_the_best_observation_limited_baseline(tmp_path, monkeypatch):
    """--warm-start: the teacher is the point's best baseline seeing the observation (not the
    full-state LQR, not the free drive), with its tuned parameters; its row and verdict are the
    'learned, from the best baseline' ones; a finished point is not recomputed."""
    energies = {"no_feedback": (3.0, 0.1), "cold_damping": (0.3, 0.01), "lqg": (0.2, 0.01), "lqr": (0.1, 0.01)}
    calls = []

    def baselines(cfg, out_dir, budget, progress, label=None):
        comp = _fake_comparison({"N": cfg.plant.n_modes}, energies)
        comp["tasks"][0]["tuning"] = {"lqg": {"best": {"rho": 0.02, "offset": 0.2}}, "lqr": {"best": {"rho": 0.5}}}
        return comp

    def learned(point, budget, seeds, out_dir, address, num_cpus, progress, extra=()):
        calls.append(list(extra))
        e = 0.18 if extra else 0.25
        return [{"seed": s, "E_final": e + 0.001 * s, "E_final_se": 0.01, "per_mode": [e]} for s in seeds]

    monkeypatch.setattr(sc, "compute_bounds", lambda cfg: LIMITS)
    monkeypatch.setattr(sc, "compute_baselines", baselines)
    monkeypatch.setattr(sc, "compute_learned", learned)
    kw = dict(seeds=[0, 1], points=["linear_N1_rectangular"], budget="smoke", progress=False, figures=False)
    sc.scaling(tmp_path, **kw)
    assert calls == [[]]  # off by default: the from-scratch recipe only
    res = sc.scaling(tmp_path, warm_start=True, **kw)
    import tomllib

    teacher, params = calls[-1]
    assert teacher == 'train.teacher="lqg"' and params.startswith("train.teacher_params=")
    assert json.loads(tomllib.loads("x = " + params.split("=", 1)[1])["x"]) == {"rho": 0.02, "offset": 0.2}
    rows = {r["controller"]: r for r in res["rows"]}
    assert rows[sc.WARM_ROW]["seeds"] == [0.18, 0.181] and rows["learned"]["E_final"] == pytest.approx(0.2505)
    rec = next(iter(res["points"].values()))
    assert rec["teacher"] == {"key": "lqg", "params": {"rho": 0.02, "offset": 0.2}} and rec["warm_done"] == 2
    assert sc.verdict_of(res["rows"], sc.WARM_ROW)["against"] == "LQG"
    assert "from the best baseline: " in (tmp_path / sc.MARKDOWN).read_text()
    n = len(calls)
    sc.scaling(tmp_path, warm_start=True, **kw)
    sc.scaling(tmp_path, **kw)  # a point with the warm row is finished for a run without it too
    assert len(calls) == n
    from optocool.cli import parser

    assert parser().parse_args(["study", "scaling", "--warm-start"]).warm_start is True
