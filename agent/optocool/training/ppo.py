"""PPO with generalised advantage estimation and an asymmetric critic (train.algorithm = 'ppo').

Per epoch, from the rollout buffers (optocool.training.engine; the rollout also records the full
plant state s_t = (q_j, p_j))::

    R_t from the energies (train.reward; e.g. 'log_energy': ln E_t - ln E_{t+1})
    V_t = critic(phi(s_t)), t = 0..T            phi(s) = (q/sqrt(E), p/sqrt(E), ln E_j, ln E)
    A_t, target_t = GAE(R, V; gamma, lambda)    (optocool.returns.gae; truncated at T)
    draw ppo.sample_fraction of the T*B transitions; ppo.update_epochs passes in minibatches of
    ppo.minibatch, each one Adam step on
        L = -mean(min(rho A, clip(rho, 1-eps, 1+eps) A)) + c_v mean((V - target)^2)/2 - c_e mean(H)
    with rho = pi_theta(a|x) / pi_old(a|x), A normalised per minibatch, the gradient norm clipped
    to ppo.max_grad_norm.

Anchor (``ppo.anchor`` w_0 > 0; DAPG-style, Rajeswaran et al. 2018, with a KL in place of the
demonstrations' likelihood): update k = 0, 1, .. adds

        w_k mean_x KL(pi_0(.|x) || pi_theta(.|x)),    w_k = w_0 ppo.anchor_decay^k

over the minibatch, pi_0 the policy the first update starts from (after a warm start
``train.teacher``, the clone), frozen; so fine-tuning stays near the warm start early and is
released as w_k decays. ``anchor_kl`` in the epoch's statistics. With w_0 = 0 nothing of it is
computed (bit-identical to PPO without it). Checkpoint state with it: ``anchor`` (pi_0's weights)
and ``anchor_updates`` (k).

The actor sees only the task's observation (through its features: ``policy.kind``); the critic sees
the true state, which is legitimate in simulation and makes the value of the log-energy reward a
simple function (roughly ln E minus its floor). Checkpoint state: ``optimizer`` (actor and critic
parameters in one Adam) and ``critic`` (its weights).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from optocool.algorithms import CHUNK, register_algorithm
from optocool.config import ExperimentConfig
from optocool.policy import mlp
from optocool.returns import gae, step_rewards


def ppo_loss(
    logits: torch.Tensor,
    actions: torch.Tensor,
    old_logp: torch.Tensor,
    adv: torch.Tensor,
    values: torch.Tensor,
    targets: torch.Tensor,
    clip: float,
    value_coef: float,
    entropy_coef: float,
) -> tuple[torch.Tensor, dict]:
    """The clipped-surrogate PPO loss of one minibatch (advantages used as given) and its parts."""
    logp_all = torch.log_softmax(logits, dim=-1)
    logp = logp_all.gather(-1, actions[:, None]).squeeze(-1)
    ratio = torch.exp(logp - old_logp)
    pg = -torch.minimum(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv).mean()
    vloss = 0.5 * (values - targets).square().mean()
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    loss = pg + value_coef * vloss - entropy_coef * entropy
    with torch.no_grad():
        parts = {
            "policy_loss": float(pg),
            "value_loss": float(vloss),
            "entropy": float(entropy),
            "clipfrac": float(((ratio - 1).abs() > clip).float().mean()),
            "approx_kl": float(((ratio - 1) - torch.log(ratio)).mean()),
        }
    return loss, parts


def anchor_kl(logits: torch.Tensor, anchor_logp: torch.Tensor) -> torch.Tensor:
    """mean over rows of KL(pi_0 || pi_theta) = sum_a pi_0(a) (ln pi_0(a) - ln pi_theta(a)), from the
    policy's logits and the anchor's log-probabilities (n, A)."""
    return (anchor_logp.exp() * (anchor_logp - torch.log_softmax(logits, dim=-1))).sum(-1).mean()


def critic_features(state: torch.Tensor, n_modes: int) -> torch.Tensor:
    """phi(s) for full states (..., 2N) = (q_1..q_N, p_1..p_N): (q/sqrt(E), p/sqrt(E), ln E_j, ln E)."""
    q, p = state[..., :n_modes], state[..., n_modes:]
    Ej = 0.5 * (q.square() + p.square())
    E = Ej.sum(-1, keepdim=True).clamp_min(1e-12)
    s = torch.sqrt(E)
    return torch.cat([q / s, p / s, torch.log(Ej.clamp_min(1e-12)), torch.log(E)], dim=-1)


class PPO:
    """Proximal policy optimisation (clipped objective) with GAE; critic on the full plant state."""

    needs_state = True

    def __init__(self, cfg: ExperimentConfig, policy: nn.Module, device: torch.device):
        self.cfg, self.policy, self.device = cfg, policy, device
        self.N = cfg.plant.n_modes
        self.critic = mlp(3 * self.N + 1, cfg.ppo.critic_hidden, 1).to(device)
        self.params = list(policy.parameters()) + list(self.critic.parameters())
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.train.lr, eps=1e-5)
        self.anchor: nn.Module | None = None  # pi_0, frozen at the first update (ppo.anchor > 0)
        self.anchor_updates = 0

    def critic_features(self, state: torch.Tensor) -> torch.Tensor:
        """The critic's input phi(s) from full states (..., 2N) (:func:`critic_features`)."""
        return critic_features(state, self.N)

    def state_dict(self) -> dict:
        out = {
            "optimizer": self.optimizer.state_dict(),
            "critic": {k: v.detach().cpu() for k, v in self.critic.state_dict().items()},
        }
        if self.anchor is not None:
            out["anchor"] = {k: v.detach().cpu().clone() for k, v in self.anchor.state_dict().items()}
            out["anchor_updates"] = self.anchor_updates
        return out

    def load_state_dict(self, ck: dict) -> None:
        self.critic.load_state_dict(ck["critic"])
        self.optimizer.load_state_dict(ck["optimizer"])
        if "anchor" in ck:
            self._freeze_anchor()
            self.anchor.load_state_dict(ck["anchor"])
            self.anchor_updates = int(ck["anchor_updates"])

    def _freeze_anchor(self) -> None:
        self.anchor = copy.deepcopy(self.policy).requires_grad_(False)

    def anchor_weight(self) -> float:
        """w_k of this update (0: no anchor)."""
        pc = self.cfg.ppo
        return pc.anchor * pc.anchor_decay**self.anchor_updates if pc.anchor > 0 else 0.0

    @torch.no_grad()
    def _chunked(self, fn, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([fn(x[c : c + CHUNK].to(self.device)).cpu() for c in range(0, x.shape[0], CHUNK)])

    def update(self, buf, gen: torch.Generator) -> dict:
        tc, pc, policy, critic = self.cfg.train, self.cfg.ppo, self.policy, self.critic
        T, B = buf.act.shape
        r = step_rewards(buf.E, tc.reward, tc.reward_scale)  # (T, B) float64
        n = max(1, int(round(pc.sample_fraction * T * B)))
        chosen = torch.randperm(T * B, generator=gen)[:n]  # the transitions this update uses
        act = buf.act_t.reshape(T * B)[chosen]
        with torch.no_grad():
            X = policy.features_sequence(buf.obs_t, buf.act_t)
            X = X.reshape(T * B, X.shape[-1])[chosen]
            # pi_old only where it is used (row-wise, the same numbers as over the whole rollout)
            old_logp = self._chunked(lambda x: torch.log_softmax(policy(x), dim=-1), X)
            old_logp = old_logp.gather(1, act[:, None]).squeeze(1)
            w_anchor = self.anchor_weight()
            if w_anchor > 0:
                if self.anchor is None:
                    self._freeze_anchor()
                anchor_logp = self._chunked(lambda x: torch.log_softmax(self.anchor(x), dim=-1), X)
            C = critic_features(torch.from_numpy(buf.state), self.N)  # (T+1, B, 3N+1)
            C = C.reshape((T + 1) * B, C.shape[-1])
            V = self._chunked(lambda x: critic(x).squeeze(-1), C).reshape(T + 1, B).double().numpy()
        adv, target = gae(r, V, tc.gamma, pc.gae_lambda)
        adv_t = torch.from_numpy(adv.astype(np.float32)).reshape(T * B)[chosen]
        tgt_t = torch.from_numpy(target.astype(np.float32)).reshape(T * B)[chosen]
        C = C[: T * B][chosen]  # states s_0..s_{T-1} of the chosen transitions

        sums: dict[str, float] = {}
        steps = 0
        for _ in range(pc.update_epochs):
            order = torch.randperm(n, generator=gen)
            for c in range(0, n, pc.minibatch):
                mb = order[c : c + pc.minibatch]
                a = adv_t[mb]
                a = (a - a.mean()) / (a.std() + 1e-8) if a.numel() > 1 else a
                d = self.device
                logits = policy(X[mb].to(d))
                loss, parts = ppo_loss(
                    logits,
                    act[mb].to(d),
                    old_logp[mb].to(d),
                    a.to(d),
                    critic(C[mb].to(d)).squeeze(-1),
                    tgt_t[mb].to(d),
                    pc.clip,
                    pc.value_coef,
                    pc.entropy_coef,
                )
                if w_anchor > 0:
                    kl = anchor_kl(logits, anchor_logp[mb].to(d))
                    loss = loss + w_anchor * kl
                    parts["anchor_kl"] = float(kl.detach())
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.params, pc.max_grad_norm)
                self.optimizer.step()
                parts["loss"] = float(loss.detach())
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
                steps += 1
        stats = {k: v / steps for k, v in sums.items()}
        if w_anchor > 0:
            stats["anchor_weight"] = w_anchor
            self.anchor_updates += 1
        R = r.sum(axis=0)
        stats.update(
            {
                "mean_return": float(R.mean()),
                "std_return": float(R.std(ddof=1)) if B > 1 else 0.0,
                "return_baseline": float(V[0].mean()),
                "explained_variance": float(1 - np.var(target - V[:-1]) / max(np.var(target), 1e-12)),
            }
        )
        return stats


register_algorithm("ppo", PPO)
