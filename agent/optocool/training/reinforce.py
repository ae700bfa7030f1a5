"""REINFORCE, the paper's algorithm (Reinforcement learning, Methods C, Table A1).

Per epoch, from the rollout buffers (optocool.training.engine)::

    R_t from the energies (optocool.returns), R = sum_t R_t  (or reward-to-go G_t)
    A = R - b  (return baseline b: paper running mean / batch mean / none; optionally / std(A))
    loss = -(1/B) sum_b sum_t A_{b,t} log pi_theta(a_{b,t}|s_{b,t});  one Adam step

The gradient comes from one batched recomputation of log pi for all T*B (features, action) pairs, in
chunks of ``CHUNK`` rows. Checkpoint state: ``optimizer`` (Adam) and ``return_baseline`` (the
paper's running mean: {"sum", "count"}).
"""

from __future__ import annotations

import numpy as np
import torch

from optocool.algorithms import CHUNK, register_algorithm
from optocool.config import ExperimentConfig
from optocool.returns import PaperReturnBaseline, advantages, batch_return_baseline, reward_to_go, step_rewards


class Reinforce:
    """The paper's policy gradient with its running-mean return baseline (or a batch / no baseline)."""

    needs_state = False
    critic = None  # no value network (the warm start fits the actor only)

    def __init__(self, cfg: ExperimentConfig, policy: torch.nn.Module, device: torch.device):
        self.cfg, self.policy, self.device = cfg, policy, device
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.train.lr)
        self.paper_b = PaperReturnBaseline()

    def critic_features(self, state: torch.Tensor) -> torch.Tensor:
        raise TypeError("REINFORCE has no critic")

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "return_baseline": self.paper_b.state_dict()}

    def load_state_dict(self, ck: dict) -> None:
        self.optimizer.load_state_dict(ck["optimizer"])
        self.paper_b.load_state_dict(ck["return_baseline"])

    def update(self, buf, gen: torch.Generator) -> dict:
        tc, device, policy = self.cfg.train, self.device, self.policy
        T, B = buf.act.shape
        r = step_rewards(buf.E, tc.reward, tc.reward_scale)  # (T, B)
        if tc.gamma != 1.0:
            r = r * tc.gamma ** np.arange(T)[:, None]  # discounted from t = 0
        R = r.sum(axis=0)  # (B,)
        g = reward_to_go(r) if tc.reward_to_go else R  # (T, B) or (B,)
        if tc.return_baseline == "paper":
            b = self.paper_b.value()
        elif tc.return_baseline == "batch":
            b = batch_return_baseline(g)
        else:
            b = 0.0
        adv = advantages(g, b, tc.normalize_advantages)
        if tc.return_baseline == "paper":
            self.paper_b.update(g.mean(axis=1) if tc.reward_to_go else R.mean())
        w = np.broadcast_to(adv, (T, B)) if adv.ndim == 1 else adv
        w_t = torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32)).reshape(-1)

        self.optimizer.zero_grad(set_to_none=True)
        obs_t, act_t = buf.obs_t, buf.act_t
        x_all = policy.features_sequence(obs_t, act_t)
        x_all, a_all = x_all.reshape(T * B, x_all.shape[-1]), act_t.reshape(T * B)
        loss_sum = ent_sum = 0.0
        for c in range(0, T * B, CHUNK):
            sl = slice(c, c + CHUNK)
            logp = torch.log_softmax(policy(x_all[sl].to(device)), dim=1)
            lp_a = logp.gather(1, a_all[sl].to(device)[:, None]).squeeze(1)
            loss = -(w_t[sl].to(device) * lp_a).sum() / B
            loss.backward()
            loss_sum += float(loss.detach())
            with torch.no_grad():
                ent_sum += float(-(logp.exp() * logp).sum())
        self.optimizer.step()
        return {
            "mean_return": float(R.mean()),
            "std_return": float(R.std(ddof=1)) if B > 1 else 0.0,
            "return_baseline": float(np.ravel(b)[0]) if np.ndim(b) else float(b),
            "entropy": ent_sum / (T * B),
            "loss": loss_sum,
        }


register_algorithm("reinforce", Reinforce)
