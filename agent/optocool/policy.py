"""Policy networks: what the agent sees, how it remembers, and its softmax over the actions.

Two kinds (``policy.kind``), one interface:

``mlp`` (:class:`Policy`, paper Table A1)
    pi_theta(a | o_t): the current observation o_t (B, obs_dim) -> dense ReLU layers -> logits.
    Memoryless: with the collective observation (Q, Qdot) it cannot tell the four modes apart.

``history`` (:class:`HistoryPolicy`)
    pi_theta(a | z_t, z_{t-s}, ..., z_{t-(k-1)s}) with rows z_tau = (o_tau, a_{tau-1} / (A-1)):
    a window of the last k observations, ``stride`` s steps apart, each with the action taken just
    before it (rows before the episode start are zeros: no signal, no kick). With
    ``policy.normalize = 'window'`` the observation part is divided by its rms over the window,
    r = sqrt(mean |o|^2 + 1e-12), and ln r is appended, so the network sees an O(1) shape whatever
    the energy (cooling spans three decades) and the scale as one number; ``'fixed'`` feeds the
    window as it is. Features: 3k (+1) numbers.

Every kind offers
    ``features_sequence(obs (T, B, D), actions (T, B)) -> X (T, B, F)``  batched recomputation;
    ``net(X) -> logits``                                                   the dense layers;
    ``stepper(B, device) -> Stepper``   step-by-step rollout with the memory carried in
                                         preallocated buffers (training rollout, greedy evaluation,
                                         ``optocool compare --policy``).
The two paths give the same logits (to float rounding; tested). The memory is a rollout state, not
a parameter, so checkpoints hold weights only and load with ``torch.load(weights_only=True)``.

Two heads (``policy.head``) turn the dense layers' output into the logits over the A ordered levels:

``softmax`` (paper)  A free logits: pi can be any distribution over the levels, also a bimodal one.
``gaussian``         a Gaussian over the level index k = 0..A-1 (a discretised normal):
                     logits_k = -(k - mu)^2 / (2 sigma^2), mu = (A-1)/2 (1 + u) from the network's
                     one output u, sigma a learned number (state-independent, as PPO's Gaussian
                     policies). pi is unimodal, so its argmax (the greedy action) is the level
                     nearest mu, its mode and, away from the edges, its mean: the greedy policy is
                     the policy's own centre, never a kick the stochastic policy takes only part of
                     the time.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from optocool.policy_spec import HEADS, NORMALIZE, READOUTS, head_outputs, input_width

#: range of the gaussian head's log sigma (in level units): 0.05 .. 7.4 levels
LOG_SIGMA_RANGE = (-3.0, 2.0)


def mlp(width_in: int, hidden, width_out: int) -> nn.Sequential:
    """Dense ReLU network (width_in, *hidden, width_out)."""
    layers: list[nn.Module] = []
    width = width_in
    for h in hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, width_out))
    return nn.Sequential(*layers)


class GaussianLevels(nn.Module):
    """Head: the network's output u (..., 1) -> logits (..., A) of a Gaussian over the levels.

    mu = c (1 + u) with c = (A-1)/2 (u = 0 is the middle level, u = +-1 the edges);
    logits_k = -(k - mu)^2 / (2 sigma^2), ln sigma a parameter clamped to LOG_SIGMA_RANGE.
    """

    def __init__(self, n_actions: int, sigma0: float = 2.0):
        super().__init__()
        self.n_actions = int(n_actions)
        self.centre = (self.n_actions - 1) / 2
        self.log_sigma = nn.Parameter(torch.tensor(math.log(sigma0)))
        self.register_buffer("levels", torch.arange(self.n_actions, dtype=torch.float32), persistent=False)

    def mean_level(self, u: torch.Tensor) -> torch.Tensor:
        return self.centre * (1.0 + u[..., 0])

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        mu = self.mean_level(u)[..., None]
        inv = 0.5 * torch.exp(-2.0 * self.log_sigma.clamp(*LOG_SIGMA_RANGE))
        return (self.levels - mu).square().mul(-inv)


def head_net(width_in: int, hidden, n_actions: int, head: str = "softmax") -> nn.Sequential:
    """Dense layers and the head: logits (..., n_actions) from features (..., width_in)."""
    if head not in HEADS:
        raise ValueError(f"head = {head!r}: must be one of {HEADS}")
    if head == "softmax":
        return mlp(width_in, hidden, head_outputs(head, n_actions))
    net = mlp(width_in, hidden, head_outputs(head, n_actions))
    net.append(GaussianLevels(n_actions))
    return net


class DenseForward:
    """``net(x)`` for one (B, F) batch into preallocated buffers, without autograd.

    The same ``addmm(bias, x, W^T)`` / in-place ReLU ops as ``net(x)`` (so the logits are
    bit-identical), with no allocation per step. Falls back to ``net(x)`` for other layer types.
    """

    def __init__(self, net: nn.Module, batch: int, device: torch.device):
        self.net = net
        self.ops: list | None = []
        for m in net:
            if isinstance(m, nn.Linear):
                out = torch.empty((batch, m.out_features), device=device)
                self.ops.append((m.weight.detach().t(), m.bias.detach(), out))  # views: follow updates
            elif isinstance(m, nn.ReLU):
                self.ops.append(None)
            elif isinstance(m, GaussianLevels):
                self.ops.append(m)  # a small head: applied as it is
            else:
                self.ops = None
                break
        if self.ops and self.ops[0] is None:  # an in-place ReLU would write into the caller's input
            self.ops = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if not self.ops:
            return self.net(x)
        for op in self.ops:
            if op is None:
                x.relu_()
            elif isinstance(op, nn.Module):
                x = op(x)
            else:
                x = torch.addmm(op[1], x, op[0], out=op[2])
        return x


class Stepper:
    """Step-by-step logits for a batch of B trajectories, carrying the policy's memory.

    ``reset()`` at an episode start; ``logits(obs (B, D))`` for the current step; ``push(actions)``
    once the actions of this step are chosen. The returned logits live in a reused buffer.
    """

    def __init__(self, policy: Policy, batch: int, device: torch.device):
        self.forward = DenseForward(policy.net, batch, device)

    def reset(self) -> None:
        pass

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)

    def push(self, actions: torch.Tensor) -> None:
        pass


class Policy(nn.Module):
    """pi_theta(a|o): obs (B, obs_dim) float32 -> logits (B, n_actions) (the paper's network).

    Layers (obs_dim, *hidden, n_actions); e.g. (2, 100, 100, 11) for four modes. The logits' softmax is
    pi_theta; actions are drawn or read out from the logits (:func:`readout_actions`, :class:`Readout`).
    """

    kind = "mlp"

    def __init__(self, obs_dim: int = 2, hidden=(100, 100), n_actions: int = 11, head: str = "softmax"):
        super().__init__()
        self.net = head_net(obs_dim, hidden, n_actions, head)
        self.obs_dim, self.hidden, self.n_actions, self.head = obs_dim, tuple(hidden), n_actions, head
        self.feature_dim = input_width(self.kind, obs_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def features_sequence(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Network inputs for every step of a rollout: here the observations themselves."""
        return obs

    def stepper(self, batch: int, device: torch.device | str = "cpu") -> Stepper:
        return Stepper(self, batch, torch.device(device))


def readout_actions(
    logits: torch.Tensor, readout: str = "argmax", generator: torch.Generator | None = None
) -> torch.Tensor:
    """Actions from logits (B, A) by a readout of the policy pi = softmax(logits):

    ``argmax``  the most probable action (the paper's greedy test);
    ``mean``    deterministic: the action nearest the mean action sum_a a pi(a) (the levels are
                ordered intensities, so this is the level nearest the policy's mean kick: the
                deterministic counterpart of a policy that dithers between levels, as the mean is
                for a continuous-action policy; argmax of a bimodal pi holds a kick pi takes only
                part of the time);
    ``sample``  a draw from pi (the stochastic policy).

    ``dither`` carries a state from step to step: use :class:`Readout`.
    """
    if readout == "argmax":
        return logits.argmax(dim=-1)
    if readout == "mean":
        return torch.round(mean_action(logits)).long()
    if readout == "sample":
        return sample_actions(logits, False, generator)
    if readout == "dither":
        raise ValueError("readout = 'dither' carries a residual from step to step: use optocool.policy.Readout")
    raise ValueError(f"readout = {readout!r}: must be one of {READOUTS}")


def mean_action(logits: torch.Tensor) -> torch.Tensor:
    """The policy's mean action sum_a a pi(a) for logits (B, A) (a real number per row)."""
    p = torch.softmax(logits, dim=-1)
    return p @ torch.arange(logits.shape[-1], dtype=p.dtype, device=p.device)


class Readout:
    """A readout of the policy step by step, with the state a readout may carry.

    ``argmax``, ``mean`` and ``sample`` as :func:`readout_actions`. ``dither`` is a deterministic
    error-diffusion (sigma-delta) quantiser of the mean action m_t = sum_a a pi(a | x_t): per
    trajectory u_t = m_t + e_{t-1}, a_t = round(u_t), e_t = u_t - a_t (|e| <= 1/2), so the levels
    taken follow the policy's mean kick on average, as the sampled policy does, without drawing
    random numbers. ``reset(B)`` at an episode start (the residual is zeroed).
    """

    def __init__(self, kind: str = "argmax", generator: torch.Generator | None = None):
        if kind not in READOUTS:
            raise ValueError(f"readout = {kind!r}: must be one of {READOUTS}")
        self.kind, self.generator, self.residual = kind, generator, None

    def reset(self, batch: int) -> None:
        self.residual = torch.zeros(batch) if self.kind == "dither" else None

    def __call__(self, logits: torch.Tensor) -> torch.Tensor:
        if self.kind != "dither":
            return readout_actions(logits, self.kind, self.generator)
        m = mean_action(logits)
        if self.residual is None or self.residual.shape != m.shape:
            self.residual = torch.zeros_like(m)
        u = m + self.residual
        a = torch.round(u).clamp_(0, logits.shape[-1] - 1)
        self.residual = u - a
        return a.long()


def sample_actions(
    logits: torch.Tensor, greedy: bool = False, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Argmax (greedy) or a draw from softmax(logits) by inverse CDF (one uniform per row)."""
    if greedy:
        return logits.argmax(dim=-1)
    cdf = torch.softmax(logits, dim=-1).cumsum(dim=-1)
    u = torch.rand(cdf.shape[:-1] + (1,), generator=generator, dtype=cdf.dtype)
    return (cdf < u).sum(dim=-1).clamp_(max=logits.shape[-1] - 1)


class HistoryPolicy(nn.Module):
    """pi_theta(a | last k (o, previous action) rows, ``stride`` steps apart); see the module doc."""

    kind = "history"

    def __init__(
        self,
        obs_dim: int = 2,
        hidden=(100, 100),
        n_actions: int = 11,
        history: int = 16,
        stride: int = 4,
        normalize: str = "window",
        head: str = "softmax",
    ):
        super().__init__()
        if normalize not in NORMALIZE:
            raise ValueError(f"normalize = {normalize!r}: must be one of {NORMALIZE}")
        self.obs_dim, self.hidden, self.n_actions, self.head = obs_dim, tuple(hidden), n_actions, head
        self.history, self.stride, self.normalize = int(history), int(stride), normalize
        self.span = (self.history - 1) * self.stride + 1  # steps covered by the window
        self.feature_dim = input_width(self.kind, obs_dim, self.history, normalize)
        self.net = head_net(self.feature_dim, hidden, n_actions, head)

    # -------------------------------------------------------------- features
    def _features(self, win: torch.Tensor) -> torch.Tensor:
        """win (..., k, obs_dim + 1) rows oldest first -> features (..., F)."""
        o, a = win[..., : self.obs_dim], win[..., self.obs_dim]
        lead = win.shape[:-2]
        if self.normalize == "window":
            r = torch.sqrt(o.square().mean(dim=(-2, -1)) + 1e-12)  # (...,)
            o = o / r[..., None, None]
            return torch.cat([o.reshape(*lead, -1), a, torch.log(r)[..., None]], dim=-1)
        return torch.cat([o.reshape(*lead, -1), a], dim=-1)

    def rows_sequence(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Rows z_t = (o_t, a_{t-1}/(A-1)) of a rollout, front-padded with span-1 zero rows."""
        T, B, D = obs.shape
        z = torch.zeros((T + self.span - 1, B, D + 1), dtype=obs.dtype, device=obs.device)
        z[self.span - 1 :, :, :D] = obs
        z[self.span :, :, D] = actions[:-1].to(obs.dtype) / (self.n_actions - 1)
        return z

    def features_sequence(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """obs (T, B, D), actions (T, B) -> features (T, B, F) of every step's window."""
        z = self.rows_sequence(obs, actions)
        win = z.unfold(0, self.span, 1)[..., :: self.stride]  # (T, B, D+1, k)
        return self._features(win.transpose(-1, -2))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)

    def stepper(self, batch: int, device: torch.device | str = "cpu") -> HistoryStepper:
        return HistoryStepper(self, batch, torch.device(device))


class HistoryStepper(Stepper):
    """The last ``span`` rows per trajectory in a preallocated ring (one row written per step, the
    strided window gathered in one index_select: the same features as shifting a window)."""

    def __init__(self, policy: HistoryPolicy, batch: int, device: torch.device):
        super().__init__(policy, batch, device)
        self.p = policy
        S = policy.span
        self.rows = torch.zeros((batch, S, policy.obs_dim + 1), device=device)
        self.prev = torch.zeros(batch, device=device)
        # window of the newest row at ring position w: the rows S-1, S-1-stride, .., 0 steps back, oldest first
        back = torch.arange(S - 1, -1, -policy.stride)
        self._window = ((torch.arange(S)[:, None] - back[None, :]) % S).to(device)  # (S, k)
        self.pos = S - 1

    def reset(self) -> None:
        self.rows.zero_()
        self.prev.zero_()
        self.pos = self.p.span - 1

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        D = self.p.obs_dim
        self.pos = (self.pos + 1) % self.p.span
        self.rows[:, self.pos, :D] = obs
        self.rows[:, self.pos, D] = self.prev
        win = self.rows.index_select(1, self._window[self.pos])
        return self.forward(self.p._features(win))

    def push(self, actions: torch.Tensor) -> None:
        self.prev.copy_(actions.to(self.prev.dtype) / (self.p.n_actions - 1))


def make_policy(cfg, obs_dim: int) -> nn.Module:
    """The policy network of an ExperimentConfig (kind, widths, memory and action count from it)."""
    p = cfg.policy
    head = getattr(p, "head", "softmax")
    if getattr(p, "kind", "mlp") == "history":
        return HistoryPolicy(obs_dim, p.hidden, cfg.action.n_actions, p.history, p.stride, p.normalize, head)
    return Policy(obs_dim, p.hidden, cfg.action.n_actions, head)
