"""The policy network (paper Table A1): dense, ReLU hidden layers, softmax over the actions."""
from __future__ import annotations

import torch
from torch import nn


class Policy(nn.Module):
    """pi_theta(a|s): obs (B, obs_dim) float32 -> logits (B, n_actions).

    Layers (obs_dim, *hidden, n_actions); e.g. (2, 100, 100, 11) for four modes. ``probs`` applies
    the softmax; ``act`` samples (training) or takes the argmax (greedy evaluation, as the paper).
    """

    def __init__(self, obs_dim: int = 2, hidden=(100, 100), n_actions: int = 11):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.net = nn.Sequential(*layers)
        self.obs_dim, self.hidden, self.n_actions = obs_dim, tuple(hidden), n_actions

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def probs(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net(obs), dim=-1)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, greedy: bool = False, generator: torch.Generator | None = None):
        logits = self.net(obs)
        if greedy:
            return logits.argmax(dim=-1)
        # inverse-CDF sampling: one uniform per row (same distribution as torch.multinomial,
        # several times faster for small action sets)
        cdf = torch.softmax(logits, dim=-1).cumsum(dim=-1)
        u = torch.rand(cdf.shape[:-1] + (1,), generator=generator, dtype=cdf.dtype)
        return (cdf < u).sum(dim=-1).clamp_(max=self.n_actions - 1)


def make_policy(cfg, obs_dim: int) -> Policy:
    """Policy for an ExperimentConfig (hidden widths and action count from the config)."""
    return Policy(obs_dim, cfg.policy.hidden, cfg.action.n_actions)
