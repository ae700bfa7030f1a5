"""Rewards, returns, reward-to-go, return baselines and advantages against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from optocool.returns import (
    PaperReturnBaseline,
    advantages,
    batch_return_baseline,
    reward_to_go,
    step_rewards,
)

# Energies E (T+1 = 4, B = 3); column b is one trajectory, row 0 is E_0.
#   b=0: 10, 8, 9, 5   drops E_t - E_{t+1}: 2, -1, 4
#   b=1:  4, 3, 3, 2   drops: 1, 0 (equality: theta(0) = 0), 1
#   b=2:  2, 5, 4, 1   drops: -3, 1, 3 (the t=1 drop leaves E above E_0 -> negative paper reward)
E = np.array([[10.0, 4.0, 2.0], [8.0, 3.0, 5.0], [9.0, 3.0, 4.0], [5.0, 2.0, 1.0]])

# paper: R_t = (E_0 - E_{t+1}) theta(E_t - E_{t+1})
#   b=0: (10-8)*1 = 2, (10-9)*0 = 0, (10-5)*1 = 5        -> R = 7
#   b=1: (4-3)*1 = 1,  (4-3)*0 = 0,  (4-2)*1 = 2          -> R = 3
#   b=2: (2-5)*0 = 0,  (2-4)*1 = -2, (2-1)*1 = 1          -> R = -1
PAPER = np.array([[2.0, 1.0, 0.0], [0.0, 0.0, -2.0], [5.0, 2.0, 1.0]])
# energy_drop: R_t = E_t - E_{t+1}; sums to E_0 - E_T = 5, 2, 1
DROP = np.array([[2.0, 1.0, -3.0], [-1.0, 0.0, 1.0], [4.0, 1.0, 3.0]])


def test_paper_reward_by_hand():
    np.testing.assert_array_equal(step_rewards(E, "paper"), PAPER)
    np.testing.assert_array_equal(PAPER.sum(axis=0), [7.0, 3.0, -1.0])


def test_energy_drop_reward_telescopes():
    r = step_rewards(E, "energy_drop")
    np.testing.assert_array_equal(r, DROP)
    np.testing.assert_array_equal(r.sum(axis=0), E[0] - E[-1])  # 5, 2, 1


def test_reward_scale_multiplies():
    np.testing.assert_array_equal(step_rewards(E, "paper", scale=0.5), 0.5 * PAPER)


def test_reward_to_go_by_hand():
    # G_t = sum_{t' >= t} R_t'.  b=0: 2+0+5, 0+5, 5;  b=1: 3, 2, 2;  b=2: -1, -1, 1
    G = reward_to_go(PAPER)
    np.testing.assert_array_equal(G, [[7.0, 3.0, -1.0], [5.0, 2.0, -1.0], [5.0, 2.0, 1.0]])
    np.testing.assert_array_equal(G[0], PAPER.sum(axis=0))


def test_paper_return_baseline_is_mean_of_earlier_epochs():
    b = PaperReturnBaseline()
    assert b.value() == 0.0  # b_1 = 0
    b.update(10.0)
    assert b.value() == 10.0  # b_2 = 10
    b.update(20.0)
    assert b.value() == 15.0  # b_3 = (10 + 20) / 2
    b.update(-3.0)
    assert b.value() == 9.0  # b_4 = (10 + 20 - 3) / 3
    # state dict round trip, then both continue identically: b_5 = (27 + 5) / 4 = 8
    c = PaperReturnBaseline()
    c.load_state_dict(b.state_dict())
    assert b.state_dict() == {"sum": 27.0, "count": 3}
    b.update(5.0)
    c.update(5.0)
    assert b.value() == c.value() == 8.0


def test_paper_return_baseline_per_step_vector():
    # reward-to-go: b_n(t) is the mean over earlier epochs of the batch-mean G_t
    b = PaperReturnBaseline()
    b.update(np.array([1.0, 2.0]))
    b.update(np.array([3.0, 6.0]))
    np.testing.assert_array_equal(b.value(), [2.0, 4.0])
    c = PaperReturnBaseline()
    c.load_state_dict(b.state_dict())
    np.testing.assert_array_equal(c.value(), [2.0, 4.0])


def test_batch_return_baseline_by_hand():
    assert batch_return_baseline(np.array([7.0, 3.0, -1.0])) == 3.0
    # per-step means of G rows: (7+3-1)/3 = 3, (5+2-1)/3 = 2, (5+2+1)/3 = 8/3
    np.testing.assert_allclose(batch_return_baseline(reward_to_go(PAPER)), [[3.0], [2.0], [8.0 / 3.0]])


def test_advantages_by_hand():
    R = np.array([7.0, 3.0, -1.0])
    np.testing.assert_array_equal(advantages(R, 3.0), [4.0, 0.0, -4.0])
    # std of (4, 0, -4) = sqrt(32/3); 4 / sqrt(32/3) = sqrt(3/2)
    s = math.sqrt(1.5)
    np.testing.assert_allclose(advantages(R, 3.0, normalize=True), [s, 0.0, -s], rtol=1e-7)
    # a per-step return baseline (T,) broadcasts over the batch of G (T, B)
    G = reward_to_go(PAPER)
    np.testing.assert_array_equal(
        advantages(G, np.array([1.0, 2.0, 3.0])), [[6.0, 2.0, -2.0], [3.0, 0.0, -3.0], [2.0, -1.0, -2.0]]
    )


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="reward = 'nope'"):
        step_rewards(E, "nope")
    with pytest.raises(ValueError, match=r"expected \(T\+1, B\)"):
        step_rewards(np.ones(5))
