"""The rollout buffers of a training epoch (NumPy, with torch views), and their size.

Torch-free at import (the machine's memory estimate, :mod:`optocool.machine`, asks
:meth:`RolloutBuffers.bytes_per_step`); the torch views import torch when used, by the trainer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


@dataclass
class RolloutBuffers:
    """One epoch's rollout, preallocated once: T steps of B trajectories.

    obs (T, B, D) float32   the observation each action was chosen on
    act (T, B) int64        the actions
    E (T+1, B) float64      total energy before step 0 and after every step [quanta]
    state (T+1, B, 2N)      full plant state (q_j, p_j) at the same times, or None (critic input)
    The torch views ``obs_t``/``act_t`` share memory with the NumPy arrays.
    """

    obs: np.ndarray
    act: np.ndarray
    E: np.ndarray
    state: np.ndarray | None

    @staticmethod
    def bytes_per_step(obs_dim: int, n_actions: int, n_modes: int, with_state: bool) -> int:
        """Memory [bytes] per step and trajectory of the arrays :meth:`allocate` makes and of the
        engine's Gumbel noise for the action sampling ((T, B, A) float32, drawn per epoch):
        4 D (obs) + 8 (act) + 8 (E) + 4 A (noise), and 8 N for the states (``with_state``)."""
        return 4 * obs_dim + 8 + 8 + 4 * n_actions + (8 * n_modes if with_state else 0)

    @classmethod
    def allocate(cls, T: int, B: int, D: int, n_modes: int, with_state: bool) -> RolloutBuffers:
        return cls(
            np.empty((T, B, D), np.float32),
            np.empty((T, B), np.int64),
            np.empty((T + 1, B), np.float64),
            np.empty((T + 1, B, 2 * n_modes), np.float32) if with_state else None,
        )

    @property
    def obs_t(self) -> torch.Tensor:
        import torch

        return torch.from_numpy(self.obs)

    @property
    def act_t(self) -> torch.Tensor:
        import torch

        return torch.from_numpy(self.act)
