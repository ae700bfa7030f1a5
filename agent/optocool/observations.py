"""What a controller sees (``policy.observation``): one row per observation, read by the config
(validation, ``obs_dim``), the environments and the comparison (which information class a
policy is compared within).

=============  ========  ============  ==================================================================
name           entries   information   the observation o_t (units: the plant's, scaled by policy.obs_scale)
=============  ========  ============  ==================================================================
collective     2         observation   (Q, Qdot) = (sum_j c_j q_j, sum_j c_j omega_j p_j): the paper's
full           2N        full state    (q_1 .. q_N, omega_1 p_1 .. omega_N p_N): every mode (an oracle)
signal         1         observation   y_k = Q(t_k) + sqrt(S / dt) xi_k: the detector's noisy signal only
filter         2N        observation   (m_q1 .. m_qN, omega_1 m_p1 .. omega_N m_pN): the posterior mean m_t of
                                       the Kalman filter of the plant's model fed the collective (Q, Qdot)
                                       up to t and the applied drives (optocool.kalman): laid out as
                                       'full', it is the physicist's estimate of that state
=============  ========  ============  ==================================================================

``c_j``: plant.detect; ``S``: plant.imprecision (docs/theory.md section 8). The information class
says which baselines a learned policy is set against: a policy that sees the full state against the
best full-state law, the others against the best law seeing the observation. To add one: :func:`register` an :class:`Observation`
(docs/extending.md has a worked example).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Observation:
    """One observation: its name, its entries per step for N modes, its information class, how it is
    read from a step's outputs, and its linear map of the state (for the bounds and the filters)."""

    name: str
    entries: Callable[[int], int]
    information: str  # 'observation' | 'full state'
    read: Callable[..., np.ndarray]
    """read(Q, Qdot, plant, omega) -> (B, entries) float64, unscaled: Q, Qdot (B,) the step's
    collective outputs, ``plant`` the FMU plant (``plant.y`` (B,) the detector's signal,
    ``plant.state()`` (q, p) each (B, N)), ``omega`` (N,) the frequencies"""
    matrix: Callable[[np.ndarray, np.ndarray], np.ndarray]
    """matrix(omega, c) -> H (entries, 2N), the observation o = H (q, p) without its noise (c_j the
    detection weights plant.detect)"""
    imprecise: bool = False
    """carries the detector's imprecision noise S / dt (y_k = Q(t_k) + sqrt(S/dt) xi_k)"""
    filtered: str = ""
    """'' or the measured observation a Kalman filter of the plant reads (``read`` and ``matrix``
    are that one's): the controller then sees the filter's posterior mean, laid out as 'full'
    (linear coupling, free space; optocool.env)"""


def _collective_matrix(w, c):
    H = np.zeros((2, 2 * len(w)))
    H[0, : len(w)], H[1, len(w) :] = c, c * w
    return H


def _full(Q, Qd, plant, omega):
    q, p = plant.state()
    return np.concatenate([q, p * omega], axis=1)


OBSERVATIONS: dict[str, Observation] = {}


def register(obs: Observation) -> Observation:
    """Add an observation (docs/extending.md); a name already taken is a ValueError."""
    if obs.name in OBSERVATIONS:
        raise ValueError(f"observation {obs.name!r} is already registered")
    OBSERVATIONS[obs.name] = obs
    return obs


register(
    Observation(
        "collective",
        lambda n: 2,
        "observation",
        read=lambda Q, Qd, plant, omega: np.stack([Q, Qd], axis=1),
        matrix=_collective_matrix,
    )
)
register(
    Observation(
        "full",
        lambda n: 2 * n,
        "full state",
        read=_full,
        matrix=lambda w, c: np.diag(np.concatenate([np.ones(len(w)), w])),
    )
)
register(
    Observation(
        "signal",
        lambda n: 1,
        "observation",
        read=lambda Q, Qd, plant, omega: plant.y[:, None],
        matrix=lambda w, c: _collective_matrix(w, c)[:1],
        imprecise=True,
    )
)


register(
    Observation(
        "filter",
        lambda n: 2 * n,
        "observation",
        read=OBSERVATIONS["collective"].read,
        matrix=_collective_matrix,
        filtered="collective",
    )
)


def names() -> str:
    """The allowed names, for error messages: 'collective', 'full', 'signal' or 'filter'."""
    q = [repr(k) for k in OBSERVATIONS]
    return ", ".join(q[:-1]) + " or " + q[-1]
