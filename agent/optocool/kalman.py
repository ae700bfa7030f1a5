r"""The plant's linear-Gaussian model over one control step and its Kalman filter: one implementation,
used by the model-based controllers (optocool.controllers.baselines), the bounds
(optocool.controllers.limits) and the filter observation (``policy.observation = 'filter'``,
optocool.env).

Model (free space; the core's exact zero-order-hold discretisation,
:func:`optocool_plant.core.exact_coefficients`). State x = (q_1..q_N, p_1..p_N). Over one step with
the level I held, x' = Phi(D) x + b I + w, w ~ N(0, Sigma(D)), D = 0 (linear) or D_j = 2 g2_j I
(quadratic), b_j = -g_j (uq_j, up_j) (linear) or 0 (quadratic); Sigma includes the detector's
backaction noise (``plant.backaction``). Measurement y = H x + v, v ~ N(0, R): H from the
observation registry (collective: (sum_j c_j q_j, sum_j c_j w_j p_j)), R = meas_sd^2 1 plus, for
the detector signal, its imprecision S / dt.

Filter (:class:`KalmanFilter`). Prior at t = 0: the thermal state, mean 0, covariance (nbar_j + 1/2) 1
(how the test set is drawn, so the posterior is the exact Bayes posterior of the linear-Gaussian
plant with known inputs). ``update(y)``: gain K = P H^T (H P H^T + R)^-1, m <- m + K (y - H m),
Joseph form P <- (1 - K H) P (1 - K H)^T + K R K^T (symmetrised). ``predict(u)``: m <- Phi m + b u,
P <- Phi P Phi^T + Sigma (linear; the covariance is then shared by the batch), or
``predict_levels(a)`` with each trajectory's level a (quadratic: Phi, Sigma depend on the level;
one covariance per trajectory). The collective measurement is noiseless: ``meas_sd`` = 1e-5
(:data:`MEAS_SD`) regularises the innovation covariance (above the float32 rounding of the
observation, far below the per-step process noise).
"""

from __future__ import annotations

import numpy as np

from optocool_plant.core import backaction_covariance, exact_coefficients
from optocool_plant.params import PlantConfig

from optocool.config import ConfigError
from optocool.observations import OBSERVATIONS
from optocool.observations import names as observation_names

#: the filter's measurement regulariser r (R = r^2 1) for the noiseless collective measurement
MEAS_SD = 1e-5


def state_space(plant: PlantConfig, dt: float | None = None, D=None):
    """The core's exact one-step model in matrix form: (Phi (L, 2N, 2N), b (2N,), Sigma (L, 2N, 2N)).

    State ordering (q_1..q_N, p_1..p_N). ``D`` (L, N): spring shifts, one row per held level
    (quadratic coupling); None = no shift (L = 1). Sigma includes the detector's backaction noise
    (``plant.backaction``; computed without spring shift). b is the response to a unit held drive for linear
    coupling (F_j = -g_j u), zero for quadratic coupling. Free space only (the drive is the intensity).
    """
    dt = plant.dt if dt is None else float(dt)
    N = plant.n_modes
    n = 2 * N
    D = np.zeros((1, N)) if D is None else np.atleast_2d(np.asarray(D, dtype=float))
    L = D.shape[0]
    w = np.asarray(plant.omega)
    c = exact_coefficients(w[None, :], np.asarray(plant.gamma)[None, :], D, np.asarray(plant.nbar)[None, :], dt)
    Phi = np.zeros((L, n, n))
    Sig = np.zeros((L, n, n))
    iq, ip = np.arange(N), N + np.arange(N)
    for (r, k), key in (((iq, iq), "phi11"), ((iq, ip), "phi12"), ((ip, iq), "phi21"), ((ip, ip), "phi22")):
        Phi[:, r, k] = np.broadcast_to(c[key], (L, N))
    Sig[:, iq, iq] = np.broadcast_to(c["Sqq"], (L, N))
    Sig[:, iq, ip] = Sig[:, ip, iq] = np.broadcast_to(c["Sqp"], (L, N))
    Sig[:, ip, ip] = np.broadcast_to(c["Spp"], (L, N))
    if plant.backaction > 0:  # the detector's force noise, common to the modes (linear coupling: D = 0)
        Sig += backaction_covariance(plant, dt)[None]
    b = np.zeros(n)
    if plant.coupling == "linear":
        g = np.asarray(plant.g)
        b[iq] = -g * np.broadcast_to(c["uq"][0], (L, N))[0]
        b[ip] = -g * np.broadcast_to(c["up"][0], (L, N))[0]
    return Phi, b, Sig


def observation_matrix(plant: PlantConfig, observation: str = "collective") -> np.ndarray:
    """H with y = H x: 'collective' (Q, Qdot) = (sum_j c_j q_j, sum_j c_j w_j p_j), (2, 2N); 'full'
    every (q_j, w_j p_j), (2N, 2N) (the state itself, up to scaling); 'signal' Q only, (1, 2N)
    (its imprecision noise: :func:`measurement_noise`). c_j = ``plant.detect``."""
    if observation not in OBSERVATIONS:
        raise ConfigError(f"observation = {observation!r}: must be {observation_names()}")
    return OBSERVATIONS[observation].matrix(np.asarray(plant.omega, float), np.asarray(plant.detect, dtype=float))


def measurement_noise(plant: PlantConfig, observation: str, meas_sd: float = 0.0) -> np.ndarray:
    """R, the covariance of the measurement noise of y_k: meas_sd^2 1 plus, for 'signal', the
    detector's imprecision S / dt (y_k = Q(t_k) + sqrt(S/dt) xi_k)."""
    m = observation_matrix(plant, observation).shape[0]
    R = float(meas_sd) ** 2 * np.eye(m)
    if OBSERVATIONS[observation].imprecise:
        R += plant.imprecision / plant.dt
    return R


class KalmanFilter:
    """The Kalman filter of the plant's model for B trajectories (module docstring).

    ``levels`` (L,): the intensity of each action level, needed for quadratic coupling (one Phi,
    Sigma per level). Attributes after ``reset``: ``m`` (B, 2N) the posterior mean, ``P`` the
    posterior covariance ((2N, 2N) shared by the batch, linear; (B, 2N, 2N), quadratic).
    """

    def __init__(self, plant: PlantConfig, observation: str = "collective", meas_sd: float = MEAS_SD, levels=None):
        if plant.cavity:
            raise ConfigError("Kalman filter: needs plant.cavity = false (the drive must be the intensity)")
        self.linear = plant.coupling == "linear"
        if not self.linear and levels is None:
            raise ConfigError("Kalman filter: quadratic coupling needs the action levels")
        N = plant.n_modes
        self.n = 2 * N
        D = None if self.linear else 2 * np.asarray(plant.g2)[None, :] * np.asarray(levels, float)[:, None]
        Phi, self.b, Sig = state_space(plant, plant.dt, D)
        if self.linear:
            self.Phi, self.Sigma = Phi[0], Sig[0]
        else:
            self.Phi_tab, self.Sigma_tab = Phi, Sig
        self.H = observation_matrix(plant, observation)
        self.R = measurement_noise(plant, observation, meas_sd)
        self.P0 = np.diag(np.concatenate([np.asarray(plant.nbar) + 0.5] * 2))
        self.m = None
        self.P = None

    def reset(self, y: np.ndarray) -> None:
        """Start from the thermal prior and take in the first measurement y (B, m) (float64, physical units)."""
        B = len(y)
        self.m = np.zeros((B, self.n))
        self.P = self.P0.copy() if self.linear else np.broadcast_to(self.P0, (B, self.n, self.n)).copy()
        self.update(y)

    def update(self, y: np.ndarray) -> None:
        """Measurement update with y (B, m)."""
        H, P = self.H, self.P
        PHt = P @ H.T  # (..., n, m)
        Sinn = H @ PHt + self.R  # (..., m, m)
        K = np.linalg.solve(Sinn, np.swapaxes(PHt, -1, -2))  # S^-1 (P H^T)^T = K^T
        K = np.swapaxes(K, -1, -2)  # (..., n, m)
        innov = y - self.m @ H.T
        if K.ndim == 2:
            self.m = self.m + innov @ K.T
        else:
            self.m = self.m + np.einsum("bij,bj->bi", K, innov)
        A = np.eye(self.n) - K @ H
        P = A @ P @ np.swapaxes(A, -1, -2) + K @ self.R @ np.swapaxes(K, -1, -2)
        self.P = 0.5 * (P + np.swapaxes(P, -1, -2))

    def predict(self, u: np.ndarray) -> None:
        """Time update over one step with the applied drive u (B,) held (linear coupling)."""
        self.m = self.m @ self.Phi.T + np.asarray(u, float)[:, None] * self.b
        self.P = self.Phi @ self.P @ self.Phi.T + self.Sigma

    def predict_levels(self, a: np.ndarray) -> None:
        """Time update with each trajectory's level index a (B,) held (quadratic coupling)."""
        Phi = self.Phi_tab[np.asarray(a, dtype=np.int64)]
        self.m = np.einsum("bij,bj->bi", Phi, self.m)
        self.P = Phi @ self.P @ np.swapaxes(Phi, -1, -2) + self.Sigma_tab[a]

    def energy(self) -> np.ndarray:
        """The posterior mean energy E_est = |m|^2 / 2 + tr(P) / 2 per trajectory (B,) [quanta]."""
        tr = np.trace(self.P, axis1=-2, axis2=-1)
        return 0.5 * np.einsum("bi,bi->b", self.m, self.m) + 0.5 * tr
