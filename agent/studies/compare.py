"""Side-by-side comparison: every baseline (and a trained policy) on the same test set.

``compare(cfg)`` runs, for the task of ``cfg`` and (linear coupling) each kick scale s in ``scales``
(F_j = -g_j s a, ``action.scale = s``, ``plant.drive_max = 10 s``),

    no feedback, bang-bang, cold damping (gain tuned), Kalman + lookahead (rho tuned),
    oracle (same rule on the true state), LQR on the true state and LQG (the same law on the Kalman
    estimate) around a drive offset, clipped and quantised (rho and offset tuned; linear only),
    learned policy (only for cfg's own scale, if given)

through the FMU with :func:`optocool.controllers.rollout.rollout`. Common random numbers: every controller of
every scale uses ``cfg.eval.seed`` and the same batch, hence the same thermal initial states and the
same noise. The tuning sweeps (:func:`optocool.controllers.baselines.tune_cold_damping`,
:func:`~optocool.controllers.baselines.tune_model_based`) run first, on the training seed
:data:`~optocool.controllers.baselines.TUNE_SEED`, never on the test set.

Outputs in ``out_dir`` (default ``runs/compare_<cfg.name>``):

``comparison.json``   settings, the physical limits (:func:`optocool.controllers.limits.limits`:
                      full-state and observation-limited bounds, drawn as horizontal lines and
                      quoted as "x % above" in the tables), tuning tables, and per controller the metrics of
                      :func:`optocool.studies.evaluate.compute_metrics` (energies at t = 200 and 1000 with
                      standard errors, total and per mode; cooling factor E(0)/E(T) with its paired
                      standard error; times to cool 2x, 10x, 100x; the mean-energy curves);
``comparison.md``     the Markdown tables;
``energy_vs_time_<tag>.png``, ``final_modes_<tag>.png``   per scale: mean total energy vs time for all
                      controllers (log y, band +-1 SE) and final per-mode occupancies (bars +- SE).

While it runs, ``comparison.partial.json`` holds each tuning and each controller's result as it
finishes; the same comparison rerun (same config and settings) resumes from it and reruns only
what is missing; it is removed when comparison.json is written.

``python -m optocool.studies.compare OUT_DIR`` (:func:`replot`) redraws the figures and the Markdown from
``comparison.json`` alone.
"""

from __future__ import annotations

import functools
import json
import math
import time
from pathlib import Path

import numpy as np

from optocool.config import ConfigError, ExperimentConfig, load_config
from optocool.controllers.baselines import (
    TUNE_SEED,
    BangBang,
    ColdDamping,
    LinearFeedback,
    ModelBased,
    NoFeedback,
    Oracle,
    learned_controller,
    model_based_rule,
    scaled_config,
    tune_cold_damping,
    tune_linear_feedback,
    tune_model_based,
)
from optocool.controllers.limits import above, bound_lines, limits_or_reason, reference_bound
from optocool.controllers.rollout import rollout
from optocool.env import CoolingEnv, fmu_for
from optocool.progress import tqdm
from optocool.studies.evaluate import REPORT_TIMES, compute_metrics, resolve_settings
from optocool.studies.report import pm
from optocool.training.checkpoint import CheckpointError
from optocool.training.runfolder import runs_root

JSON = "comparison.json"
MARKDOWN = "comparison.md"
#: each finished tuning and controller result of a running comparison (removed when it is complete);
#: rerunning the same comparison resumes from it
PARTIAL = "comparison.partial.json"


def _tasks(cfg: ExperimentConfig, scales) -> list[tuple[str, ExperimentConfig]]:
    """(tag, config) per task: cfg itself plus, for linear coupling, each other kick scale."""
    if cfg.plant.coupling != "linear" or not scales:
        return [("task", cfg)]
    out = {cfg.action.scale: cfg}
    for s in scales:
        if not any(math.isclose(s, k, rel_tol=1e-12) for k in out):
            out[float(s)] = scaled_config(cfg, s)
    return [(f"s{s:g}", out[s]) for s in sorted(out)]


def _choose(values, tuner, task, **kw):
    """A given single value is used as is; a sequence (or None = default grid) is swept."""
    if values is not None and np.ndim(values) == 0:
        values = [float(values)]
    return tuner(task, values, **kw)


def compare(
    cfg: ExperimentConfig,
    policy_run=None,
    out_dir=None,
    trajectories: int | None = None,
    steps: int | None = None,
    scales=(0.1, 1.0),
    progress: bool = True,
    fmu_path=None,
    *,
    batch: int | None = None,
    gains=None,
    rhos=None,
    tune_trajectories: int | None = None,
    tune_steps: int | None = None,
    figures: bool = True,
    lqr_rhos=None,
    lqr_offsets=None,
    extended: bool = True,
) -> dict:
    """Run every controller on the same test set; write comparison.json/.md and figures.

    ``trajectories``, ``steps``, ``batch`` default to ``cfg.eval`` (4000 x 20000, batch 1000).
    ``gains`` / ``rhos``: a single value fixes the cold-damping gain / the Kalman controller's rho
    (no sweep); a sequence or None (default grids) is swept on the training seed with
    ``tune_trajectories`` (default one batch) x ``tune_steps`` (default ``steps``). ``fmu_path``: the
    FMU for ``batch`` (default build/fmus/MembraneCavity_<preset>_b<batch>.fmu). ``lqr_rhos`` /
    ``lqr_offsets``: the LQR/LQG control weights and drive offsets (``extended = False``: only no
    feedback, tuned cold damping and Kalman + LQR, the main job's comparison; ``True``: also
    bang-bang, the oracle and the tuned LQR/LQG laws); the weights and offsets (default grids
    :func:`~optocool.controllers.baselines.lqr_grids`; single values fix them). Returns the
    comparison dict (also written to ``out_dir/comparison.json``). Raises CheckpointError if
    ``policy_run`` was trained on another task, FMUError if the FMU is missing or stale.
    """
    trajectories, steps, _, batch = resolve_settings(cfg, trajectories, steps, True, batch)
    fmu = fmu_for(cfg, batch, fmu_path)
    out_dir = Path(out_dir) if out_dir else runs_root() / f"compare_{cfg.name}"
    learned = learned_controller(policy_run, cfg) if policy_run is not None else None  # fail early
    tasks = _tasks(cfg, scales)
    tune_kw = dict(
        trajectories=tune_trajectories,
        steps=tune_steps if tune_steps else steps,
        batch=batch,
        seed=TUNE_SEED,
        fmu_path=fmu,
        progress=progress,
    )
    out = {
        "config": cfg.name,
        "preset": cfg.preset,
        "coupling": cfg.plant.coupling,
        "omega": list(cfg.plant.omega),
        "settings": {
            "trajectories": trajectories,
            "steps": steps,
            "dt": cfg.plant.dt,
            "batch": batch,
            "test_seed": cfg.eval.seed,
            "tune_seed": TUNE_SEED,
            "record_every": cfg.eval.record_every,
            "fmu": str(fmu),
            "policy_run": str(policy_run) if policy_run is not None else None,
            "report_times": list(REPORT_TIMES),
        },
        "limits": limits_or_reason(cfg),
        "tasks": [],
    }
    t_start = time.perf_counter()
    key = json.dumps(
        {
            "config": cfg.to_dict(),
            "settings": {k: v for k, v in out["settings"].items() if k != "fmu"},
            "grids": [scales, gains, rhos, lqr_rhos, lqr_offsets, tune_trajectories, tune_steps, extended],
        },
        sort_keys=True,
        default=repr,
    )
    partial = _read_partial(out_dir, key)
    if partial["tasks"] and progress:
        done = sum(len(e["controllers"]) for e in partial["tasks"].values())
        print(f"resuming the comparison in {out_dir}: {done} controller result(s) kept ({PARTIAL})")
    for tag, task in tasks:
        t0 = time.perf_counter()
        rule = model_based_rule(task)
        entry = partial["tasks"].get(tag)
        if entry is None:  # tuning (on the training seed), then saved before any test rollout
            gain, gain_table = _choose(gains, tune_cold_damping, task, **tune_kw)
            rho, rho_table = _choose(rhos, functools.partial(tune_model_based, rule=rule), task, **tune_kw)
            lq_tuning = {}
            if task.plant.coupling == "linear" and extended:
                for k, oracle in (("lqr", True), ("lqg", False)):
                    best, info = tune_linear_feedback(task, oracle, lqr_rhos, lqr_offsets, **tune_kw)
                    lq_tuning[k] = {"best": list(best), **info}
            entry = {
                "tag": tag,
                "scale": task.action.scale,
                "drive_max": task.plant.drive_max,
                "tuning": {
                    "cold_damping": {"best": gain, "table": gain_table},
                    "model_based": {"rule": rule, "best": rho, "table": rho_table},
                    **lq_tuning,
                },
                "tuning_wall_time_s": round(time.perf_counter() - t0, 1),
                "controllers": {},
            }
            partial["tasks"][tag] = entry
            _write_partial(out_dir, partial)
        tu = entry["tuning"]
        gain, rho = tu["cold_damping"]["best"], tu["model_based"]["best"]
        controllers = [
            NoFeedback(task),
            BangBang(task),
            ColdDamping(task, gain),
            ModelBased(task, rho=rho, rule=rule),
            Oracle(task, rho=rho, rule=rule),
        ]
        if not extended:  # the main job's short list: no feedback, cold damping, Kalman + LQR
            controllers = [controllers[0], controllers[2], controllers[3]]
        for k, oracle in (("lqr", True), ("lqg", False)):
            if k not in tu:
                continue
            best = tu[k]["best"]
            controllers.append(LinearFeedback(task, best[0], best[1], oracle=oracle))
            # the same law with the clipped real drive: separates the one-sided/saturation cost
            # from the quantisation cost (free space only)
            if not task.plant.cavity:
                controllers.append(LinearFeedback(task, best[0], best[1], oracle=oracle, quantised=False))
                tu[k]["names"] = [controllers[-2].name, controllers[-1].name]
        use_learned = learned is not None and task is cfg
        jobs = controllers + ([learned[0]] if use_learned else [])
        env = CoolingEnv(task, batch, seed=0, fmu_path=fmu, instance_name=f"compare-{tag}")
        try:
            bar = tqdm(jobs, desc=f"compare {cfg.name} {tag}", unit="controller", disable=not progress)
            for c in bar:
                if c.name in entry["controllers"]:  # its result from an interrupted run of the same comparison
                    continue
                t1 = time.perf_counter()
                is_learned = use_learned and c is learned[0]
                r = rollout(
                    learned[1] if is_learned else task,
                    c,
                    trajectories,
                    steps,
                    batch,
                    seed=cfg.eval.seed,
                    record_every=cfg.eval.record_every,
                    env=None if is_learned else env,
                    fmu_path=fmu,
                    progress=progress,
                )
                wall = time.perf_counter() - t1
                m = compute_metrics(r, task, {"wall_time_s": round(wall, 1), "seed": cfg.eval.seed})
                m["information"] = "full state" if getattr(c, "oracle", False) else "observation"
                entry["controllers"][c.name] = m
                _write_partial(out_dir, partial)  # each controller's result as it finishes
                if progress:
                    tqdm.write(
                        f"  {tag} {c.name}: E(0) = {m['initial']['total']:.4g}, "
                        f"E(T) = {pm(m['final']['total'], m['final']['total_se'])} quanta "
                        f"({wall:.0f} s)"
                    )
        finally:
            env.close()
        if figures:
            entry["figures"] = [
                p.name
                for p in _figures(
                    entry, task.plant.n_modes, task.plant.omega, _title(out, entry), out_dir, out["limits"]
                )
            ]
        out["tasks"].append(entry)
    out["settings"]["wall_time_s"] = round(time.perf_counter() - t_start, 1)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / (JSON + ".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(out_dir / JSON)
    (out_dir / MARKDOWN).write_text(markdown(out))
    (out_dir / PARTIAL).unlink(missing_ok=True)
    if progress:
        print(f"comparison written to {out_dir}/{MARKDOWN}")
    return out


def _read_partial(out_dir: Path, key: str) -> dict:
    """The results an interrupted :func:`compare` with the same settings (``key``) left in
    ``out_dir/comparison.partial.json``; empty if none, or if they are of other settings."""
    try:
        d = json.loads((out_dir / PARTIAL).read_text())
    except (OSError, ValueError):
        return {"key": key, "tasks": {}}
    if not isinstance(d, dict) or d.get("key") != key or not isinstance(d.get("tasks"), dict):
        return {"key": key, "tasks": {}}
    return d


def _write_partial(out_dir: Path, partial: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / (PARTIAL + ".tmp")
    tmp.write_text(json.dumps(partial))
    tmp.replace(out_dir / PARTIAL)


# ----------------------------------------------------------------------------- Markdown
def _at(m: dict, t: float):
    d = m["energy_at"].get(f"{t:g}")
    return (d["total"], d["total_se"], d["per_mode"], d["per_mode_se"]) if d else None


def _time(x) -> str:
    return "never" if x is None else f"{x:g}"


def markdown(out: dict) -> str:
    """The comparison tables (Markdown) from the dict :func:`compare` returns."""
    s = out["settings"]
    lines = [
        f"# Controller comparison: {out['config']}",
        "",
        f"{s['trajectories']} thermal trajectories x {s['steps']} steps of dt = {s['dt']:g} "
        f"(t_final = {s['steps'] * s['dt']:g} / omega_1), test seed {s['test_seed']} (the same "
        f"initial states and noise for every controller), tuning on seed {s['tune_seed']}. "
        "Energies in quanta, mean ± standard error; cooling factor = E(0)/E(t_final) with its "
        "paired standard error; times in 1/omega_1 (first recorded time with mean total energy "
        "below E(0)/10 or E(0)/100).",
        "",
    ]
    T = list(s["report_times"])
    lim = out.get("limits") or {}
    ref = reference_bound(lim)
    lines += _limits_markdown(lim)
    for task in out["tasks"]:
        tu = task["tuning"]
        head = (
            f"## kick scale s = {task['scale']:g} (F_j = -g_j s a, drive_max = {task['drive_max']:g})"
            if out["coupling"] == "linear"
            else f"## parametric task (D = 2 g2 I, levels I = {task['scale']:g} a)"
        )
        lines += [
            head,
            "",
            f"Tuned on the training seed: cold-damping gain G = {tu['cold_damping']['best']:.4g}; "
            f"model-based rule '{tu['model_based']['rule']}', rho = {tu['model_based']['best']:.4g}.",
            "",
        ]
        tf = s["steps"] * s["dt"]
        extra = not any(math.isclose(t, tf) for t in T)  # final time not among the report times
        cols = (
            ["controller"]
            + [f"E(t={t:g})" for t in T]
            + ([f"E(t_final={tf:g})"] if extra else [])
            + ["cooling factor", "t 10x", "t 100x"]
            + ([f"E(t_final) vs {ref[0]}"] if ref else [])
        )
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for name, m in task["controllers"].items():
            cells = [name]
            for t in T:
                a = _at(m, t)
                cells.append(pm(a[0], a[1]) if a else "beyond T")
            if extra:
                cells.append(pm(m["final"]["total"], m["final"]["total_se"]))
            cells += [
                pm(m["cooling_factor"], m["cooling_factor_se"]),
                _time(m["time_to_cool"]["10x"]),
                _time(m["time_to_cool"]["100x"]),
            ]
            if ref:
                info = m.get("information") or (
                    "full state" if name.startswith(("oracle", "LQR (full state)")) else "observation"
                )  # (comparisons written before it was stored)
                full = info == "full state" and "full_state" in lim
                b = lim["full_state"]["total"] if full else ref[1]
                cells.append(above(m["final"]["total"], b) + (" (full-state bound)" if full else ""))
            lines.append("| " + " | ".join(cells) + " |")
        n = len(next(iter(task["controllers"].values()))["initial"]["per_mode"])
        if n > 1:
            lines += ["", "Per-mode mean energies:", ""]
            cols = ["controller", "t"] + [f"mode {j + 1}" for j in range(n)]
            lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            for name, m in task["controllers"].items():
                rows = [(f"{t:g}", _at(m, t)) for t in T if t < tf - 1e-9 or not extra]
                if extra:
                    rows.append((f"{tf:g}", (None, None, m["final"]["per_mode"], m["final"]["per_mode_se"])))
                for t, a in rows:
                    if a:
                        lines.append("| " + " | ".join([name, t] + [pm(v, e, 3) for v, e in zip(a[2], a[3])]) + " |")
        for key, title in (("cold_damping", "cold-damping gain sweep"), ("model_based", "model-based rho sweep")):
            tab = tu[key]["table"]
            if tab:
                label = "gain" if key == "cold_damping" else "rho"
                lines += [
                    "",
                    f"Tuning, {title} ({tab[0]['time_final']:g} / omega_1, lowest final energy wins):",
                    "",
                    f"| {label} | E(t_final/2) | E(t_final) |",
                    "|---|---|---|",
                ]
                lines += [
                    f"| {r[label]:.4g} | {pm(r['mid'], r['mid_se'])} | {pm(r['final'], r['final_se'])} |" for r in tab
                ]
        lines += _constraint_markdown(task, lim)
        for key, title in (("lqr", "LQR (full state)"), ("lqg", "LQG (Kalman + LQR)")):
            if key in tu:
                lines += _lq_tuning_markdown(tu[key], title)
        if task.get("figures"):
            lines += [""] + [f"![{f}]({f})" for f in task["figures"]]
        lines.append("")
    return "\n".join(lines)


def _limits_markdown(lim: dict) -> list[str]:
    """The physical-limits paragraph (optocool limits) of comparison.md."""
    if not lim:
        return []
    if "not_applicable" in lim:
        return [f"Physical limits: none computed ({lim['not_applicable']}).", ""]
    L = ["## Physical limits (`optocool limits`, docs/theory.md section 6)", ""]
    if "full_state" in lim:
        n = len(lim["thermal_per_mode"])
        L += [
            "Lowest mean steady-state energy any controller can reach with a free (unbounded, two-sided, "
            "continuous) drive held over each step, from the Riccati and Lyapunov equations of the "
            "exact discretisation [quanta]. The observation-limited bound splits into the Kalman "
            "filter's error (estimation) and the control of the estimate.",
            "",
            "| bound | total | " + " | ".join(f"mode {j + 1}" for j in range(n)) + " |",
            "|---|---|" + "---|" * n,
        ]
        rows = [("full state (LQR, rho -> 0)", lim["full_state"]["total"], lim["full_state"]["per_mode"])]
        for key in ("observation", "collective"):
            if key in lim:
                o = lim[key]
                rows += [
                    (f"{o['observation']} observation (LQG)", o["total"], o["per_mode"]),
                    ("  of which estimation", o["estimation"], o["per_mode_estimation"]),
                    ("  of which control", o["control"], o["per_mode_control"]),
                ]
        L += [f"| {a} | {b:.4g} | " + " | ".join(f"{x:.4g}" for x in c) + " |" for a, b, c in rows]
    if "parametric" in lim:
        L += [
            "Quadratic coupling: the LQ bounds do not apply (the drive multiplies the state). Energy-balance "
            f"bound for any policy, <E_j> >= gamma_j (nbar_j + 1/2) / (D_max,j + 2 gamma_j): "
            f"{lim['parametric']['total']:.4g} quanta (loose: it assumes |q p| = E at all times)."
        ]
    L.append("")
    return L


def _constraint_markdown(task: dict, lim: dict) -> list[str]:
    """The cost of the actuator's constraints: the bound (free drive) -> the same LQ law with the
    one-sided, saturating real drive -> with the quantised levels (the tuned rho, u0)."""
    if "full_state" not in lim:
        return []
    rows = []
    for key, bkey, title in (("lqr", "full_state", "LQR, full state"), ("lqg", "observation", "LQG, observation")):
        names = task["tuning"].get(key, {}).get("names")
        if not names or not all(n in task["controllers"] for n in names):
            continue
        b = lim[bkey]["total"]
        fin = [task["controllers"][n]["final"] for n in names]
        rows.append(
            f"| {title} | {b:.4g} | {pm(fin[1]['total'], fin[1]['total_se'])} ({above(fin[1]['total'], b)}) "
            f"| {pm(fin[0]['total'], fin[0]['total_se'])} ({above(fin[0]['total'], b)}) |"
        )
    if not rows:
        return []
    return [
        "",
        "Cost of the actuator's constraints (E(t_final), the tuned law of each row; the bound is its "
        "free-drive limit, attained by the same law with rho = 0, two-sided and unbounded):",
        "",
        "| law | bound (free drive) | one-sided, saturating, continuous | + quantised levels |",
        "|---|---|---|---|",
        *rows,
    ]


def _lq_tuning_markdown(t: dict, title: str) -> list[str]:
    rows = t["rho_table"] + t["offset_table"]
    if not rows:
        return []
    edge = ("; optimum at the grid edge in " + ", ".join(t["edge"])) if t["edge"] else "; optimum inside both grids"
    L = [
        "",
        f"Tuning, {title} (coordinate search: rho at u0 = {rows[0]['offset']:.4g} if swept, then u0 "
        f"at the best rho; rho grid {', '.join(f'{x:.3g}' for x in t['rho_grid'])}, u0 grid "
        f"{', '.join(f'{x:.3g}' for x in t['offset_grid'])}; chosen rho = {t['best'][0]:.4g}, u0 = {t['best'][1]:.4g}{edge}):",
        "",
        "| rho | u0 | E(t_final/2) | E(t_final) |",
        "|---|---|---|---|",
    ]
    L += [
        f"| {r['rho']:.4g} | {r['offset']:.4g} | {pm(r['mid'], r['mid_se'])} | {pm(r['final'], r['final_se'])} |"
        for r in rows
    ]
    return L


# ----------------------------------------------------------------------------- figures
def energy_figure(task: dict, title: str, lim: dict | None = None):
    """Mean total energy vs time of every controller of one task (a matplotlib Figure), with the
    thermal energy and the physical bounds as horizontal lines. The legend sits below the axes, so
    it covers neither the curves nor the bound lines near the floor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optocool.studies.plots import E_LABEL, T_LABEL

    ctrls = task["controllers"]
    fig, ax = plt.subplots(figsize=(7.5, 6.0))
    thermal = None
    for name, m in ctrls.items():
        t = np.asarray(m["curve"]["times"])
        e, se = np.asarray(m["curve"]["mean_total"]), np.asarray(m["curve"]["se_total"])
        (line,) = ax.plot(t, e, lw=1.3, label=name)
        ax.fill_between(t, np.maximum(e - se, e * 1e-3), e + se, color=line.get_color(), alpha=0.2, lw=0)
        thermal = sum(m["thermal_energy"])
    if thermal is not None:
        ax.axhline(thermal, color="0.4", ls=":", lw=1, label=r"thermal $\sum_j (\bar n_j + 1/2)$")
    styles = ("--", "-.", (0, (1, 1)), (0, (5, 1)))
    for (label, value), ls in zip(bound_lines(lim or {}), styles):
        ax.axhline(value, color="k", ls=ls, lw=1, label=f"{label}: {value:.3g}")
    ax.set_yscale("log")
    ax.set_xlabel(T_LABEL)
    ax.set_ylabel("mean total " + E_LABEL)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, frameon=False)
    fig.tight_layout()
    return fig


def _figures(task: dict, n_modes: int, omega, title: str, out_dir: Path, lim: dict | None = None) -> list[Path]:
    """The two PNGs of one task from its metrics dicts (so they can be redrawn from the JSON)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optocool.studies.plots import DPI

    out_dir.mkdir(parents=True, exist_ok=True)
    tag, ctrls = task["tag"], task["controllers"]
    paths = []
    fig = energy_figure(task, title, lim)
    paths.append(out_dir / f"energy_vs_time_{tag}.png")
    fig.savefig(paths[-1], dpi=DPI)
    plt.close(fig)

    names = list(ctrls)
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    width = 0.8 / len(names)
    x = np.arange(n_modes)
    for k, name in enumerate(names):
        f = ctrls[name]["final"]
        ax.bar(
            x + (k - (len(names) - 1) / 2) * width, f["per_mode"], width, yerr=f["per_mode_se"], capsize=2, label=name
        )
    ax.set_yscale("log")
    ref = (lim or {}).get("observation")
    if ref:  # per-mode observation-limited bound: a short black bar over each group
        for j, v in enumerate(ref["per_mode"]):
            ax.hlines(v, j - 0.45, j + 0.45, color="k", lw=1.5, label="observation-limited bound" if j == 0 else None)
    ax.set_xticks(x, [rf"mode {j + 1} ($\omega$ = {omega[j]:g})" for j in range(n_modes)])
    tf = ctrls[names[0]]["final_time"]
    ax.set_ylabel(f"mean energy at t = {tf:g} [quanta]")
    ax.set_title(title + " (final occupancies, ± SE)", fontsize=10)
    ax.grid(alpha=0.3, axis="y", which="both")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
    fig.tight_layout()
    paths.append(out_dir / f"final_modes_{tag}.png")
    fig.savefig(paths[-1], dpi=DPI)
    plt.close(fig)
    return paths


def _title(out: dict, task: dict) -> str:
    if out["coupling"] == "linear":
        return f"{out['config']}, kick scale s = {task['scale']:g}"
    return str(out["config"])


def add_learned(cfg: ExperimentConfig, policy_run, out_dir=None, progress: bool = True, fmu_path=None) -> dict:
    """Add the learned-policy column to an existing comparison without rerunning the baselines.

    Runs the policy of ``policy_run`` on the comparison's own test set (same trajectories, steps,
    batch and test seed as stored in ``out_dir/comparison.json``, hence the same initial states and
    noise as every baseline there) for the task entry with the policy's kick scale, then rewrites
    comparison.json/.md and the figures.
    """
    out_dir = Path(out_dir) if out_dir else runs_root() / f"compare_{cfg.name}"
    path = out_dir / JSON
    if not path.is_file():
        raise CheckpointError(f"no comparison in {out_dir} (run `optocool compare {cfg.name}` first)")
    out = json.loads(path.read_text())
    if out.get("config") != cfg.name:
        raise CheckpointError(f"{path} compares {out.get('config')!r}, not {cfg.name!r}")
    st = out["settings"]
    learned, pcfg = learned_controller(policy_run, cfg)
    learned.name = f"learned policy ({Path(policy_run).name})"  # several runs can stand side by side
    entry = next((t for t in out["tasks"] if math.isclose(t["scale"], pcfg.action.scale)), None)
    if entry is None:
        raise CheckpointError(f"{path} has no task with kick scale {pcfg.action.scale} (the policy's)")
    fmu = fmu_for(cfg, st["batch"], fmu_path)
    t1 = time.perf_counter()
    r = rollout(
        pcfg,
        learned,
        st["trajectories"],
        st["steps"],
        st["batch"],
        seed=st["test_seed"],
        record_every=st["record_every"],
        fmu_path=fmu,
        progress=progress,
    )
    wall = time.perf_counter() - t1
    entry["controllers"][learned.name] = compute_metrics(
        r, pcfg, {"wall_time_s": round(wall, 1), "seed": st["test_seed"]}
    )
    st["policy_run"] = str(policy_run)
    tmp = out_dir / (JSON + ".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(path)
    replot(out_dir)
    if progress:
        print(f"learned policy added to {out_dir}/{MARKDOWN}")
    return out


def replot(out_dir) -> list[Path]:
    """Redraw the figures and comparison.md from ``out_dir/comparison.json``."""
    out_dir = Path(out_dir)
    out = json.loads((out_dir / JSON).read_text())
    if "limits" not in out:  # written before the limits existed: compute them from the named config
        try:
            out["limits"] = limits_or_reason(load_config(out["config"]))
        except ConfigError:
            out["limits"] = None
    paths = []
    for task in out["tasks"]:
        first = next(iter(task["controllers"].values()))
        n = first["n_modes"]
        task["figures"] = [
            p.name
            for p in _figures(task, n, out.get("omega", [1.0] * n), _title(out, task), out_dir, out.get("limits"))
        ]
        paths += [out_dir / f for f in task["figures"]]
    (out_dir / MARKDOWN).write_text(markdown(out))
    return paths


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m optocool.studies.compare OUT_DIR   (redraw figures and comparison.md)")
    for path in replot(sys.argv[1]):
        print(path)
