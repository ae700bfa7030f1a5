"""The seam between the trainer and its algorithms: what the engine calls (:class:`Algorithm`) and
the one table of the algorithms (:data:`ALGORITHMS`), which the config's check of ``train.algorithm``
reads too.

This module imports nothing of optocool (the config imports it): the table names each algorithm's
class as ``"module:Class"``, and :func:`optocool.training.engine.algorithm_class` imports it.

Adding an algorithm: a class with the members of :class:`Algorithm` in a module of
``optocool.training`` (see :mod:`optocool.training.reinforce`, :mod:`optocool.training.ppo`), and
one row here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch

#: train.algorithm -> its class, "module:Class" (imported when a training starts)
ALGORITHMS = {
    "reinforce": "optocool.training.reinforce:Reinforce",
    "ppo": "optocool.training.ppo:PPO",
}

#: Rows per chunk of a batched recomputation (bounds memory to ~100 MB).
CHUNK = 65536


@runtime_checkable
class Algorithm(Protocol):
    """What :func:`optocool.training.engine.train` calls on an algorithm.

    Built once per training as ``Algo(cfg, policy, device)`` (under the run's forked, seeded torch
    RNG, so its own weights are reproducible); then per epoch ``update(buffers, gen)`` on the
    rollout buffers (:class:`optocool.buffers.RolloutBuffers`; ``gen``: the run's torch
    generator, for any sampling) returns the epoch's statistics: at least ``mean_return``,
    ``std_return``, ``return_baseline``, ``entropy`` and ``loss`` (the learning curve's columns;
    more keys go to TensorBoard). ``state_dict()`` is merged into the checkpoint and
    ``load_state_dict(checkpoint)`` restores it on resume (bit-exact). ``needs_state``: the rollout
    also records the full plant state (a critic's input). ``optimizer``: checked for non-finite
    state after every update.
    """

    needs_state: bool
    optimizer: torch.optim.Optimizer

    def update(self, buf, gen: torch.Generator) -> dict[str, float]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, ck: dict) -> None: ...
