"""Rewards, returns, return baselines and advantages for REINFORCE (paper: Reinforcement learning, Methods C).

All functions are pure NumPy on the rollout's energy sequence ``E`` of shape (T+1, B): ``E[0]`` is the
total energy E_0 of each of the B trajectories at the start, ``E[t]`` the total energy after t control
steps of dt [quanta]. Step index t = 0..T-1 stands for the interval (t dt, (t+1) dt].

Rewards (per step, shape (T, B))
    'paper'        R_t = (E_0 - E_{t+dt}) * theta(E_t - E_{t+dt}),  theta(x) = 1 if x > 0 else 0
                   (paper Eq. 6 / Methods C: rewarded only when the step lowered the energy, by how far
                   the energy is below its initial value).
    'energy_drop'  R_t = E_t - E_{t+dt}   (sums to the total drop E_0 - E_T: a dense, unbiased signal).
    'log_energy'   R_t = ln E_t - ln E_{t+dt}   (sums to ln(E_0 / E_T), the log cooling factor: a
                   relative signal, as large for 0.4 -> 0.2 quanta as for 400 -> 200).

Returns
    whole trajectory   R = sum_{t=0}^{T-1} R_t                              (B,)
    reward-to-go       G_t = sum_{t'=t}^{T-1} R_t'                          (T, B), G_0 = R

Return baselines (``train.return_baseline``; b is subtracted from the returns, it is not one of
the baseline controllers of :mod:`optocool.controllers.baselines`)
    'paper'  b_n = (1/(n-1)) sum_{i=1}^{n-1} Rbar^(i), the mean of the batch-average returns of the
             earlier epochs, b_1 = 0 (paper, after Eq. 4).  :class:`PaperReturnBaseline`.
    'batch'  b = mean over the batch of this epoch's returns (per step t for reward-to-go).
    'none'   b = 0.

Generalised advantage estimation (PPO)
    delta_t = R_t + gamma V_{t+1} - V_t,  A_t = sum_l (gamma lambda)^l delta_{t+l},  target_t = A_t + V_t
    with V_T the critic's value of the last state (the episode is truncated, not terminated).
    :func:`gae`.

Advantages
    A = R - b (or G_t - b_t), optionally divided by std(A) over the batch (and steps):
    A <- A / (std(A) + eps).  The REINFORCE loss is then  L = -(1/B) sum_b sum_t A_{b,t} log pi(a_t|s_t)
    (paper Eq. 4 with the expectation replaced by the batch mean).
"""

from __future__ import annotations

import numpy as np

#: train.reward: the per-step rewards of :func:`step_rewards`
REWARDS = ("paper", "energy_drop", "log_energy")
#: train.return_baseline: the return baselines b (module docstring; REINFORCE subtracts them)
RETURN_BASELINES = ("paper", "batch", "none")


def _energies(E) -> np.ndarray:
    E = np.asarray(E, dtype=np.float64)
    if E.ndim != 2 or E.shape[0] < 2:
        raise ValueError(f"energies: shape {E.shape}, expected (T+1, B) with T >= 1 (E[0] = E_0)")
    return E


def step_rewards(E, kind: str = "paper", scale: float = 1.0) -> np.ndarray:
    """Per-step rewards (T, B) from energies E (T+1, B), multiplied by ``scale``.

    'paper':       R_t = (E_0 - E_{t+1}) * theta(E_t - E_{t+1}), theta(0) = 0.
    'energy_drop': R_t = E_t - E_{t+1}.
    'log_energy':  R_t = ln E_t - ln E_{t+1}  (energies floored at 1e-300).
    """
    E = _energies(E)
    drop = E[:-1] - E[1:]  # E_t - E_{t+dt}
    if kind == "paper":
        r = (E[0] - E[1:]) * (drop > 0)
    elif kind == "energy_drop":
        r = drop
    elif kind == "log_energy":
        lnE = np.log(np.maximum(E, 1e-300))
        r = lnE[:-1] - lnE[1:]
    else:
        raise ValueError(f"reward = {kind!r}: must be one of {REWARDS}")
    return r * scale if scale != 1.0 else r


def reward_to_go(rewards) -> np.ndarray:
    """G_t = sum_{t' >= t} R_t' for each trajectory: rewards (T, B) -> (T, B), G_0 = R."""
    r = np.asarray(rewards, dtype=np.float64)
    return np.flip(np.cumsum(np.flip(r, axis=0), axis=0), axis=0).copy()


class PaperReturnBaseline:
    """The paper's return baseline b_n = (1/(n-1)) sum_{i=1}^{n-1} Rbar^(i), b_1 = 0.

    ``value()`` is the return baseline for the current epoch n (the mean of the ``update``s so far);
    ``update(rbar)`` records epoch n's batch-average return Rbar^(n) after the update. ``rbar`` may
    be a scalar (whole-trajectory returns) or an array (T,) of per-step batch-mean reward-to-go, in
    which case b_n is a per-step vector. ``state_dict``/``load_state_dict`` round-trip it exactly
    through a checkpoint: {"sum": float or list of floats, "count": int}.
    """

    def __init__(self):
        self.sum: float | np.ndarray = 0.0
        self.count = 0

    def value(self):
        if self.count == 0:
            return 0.0
        return self.sum / self.count

    def update(self, rbar) -> None:
        rbar = np.asarray(rbar, dtype=np.float64)
        self.sum = (self.sum + rbar) if rbar.ndim else float(self.sum + float(rbar))
        self.count += 1

    def state_dict(self) -> dict:
        s = self.sum.tolist() if isinstance(self.sum, np.ndarray) else float(self.sum)
        return {"sum": s, "count": int(self.count)}

    def load_state_dict(self, d: dict) -> None:
        s = d["sum"]
        self.sum = np.asarray(s, dtype=np.float64) if isinstance(s, (list, tuple)) else float(s)
        self.count = int(d["count"])


def batch_return_baseline(returns) -> np.ndarray | float:
    """This batch's mean return: R (B,) -> scalar, or G (T, B) -> per-step means (T, 1)."""
    g = np.asarray(returns, dtype=np.float64)
    if g.ndim == 1:
        return float(g.mean())
    return g.mean(axis=1, keepdims=True)


def advantages(returns, b=0.0, normalize: bool = False, eps: float = 1e-8) -> np.ndarray:
    """A = returns - b (the return baseline), and with ``normalize`` A / (std(A) + eps) (std over every entry).

    ``returns``: R (B,) or G (T, B); ``b``: scalar, (T,) or (T, 1) for G.
    """
    g = np.asarray(returns, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if g.ndim == 2 and b.ndim == 1:
        b = b[:, None]
    a = g - b
    if normalize:
        a = a / (a.std() + eps)
    return a


def gae(rewards, values, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates and value targets.

    ``rewards`` (T, B), ``values`` (T+1, B) with ``values[T]`` the bootstrap value of the last state.
    Returns (A (T, B), A + V[:T]): A_t = delta_t + gamma lam A_{t+1}, delta_t = R_t + gamma V_{t+1} - V_t.
    """
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (r.shape[0] + 1,) + r.shape[1:]:
        raise ValueError(f"gae: values shape {v.shape}, expected {(r.shape[0] + 1,) + r.shape[1:]}")
    delta = r + gamma * v[1:] - v[:-1]
    adv = np.empty_like(delta)
    acc = np.zeros(r.shape[1:])
    for t in range(r.shape[0] - 1, -1, -1):
        acc = delta[t] + gamma * lam * acc
        adv[t] = acc
    return adv, adv + v[:-1]
