r"""Paper Fig. A1 (a)-(d): one mode thermalising from a cold state, no feedback, through the FMU.

The undriven mode obeys dq = w p dt, dp = (-w q - gamma p) dt + sqrt((2 nbar + 1) gamma) dW
(gamma = 4e-5, nbar = 100: ``agent/optocool/configs/thermalization.toml``). Started from a thermal state of small
mean energy E_0, its mean energy relaxes as

    <E(t)> = (nbar + 1/2) (1 - e^{-gamma t}) + E_0 e^{-gamma t}        [quanta]

(the paper's (nbar + 1/2)(1 - e^{-gamma t}) for E_0 = 0), and its energy distribution stays
exponential, tending to the Boltzmann law e^{-E/Ebar}/Ebar with Ebar = nbar + 1/2.

Relaxation takes a few 1/gamma = 25000 time units, i.e. millions of control steps dt = 0.05. The
FMU's exact integrator is exact for any communication step (the drive is zero and held), so the
ensemble is stepped with a large step h (default 50) with the noise normals fed as inputs from a
seeded generator; the first and the last interval of length h are instead stepped with dt so panel (c)
can show the oscillation itself. The simulated mean energy at every multiple of h is compared with
the formula above (z = difference / standard error) and, as a cross-check, with the exact second
moments of the SDE from :func:`optocool_plant.core.exact_coefficients`.

Outputs in ``out_dir``: ``fig_a1.png`` (panels (a)-(d)), ``thermalization.json`` (the comparison at
a few times, the whole curve and the settings), ``report.md``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from optocool_plant.core import energy, exact_coefficients, thermal_state

from optocool.config import ConfigError, ExperimentConfig
from optocool.env import fmu_for
from optocool.fmi import FMUError, FMUPlant
from optocool.progress import tqdm
from optocool.training.runfolder import write_file


def analytic_mean_energy(t, gamma: float, nbar: float, e0: float = 0.0) -> np.ndarray:
    """(nbar + 1/2)(1 - e^{-gamma t}) + E_0 e^{-gamma t} [quanta]."""
    x = np.exp(-gamma * np.asarray(t, float))
    return (nbar + 0.5) * (1 - x) + e0 * x


def exact_mean_energy(t, omega: float, gamma: float, nbar: float, e0: float = 0.0) -> np.ndarray:
    """Exact <E(t)> = tr(Phi C_0 Phi^T + Sigma(t)) / 2 for an isotropic start C_0 = E_0 * 1."""
    out = []
    for tt in np.atleast_1d(np.asarray(t, float)):
        if tt == 0:
            out.append(e0)
            continue
        c = exact_coefficients([omega], [gamma], 0.0, [nbar], float(tt))
        phi2 = sum(float(c[k][0]) ** 2 for k in ("phi11", "phi12", "phi21", "phi22"))
        out.append(0.5 * e0 * phi2 + 0.5 * float(c["Sqq"][0] + c["Spp"][0]))
    return np.array(out)


def thermalization(
    cfg: ExperimentConfig,
    out_dir: str | Path,
    trajectories: int = 2000,
    t_end: float | None = None,
    h: float = 50.0,
    initial_energy: float = 0.5,
    seed: int = 0,
    progress: bool = True,
    fmu_path: str | Path | None = None,
    figure: bool = True,
) -> dict:
    """Run the thermalisation demo and write fig_a1.png, thermalization.json and report.md.

    trajectories
        Ensemble size; also the FMU batch (``build/fmus/MembraneCavity_<preset>_b<trajectories>.fmu``
        unless ``fmu_path`` is given).
    t_end
        Final time [1/omega]; default 5/gamma (rounded to a multiple of h).
    h
        Communication step of the coarse stretch [1/omega]; must be a multiple of ``cfg.plant.dt``.
    initial_energy
        Mean energy E_0 [quanta] of the cold thermal start (q, p Gaussians of variance E_0).
    """
    p = cfg.plant
    if p.n_modes != 1:
        raise ConfigError(
            f"thermalization: needs a one-mode plant, {cfg.name} has {p.n_modes} modes "
            "(use agent/optocool/configs/thermalization.toml)"
        )
    gamma, nbar, omega = p.gamma[0], p.nbar[0], p.omega[0]
    if gamma <= 0:
        raise ConfigError(f"thermalization: plant.gamma = {gamma}: must be > 0")
    if not (isinstance(trajectories, int) and trajectories >= 2):
        raise ConfigError(f"trajectories = {trajectories!r}: must be an integer >= 2")
    if not (math.isfinite(h) and h > 0):
        raise ConfigError(f"h = {h!r}: must be finite and > 0")
    fine_steps = int(round(h / p.dt))
    if fine_steps < 1 or abs(fine_steps * p.dt - h) > 1e-9 * h:
        raise ConfigError(f"h = {h}: must be a positive multiple of plant.dt = {p.dt}")
    if not (math.isfinite(initial_energy) and initial_energy >= 0):
        raise ConfigError(f"initial_energy = {initial_energy!r}: must be >= 0")
    t_end = 5.0 / gamma if t_end is None else float(t_end)
    n = int(round(t_end / h))
    if n < 3:
        raise ConfigError(f"t_end = {t_end}: must be at least 3 h = {3 * h}")
    t_end = n * h
    out_dir = Path(out_dir)
    fmu = fmu_for(cfg, trajectories, fmu_path)

    rng = np.random.Generator(np.random.PCG64(seed))
    B, K = trajectories, 2
    ebar = nbar + 0.5
    boltz = np.stack(thermal_state(rng.standard_normal((B, 1, 2)), [ebar]), -1)[:, 0]  # (B, 2)
    q0, p0 = thermal_state(rng.standard_normal((B, 1, 2)), [initial_energy])
    # the examples: the two coldest starts (paper: "starting energies close to zero")
    order = np.argsort(energy(q0[:, 0], p0[:, 0]))
    ex = np.sort(order[:K])

    times = np.arange(n + 1) * h
    mean, se = np.zeros(n + 1), np.zeros(n + 1)
    ex_e = np.zeros((n + 1, K))
    fine_t = [np.arange(fine_steps + 1) * p.dt, t_end - h + np.arange(fine_steps + 1) * p.dt]
    fine_q = [np.zeros((fine_steps + 1, K)), np.zeros((fine_steps + 1, K))]
    zero = np.zeros(B)
    t0 = time.perf_counter()
    plant = FMUPlant(fmu, p, noise_source="input", instance_name="thermalization")
    try:
        if plant.batch != B:
            raise FMUError(f"{fmu}: built for batch {plant.batch}, asked for {B} trajectories")
        plant.reset(q0, p0)

        def record(k):
            e = plant.energy()[:, 0]
            mean[k], se[k] = e.mean(), e.std(ddof=1) / math.sqrt(B)
            ex_e[k] = e[ex]

        def fine(which):
            fine_q[which][0] = plant.state()[0][ex, 0]
            for i in range(1, fine_steps + 1):
                plant.step(zero, rng.standard_normal((B, 1, 2)), h=p.dt)
                fine_q[which][i] = plant.state()[0][ex, 0]

        record(0)
        for k in tqdm(range(1, n + 1), desc="thermalization", unit="step", disable=not progress, leave=False):
            if k == 1 or k == n:
                fine(0 if k == 1 else 1)
            else:
                plant.step(zero, rng.standard_normal((B, 1, 2)), h=h)
            record(k)
        if abs(plant.time - t_end) > 1e-9 * t_end:  # the recorded times must be the plant's
            raise RuntimeError(f"thermalization: the plant is at t = {plant.time}, expected {t_end}")
        q, pp = plant.state()
        final = np.stack([q[:, 0], pp[:, 0]], -1)
    finally:
        plant.close()
    wall = time.perf_counter() - t0

    from scipy import stats

    analytic = analytic_mean_energy(times, gamma, nbar, initial_energy)
    exact = exact_mean_energy(times, omega, gamma, nbar, initial_energy)
    z = np.where(se > 0, (mean - analytic) / np.where(se > 0, se, 1.0), 0.0)  # t = 0 with E_0 = 0: se = 0
    e_final = energy(final[:, 0], final[:, 1])
    ks = stats.kstest(e_final, "expon", args=(0.0, float(analytic[-1])))
    marks = sorted({0, *(int(round(x / gamma / h)) for x in (0.1, 0.5, 1.0, 2.0, 3.0)), n})
    checkpoints = [
        {
            "time": float(times[k]),
            "gamma_t": float(gamma * times[k]),
            "mean": float(mean[k]),
            "se": float(se[k]),
            "analytic": float(analytic[k]),
            "exact": float(exact[k]),
            "z": float(z[k]),
        }
        for k in marks
        if k <= n
    ]
    summary = {
        "gamma": gamma,
        "nbar": nbar,
        "omega": omega,
        "trajectories": B,
        "t_end": t_end,
        "h": h,
        "fine_dt": p.dt,
        "fine_steps": fine_steps,
        "initial_energy": initial_energy,
        "seed": seed,
        "fmu": str(fmu),
        "wall_time_s": round(wall, 3),
        "n_times": n + 1,
        "checkpoints": checkpoints,
        "max_abs_z": float(np.max(np.abs(z))),
        "max_abs_analytic_minus_exact": float(np.max(np.abs(analytic - exact))),
        "final_mean": float(e_final.mean()),
        "final_se": float(e_final.std(ddof=1) / math.sqrt(B)),
        "ks_statistic": float(ks.statistic),
        "ks_pvalue": float(ks.pvalue),
        "curve": {"times": times.tolist(), "mean": mean.tolist(), "se": se.tolist(), "analytic": analytic.tolist()},
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_file(out_dir / "thermalization.json", json.dumps(summary, indent=1))
    if figure:
        from optocool.studies.plots import plot_fig_a1
        from optocool.studies.report import write_thermalization_report

        e0_ex = energy(q0[ex, 0], p0[ex, 0])
        plot_fig_a1(
            dict(
                boltzmann=boltz,
                initial=np.stack([q0[:, 0], p0[:, 0]], -1),
                final=final,
                ebar=ebar,
                gamma=gamma,
                e_initial_mean=float(energy(q0, p0).mean()),
                initial_energy=initial_energy,
                t_end=t_end,
                h=h,
                times=times,
                mean=mean,
                se=se,
                analytic=analytic,
                example_e=ex_e,
                example_e0=e0_ex,
                fine_start_t=fine_t[0],
                fine_start_q=fine_q[0],
                fine_end_t=fine_t[1],
                fine_end_q=fine_q[1],
                fine_dt=p.dt,
                trajectories=B,
                ks_pvalue=float(ks.pvalue),
            ),
            out_dir / "fig_a1.png",
        )
        write_thermalization_report(out_dir, summary)
    if progress:
        last = checkpoints[-1]
        print(
            f"thermalization: <E>(t = {last['time']:g}) = {last['mean']:.4g} +- {last['se']:.2g} "
            f"(analytic {last['analytic']:.4g}), max |z| = {summary['max_abs_z']:.2f} over {n + 1} times,"
            f" {wall:.1f} s; written to {out_dir}"
        )
    return summary
