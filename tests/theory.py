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

from optocool.kalman import state_space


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


def cold_damping_energy_imprecision(
    nbar: float, gamma: float, rate: float, S: float, S_F: float = 0.0, w: float = 1.0, dt: float = 0.0
) -> float:
    """Stationary energy of one mode (detect 1) under cold damping of rate Gamma = g G w whose velocity
    is the backward difference of a signal with imprecision S (and backaction S_F), high-Q limit:

        E = [gamma (nbar + 1/2) + S_F / 2 + Gamma^2 S / 2] / (gamma + Gamma) + Gamma^2 S / (2 w^2 dt)

    The first term is the resonant part (the force noise g G d(noise)/dt has density Gamma^2 S at
    w); the second the out-of-band kick of the latest sample, seen at the sampling times (dt = 0:
    a band-limited velocity estimate, no such term). docs/theory.md, section 8."""
    out = (gamma * (nbar + 0.5) + 0.5 * S_F + 0.5 * rate * rate * S) / (gamma + rate)
    return out + (rate * rate * S / (2 * w * w * dt) if dt > 0 else 0.0)


def cold_damping_optimal_rate(
    nbar: float, gamma: float, S: float, S_F: float = 0.0, w: float = 1.0, dt: float = 0.0
) -> tuple[float, float]:
    """(Gamma*, E*) minimising :func:`cold_damping_energy_imprecision` over Gamma > 0. dt = 0:
    Gamma* = -gamma + sqrt(gamma^2 + (2 gamma (nbar + 1/2) + S_F) / S), E* = S Gamma*
    (~ sqrt(2 gamma (nbar + 1/2) S) at small S); dt > 0: the root of the cubic dE/dGamma = 0."""
    if not S > 0:
        return math.inf, 0.0
    if dt <= 0:
        r = -gamma + math.sqrt(gamma * gamma + (2 * gamma * (nbar + 0.5) + S_F) / S)
        return r, S * r
    a, b, c = gamma * (nbar + 0.5) + 0.5 * S_F, 0.5 * S, S / (2 * w * w * dt)
    # d/dG [(a + b G^2)/(gamma + G) + c G^2] = 0  <=>  b G^2 + 2 b gamma G - a + 2 c G (gamma + G)^2 = 0
    roots = np.roots([2 * c, 4 * c * gamma + b, 2 * c * gamma * gamma + 2 * b * gamma, -a])
    r = min((float(x.real) for x in roots if abs(x.imag) < 1e-12 and x.real > 0), default=math.inf)
    return r, cold_damping_energy_imprecision(nbar, gamma, r, S, S_F, w, dt)


def cold_damping_energy_signal_discrete(
    w: float, gamma: float, nbar: float, g: float, G: float, dt: float, S: float, S_F: float = 0.0
) -> float:
    """Exact stationary mean energy at the sampling times of one mode (detect 1) under the
    ``ColdDamping`` law on the signal: I_k = G (y_k - y_{k-1}) / dt, y_k = q_k + sqrt(S/dt) n_k,
    force -g I_k held over the step (two-sided, unclipped). Augmented state z = (q_k, p_k, q_{k-1},
    n_{k-1}); its covariance from the discrete Lyapunov equation with the core's exact coefficients."""
    from dataclasses import replace as _replace

    from optocool_plant.params import PlantConfig

    plant = PlantConfig(omega=(w,), gamma=(gamma,), nbar=(nbar,), g=(g,), g2=(0.0,), dt=dt, backaction=S_F)
    Phi, b, Sig = state_space(_replace(plant, dt=dt), dt)
    Phi, Sig = Phi[0], Sig[0]
    s = math.sqrt(S / dt)
    k = G / dt
    A = np.zeros((4, 4))
    A[:2, :2] = Phi
    A[:2, 0] += b * k
    A[:2, 2] = -b * k
    A[:2, 3] = -b * k * s
    A[2, 0] = 1.0
    v = np.array([b[0] * k * s, b[1] * k * s, 0.0, 1.0])
    Qz = np.zeros((4, 4))
    Qz[:2, :2] = Sig
    Qz += np.outer(v, v)
    C = solve_discrete_lyapunov(A, Qz)
    return float(0.5 * (C[0, 0] + C[1, 1]))
