"""Short human-readable reports (Markdown) that put the numbers and the figures together.

``write_report(run_dir)`` writes ``run_dir/report.md`` from ``run_dir/metrics.json`` and the PNGs in
``run_dir/figures`` (both written by :func:`optocool.studies.evaluate.evaluate`); it can be rerun on its own:
``optocool report RUN_DIR``. ``write_thermalization_report(out_dir, summary)`` does the same
for :mod:`optocool.studies.thermalization`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from optocool.config import plant_label
from optocool.controllers.limits import above, reference_bound
from optocool.training.runfolder import METRICS, TRAJECTORIES, write_file

LEARNING_CURVE = "learning_curve.csv"


def pm(m, s, digits: int = 4) -> str:
    """``m ± s`` for tables: m to ``digits`` significant digits, s to 2; just m when s is None or not
    finite, ``n/a`` when m is None."""
    if m is None:
        return "n/a"
    if s is None or not math.isfinite(s):
        return f"{m:.{digits}g}"
    return f"{m:.{digits}g} ± {s:.2g}"


def _energy_table(m: dict) -> list[str]:
    n = m["n_modes"]
    head = ["quantity"] + [f"mode {j + 1}" for j in range(n)] + (["total"] if n > 1 else ["energy"])
    rows = [head, ["---"] * len(head)]

    def row(name, d):
        if d is None:
            return [name] + ["n/a"] * (n + 1)
        cells = [pm(v, s) for v, s in zip(d["per_mode"], d["per_mode_se"])] if n > 1 else []
        return [name] + cells + [pm(d["total"], d["total_se"])]

    rows.append(
        row(
            "thermal  n̄ + 1/2",
            {
                "per_mode": m["thermal_energy"],
                "per_mode_se": [None] * n,
                "total": sum(m["thermal_energy"]),
                "total_se": None,
            },
        )
    )
    rows.append(row("initial  (t = 0)", m["initial"]))
    for key, d in m["energy_at"].items():
        rows.append(row(f"t = {key}", d) if d else [f"t = {key}"] + ["beyond T"] * (len(head) - 1))
    rows.append(row(f"final  (t = {m['final_time']:g})", m["final"]))
    cf = m["cooling_factor_per_mode"], m["cooling_factor_per_mode_se"]
    rows.append(
        ["cooling factor E(0)/E(T)"]
        + ([pm(c, s) for c, s in zip(*cf)] if n > 1 else [])
        + [pm(m["cooling_factor"], m["cooling_factor_se"])]
    )
    return ["| " + " | ".join(r) + " |" for r in rows]


def _limits_paragraph(m: dict) -> list[str]:
    """The final energy against the physical limits stored in metrics.json (``optocool limits``)."""
    lim = m.get("limits")
    if not lim:
        return []
    ref = reference_bound(lim)
    if ref is None:
        return [f"Physical limits: none computed ({lim.get('not_applicable', 'not applicable')}).", ""]
    e = m["final"]["total"]
    parts = [f"{ref[0]} {ref[1]:.4g} quanta"]
    if "full_state" in lim:
        parts.insert(0, f"full-state bound {lim['full_state']['total']:.4g}")
    return [
        f"Physical limits (`optocool limits {m['config']}`, docs/theory.md section 6): "
        + ", ".join(parts)
        + f". The final energy {e:.4g} is {above(e, ref[1])} the {ref[0]}.",
        "",
    ]


#: how the evaluation chose its actions, per readout (settings["readout"]; "sample": not greedy)
READOUTS = {
    "argmax": "greedy (argmax)",
    "mean": "deterministic: the level nearest the policy's mean action (mean readout)",
    "dither": "deterministic: error-diffusion quantisation of the policy's mean action (dither readout)",
    "sample": "sampled from the policy",
}


def train_command(run_dir: Path, config: str) -> str:
    """The ``optocool train`` command that trains this run's config (its config.json): the shipped
    config ``config`` with the ``--set`` overrides that make it the run's, or the config.json itself."""
    import shlex

    from optocool.config import ConfigError, config_from_full_dict
    from optocool.loading import load_config, overrides_between

    try:
        cfg = config_from_full_dict(json.loads((run_dir / "config.json").read_text()))
        sets = overrides_between(load_config(config), cfg)
    except (OSError, ValueError, ConfigError):  # no config.json (or unreadable), or not a shipped name
        sets = None
        if not (run_dir / "config.json").is_file():
            return f"optocool train {config} --run-dir {run_dir}"
    if sets is None:
        return f"optocool train {run_dir / 'config.json'} --run-dir {run_dir}"
    return " ".join(["optocool train", config, *(f"--set {shlex.quote(x)}" for x in sets), f"--run-dir {run_dir}"])


def write_report(run_dir: str | Path) -> Path:
    """run_dir/report.md from metrics.json and figures/*.png (returns its path)."""
    run_dir = Path(run_dir)
    m = json.loads((run_dir / METRICS).read_text())
    s = m["settings"]
    figs = sorted((run_dir / "figures").glob("*.png")) if (run_dir / "figures").is_dir() else []
    main = [f for f in figs if f.stem in ("fig2", "fig3")]
    panels = [f for f in figs if f not in main and f.stem != "fig_a1e"]
    readout = s.get("readout", "argmax") if s["greedy"] else "sample"
    mode = READOUTS.get(readout, f"read out by {readout!r}")
    how = f" --readout {readout}" if s["greedy"] else " --sampled"
    L = [
        f"# Evaluation of `{run_dir.name}`: {plant_label(m['preset'], m.get('n_modes'))} (config {m['config']})",
        "",
        f"Policy from `checkpoint.pt` (epoch {s.get('checkpoint_epoch', '?')}), actions {mode}, on "
        f"{s['trajectories']} fresh thermal trajectories for {s['steps']} steps of dt = {s['dt']:g} "
        f"(T = {m['final_time']:g} [1/ω₁]), test-set seed {s['seed']}, FMU batch {s['batch']}, "
        f"integrator `{s.get('integrator', '?')}`. Wall time {s['wall_time_s']:.1f} s.",
        "",
        "Energies in quanta (mean ± standard error over the trajectories). The cooling factor is "
        "initial over final mean total energy; its uncertainty is first-order error propagation "
        "including the covariance of the paired initial/final energies.",
        "",
        *_energy_table(m),
        "",
    ]
    L += _limits_paragraph(m)
    ttc = m.get("time_to_cool", {})
    if ttc:
        L += [
            "Time for the mean total energy to fall by a factor: "
            + ", ".join(f"{k}: {'not reached' if v is None else f't = {v:g}'}" for k, v in ttc.items()),
            "",
        ]
    L += ["## Figures", ""]
    for f in main:
        L += [f"![{f.stem}](figures/{f.name})", ""]
    if panels:
        L += ["Single panels: " + ", ".join(f"[{f.stem}](figures/{f.name})" for f in panels), ""]
    lc = run_dir / "figures" / "fig_a1e.png"
    if lc.is_file():
        L += ["Learning curve (paper Fig. A1 (e)):", "", "![learning curve](figures/fig_a1e.png)", ""]
    elif not (run_dir / LEARNING_CURVE).is_file():
        L += [
            f"No learning curve: `{LEARNING_CURVE}` is not in the run folder (it is written by `optocool train`).",
            "",
        ]
    else:
        L += [f"No learning curve: `{LEARNING_CURVE}` has no `epoch`/`mean_return` columns.", ""]
    L += [
        "## Reproduce",
        "",
        "```",
        f"{train_command(run_dir, m['config'])}    # training (config stored in the checkpoint)",
        f"optocool evaluate {run_dir} --trajectories {s['trajectories']} --steps {s['steps']} "
        f"--batch {s['batch']}{how}",
        "```",
        "",
        f"Raw arrays: `{TRAJECTORIES}` (initial/final (q, p) of every trajectory, recorded mean "
        f"energies, example trajectories); all numbers: `{METRICS}`.",
        "",
    ]
    return write_file(run_dir / "report.md", "\n".join(L))


def write_thermalization_report(out_dir: str | Path, summary: dict) -> Path:
    """out_dir/report.md for the thermalisation demo (paper Fig. A1 (a)-(d))."""
    out_dir = Path(out_dir)
    s = summary
    L = [
        "# Thermalisation without feedback (paper Fig. A1 (a)-(d))",
        "",
        f"One mode, γ = {s['gamma']:g}, n̄ = {s['nbar']:g}, {s['trajectories']} trajectories from a cold "
        f"thermal state (mean energy E₀ = {s['initial_energy']:g} quanta) to t = {s['t_end']:g} "
        f"(γt = {s['gamma'] * s['t_end']:.3g}), FMU exact integrator with communication step "
        f"h = {s['h']:g} (plus {s['fine_steps']} steps of dt = {s['fine_dt']:g} at the start and "
        f"the end for panel (c)). Seed {s['seed']}, wall time {s['wall_time_s']:.1f} s.",
        "",
        "Analytic mean energy: ⟨E(t)⟩ = (n̄ + 1/2)(1 − e^(−γt)) + E₀ e^(−γt); z = (simulation − analytic)/SE.",
        "",
        "| t | γt | simulated ⟨E⟩ [quanta] | analytic | z |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in s["checkpoints"]:
        L.append(
            f"| {r['time']:g} | {r['gamma_t']:.3g} | {pm(r['mean'], r['se'])} | {r['analytic']:.4g} | {r['z']:+.2f} |"
        )
    L += [
        "",
        f"Largest |z| over all {s['n_times']} recorded times: {s['max_abs_z']:.2f}. "
        f"Kolmogorov-Smirnov test of the final energies against the exponential law with the "
        f"analytic mean at t = {s['t_end']:g}: p = {s['ks_pvalue']:.3f}.",
        "",
        "![Fig. A1](fig_a1.png)",
        "",
        "Reproduce (defaults): `optocool thermalization --out " + str(out_dir) + "`; these settings: "
        f"`thermalization(load_config('thermalization'), {str(out_dir)!r}, trajectories={s['trajectories']}, "
        f"t_end={s['t_end']:g}, h={s['h']:g}, initial_energy={s['initial_energy']:g}, seed={s['seed']})`.",
        "",
    ]
    return write_file(out_dir / "report.md", "\n".join(L))
