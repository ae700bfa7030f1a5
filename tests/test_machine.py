"""optocool.machine's memory estimate asks the owners: the policy's weight count is the network's
own, the rollout buffers' bytes are what they allocate."""

from __future__ import annotations

import itertools
from dataclasses import replace

import pytest

from conftest import checkpoint_payload, one_line_error, policy_and_adam, run_cli
from optocool.algorithms import CHUNK
from optocool.buffers import RolloutBuffers
from optocool.config import ConfigError, default_config
from optocool.loading import load_config
from optocool.machine import (
    BYTES_PER_WEIGHT,
    THREADS_PER_CPU,
    check_machine_limits,
    cpu_count,
    evaluation_buffer_bytes,
    training_buffer_bytes,
    training_memory_bytes,
    training_networks,
)
from optocool.policy import make_policy
from optocool.policy_spec import HEADS, KINDS, NORMALIZE, policy_weights
from optocool.training.checkpoint import save_checkpoint


@pytest.mark.parametrize("kind, head, normalize", list(itertools.product(KINDS, HEADS, NORMALIZE)))
def test_the_policy_weights_the_estimate_counts_are_the_networks(kind, head, normalize):
    cfg = load_config(
        "four_mode_linear",
        [f"policy.kind={kind!r}", f"policy.head={head!r}", f"policy.normalize={normalize!r}", "policy.hidden=[7, 5]"],
    )
    net = make_policy(cfg, cfg.obs_dim)
    count = sum(p.numel() for p in net.parameters())
    assert policy_weights(cfg.policy, cfg.obs_dim, cfg.action.n_actions) == count
    assert training_networks(cfg)["policy.hidden"][0] == count


@pytest.mark.parametrize("with_state", [False, True])
def test_the_rollout_buffers_bytes_per_step_are_what_they_allocate(with_state):
    T, B, D, A, N = 50, 3, 5, 11, 4
    buf = RolloutBuffers.allocate(T, B, D, N, with_state)
    arrays = [buf.obs, buf.act, buf.E] + ([buf.state] if with_state else [])
    allocated = sum(a.nbytes for a in arrays) + T * B * A * 4  # and the engine's (T, B, A) float32 noise
    per_step = RolloutBuffers.bytes_per_step(D, A, N, with_state)
    # the estimate counts T steps (the one extra row of energies and states is below a step's share)
    assert T * B * per_step <= allocated <= (T + 1) * B * per_step


# ----------------------------------------------------------------------------- the limits (issue 11, issue 12)
def test_buffer_memory_estimate_and_limit():
    cfg = default_config("four_mode_linear")
    T, B, D, A = cfg.train.steps, cfg.train.batch, 2, cfg.action.n_actions
    need = training_buffer_bytes(cfg)
    assert need == T * B * (4 * D + 8 + 4 * A + 8 + 3 * 8 + 4)
    full = replace(cfg, policy=replace(cfg.policy, observation="full"))
    assert training_buffer_bytes(full) - need == T * B * 4 * (2 * cfg.plant.n_modes - 2)
    need_eval = evaluation_buffer_bytes(cfg)
    M, S, N, R = cfg.eval.trajectories, cfg.eval.steps, cfg.plant.n_modes, cfg.eval.steps // cfg.eval.record_every + 2
    assert need_eval == 8 * ((S + 1) * 2 * N * 2 + S * 2 + R * (2 * N + 2) + M * N * 4)
    assert need_eval < need  # the training buffers set the limit here
    total = training_memory_bytes(cfg)  # with the policy network: weights, Adam's moments, activations
    w = (2 + 1) * 100 + (100 + 1) * 100 + (100 + 1) * A
    assert total == need + BYTES_PER_WEIGHT * w + 8 * min(CHUNK, T * B) * 200
    check_machine_limits(cfg, memory=2 * total, cpus=1)
    with pytest.raises(ConfigError, match=r"training buffers: needs .* GiB, more than half"):
        check_machine_limits(cfg, memory=2 * total - 2, cpus=1)
    ppo = replace(cfg, train=replace(cfg.train, algorithm="ppo"))  # PPO's buffers: states, critic, GAE
    assert training_buffer_bytes(ppo) - need == T * B * (32 * cfg.plant.n_modes + 4 * A + 72)
    many = replace(cfg, train=replace(cfg.train, threads=THREADS_PER_CPU * 3 + 1))
    check_machine_limits(replace(many, train=replace(many.train, threads=THREADS_PER_CPU * 3)), cpus=3)
    with pytest.raises(ConfigError, match=r"train.threads = 13: must be in \[0, 12\]"):
        check_machine_limits(many, cpus=3)


def test_checkpoint_config_is_not_held_to_this_machines_limits():
    # a run trained elsewhere with more threads must still load here (evaluate, resume checks)
    from optocool.config import config_from_full_dict

    cfg = default_config("four_mode_linear")
    big = replace(cfg, train=replace(cfg.train, threads=THREADS_PER_CPU * cpu_count() + 1))
    assert config_from_full_dict(big.to_dict()) == big


def test_evaluate_refuses_huge_overrides_before_running(tmp_path, capsys):
    cfg, pol, opt = policy_and_adam(1e-3)
    save_checkpoint(tmp_path / "run" / "checkpoint.pt", checkpoint_payload(cfg, pol, opt))
    line = one_line_error(*run_cli(capsys, "evaluate", tmp_path / "run", "--steps", 10**13, "--trajectories", 1000))
    assert "steps = 10000000000000, trajectories = 1000: the evaluation's arrays: needs" in line
