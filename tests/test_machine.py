"""optocool.machine's memory estimate asks the owners: the policy's weight count is the network's
own, the rollout buffers' bytes are what they allocate."""

from __future__ import annotations

import itertools

import pytest

from optocool.buffers import RolloutBuffers
from optocool.loading import load_config
from optocool.machine import training_networks
from optocool.policy import make_policy
from optocool.policy_spec import HEADS, KINDS, NORMALIZE, policy_weights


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
