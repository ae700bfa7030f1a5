"""The seam between the trainer and its algorithms: what the engine calls (:class:`Algorithm`) and
the one table of the algorithms (:data:`ALGORITHMS`), which the config's check of ``train.algorithm``
reads too.

This module imports nothing of optocool (the config imports it, and it stays torch-free): the
built-in algorithms' names are declared here, their classes are registered by their own modules
(:mod:`optocool.training.reinforce`, :mod:`optocool.training.ppo`), which the engine
(:mod:`optocool.training.engine`) imports.

Adding an algorithm: a class with the members of :class:`Algorithm` (e.g. a subclass of
:class:`optocool.training.reinforce.Reinforce`), then ``register_algorithm(name, cls)``
(docs/extending.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch

#: train.algorithm -> its class (:func:`register_algorithm`). The built-ins are declared by name (the
#: config checks train.algorithm without importing torch); their modules register their classes.
ALGORITHMS: dict[str, type | None] = dict.fromkeys(("reinforce", "ppo"))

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
    state after every update. ``critic``: a value network the warm start
    (:mod:`optocool.training.warmstart`) fits to the teacher's returns, with
    ``critic_features(state)`` its input from the full plant state; None (no critic) for an
    algorithm without one.
    """

    needs_state: bool
    optimizer: torch.optim.Optimizer
    critic: torch.nn.Module | None

    def critic_features(self, state: torch.Tensor) -> torch.Tensor: ...

    def update(self, buf, gen: torch.Generator) -> dict[str, float]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, ck: dict) -> None: ...


#: what a class needs to be an algorithm (the members of :class:`Algorithm` a class itself defines)
MEMBERS = ("needs_state", "update", "state_dict", "load_state_dict", "critic_features")


def register_algorithm(name: str, cls: type) -> None:
    """Make ``cls`` the algorithm ``train.algorithm = name``: the config accepts the name, the engine
    builds ``cls(cfg, policy, device)``. A name already registered to another class is refused (the
    same class again, also from a module imported anew, replaces it)."""
    if not (isinstance(name, str) and name.isidentifier()):
        raise ValueError(f"register_algorithm: name {name!r} must be an identifier")
    if not isinstance(cls, type) or any(not hasattr(cls, m) for m in MEMBERS):
        raise TypeError(f"register_algorithm({name!r}): {cls!r} must be a class with {', '.join(MEMBERS)}")
    old = ALGORITHMS.get(name)
    if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"register_algorithm: {name!r} is already {old.__qualname__}")
    ALGORITHMS[name] = cls
