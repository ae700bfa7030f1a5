"""optocool.training.guard: the finiteness guard names what diverged, evaluate refuses a non-finite
policy, and a training stops at the first non-finite loss keeping the last checkpoint (issue 12)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import checkpoint_payload, one_line_error, policy_and_adam, policy_loss, run_cli, tiny_training_config
from optocool.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from optocool.training.guard import NonFiniteError, check_finite, check_finite_policy


# ----------------------------------------------------------------------------- finiteness guard
def test_check_finite_passes_a_sane_update_and_names_what_diverged():
    _, pol, opt = policy_and_adam(1e-3)
    loss = policy_loss(pol)
    loss.backward()
    opt.step()
    check_finite(loss, pol, opt, epoch=1)  # nothing raised
    with pytest.raises(NonFiniteError, match=r"epoch 4: the loss became non-finite \(= nan\).*epoch 3\) is kept"):
        check_finite(torch.tensor(float("nan")), pol, opt, epoch=4, last_good=3)
    pol.net[2].weight.grad[0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match=r"the gradient of net.2.weight became non-finite \(0 nan, 1 inf"):
        check_finite(loss, pol, opt)
    pol.net[2].weight.grad[0, 0] = 0.0
    opt.state[pol.net[0].bias]["exp_avg_sq"][5] = float("nan")
    with pytest.raises(NonFiniteError, match="the optimizer state exp_avg_sq of net.0.bias"):
        check_finite(loss, pol, opt)


def test_check_finite_catches_a_huge_learning_rate():
    # lr = 1e30 (now refused by the config, here forced): after one Adam step the weights are ~1e30
    # and the next forward overflows; the guard stops at the first non-finite item
    _, pol, opt = policy_and_adam(1e30)
    for _ in range(3):
        opt.zero_grad()
        loss = policy_loss(pol)
        loss.backward()
        opt.step()
        if not all(torch.isfinite(p).all() for p in pol.parameters()) or not torch.isfinite(loss):
            break
    with pytest.raises(NonFiniteError, match="became non-finite"):
        check_finite(loss, pol, opt)
    with pytest.raises(NonFiniteError, match="is not finite"):
        check_finite_policy(pol, "x.pt")


def test_evaluate_refuses_a_non_finite_policy(tmp_path, capsys):
    from optocool.studies.evaluate import evaluate

    cfg, pol, opt = policy_and_adam(1e-3)
    with torch.no_grad():
        pol.net[0].weight[1, 1] = float("nan")
    run_dir = tmp_path / "diverged"
    save_checkpoint(run_dir / "checkpoint.pt", checkpoint_payload(cfg, pol, opt))
    with pytest.raises(CheckpointError, match=r"the policy weight net.0.weight is not finite \(1 nan"):
        evaluate(run_dir, progress=False, fmu_path=tmp_path / "unused.fmu")
    assert "training diverged" in one_line_error(*run_cli(capsys, "evaluate", run_dir))
    assert not (run_dir / "metrics.json").exists()


# ----------------------------------------------------------------------------- the trainer, once wired
def test_training_stops_at_the_first_non_finite_loss_keeping_the_last_checkpoint(fmu8, tmp_path, monkeypatch):
    import optocool.training.engine as engine
    import optocool.training.reinforce as reinforce

    real, calls = reinforce.step_rewards, {"n": 0}

    def nan_at_epoch_3(*a, **kw):
        calls["n"] += 1
        r = real(*a, **kw)
        return r * np.nan if calls["n"] == 3 else r

    monkeypatch.setattr(reinforce, "step_rewards", nan_at_epoch_3)
    with pytest.raises(NonFiniteError, match="epoch 3: the loss became non-finite"):
        engine.train(tiny_training_config(), tmp_path / "run", progress=False, fmu_path=fmu8)
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck["epoch"] == 2
    assert all(torch.isfinite(v).all() for v in ck["policy"].values())
