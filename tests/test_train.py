"""REINFORCE through the FMU: learning, checkpoints, bit-identical resume, run-folder errors."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import optocool.training.reinforce as reinforce_mod
from optocool.config import default_config
from optocool.fmi import FMUError
from optocool.training.checkpoint import CheckpointError, load_policy
from optocool.training.engine import CURVE_COLUMNS, train

B = 16


def small_cfg(**train_kw):
    cfg = default_config("four_mode_linear")
    return replace(cfg, train=replace(cfg.train, batch=B, **train_kw))


@pytest.fixture(scope="module")
def fmu16(build_fmu):
    return build_fmu("four_mode_linear", B)


RESUME_KW = dict(steps=100, epochs=6, checkpoint_every=3, seed=7)


@pytest.fixture(scope="module")
def straight_run(fmu16, tmp_path_factory):
    """6 uninterrupted epochs (checkpoints at 3 and 6)."""
    d = tmp_path_factory.mktemp("straight")
    out = train(small_cfg(**RESUME_KW), d, progress=False, fmu_path=fmu16)
    return d, out


def read_curve(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return [{k: float(v) for k, v in r.items()} for r in rows]


def test_training_raises_the_mean_return(fmu16, tmp_path):
    # energy-drop reward R = E_0 - E_T, batch return baseline, normalised advantages, lr 1e-2: the random
    # initial policy heats (R < 0); after 30 updates it cools. Seeds 0-3 give z = 7.6-10.6.
    cfg = small_cfg(
        steps=300, epochs=30, lr=1e-2, reward="energy_drop", return_baseline="batch", normalize_advantages=True, seed=0
    )
    h = train(cfg, tmp_path / "run", progress=False, fmu_path=fmu16)["history"]
    R = np.array([x["mean_return"] for x in h])
    S = np.array([x["std_return"] for x in h])
    k = 5
    rise = R[-k:].mean() - R[:k].mean()
    # standard error of the difference of two means of k independent epoch means (B trajectories each)
    se = np.sqrt((S[:k] ** 2).sum() / B + (S[-k:] ** 2).sum() / B) / k
    assert R[:k].mean() < 0, "the untrained random policy should heat the modes"
    assert rise > 4 * se, f"mean return rose by {rise:.3g}, standard error {se:.3g}"
    # the energy the returns are computed from went down too
    ET = np.array([x["mean_final_energy"] for x in h])
    assert ET[-k:].mean() < ET[:k].mean()


def test_resume_after_a_kill_is_bit_identical(straight_run, fmu16, tmp_path, monkeypatch):
    d_straight, out_straight = straight_run
    d = tmp_path / "killed"
    cfg = small_cfg(**RESUME_KW)
    # kill the run in epoch 5: the checkpoint holds epoch 3, the curve already has epoch 4
    real = reinforce_mod.step_rewards
    calls = {"n": 0}

    def dying(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(reinforce_mod, "step_rewards", dying)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, d, progress=False, fmu_path=fmu16)
    monkeypatch.setattr(reinforce_mod, "step_rewards", real)
    assert [r["epoch"] for r in read_curve(d / "learning_curve.csv")] == [1, 2, 3, 4]
    assert torch.load(d / "checkpoint.pt", weights_only=True)["epoch"] == 3

    out = train(cfg, d, resume=True, progress=False, fmu_path=fmu16)
    _, pol_a, ck_a = load_policy(d_straight)
    _, pol_b, ck_b = load_policy(d)
    sa, sb = pol_a.state_dict(), pol_b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    for ga, gb in zip(ck_a["optimizer"]["state"].values(), ck_b["optimizer"]["state"].values()):
        assert torch.equal(ga["exp_avg"], gb["exp_avg"]) and torch.equal(ga["exp_avg_sq"], gb["exp_avg_sq"])
    assert torch.equal(ck_a["rng"]["torch"], ck_b["rng"]["torch"])
    assert ck_a["rng"]["numpy"] == ck_b["rng"]["numpy"]
    # identical learning curves (every column but the wall-clock time)
    ca, cb = read_curve(d_straight / "learning_curve.csv"), read_curve(d / "learning_curve.csv")
    assert len(ca) == len(cb) == 6
    for ra, rb in zip(ca, cb):
        for c in CURVE_COLUMNS:
            if c != "wall_time":
                assert ra[c] == rb[c], (c, ra["epoch"])
    assert [x["mean_return"] for x in out["history"]] == [x["mean_return"] for x in out_straight["history"]]


def test_checkpoint_loads_with_weights_only(straight_run):
    d, out = straight_run
    ck = torch.load(d / "checkpoint.pt", weights_only=True)
    assert ck["epoch"] == 6 and len(ck["history"]) == 6
    assert set(ck) >= {"format", "config", "epoch", "policy", "optimizer", "return_baseline", "rng", "history"}
    # paper return baseline state: the sum of the 6 epochs' mean returns
    assert ck["return_baseline"]["count"] == 6
    assert ck["return_baseline"]["sum"] == pytest.approx(sum(h["mean_return"] for h in out["history"]), rel=1e-12)
    # epoch n's return baseline is the mean of epochs 1..n-1 (0 at the first)
    R = [h["mean_return"] for h in out["history"]]
    b = [h["return_baseline"] for h in out["history"]]
    assert b == pytest.approx([0.0] + [np.mean(R[:n]) for n in range(1, 6)])
    assert json.loads((d / "config.json").read_text()) == small_cfg(**RESUME_KW).to_dict()
    assert any((d / "tb").iterdir())


def test_resume_with_a_different_config_names_the_keys(straight_run, fmu16):
    d, _ = straight_run
    cfg = small_cfg(**{**RESUME_KW, "lr": 1e-3})
    with pytest.raises(CheckpointError, match=r"train\.lr .*another --run-dir") as e:
        train(cfg, d, resume=True, progress=False, fmu_path=fmu16)
    assert "\n" not in str(e.value)


def test_fresh_run_never_overwrites_a_checkpoint(straight_run, fmu16):
    d, _ = straight_run
    before = (d / "checkpoint.pt").read_bytes()
    with pytest.raises(CheckpointError, match="--resume or train into another --run-dir"):
        train(small_cfg(**RESUME_KW), d, progress=False, fmu_path=fmu16)
    assert (d / "checkpoint.pt").read_bytes() == before


def test_resume_without_checkpoint_and_missing_fmu(tmp_path, fmu16):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(small_cfg(**RESUME_KW), tmp_path / "empty", resume=True, progress=False, fmu_path=fmu16)
    with pytest.raises(FMUError, match="build-fmu --preset four_mode_linear --batch 16"):
        train(small_cfg(**RESUME_KW), tmp_path / "nofmu", progress=False, fmu_path=tmp_path / "missing.fmu")
    assert not (tmp_path / "nofmu").exists()


def test_rollout_forward_matches_the_policy_bit_for_bit():
    from optocool.policy import DenseForward, Policy

    torch.manual_seed(0)
    pol = Policy(2, (100, 100), 11)
    fwd = DenseForward(pol.net, 80, torch.device("cpu"))
    x = torch.randn(80, 2)
    x0 = x.clone()
    with torch.no_grad():
        assert torch.equal(fwd(x), pol(x))
        assert torch.equal(x, x0)  # the input is not modified
        for p in pol.parameters():  # in-place updates (Adam) are followed
            p.mul_(1.5)
        assert torch.equal(fwd(x), pol(x))


def test_worker_processes_give_the_same_weights(fmu16, build_fmu, tmp_path):
    # train.workers = 2 steps the batch in two FMU processes of B/2 each: the same run bit for bit
    states = []
    for w, fmu in ((1, fmu16), (2, build_fmu("four_mode_linear", B // 2))):
        train(small_cfg(steps=50, epochs=2, workers=w), tmp_path / f"w{w}", progress=False, fmu_path=fmu)
        states.append(load_policy(tmp_path / f"w{w}")[1].state_dict())
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_a_run_written_before_the_return_baseline_rename_resumes(straight_run, fmu16, tmp_path):
    # old name of the REINFORCE return baseline: "baseline" (config key train.baseline, checkpoint key,
    # history records, learning_curve.csv column); such a run resumes with its return baseline state
    from optocool.studies.plots import read_learning_curve
    from optocool.training.checkpoint import load_checkpoint, save_checkpoint

    d_straight, out_straight = straight_run
    d = tmp_path / "old"
    ck = load_checkpoint(d_straight / "checkpoint.pt")
    old = {k: v for k, v in ck.items() if k not in ("format", "checksum", "return_baseline")}
    old["baseline"] = ck["return_baseline"]
    old["history"] = [{("baseline" if k == "return_baseline" else k): v for k, v in h.items()} for h in ck["history"]]
    old["config"] = json.loads(json.dumps(ck["config"]))
    old["config"]["train"]["baseline"] = old["config"]["train"].pop("return_baseline")
    save_checkpoint(d / "checkpoint.pt", old)
    text = (d_straight / "learning_curve.csv").read_text()
    assert text.startswith("epoch,") and ",return_baseline," in text.splitlines()[0]
    (d / "learning_curve.csv").write_text(text.replace(",return_baseline,", ",baseline,", 1))
    c = read_learning_curve(d / "learning_curve.csv")
    assert "baseline" not in c and c["return_baseline"].tolist() == pytest.approx(
        [h["return_baseline"] for h in out_straight["history"]]
    )

    out = train(small_cfg(**{**RESUME_KW, "epochs": 7}), d, resume=True, progress=False, fmu_path=fmu16)
    R = [h["mean_return"] for h in out["history"]]
    assert len(R) == 7 and R[:6] == [h["mean_return"] for h in out_straight["history"]]
    # epoch 7's return baseline is the mean of epochs 1..6: the old checkpoint's state was carried over
    assert out["history"][6]["return_baseline"] == pytest.approx(np.mean(R[:6]), rel=1e-12)
    rows = read_curve(d / "learning_curve.csv")
    assert len(rows) == 7 and "return_baseline" in rows[0] and "baseline" not in rows[0]
    assert rows[6]["return_baseline"] == pytest.approx(np.mean(R[:6]), rel=1e-12)


def test_a_checkpoint_without_the_algorithms_state_cannot_resume(straight_run, fmu16, tmp_path):
    # the one-line CheckpointError, not an error of the clean-up (the validation env not yet opened)
    from optocool.training.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(straight_run[0] / "checkpoint.pt")
    save_checkpoint(tmp_path / "checkpoint.pt", {k: v for k, v in ck.items() if k != "return_baseline"})
    with pytest.raises(CheckpointError, match=r"cannot resume .*KeyError: 'return_baseline' \(delete the run"):
        train(small_cfg(**{**RESUME_KW, "epochs": 7}), tmp_path, resume=True, progress=False, fmu_path=fmu16)


def test_the_algorithm_table_is_what_the_config_accepts_and_the_engine_builds(monkeypatch):
    """One table (optocool.algorithms.ALGORITHMS): a class registered there (register_algorithm) is
    a valid train.algorithm and the engine's class; every row's class implements the Algorithm protocol."""
    from optocool import algorithms
    from optocool.config import ConfigError
    from optocool.loading import config_from_dict
    from optocool.policy import make_policy
    from optocool.training.engine import algorithm_class
    from optocool.training.ppo import PPO

    assert {n: algorithm_class(n) for n in algorithms.ALGORITHMS} == {"reinforce": reinforce_mod.Reinforce, "ppo": PPO}
    for name in algorithms.ALGORITHMS:
        cfg = config_from_dict({"train": {"algorithm": name, "batch": 4, "steps": 8}})
        algo = algorithm_class(name)(cfg, make_policy(cfg, 2), torch.device("cpu"))
        assert isinstance(algo, algorithms.Algorithm) and isinstance(algo.needs_state, bool)
    with pytest.raises(ConfigError, match=r"train.algorithm = 'twin': must be 'reinforce' or 'ppo'"):
        config_from_dict({"train": {"algorithm": "twin"}})
    monkeypatch.setitem(algorithms.ALGORITHMS, "twin", None)  # the row is removed after the test
    algorithms.register_algorithm("twin", reinforce_mod.Reinforce)
    with pytest.raises(ValueError, match="already Reinforce"):
        algorithms.register_algorithm("twin", PPO)
    with pytest.raises(TypeError, match="must be a class with needs_state"):
        algorithms.register_algorithm("thing", object)
    assert config_from_dict({"train": {"algorithm": "twin"}}).train.algorithm == "twin"
    assert algorithm_class("twin") is reinforce_mod.Reinforce
