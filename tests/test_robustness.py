"""A wrong model (issue 33): optocool.controllers.model_error, the compare's ``model``, the rollout's
settled-window statistics, and (slow) the robustness study end to end."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from optocool.config import ConfigError
from optocool.controllers.baselines import LinearFeedback
from optocool.controllers.model_error import ModelError, applies, model_task
from optocool.loading import load_config
from optocool.rollout import rollout
from optocool.studies import robustness as rb
from optocool.studies.evaluate import HOT_QUANTA_PER_MODE, steady_summary

LQG = {"rho": 0.04, "offset": 0.15, "gain": 2.5}


@pytest.fixture(scope="module")
def cfg():
    return load_config("four_mode_linear", ["eval.batch=40", "eval.trajectories=40", "eval.steps=600"])


def test_the_exact_model_is_the_plant_and_builds_the_exact_law(cfg):
    for e in (ModelError(), ModelError(draw=2, seed=7)):
        assert e.exact and e.apply(cfg.plant) is cfg.plant and model_task(cfg, e) is cfg
    a, b = LinearFeedback(cfg, **LQG), LinearFeedback(model_task(cfg, ModelError(draw=1)), **LQG)
    assert np.array_equal(a.K, b.K)


def test_frequency_errors_are_seeded_signs_per_mode_and_recorded(cfg):
    w = np.asarray(cfg.plant.omega)
    for d in (1e-3, 3e-2):
        for k in range(3):
            e = ModelError(delta=d, draw=k)
            model = e.apply(cfg.plant)
            s = e.signs(4)["omega"]
            assert set(s) <= {-1.0, 1.0}
            np.testing.assert_allclose(np.asarray(model.omega) / w - 1, s * d, rtol=1e-12)
            assert model.g == cfg.plant.g and model.detect == cfg.plant.detect and model.nbar == cfg.plant.nbar
            rec = e.to_dict(cfg.plant)
            assert rec["signs"]["omega"] == s.tolist() and rec["model"]["omega"] == list(model.omega)
            assert np.array_equal(ModelError(delta=d, draw=k).signs(4)["omega"], s)  # same seed, same draw
    patterns = {tuple(ModelError(delta=0.01, draw=k).signs(8)["omega"]) for k in range(3)}
    assert len(patterns) == 3  # the draws differ


def test_weight_errors_and_the_missing_mode(cfg):
    e = ModelError(coupling=0.2, detect=0.2, draw=1)
    m = e.apply(cfg.plant)
    s = e.signs(4)
    np.testing.assert_allclose(np.asarray(m.g), np.asarray(cfg.plant.g) * (1 + 0.2 * s["coupling"]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(m.detect), 1 + 0.2 * s["detect"], rtol=1e-12)
    assert m.omega == cfg.plant.omega
    # the paper's four modes: g = (0.3, 0.2, 0.4, 0.3), detect 1: the weakest is mode 2
    miss = ModelError(missing=1)
    assert miss.dropped(cfg.plant) == [1]
    m = miss.apply(cfg.plant)
    assert m.n_modes == 3 and m.omega == (1.0, 1.2, 0.6) and m.g == (0.3, 0.4, 0.3)
    assert not applies("full state", miss) and applies("observation", miss) and applies("full state", e)
    with pytest.raises(ConfigError, match="missing = 4: must be in"):
        ModelError(missing=4).apply(cfg.plant)
    for bad in ({"delta": -0.1}, {"delta": 1.0}, {"coupling": math.nan}, {"draw": -1}, {"missing": 1.5}):
        with pytest.raises(ConfigError, match="model error"):
            ModelError(**bad)


def test_the_fmu_runs_the_truth_and_the_law_the_model(cfg, tmp_path):
    """A model error changes the laws built on the model and nothing else: the model-free cold
    damping (tested on the same trajectories) is bit-identical, the LQG is not."""
    from optocool.studies.compare import compare

    fixed = {"cold_damping": {"gain": 1.7}, "lqg": LQG}
    kw = dict(only=["cold_damping", "lqg"], fixed=fixed, figures=False, progress=False, workers=1)
    exact = compare(cfg, out_dir=tmp_path / "a", **kw)["tasks"][0]["controllers"]
    wrong = compare(cfg, out_dir=tmp_path / "b", model=ModelError(delta=0.05), **kw)
    rows = wrong["tasks"][0]["controllers"]
    assert wrong["model"]["delta"] == 0.05 and len(wrong["model"]["signs"]["omega"]) == 4
    (cd_a,) = [v for k, v in exact.items() if k.startswith("cold damping")]
    (cd_b,) = [v for k, v in rows.items() if k.startswith("cold damping")]
    assert cd_a["final"] == cd_b["final"] and cd_a["steady"] == cd_b["steady"]
    (lq_a,) = [v for k, v in exact.items() if k.startswith("LQG")]
    (lq_b,) = [v for k, v in rows.items() if k.startswith("LQG")]
    assert lq_a["final"]["total"] != lq_b["final"]["total"]
    # a model without a mode: the full-state laws are left out (they read the true state)
    only = compare(cfg, out_dir=tmp_path / "c", model=ModelError(missing=1), **{**kw, "only": ["lqr", "lqg"]})
    assert [m["key"] for m in only["tasks"][0]["controllers"].values()] == ["lqg"]


def test_the_settled_window_is_the_time_average_of_the_recorded_energies(cfg):
    """Recording every step, the trajectories' settled means average to the mean of the recorded
    total energies over the second half's steps (k > steps / 2)."""
    from optocool.controllers.baselines import ColdDamping

    steps = 300
    r = rollout(cfg, ColdDamping(cfg, 1.7), 40, steps, 40, seed=5, record_every=1, progress=False)
    assert r.steady_energy.shape == (40,)
    k = np.arange(steps + 1)
    np.testing.assert_allclose(r.steady_energy.mean(), r.mean_total[2 * k > steps].mean(), rtol=1e-12)


def test_steady_summary_hot_share_and_the_others():
    x = np.array([0.1, 0.2, 0.3, 5.0, 0.4])  # one mode: threshold 1 quantum
    s = steady_summary(x, 1, (500.0, 1000.0))
    assert s["hot_threshold"] == HOT_QUANTA_PER_MODE
    assert s["hot_share"] == 0.2 and math.isclose(s["cold_mean"], 0.25)
    assert math.isclose(s["mean"], x.mean()) and math.isclose(s["se"], x.std(ddof=1) / math.sqrt(5))
    assert steady_summary(x, 8, (0, 1))["hot_share"] == 0.0  # 8 modes: 8 quanta
    assert steady_summary(np.zeros(0), 1, (0, 1)) is None


def test_the_study_grid_and_verdicts():
    table = rb.errors()
    assert list(table)[0] == "exact"
    deltas = [e.delta for e in table.values() if rb.kind(e) == "delta"]
    assert sorted(set(deltas)) == [d for d in rb.DELTAS if d > 0] and len(deltas) == rb.DRAWS * (len(rb.DELTAS) - 1)
    assert sum(rb.kind(e) == "weights" for e in table.values()) == rb.DRAWS
    assert [rb.kind(e) for e in table.values()].count("missing") == 1

    def row(error, key, e, se=0.001, learned=False, seeds=()):
        return {"task": "four_mode", "error": error, "key": key, "controller": key, "E_steady": e,
                "E_steady_se": se, "model_based": key in rb.MODEL_BASED, "learned": learned, "seeds": list(seeds)}  # fmt: skip

    rows = [
        row("exact", "cold_damping", 0.23),
        row("exact", "lqg", 0.19),
        row("exact", "learned", 0.20, learned=True, seeds=[0.199, 0.20, 0.201]),
        row("delta0.01_d0", "lqg", 0.40),
        row("delta0.01_d0", "kalman_lookahead", 0.35),
    ]
    v = {x["error"]: x for x in rb.verdicts(rows)}
    assert v["exact"]["vs_model_based"] == "loss" and v["exact"]["best_any"] == "lqg"
    assert v["delta0.01_d0"]["best_model_based"] == "kalman_lookahead"
    assert v["delta0.01_d0"]["best_any"] == "cold_damping"  # the model-free law holds at every error
    assert v["delta0.01_d0"]["vs_model_based"] == "win" and v["delta0.01_d0"]["vs_any"] == "win"
    assert v["delta0.01_d0"]["every_seed_below_model_based"]


def test_bad_arguments_are_one_line(tmp_path):
    for args, text in (
        (["--tasks", "five_mode"], "--tasks five_mode: unknown"),
        (["--errors", "delta7"], "--errors delta7: unknown"),
        (["--policy", "four_mode"], "must be TASK=RUN"),
        (["--policy", f"four_mode={tmp_path / 'nothing'}"], "no run folder"),
    ):
        p = subprocess.run(
            [sys.executable, "-m", "optocool.cli", "study", "robustness", "--out", str(tmp_path / "o"), *args],
            capture_output=True,
            text=True,
        )
        assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and text in p.stderr, p.stderr


@pytest.mark.slow
def test_a_tiny_study_end_to_end_and_resumed(tmp_path, monkeypatch):
    res = rb.robustness(out=tmp_path, budget="tiny", tasks=["four_mode"], names=["delta0.05_d0"], progress=False)
    assert set(res["points"]) == {"four_mode/exact", "four_mode/delta0.05_d0"}
    data = json.loads((tmp_path / rb.JSON).read_text())
    assert {r["error"] for r in data["rows"]} == {"exact", "delta0.05_d0"}
    exact = res["points"]["four_mode/exact"]
    wrong = [r for r in res["points"]["four_mode/delta0.05_d0"]["rows"] if r["key"] == "lqg_switching"]
    assert wrong and f"G = {exact['tuned']['cold_damping']['gain']:.3g}" in wrong[0]["controller"]

    import optocool.studies.compare as cmp

    monkeypatch.setattr(cmp, "compare", lambda *a, **k: pytest.fail("a finished point was recomputed"))
    again = rb.robustness(out=tmp_path, budget="tiny", tasks=["four_mode"], names=["delta0.05_d0"], progress=False)
    assert again["rows"] == res["rows"]


def test_the_progress_bar_of_a_point_names_the_point(tmp_path, monkeypatch):
    """issue 31 friction 7 for this study: its compare bar read 'compare four_mode_linear_fast task'."""
    import optocool.studies.compare as cmp

    seen = {}

    class Stop(Exception):
        pass

    def compare(cfg, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(cmp, "compare", compare)
    with pytest.raises(Stop):
        rb.run_point("four_mode", "delta0.05_d0", rb.errors()["delta0.05_d0"], tmp_path, "tiny", None, progress=False)
    assert seen["label"] == "robustness point four_mode/delta0.05_d0 (four_mode_linear, 4 modes)"
