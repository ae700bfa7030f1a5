r"""Identify the model first: the physicist's honest strongest baseline (issue 33).

A lab does not know its plant's frequencies, dampings and weights; it measures them. Here the FMU
is the lab: :func:`record` runs it open loop (no feedback) for ``T`` [1/omega_1] on ``records``
independent thermal trajectories while the drive plays a known random excitation (each step an
actuator level drawn uniformly, seeded, recorded), and keeps the measured collective coordinate Q
(the detector's output: with imprecision it carries the detector noise). :func:`fit` then fits the
linear model that the controllers are built from, and :class:`FittedModel` is the model as a
:class:`~optocool.controllers.model_error.ModelError` is: ``apply(plant)`` gives the plant a law is
built on (:func:`optocool.studies.compare.compare` ``model=``), the FMU stays the truth.

Model of the record (linear coupling, free space; mode j with x_j = (q_j, p_j), the step's exact
map of :func:`optocool_plant.core.exact_coefficients`, drive I_k held over step k)::

    x_j(k+1) = Phi_j x_j(k) + u_j F_j(k),   F_j = -g_j I_k,     Q(k) = sum_j c_j q_j(k) + noise

so Q is linear in the unknown start (c_j q_j(0), c_j p_j(0), per trajectory) and in the products
beta_j = -c_j g_j, once (omega_j, gamma_j) are fixed: the free responses of (1, 0) and (0, 1) and the
forced response to I are second-order recursions in Phi_j, u_j (run as IIR filters,
scipy.signal.lfilter, from the core's coefficients: no equation is re-derived). The fit is a
variable projection: for given (omega, log gamma) the linear unknowns are solved exactly (the
per-trajectory starts are projected out, the shared beta by normal equations), and
scipy.optimize.least_squares moves (omega, log gamma) to the least residual. Start: the N highest
peaks of the records' summed periodogram (Hann window, zero-padded); a peak the record cannot
resolve (two modes closer than ~2 pi / T) gets its second mode placed beside it.

Weights: the thermal start fixes the scale the drive alone cannot: E[q_j(0)^2 + p_j(0)^2] =
2 (nbar_j + 1/2), so c_j^2 = mean over records of |c_j x_j(0)|^2 / (2 (nbar_j + 1/2)) (the bath
occupation nbar_j is taken as known: the cryostat's temperature), and g_j = -beta_j / c_j. The
sign of each mode's coordinate is a convention (q_j -> -q_j flips c_j and g_j together and leaves
every law the same): c_j > 0. Everything else (drive levels, step, detector noise level, baths) is
the plant's.

Resolution: a record of length T resolves frequencies to ~1 / T (Rayleigh: 2 pi / T) in the
periodogram; the fit does better with a good signal-to-noise ratio, and a noiseless record gives
the frequencies to the solver's tolerance (tested: 1e-6). Dampings below ~1 / T are not resolved
(the quality factor of these plants is 25000: gamma T << 1): their fitted value is reported, and the
law is built with max(fit, 1 / T) (:attr:`FittedModel.model_gamma`): built on the fit itself (values
down to 1e-8 at T = 200), the filter gave up following the modes it thought noiseless, and the LQG
on a T = 200 model reached 0.455 quanta against 0.194 exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from optocool_plant.core import exact_coefficients
from optocool_plant.params import PlantConfig

from optocool.config import ConfigError, ExperimentConfig

#: record lengths of the study [1/omega_1]
RECORD_TIMES = (200.0, 1000.0, 5000.0)
#: independent thermal records (trajectories of one FMU batch) per identification
RECORDS = 64
#: the excitation's seed (the records' thermal starts and bath noise come from the env's seed)
SEED = 3300
#: the frequencies and dampings are fitted on the first FIT_RECORDS records (the linear unknowns,
#: and so the weights, then on all of them: the weights' scale needs many thermal starts)
FIT_RECORDS = 16
DECIMATE = 4
FIT_SAMPLES = 6000
MAX_DECIMATE = 16
#: the fit's residual uses every d-th sample, d = DECIMATE or more for long records (at most
#: FIT_SAMPLES samples per record; d <= 16 keeps 2.5 omega_1 below the Nyquist frequency at
#: dt = 0.05); the regressors are computed at every step
GAMMA_RANGE = (1e-8, 1.0)


@dataclass(frozen=True)
class Record:
    """An open-loop record: the measured Q (records, K + 1) at t = k dt and the drive I (records, K)
    held over step k."""

    Q: np.ndarray
    drive: np.ndarray
    dt: float

    @property
    def time(self) -> float:
        return self.drive.shape[1] * self.dt


def record(task: ExperimentConfig, time: float, records: int = RECORDS, seed: int = SEED) -> Record:
    """Run the task's FMU open loop for ``time`` [1/omega_1] on ``records`` thermal trajectories,
    each step an actuator level drawn uniformly (seeded by ``seed``), and return what is measured."""
    from optocool.controllers.baselines import measurement
    from optocool.env import CoolingEnv

    if task.plant.coupling != "linear" or task.plant.cavity:
        raise ConfigError("identification: only linear coupling in free space (plant.cavity = false) is fitted")
    if not (math.isfinite(time) and time > 0):
        raise ConfigError(f"identification record time = {time!r}: must be > 0 [1/omega_1]")
    steps = max(1, round(time / task.plant.dt))
    rng = np.random.Generator(np.random.PCG64(seed))
    with CoolingEnv(task, records, seed=seed + 1) as env:
        levels = np.asarray(env.levels, float)
        obs, _ = env.reset()
        Q = np.empty((records, steps + 1))
        Q[:, 0] = measurement(obs, env)[0]
        actions = rng.integers(0, len(levels), size=(records, steps))
        for k in range(steps):
            obs, _ = env.step(actions[:, k])
            Q[:, k + 1] = measurement(obs, env)[0]
    return Record(Q=Q, drive=levels[actions], dt=task.plant.dt)


# ---------------------------------------------------------------------------- the regressors
def _filters(omega, gamma, dt):
    """Per mode: the IIR denominator [1, -tr Phi, det Phi] and the numerators of q's free
    responses to x(0) = (1, 0), (0, 1) and of its response to a unit force held over each step."""
    c = exact_coefficients(omega, gamma, 0.0, 0.0, dt)
    p11, p12, p21, p22 = (np.asarray(c[k], float) for k in ("phi11", "phi12", "phi21", "phi22"))
    uq, up = np.asarray(c["uq"][0], float), np.asarray(c["up"][0], float)
    den = np.stack([np.ones_like(p11), -(p11 + p22), p11 * p22 - p12 * p21], axis=-1)
    # q(k) = e1^T Phi^k x0: numerator [x01, p12 x02 - p22 x01]; forced: [0, uq, p12 up - p22 uq]
    free_q = np.stack([np.ones_like(p11), -p22], axis=-1)
    free_p = np.stack([np.zeros_like(p11), p12], axis=-1)
    forced = np.stack([np.zeros_like(p11), uq, p12 * up - p22 * uq], axis=-1)
    return den, free_q, free_p, forced


def regressors(omega, gamma, drive: np.ndarray, dt: float, every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(Z, X) at the samples k = 0, every, 2 every, ...: Z (K', 2N) the free responses of each q_j
    (the same for every record), X (records, K', N) each q_j's response to the force +I_k (unit
    coupling)."""
    omega, gamma = np.asarray(omega, float), np.asarray(gamma, float)
    n = omega.size
    R, K = drive.shape
    den, fq, fp, fo = _filters(omega, gamma, dt)
    imp = np.zeros(K + 1)
    imp[0] = 1.0
    keep = slice(None, None, every)
    Z = np.empty((len(range(0, K + 1, every)), 2 * n))
    X = np.empty((R, Z.shape[0], n))
    # the numerator's leading 0 is the step's delay: q(k) sees I_0 .. I_{k-1} (the last input unused)
    force = np.concatenate([drive, np.zeros((R, 1))], axis=1)
    for j in range(n):
        Z[:, 2 * j] = lfilter(fq[j], den[j], imp)[keep]
        Z[:, 2 * j + 1] = lfilter(fp[j], den[j], imp)[keep]
        X[:, :, j] = lfilter(fo[j], den[j], force, axis=1)[:, keep]
    return Z, X


def _solve(Q: np.ndarray, Z: np.ndarray, X: np.ndarray):
    """The linear unknowns for fixed (omega, gamma): beta (N,), the starts theta (records, 2N), and
    the residuals (records, K + 1)."""
    qz, _ = np.linalg.qr(Z)
    proj = lambda a: a - qz @ (qz.T @ a)  # noqa: E731  (the projection off the free responses)
    Xp = np.stack([proj(X[r]) for r in range(X.shape[0])])  # (R, K+1, N)
    Qp = proj(Q.T).T  # (R, K+1)
    A = np.einsum("rkn,rkm->nm", Xp, Xp)
    b = np.einsum("rkn,rk->n", Xp, Qp)
    scale = np.sqrt(np.maximum(np.diag(A), 1e-300))
    beta = np.linalg.lstsq(A / np.outer(scale, scale), b / scale, rcond=1e-12)[0] / scale
    resid = Qp - np.einsum("rkn,n->rk", Xp, beta)
    theta = np.linalg.lstsq(Z, (Q - np.einsum("rkn,n->rk", X, beta)).T, rcond=None)[0].T
    return beta, theta, resid


# ---------------------------------------------------------------------------- the start
def peak_guess(rec: Record, n_modes: int) -> np.ndarray:
    """The N highest local maxima of the records' summed periodogram of Q (Hann window, zero
    padding x8), in rad per 1/omega_1; an unresolved pair gets its second mode half a resolution
    (pi / T) beside the strongest peak not yet doubled."""
    x = rec.Q - rec.Q.mean(axis=1, keepdims=True)
    K = x.shape[1]
    nfft = 1 << int(math.ceil(math.log2(8 * K)))
    P = (np.abs(np.fft.rfft(x * np.hanning(K), n=nfft, axis=1)) ** 2).sum(0)
    w = 2 * math.pi * np.fft.rfftfreq(nfft, rec.dt)
    inner = np.flatnonzero((P[1:-1] > P[:-2]) & (P[1:-1] >= P[2:])) + 1
    inner = inner[w[inner] > 0]
    top = inner[np.argsort(P[inner])[::-1]][:n_modes]
    guess = sorted(w[top].tolist())
    res = math.pi / rec.time
    for f in sorted(w[top], key=lambda f: -P[np.argmin(np.abs(w - f))]):
        if len(guess) >= n_modes:
            break
        guess.append(f + res)
    while len(guess) < n_modes:  # a signal with fewer visible peaks than modes
        guess.append(guess[-1] + res if guess else 1.0)
    return np.sort(np.asarray(guess[:n_modes]))


# ---------------------------------------------------------------------------- the fit
@dataclass(frozen=True)
class FittedModel:
    """The identified model (module docstring), used as a :class:`ModelError` is."""

    omega: tuple[float, ...]
    gamma: tuple[float, ...]
    g: tuple[float, ...]
    detect: tuple[float, ...]
    record_time: float
    records: int
    seed: int
    rms_residual: float
    missing: int = 0

    @property
    def exact(self) -> bool:
        return False

    @property
    def model_gamma(self) -> tuple[float, ...]:
        """The dampings the law is built with: the fitted ones, an unresolved one (below the record's
        resolution 1 / T) raised to 1 / T: the record bounds it, no more (a filter told that a mode has
        less bath noise than it has stops following it: measured, docs/results/robustness)."""
        floor = 1.0 / self.record_time
        return tuple(max(float(x), floor) for x in self.gamma)

    def apply(self, plant: PlantConfig) -> PlantConfig:
        """``plant`` with the fitted frequencies, couplings and weights, and :attr:`model_gamma`."""
        if plant.n_modes != len(self.omega):
            raise ConfigError(f"identified model of {len(self.omega)} modes for a plant of {plant.n_modes}")
        try:
            return replace(plant, omega=self.omega, gamma=self.model_gamma, g=self.g, detect=self.detect)
        except ValueError as e:
            raise ConfigError(f"identified model (T = {self.record_time:g}): no valid plant: {e}") from None

    def describe(self) -> str:
        return f"identified model (T = {self.record_time:g})"

    def to_dict(self, plant: PlantConfig | None = None) -> dict:
        out = {
            "identified": True,
            "record_time": self.record_time,
            "records": self.records,
            "seed": self.seed,
            "rms_residual": self.rms_residual,
            # the values the law is built from: a compare's resume key (partial.json) changes with them
            "model": {
                **{k: list(getattr(self, k)) for k in ("omega", "gamma", "g", "detect")},
                "model_gamma": list(self.model_gamma),
            },
        }
        if plant is not None:
            out["error"] = {
                "omega": (np.asarray(self.omega) / np.asarray(plant.omega) - 1).tolist(),
                "g": (np.asarray(self.g) / np.asarray(plant.g) - 1).tolist(),
                "detect": (np.abs(self.detect) / np.abs(plant.detect) - 1).tolist(),
            }
        return out


def fit(rec: Record, plant: PlantConfig, guess=None, max_nfev: int = 400) -> FittedModel:
    """Fit (omega, gamma, g, c) of ``plant.n_modes`` modes to the record; ``plant`` gives only what
    the lab knows (its bath occupations nbar, the number of modes). ``guess``: start frequencies
    (default :func:`peak_guess`)."""
    n = plant.n_modes
    w0 = peak_guess(rec, n) if guess is None else np.asarray(guess, float)
    lo, hi = math.log(GAMMA_RANGE[0]), math.log(GAMMA_RANGE[1])
    g0 = min(max(1.0 / rec.time, GAMMA_RANGE[0]), GAMMA_RANGE[1])
    x0 = np.concatenate([w0, np.full(n, math.log(g0))])
    K = rec.drive.shape[1]
    every = int(min(MAX_DECIMATE, max(DECIMATE, math.ceil((K + 1) / FIT_SAMPLES))))
    sl = slice(None, None, every)  # the samples the regressors are kept at
    sub = slice(0, FIT_RECORDS)

    def unpack(x):
        return x[:n], np.exp(x[n:])

    def residual(x):
        w, gm = unpack(x)
        Z, X = regressors(w, gm, rec.drive[sub], rec.dt, every)
        return _solve(rec.Q[sub, sl], Z, X)[2].ravel()

    bounds = (np.concatenate([np.full(n, 1e-3), np.full(n, lo)]), np.concatenate([np.full(n, np.inf), np.full(n, hi)]))
    x0 = np.clip(x0, bounds[0] + 1e-12, bounds[1] - 1e-12)
    res = least_squares(
        residual,
        x0,
        bounds=bounds,
        x_scale=np.concatenate([np.full(n, 1.0 / rec.time), np.ones(n)]),
        xtol=1e-14,
        ftol=1e-14,
        gtol=1e-14,
        max_nfev=max_nfev,
        diff_step=1e-9,
    )
    w, gm = unpack(res.x)
    # labels: the k-th lowest fitted mode is the plant's k-th lowest (a law does not depend on the
    # modes' order; the labels let the errors be reported per mode)
    order = np.empty(n, int)
    order[np.argsort(np.asarray(plant.omega), kind="stable")] = np.argsort(w, kind="stable")
    w, gm = w[order], gm[order]
    Z, X = regressors(w, gm, rec.drive, rec.dt, every)
    beta, theta, resid = _solve(rec.Q[:, sl], Z, X)
    nbar = np.asarray(plant.nbar, float)
    amp2 = (theta[:, 0::2] ** 2 + theta[:, 1::2] ** 2).mean(0)  # c_j^2 (q_j(0)^2 + p_j(0)^2), mean
    c = np.sqrt(amp2 / (2 * (nbar + 0.5)))
    g = -beta / np.where(c > 0, c, 1.0)  # F = -g I: the forced response to +I is -g q_resp
    return FittedModel(
        omega=tuple(map(float, w)),
        gamma=tuple(map(float, gm)),
        g=tuple(map(float, g)),
        detect=tuple(map(float, c)),
        record_time=rec.time,
        records=int(rec.Q.shape[0]),
        seed=-1,
        rms_residual=float(np.sqrt(np.mean(resid**2))),
    )


def identify(task: ExperimentConfig, time: float, records: int = RECORDS, seed: int = SEED) -> FittedModel:
    """Record the task's FMU open loop for ``time`` and fit its model (:func:`record`, :func:`fit`)."""
    model = fit(record(task, time, records, seed), task.plant)
    return replace(model, seed=seed)


@dataclass(frozen=True)
class Identification:
    """A model error that is measured, not drawn: the model is identified from an open-loop record
    of ``time`` [1/omega_1] (:func:`identify`), the physicist's first step. Used where a
    :class:`~optocool.controllers.model_error.ModelError` is (its :meth:`fitted` model is)."""

    time: float
    records: int = RECORDS
    seed: int = SEED
    delta = None  # not a drawn error: no delta, no draw
    draw = None
    missing = 0

    def __post_init__(self):
        if not (isinstance(self.time, (int, float)) and math.isfinite(self.time) and self.time > 0):
            raise ConfigError(f"identification record time = {self.time!r}: must be > 0 [1/omega_1]")
        if isinstance(self.records, bool) or not isinstance(self.records, int) or self.records < 2:
            raise ConfigError(f"identification records = {self.records!r}: must be an integer >= 2")

    @property
    def exact(self) -> bool:
        return False

    def fitted(self, task: ExperimentConfig) -> FittedModel:
        return identify(task, float(self.time), self.records, self.seed)

    def describe(self) -> str:
        return f"identified model (T = {self.time:g})"

    def to_dict(self, plant: PlantConfig | None = None) -> dict:
        # "gamma": how the law's dampings follow from the fit (a stamp: a point identified under
        # another rule is computed again)
        return {
            "identify": {"time": float(self.time), "records": self.records, "seed": self.seed, "gamma": "max(fit, 1/T)"}
        }
