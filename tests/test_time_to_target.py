"""The time-to-target benchmark's parser (benchmarks/time_to_target.py) on synthetic learning curves."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("time_to_target", ROOT / "benchmarks" / "time_to_target.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_time_to_target_is_the_first_checkpoint_below_the_threshold():
    ttt = _bench()
    # E(t) = 0.19 + 400 exp(-t / 10) sampled every 7 s: below 0.2414 for t > t* = 10 ln(400 / 0.0514)
    t = np.arange(0.0, 300.0, 7.0)
    E = 0.19 + 400 * np.exp(-t / 10)
    t_star = 10 * math.log(400 / (0.2414 - 0.19))
    expect = t[t > t_star][0]
    curve = list(zip(t, E))
    assert ttt.time_to_target(curve, 0.2414) == expect
    assert expect - 7 < t_star < expect
    # the order of the points does not matter; a later bump above does not move the first crossing
    bumped = [(w, e + (1.0 if w == expect + 14 else 0.0)) for w, e in curve[::-1]]
    assert ttt.time_to_target(bumped, 0.2414) == expect
    # never below the floor 0.19: None; a NaN (diverged) point never counts as below
    assert ttt.time_to_target(curve, 0.19) is None
    assert ttt.time_to_target([(1.0, float("nan")), (2.0, 0.1)], 0.2) == 2.0
    # medians over seeds: None as soon as one seed never reached the target
    assert ttt.median_or_none([3.0, 1.0, 2.0]) == 2.0
    assert ttt.median_or_none([3.0, None, 2.0]) is None


def test_snapshots_are_taken_at_the_first_epoch_past_each_checkpoint_and_at_the_end():
    ttt = _bench()
    import torch

    net = torch.nn.Linear(2, 1)
    snaps = ttt.Snapshots(every_s=10.0, total_epochs=8)
    walls = [4.0, 9.0, 12.0, 14.0, 35.0, 38.0, 41.0, 43.0]
    for k, w in enumerate(walls, 1):
        with torch.no_grad():
            net.weight.fill_(k)  # the snapshot holds a copy, not a view of the live weights
        snaps(k, net, {"wall_time": w})
    assert [(w, ep) for w, ep, _ in snaps.items] == [(12.0, 3), (35.0, 5), (41.0, 7), (43.0, 8)]
    assert [float(s["weight"][0, 0]) for _, _, s in snaps.items] == [3.0, 5.0, 7.0, 8.0]


def test_a_finished_training_is_kept_and_re_evaluated_not_retrained(build_fmu, tmp_path, monkeypatch):
    import argparse

    from optocool.loading import load_config

    ttt = _bench()
    monkeypatch.setattr(ttt, "ensure_fmu", lambda cfg, B, quiet=True: build_fmu("four_mode_linear", B))
    over = ["train.epochs=2", "train.batch=16", "train.steps=40", "policy.hidden=[8,8]", "train.validate_every=0"]
    cfg = load_config("four_mode_linear_fast", overrides=over)
    args = argparse.Namespace(
        checkpoint_s=1e9, every_epoch=True, val_trajectories=16, val_steps=40, lqg=0.2, final_target=0.2, fresh=False
    )
    first = ttt.one_seed(cfg, 3, args, tmp_path)
    assert (tmp_path / "seed3" / ttt.SNAPSHOTS).is_file()
    trained = []
    monkeypatch.setattr(ttt, "train", lambda *a, **k: trained.append(1) or pytest.fail("retrained"))
    again = ttt.one_seed(cfg, 3, args, tmp_path)
    assert not trained and again["_curve"] == first["_curve"] and again["_wall_s"] == first["_wall_s"]
    # another config (or --fresh) trains anew
    monkeypatch.setattr(ttt, "train", lambda *a, **k: trained.append(1) or {"history": []})
    with pytest.raises(IndexError):  # the stub training returns no snapshots
        ttt.one_seed(load_config("four_mode_linear_fast", overrides=[*over, "train.lr=2e-3"]), 3, args, tmp_path)
    assert trained == [1]
