"""Batched cooling episodes over the plant FMU: what training, evaluation and baselines step.

``CoolingEnv`` runs B trajectories in one batched FMU instance (through :mod:`optocool.fmi`, the
only module with raw FMI calls). It owns a seeded NumPy generator (PCG64) that draws the thermal
initial states and every step's noise normals and feeds them to the FMU as inputs, so a run is
reproducible from its seed, bit for bit.

Spaces
    observation: float32 array (B, 2) = (Q, Qdot) / scale with Q = sum_j q_j, Qdot = sum_j w_j p_j
    (paper, ``policy.observation = 'collective'``; for one mode this is (q, qdot)), or (B, 2N) =
    (q_1..q_N, w_1 p_1..w_N p_N) / scale with ``'full'``, or (B, 1) = y / scale with ``'signal'``:
    the detector's signal y_k = Q(t_k) + sqrt(S/dt) xi_k only (Qdot is not measured; the plant's
    ``detect``, ``imprecision`` and ``backaction``, docs/theory.md section 8), or with ``'filter'``
    (B, 2N) laid out as ``'full'``: the posterior mean of :class:`optocool.kalman.KalmanFilter` fed
    the collective measurement ``measured`` (as a controller sees it: float32, / scale, times scale)
    and the applied drives since the reset. ``scale`` is fixed (``obs_scale()``:
    the thermal rms sqrt(sum_j (nbar_j + 1/2)) unless configured).
    action: integers in [0, n_actions), mapped to drive levels by ``ExperimentConfig.drive_levels``.
Start state
    Thermal: q_j, p_j independent Gaussians with variance nbar_j + 1/2 (the stationary state of the
    undriven plant), i.e. E_j exponential with mean nbar_j + 1/2 and uniform phase (paper Methods A).
Noise
    Per step, from the env's generator in this order: the thermal normals (B, N, 2), then, only when
    the detector adds noise (imprecision or backaction > 0), the imprecision normals xi_y (B,) and
    the backaction normals xi_F (B, K); at reset after the thermal start, xi_y of y(0) (imprecision > 0).
Energies
    ``step`` returns the total energy E_t = sum_j (q_j^2 + p_j^2)/2 after the step [quanta]; the
    reward is computed from these by :mod:`optocool.returns`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from optocool_plant.core import (
    energy,
    exact_coefficients,
    held_fixed_point,
    stationary_energy,
    thermal_state,
    total_energy,
)
from optocool_plant.params import PlantConfig

from optocool.config import ExperimentConfig
from optocool.fmi import FMUError, FMUPlant
from optocool.fmus import ensure_fmu
from optocool.kalman import KalmanFilter
from optocool.observations import OBSERVATIONS

#: cooled training starts (``train.cooled_starts``): energy factor 10^U(COOLED_LOG10_MIN, 0) on the thermal state
COOLED_LOG10_MIN = -4.0


def fmu_for(cfg: ExperimentConfig, batch: int, fmu_path: str | Path | None = None, quiet: bool = False) -> Path:
    """The FMU file for this config and batch size: ``fmu_path`` if given (a one-line error if it is
    missing), else the FMU folder's, built there if missing or stale (:func:`ensure_fmu`): the one
    rule by which every command finds or builds the FMU it needs."""
    if fmu_path is None:
        return ensure_fmu(cfg, batch, quiet=quiet)
    path = Path(fmu_path)
    if not path.is_file():
        raise FMUError(
            f"FMU not found: {path} (build it with `optocool build-fmu --preset {cfg.preset} --batch {batch}`)"
        )
    return path


def equilibrium_state(plant: PlantConfig, drive: float, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fixed point (q_j, p_j) of the free-space linear plant under a held drive, (N,) each.

    Solves x = Phi x + u F_j with F_j = -g_j drive from the core's exact one-step coefficients
    (:func:`optocool_plant.core.held_fixed_point`; no damping or noise approximation):
    q_j = -g_j drive / omega_j, p_j = 0 to O(gamma). ``dt``: the step (default plant.dt).
    """
    if plant.coupling != "linear" or plant.cavity:
        raise ValueError("equilibrium_state: needs linear coupling in free space (cavity = false)")
    c = exact_coefficients(plant.omega, plant.gamma, 0.0, plant.nbar, plant.dt if dt is None else float(dt))
    return held_fixed_point(c, -np.asarray(plant.g, float) * float(drive))


class CoolingEnv:
    """B thermal trajectories of the configured plant, stepped through one FMU instance."""

    def __init__(
        self,
        cfg: ExperimentConfig,
        batch: int,
        seed: int = 0,
        fmu_path: str | Path | None = None,
        instance_name: str = "plant",
        workers: int = 1,
    ):
        """``workers > 1`` splits the batch over that many FMU worker processes
        (:class:`optocool.parallel.ParallelFMUPlant`, FMU of batch ``batch // workers``); the
        results are bit-identical to ``workers = 1``."""
        self.cfg = cfg
        self.batch = int(batch)
        self.n_modes = cfg.plant.n_modes
        self.workers = int(workers)
        if self.workers > 1:
            from optocool.parallel import ParallelFMUPlant

            if self.batch % self.workers:
                raise FMUError(f"workers = {workers}: must divide the batch {batch}")
            self.plant = ParallelFMUPlant(
                fmu_for(cfg, self.batch // self.workers, fmu_path), cfg.plant, self.batch, self.workers
            )
        else:
            self.plant = FMUPlant(
                fmu_for(cfg, batch, fmu_path), cfg.plant, noise_source="input", instance_name=instance_name
            )
        if self.plant.batch != self.batch:
            raise FMUError(f"{fmu_path}: built for batch {self.plant.batch}, asked for {self.batch}")
        self._inputs = self.plant.inputs  # (drive, normals) views, filled in place each step
        self.levels = cfg.drive_levels()
        self.scale = cfg.obs_scale()
        spec = OBSERVATIONS[cfg.policy.observation]
        self._read = OBSERVATIONS[spec.filtered or spec.name].read
        # 'filter': the Kalman filter of the plant's model, fed what is measured and the applied drive
        self.filter = KalmanFilter(cfg.plant, spec.filtered) if spec.filtered else None
        self.measured = None  # the last measurement as a controller sees it, (B, m) float32 scaled
        # what the model-based baselines decode (Q, Qdot) from (optocool.controllers.baselines)
        self.full = cfg.policy.observation == "full"
        self.signal = cfg.policy.observation == "signal"
        self.obs_dim = cfg.obs_dim
        self._det = self.plant.detector_inputs if hasattr(self.plant, "detector_inputs") else None
        self._imprecise = cfg.plant.imprecision > 0
        self.omega = np.asarray(cfg.plant.omega)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self._ebar = stationary_energy(cfg.plant)
        self.t = 0

    def seed(self, seed: int):
        self.rng = np.random.Generator(np.random.PCG64(seed))

    def _obs(self, Q, Qd, drive=None) -> np.ndarray:
        """The observation after a reset (``drive`` None) or a step with ``drive`` (B,) applied."""
        self.measured = (self._read(Q, Qd, self.plant, self.omega) / self.scale).astype(np.float32)
        if self.filter is None:
            return self.measured
        y = np.asarray(self.measured, dtype=float) * self.scale  # what a model-based controller decodes
        if drive is None:
            self.filter.reset(y)
        else:
            self.filter.predict(drive)
            self.filter.update(y)
        n = self.n_modes
        m = self.filter.m
        return (np.concatenate([m[:, :n], m[:, n:] * self.omega], axis=1) / self.scale).astype(np.float32)

    def reset(self, q0=None, p0=None, alpha0=None) -> tuple[np.ndarray, np.ndarray]:
        """New thermal batch (or the given state (q0, p0) (B, N), and cavity field ``alpha0`` (B,)
        with a cavity; default empty), at t = 0. Returns (obs, E_0 total energy (B,))."""
        if q0 is None:
            q0, p0 = thermal_state(self.rng.standard_normal((self.batch, self.n_modes, 2)), self._ebar)
        xi_y0 = self.rng.standard_normal(self.batch) if self._det is not None and self._imprecise else None
        Q, Qd = self.plant.reset(q0, p0, alpha0) if xi_y0 is None else self.plant.reset(q0, p0, alpha0, xi_y0)
        self.t = 0
        e0 = total_energy(energy(q0, p0))
        return self._obs(Q, Qd), e0

    def displaced_states(self, k: int, cooled: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Initial states for training: thermal, with the first ``k`` rows moved to a stuck state
        and the next ``cooled`` rows already cooled.

        Each of those rows sits at the equilibrium of a random held action level (1..n_actions-1:
        a one-sided kick held for a long time displaces mode j by -g_j s a / omega_j) plus thermal
        fluctuations scaled by 10^U(-3, 0) in energy. These are states a greedy policy can get stuck
        in (holding a kick) and the sampled training rollouts from thermal starts rarely visit.
        A cooled row is the thermal draw scaled by sqrt(f) with ``f = 10^U(COOLED_LOG10_MIN, 0)``
        (one f per row): q_j, p_j Gaussian with variance f (nbar_j + 1/2) given f, the energy of
        every mode lowered by the same factor f, log-uniform from 1 down to COOLED_LOG10_MIN
        decades (four modes: 402 quanta down to 0.04, below the cooling floor ~0.2), so short
        training episodes cover every stage of the cool-down and the floor. Draws from
        ``self.rng`` (the displaced rows' numbers first: ``cooled = 0`` draws exactly as before).
        """
        q, p = thermal_state(self.rng.standard_normal((self.batch, self.n_modes, 2)), self._ebar)
        if k:
            lv = self.rng.integers(1, len(self.levels), size=k)
            f = np.sqrt(10.0 ** self.rng.uniform(-3.0, 0.0, size=(k, 1)))
            eq = np.array([equilibrium_state(self.cfg.plant, self.levels[i]) for i in lv])  # (k, 2, N)
            q[:k] = f * q[:k] + eq[:, 0]
            p[:k] = f * p[:k] + eq[:, 1]
        if cooled:
            if k + cooled > self.batch:
                raise ValueError(f"displaced + cooled = {k} + {cooled}: must be at most the batch {self.batch}")
            f = np.sqrt(10.0 ** self.rng.uniform(COOLED_LOG10_MIN, 0.0, size=(cooled, 1)))
            q[k : k + cooled] *= f
            p[k : k + cooled] *= f
        return q, p

    def step(self, actions) -> tuple[np.ndarray, np.ndarray]:
        """Apply actions (B,) ints for one dt. Returns (obs, E_total after the step (B,))."""
        return self.step_drive(self.levels[np.asarray(actions)])

    def step_drive(self, drive) -> tuple[np.ndarray, np.ndarray]:
        """Like ``step`` but with real drive values (B,) (baselines that are not quantised)."""
        d, normals = self._inputs
        self.rng.standard_normal(out=normals)  # straight into the FMU's input buffer
        if self._det is not None:
            self.rng.standard_normal(out=self._det[0])
            self.rng.standard_normal(out=self._det[1])
        d[...] = drive
        Q, Qd, e = self.plant.step_inputs(with_energy=True)
        self.t += 1
        return self._obs(Q, Qd, d), e.copy()

    def energies(self) -> np.ndarray:
        """Per-mode energies (B, N) [quanta]."""
        return self.plant.energy()

    def state(self):
        return self.plant.state()

    def close(self):
        self.plant.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
