"""Finiteness guards: stop a diverging training at the first non-finite number, refuse such a policy.

A too large ``train.lr`` (or ``reward_scale``, or a plant whose energies overflow) turns the loss,
the gradients or the weights into inf/NaN; the policy then still "acts" (argmax of NaN logits is
action 0) and an evaluation would report a plausible cooling factor. :func:`check_finite` is called
by the trainer once per update, *after* ``optimizer.step()`` and *before* the epoch is recorded or
checkpointed, so the last checkpoint on disk stays the last good one. It checks, in this order, the
loss, every parameter's gradient, every parameter, and the optimizer's tensor state (Adam's moments),
and raises :class:`NonFiniteError` with a one-line message naming the first non-finite item.
:func:`check_finite_policy` is the check of a loaded policy (evaluation, comparison).
"""

from __future__ import annotations

import math

import torch

_ADVICE = "lower train.lr or train.reward_scale"


class NonFiniteError(ArithmeticError):
    """The loss, a gradient, a weight or the optimizer state became inf or NaN (one-line message)."""


def _bad(t: torch.Tensor) -> str | None:
    """None if every entry is finite, else a short description ('3 nan, 1 inf of 600')."""
    if not t.is_floating_point() and not t.is_complex():
        return None
    finite = torch.isfinite(t)
    if bool(finite.all()):
        return None
    n_nan = int(torch.isnan(t).sum())
    return f"{n_nan} nan, {t.numel() - int(finite.sum()) - n_nan} inf of {t.numel()} entries"


def first_nonfinite(loss, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None):
    """The first non-finite item as (what, detail), or None when everything is finite."""
    if loss is not None:
        value = float(loss.detach().sum()) if isinstance(loss, torch.Tensor) else float(loss)
        if not math.isfinite(value):
            return "the loss", f"= {value}"
    params = list(model.named_parameters())
    for name, p in params:
        if p.grad is not None and (d := _bad(p.grad)):
            return f"the gradient of {name}", d
    for name, p in params:
        if d := _bad(p.detach()):
            return f"the weight {name}", d
    if optimizer is not None:
        names = {id(p): name for name, p in params}
        for p, state in optimizer.state.items():
            for key, v in state.items():
                if isinstance(v, torch.Tensor) and (d := _bad(v)):
                    return f"the optimizer state {key} of {names.get(id(p), '?')}", d
    return None


def check_finite(
    loss,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    epoch: int | None = None,
    last_good: int | None = None,
) -> None:
    """Raise :class:`NonFiniteError` if the loss, a gradient, a weight or the optimizer state is not finite.

    ``epoch`` (the update just made) and ``last_good`` (the epoch of the checkpoint on disk) only go
    into the message.
    """
    bad = first_nonfinite(loss, model, optimizer)
    if bad is None:
        return
    what, detail = bad
    at = f"epoch {epoch}: " if epoch is not None else ""
    kept = f"; the last good checkpoint (epoch {last_good}) is kept" if last_good else "; no checkpoint was written"
    raise NonFiniteError(f"{at}{what} became non-finite ({detail}); training stopped{kept}; {_ADVICE}")


def check_finite_policy(model: torch.nn.Module, where: str) -> None:
    """Raise :class:`NonFiniteError` if a loaded policy has a non-finite weight (``where``: its file)."""
    for name, p in model.named_parameters():
        if d := _bad(p.detach()):
            raise NonFiniteError(
                f"{where}: the policy weight {name} is not finite ({d}): the training diverged; retrain ({_ADVICE})"
            )
