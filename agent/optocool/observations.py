"""What a controller sees (``policy.observation``): one row per observation, read by the config
(validation, ``obs_dim``), the environments and the comparison (which information class a
policy is compared within).

=============  ========  ============  ==================================================================
name           entries   information   the observation o_t (units: the plant's, scaled by policy.obs_scale)
=============  ========  ============  ==================================================================
collective     2         observation   (Q, Qdot) = (sum_j c_j q_j, sum_j c_j omega_j p_j): the paper's
full           2N        full state    (q_1 .. q_N, omega_1 p_1 .. omega_N p_N): every mode (an oracle)
signal         1         observation   y_k = Q(t_k) + sqrt(S / dt) xi_k: the detector's noisy signal only
=============  ========  ============  ==================================================================

``c_j``: plant.detect; ``S``: plant.imprecision (docs/theory.md section 8). The information class
says which baselines a learned policy is set against: a policy that sees the full state against the
best full-state law, the others against the best law seeing the observation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Observation:
    """One observation: its name, entries per step for N modes, and its information class."""

    name: str
    entries: Callable[[int], int]
    information: str  # 'observation' | 'full state'


OBSERVATIONS: dict[str, Observation] = {
    o.name: o
    for o in (
        Observation("collective", lambda n: 2, "observation"),
        Observation("full", lambda n: 2 * n, "full state"),
        Observation("signal", lambda n: 1, "observation"),
    )
}


def names() -> str:
    """The allowed names, for error messages: 'collective', 'full' or 'signal'."""
    q = [repr(k) for k in OBSERVATIONS]
    return ", ".join(q[:-1]) + " or " + q[-1]
