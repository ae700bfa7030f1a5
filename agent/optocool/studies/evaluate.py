"""Evaluate a trained run the way the paper does: the greedy policy on fresh thermal trajectories.

``evaluate(run_dir)`` loads ``run_dir/checkpoint.pt``, runs the policy (argmax, ``eval.greedy``; or
sampled) on ``eval.trajectories`` (4000) thermal trajectories for ``eval.steps`` (20000) steps of dt
through the FMU with :func:`optocool.rollout.rollout` (test set fixed by ``eval.seed``), and writes

``run_dir/metrics.json``
    initial and final mean energy per mode and in total with standard errors, cooling factors
    (total and per mode) with propagated uncertainties, mean energies at t = 200 and t = 1000, the
    mean-energy-vs-time curve, the settled window (``steady``: each trajectory's total energy
    averaged over the steps after half the horizon, its mean and SE, the share of trajectories
    above :data:`HOT_QUANTA_PER_MODE` quanta per mode and the mean of the others: a law built on a
    wrong model heats a minority of trajectories, which a mean alone hides) and the settings used
    (see :func:`compute_metrics`);
``run_dir/eval_trajectories.npz``
    the raw arrays of the :class:`~optocool.rollout.RolloutResult` (initial and final (q, p) of every
    trajectory, recorded mean energies, example trajectories and actions), so every number in
    metrics.json can be recomputed independently (:func:`load_result` reads it back);
``run_dir/figures/*.png`` and ``run_dir/report.md``
    paper Fig. 2 or 3 (:mod:`optocool.studies.plots`) and a short report (:mod:`optocool.studies.report`).

Statistics (M trajectories, per-trajectory energies E_i [quanta], E_j = (q_j^2 + p_j^2)/2)::

    mean  m = sum_i E_i / M,   SE = s / sqrt(M),   s^2 = sum_i (E_i - m)^2 / (M - 1)
    cooling factor C = m_0 / m_f  (initial over final mean), first-order error propagation with the
    paired samples' covariance (initial and final energies come from the same trajectories):
    (SE_C / C)^2 = (SE_0/m_0)^2 + (SE_f/m_f)^2 - 2 cov(E_0, E_f) / (M m_0 m_f)
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from optocool_plant.core import energy as mode_energy
from optocool_plant.core import total_energy

from optocool.config import ConfigError, ExperimentConfig
from optocool.controllers.limits import limits_or_reason
from optocool.env import fmu_for
from optocool.machine import check_memory, evaluation_buffer_bytes
from optocool.rollout import PolicyController, RolloutResult, rollout
from optocool.training.checkpoint import CheckpointError, load_policy
from optocool.training.runfolder import METRICS, TRAJECTORIES, RunFolderError, write_files

#: Times [1/omega_1] at which metrics.json reports the mean energies (paper: t = 200 and 1000).
REPORT_TIMES = (200.0, 1000.0)


# ----------------------------------------------------------------------------- statistics
def mean_se(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Sample mean and its standard error s/sqrt(M) (s with M - 1) along ``axis``."""
    x = np.asarray(x, float)
    m = x.shape[axis]
    return x.mean(axis), x.std(axis, ddof=1 if m > 1 else 0) / math.sqrt(m)


def ratio_with_error(x0: np.ndarray, xf: np.ndarray) -> tuple[float, float]:
    """C = mean(x0)/mean(xf) and its standard error by first-order propagation (paired samples)."""
    x0, xf = np.asarray(x0, float), np.asarray(xf, float)
    m = x0.size
    m0, mf = x0.mean(), xf.mean()
    if mf <= 0:
        return math.inf, math.nan
    c = m0 / mf
    if m < 2:
        return float(c), math.nan
    cov = np.cov(x0, xf, ddof=1)
    rel2 = cov[0, 0] / (m * m0 * m0) + cov[1, 1] / (m * mf * mf) - 2 * cov[0, 1] / (m * m0 * mf)
    return float(c), float(c * math.sqrt(max(rel2, 0.0)))


def energy_summary(qp: np.ndarray) -> dict:
    """Mean energy per mode and total [quanta], with SEs, from (q, p) arrays shaped (M, N, 2)."""
    e = mode_energy(qp[..., 0], qp[..., 1])  # (M, N)
    m, se = mean_se(e)
    mt, set_ = mean_se(total_energy(e))
    return {"per_mode": m.tolist(), "per_mode_se": se.tolist(), "total": float(mt), "total_se": float(set_)}


#: a trajectory is "hot" when its mean total energy over the settled window (the second half) exceeds
#: this many quanta per mode: a law that fails on a few trajectories (they heat while the rest stay
#: cold) shows as a hot share, not only as a higher mean
HOT_QUANTA_PER_MODE = 1.0


def steady_summary(steady_energy: np.ndarray, n_modes: int, window: tuple[float, float]) -> dict | None:
    """The settled window's statistics from each trajectory's time-averaged total energy over it
    (M,): the mean and its SE (the time average's SE is several times smaller than E(T)'s), the
    share of hot trajectories (> :data:`HOT_QUANTA_PER_MODE` x N quanta) and the mean over the others.
    None without per-trajectory averages (an old result)."""
    x = np.asarray(steady_energy, float)
    if x.size == 0:
        return None
    m, se = mean_se(x)
    threshold = HOT_QUANTA_PER_MODE * n_modes
    hot = x > threshold
    # fewer than two settled trajectories: no mean with an SE (None: JSON has no NaN)
    cold_m, cold_se = (float(v) for v in mean_se(x[~hot])) if (~hot).sum() > 1 else (None, None)
    return {
        "window": [float(window[0]), float(window[1])],
        "mean": float(m),
        "se": float(se),
        "hot_threshold": threshold,
        "hot_share": float(hot.mean()),
        "hot_share_se": float(math.sqrt(hot.mean() * (1 - hot.mean()) / x.size)),
        "cold_mean": cold_m,
        "cold_mean_se": cold_se,
    }


def compute_metrics(result: RolloutResult, cfg: ExperimentConfig, settings: dict) -> dict:
    """Every number of metrics.json from a rollout (see the module docstring for the formulas)."""
    e0 = mode_energy(result.initial[..., 0], result.initial[..., 1])  # (M, N)
    ef = mode_energy(result.final[..., 0], result.final[..., 1])
    c, c_se = ratio_with_error(total_energy(e0), total_energy(ef))
    per_mode = [ratio_with_error(e0[:, j], ef[:, j]) for j in range(e0.shape[1])]
    at = {}
    for t in REPORT_TIMES:
        if t > result.times[-1] + 1e-9:
            at[f"{t:g}"] = None
            continue
        tot, tot_se, mode, mode_se = result.energy_at(t)
        at[f"{t:g}"] = {
            "time": float(result.times[np.argmin(np.abs(result.times - t))]),
            "total": tot,
            "total_se": tot_se,
            "per_mode": mode.tolist(),
            "per_mode_se": mode_se.tolist(),
        }
    ttc = {f"{k}x": result.time_to_cool(k) for k in (2, 10, 100)}
    actions = None
    if result.action_counts.size:
        levels = cfg.drive_levels()
        n = result.action_counts.sum()
        ns = max(1, result.steady_action_counts.sum())
        actions = {
            "levels": levels.tolist(),
            "counts": result.action_counts.tolist(),
            "steady_counts": result.steady_action_counts.tolist(),
            "mean_action": float(result.action_counts @ np.arange(levels.size) / max(n, 1)),
            "steady_mean_action": float(result.steady_action_counts @ np.arange(levels.size) / ns),
            "steady_mean_drive": float(result.steady_action_counts @ levels / ns),
        }
    return {
        "config": cfg.name,
        "preset": cfg.preset,
        "n_modes": cfg.plant.n_modes,
        "controller": result.name,
        "initial": energy_summary(result.initial),
        "final": energy_summary(result.final),
        "final_time": float(result.times[-1]),
        "thermal_energy": (np.asarray(cfg.plant.nbar) + 0.5).tolist(),
        "cooling_factor": c,
        "cooling_factor_se": c_se,
        "cooling_factor_per_mode": [v for v, _ in per_mode],
        "cooling_factor_per_mode_se": [s for _, s in per_mode],
        "energy_at": at,
        "time_to_cool": ttc,
        "steady": steady_summary(
            result.steady_energy,
            cfg.plant.n_modes,
            (cfg.plant.dt * (result.meta.get("steps", 0) // 2 + 1), float(result.times[-1])),
        ),
        "curve": {
            "times": result.times.tolist(),
            "mean_total": result.mean_total.tolist(),
            "se_total": result.se_total.tolist(),
            "mean_per_mode": result.mean_energy.T.tolist(),
            "se_per_mode": result.se_energy.T.tolist(),
        },
        "actions": actions,
        "settings": settings,
    }


# ----------------------------------------------------------------------------- I/O
def load_result(run_dir: str | Path, name: str = "learned policy") -> RolloutResult:
    """The RolloutResult saved by :func:`evaluate` (eval_trajectories.npz + settings in metrics.json)."""
    run_dir = Path(run_dir)
    path = run_dir / TRAJECTORIES
    if not path.is_file():
        raise CheckpointError(f"{path} not found (run `optocool evaluate {run_dir}` first)")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = {}
    if (run_dir / METRICS).is_file():
        meta = json.loads((run_dir / METRICS).read_text()).get("settings", {})
    return RolloutResult(name=name, meta=meta, **arrays)


def resolve_settings(cfg: ExperimentConfig, trajectories, steps, greedy, batch) -> tuple[int, int, bool, int]:
    """(trajectories, steps, greedy, batch) of a test: each None taken from ``cfg.eval`` (batch: eval.batch,
    or one FMU instance holding all trajectories when there are fewer), checked (ConfigError) against each
    other and the machine's memory."""
    e = cfg.eval
    trajectories = e.trajectories if trajectories is None else int(trajectories)
    steps = e.steps if steps is None else int(steps)
    greedy = e.greedy if greedy is None else bool(greedy)
    if trajectories < 1:
        raise ConfigError(f"trajectories = {trajectories}: must be >= 1")
    if steps < 1:
        raise ConfigError(f"steps = {steps}: must be >= 1")
    if batch is None:
        # the configured FMU batch, or one instance holding all trajectories when there are fewer
        batch = e.batch if trajectories % e.batch == 0 else trajectories if trajectories < e.batch else None
        if batch is None:
            raise ConfigError(
                f"trajectories = {trajectories}: must be a multiple of eval.batch = {e.batch} (or pass batch)"
            )
    batch = int(batch)
    if batch < 1 or trajectories % batch:
        raise ConfigError(f"batch = {batch}: must be >= 1 and divide trajectories = {trajectories}")
    check_memory(
        evaluation_buffer_bytes(cfg, trajectories, steps, batch),
        f"steps = {steps}, trajectories = {trajectories}: the evaluation's arrays",
        "lower --steps or --trajectories",
    )
    return trajectories, steps, greedy, batch


def evaluate(
    run_dir: str | Path,
    trajectories: int | None = None,
    steps: int | None = None,
    greedy: bool | None = None,
    batch: int | None = None,
    progress: bool = True,
    *,
    readout: str | None = None,
    out_name: str | None = None,
    fmu_path: str | Path | None = None,
    figures: bool = True,
    workers: int | None = None,
) -> dict:
    """Evaluate ``run_dir/checkpoint.pt``; write metrics.json, eval_trajectories.npz, figures, report.

    Arguments left ``None`` come from the run's ``[eval]`` section (``readout``: 'argmax', 'mean';
    ``greedy = False`` samples). ``out_name`` writes only ``metrics_<out_name>.json`` (a second
    evaluation beside the main one, e.g. another readout). ``fmu_path`` overrides the FMU
    (default ``build/fmus/MembraneCavity_<preset>_b<batch>.fmu``). Returns the metrics dict.
    Raises :class:`CheckpointError` (missing or mismatched checkpoint), :class:`FMUError` (missing or
    stale FMU) or :class:`ConfigError` (bad counts), each with a one-line message.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(
            f"run folder not found: {run_dir} (train first with `optocool train CONFIG --run-dir {run_dir}`)"
        )
    cfg, policy, ck = load_policy(run_dir)
    trajectories, steps, greedy, batch = resolve_settings(cfg, trajectories, steps, greedy, batch)
    fmu = fmu_for(cfg, batch, fmu_path)
    readout = (readout or cfg.eval.readout) if greedy else "sample"
    controller = PolicyController(
        policy,
        seed=cfg.eval.seed,
        readout=readout,
        name="learned policy" if readout == "argmax" else f"learned policy ({readout})",
    )
    # The policy's matmuls are tiny (B x 100): torch's intra-op threads only add spin-waiting,
    # which costs ~40x on a loaded 2-core machine. One thread for the rollout, restored after.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        result = rollout(
            cfg,
            controller,
            trajectories,
            steps,
            batch,
            seed=cfg.eval.seed,
            record_every=cfg.eval.record_every,
            fmu_path=fmu,
            progress=progress,
            workers=(cfg.eval.workers if workers is None else int(workers)) if greedy else 1,
        )
    finally:
        torch.set_num_threads(threads)
    wall = time.perf_counter() - t0
    settings = {
        "trajectories": trajectories,
        "steps": steps,
        "dt": cfg.plant.dt,
        "greedy": greedy,
        "readout": readout,
        "seed": cfg.eval.seed,
        "batch": batch,
        "record_every": cfg.eval.record_every,
        "wall_time_s": round(wall, 3),
        "fmu": str(fmu),
        "checkpoint_epoch": int(ck.get("epoch", -1)),
        "integrator": cfg.plant.integrator,
    }
    metrics = compute_metrics(result, cfg, settings)
    metrics["limits"] = limits_or_reason(cfg)
    name = METRICS if out_name is None else f"metrics_{out_name}.json"
    # the trajectories and the metrics that describe them replace the previous ones together, or
    # (full disk, read-only folder) not at all
    files = {run_dir / TRAJECTORIES: result.to_npz} if out_name is None else {}
    files[run_dir / name] = json.dumps(metrics, indent=1)
    write_files(files)
    if figures and out_name is None:
        from optocool.studies.plots import plot_run
        from optocool.studies.report import write_report

        try:
            plot_run(cfg, result, run_dir, progress=progress)
            write_report(run_dir)
        except RunFolderError:
            report = run_dir / "report.md"
            if not report.is_symlink():
                report.unlink(missing_ok=True)  # it would describe the previous evaluation
            raise
    if progress:
        c, s = metrics["cooling_factor"], metrics["cooling_factor_se"]
        print(
            f"{cfg.name} ({cfg.plant_label}): mean energy {metrics['initial']['total']:.4g} -> {metrics['final']['total']:.4g}"
            f" quanta, cooling factor {c:.4g} +- {s:.2g} ({trajectories} x {steps} steps, {wall:.0f} s);"
            f" written to {run_dir}"
        )
    return metrics
