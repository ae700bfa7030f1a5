r"""Closed-form theory the baselines are checked against (derived in docs/theory.md; tests/test_baselines.py).

:func:`cold_damping_energy`           (nbar + 1/2) gamma / (gamma + G), F = -G p continuous;
:func:`cold_damping_energy_discrete`  the same with the drive held over dt (exact, Lyapunov);
:func:`parametric_rate`               Gamma = eps w / pi (averaged, leading order);
:func:`parametric_rate_switching`     exact per-cycle rate of ideal quadrant switching;
:func:`parametric_rate_sampled`       the same with the switch decided once per control step;
:func:`parametric_floor`              E_inf = gamma (nbar + 1/2) / (gamma + Gamma).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from optocool_plant.core import exact_coefficients


def cold_damping_energy(nbar: float, gamma: float, G: float) -> float:
    """Stationary mean energy under F = -G p (continuous, ideal): (nbar + 1/2) gamma / (gamma + G)."""
    return (nbar + 0.5) * gamma / (gamma + G)


def cold_damping_energy_discrete(w: float, gamma: float, nbar: float, G: float, dt: float) -> float:
    """Stationary mean energy of one mode when F = -G p(t_k) is held over [t_k, t_k + dt).

    With the core's exact coefficients the step is x' = (Phi - G u e_p^T) x + noise(Sigma); the
    stationary covariance C solves C = A C A^T + Sigma (discrete Lyapunov) and <E> = tr(C)/2.
    """
    c = exact_coefficients(w, gamma, 0.0, nbar, dt)
    A = np.array([[c["phi11"], c["phi12"]], [c["phi21"], c["phi22"]]], dtype=float)
    A[:, 1] -= G * np.array([c["uq"][0], c["up"][0]], dtype=float)
    Sig = np.array([[c["Sqq"], c["Sqp"]], [c["Sqp"], c["Spp"]]], dtype=float)
    return float(np.trace(solve_discrete_lyapunov(A, Sig)) / 2)


def parametric_rate(eps: float, w: float = 1.0) -> float:
    """Averaged energy cooling rate of parametric bang-bang (D = eps w when q qdot > 0): eps w / pi."""
    return eps * w / math.pi


def parametric_rate_switching(eps: float, w: float = 1.0) -> float:
    """Exact rate of ideal (continuous-time) quadrant switching, no noise, no damping.

    Each stiff quadrant maps the turning amplitude A^2 -> A^2 / (1 + eps) (conservation of
    (w + D) q^2 + w p^2 inside it, of q^2 + p^2 outside); a cycle takes pi/w (1 + (1 + eps)^-1/2).
    Rate = 2 ln(1 + eps) / period = (eps w / pi) (1 - eps/4 + O(eps^2)).
    """
    return 2 * w * math.log1p(eps) / (math.pi * (1 + 1 / math.sqrt(1 + eps)))


def parametric_rate_sampled(eps: float, w: float = 1.0, dt: float = 0.05) -> float:
    """:func:`parametric_rate_switching` with the switching decided from the state at the start of
    each control step and held over dt: each switch lags the quadrant boundary by tau uniform in
    [0, dt), which multiplies the energy taken per quadrant by <cos 2 w tau> = sin(2 w dt)/(2 w dt)
    (to leading order in eps; docs/theory.md)."""
    x = 2 * w * dt
    return parametric_rate_switching(eps, w) * (math.sin(x) / x if x > 0 else 1.0)


def parametric_floor(gamma: float, nbar: float, rate: float) -> float:
    """Stationary mean energy with cooling rate Gamma and bath (gamma, nbar): gamma (nbar+1/2)/(gamma+Gamma)."""
    return gamma * (nbar + 0.5) / (gamma + rate)
