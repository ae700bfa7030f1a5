"""Claims over training seeds: one config trained with seeds 0..4, each evaluated greedy on the common
test set (eval.trajectories x eval.steps, eval.seed), summarised by median, min and max.

The seeds are trained and evaluated by ``optocool sweep`` (Ray; resumable, one run folder per seed)::

    optocool sweep CONFIG --seeds 0 1 2 3 4 --out runs/sweeps/NAME
    optocool seeds summarise NAME CONFIG runs/sweeps/NAME/seed=* [--out docs/results]

``summarise`` reads every run folder's ``config.json`` (the seed) and ``metrics.json`` (``optocool
evaluate``; ``metrics_argmax.json`` too when the run's readout is not argmax), merges the entry
``NAME`` into ``OUT/learned_seeds.json``::

    {"<NAME>": {"config": "agent/optocool/configs/<file>.toml", "seeds": [{"seed": 0, "E_final": ..., "E_final_se": ...,
                "cooling_factor": ..., "cooling_factor_se": ..., "t_final": ..., "run": ...,
                "epochs": ..., "train_wall_s": ..., "s_per_epoch": ..., "rollout_share": ...}, ...],
                "median_E_final": ..., "min_E_final": ..., "max_E_final": ...}}

(E_final = mean total energy at the evaluation's last time, t = 1000 / omega_1 for the default
20000 steps, in quanta) and draws ``OUT/<NAME>_seeds.png``: the learning curves of every seed
(mean energy at the end of the training episodes; median line and min-max band) and, per seed, how
often the greedy policy uses each action level in the steady state (second half of the test).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from optocool.policy_spec import DETERMINISTIC_READOUTS
from optocool.training.runfolder import METRICS, write_file

SEEDS_JSON = "learned_seeds.json"


def _curve(run: Path) -> tuple[np.ndarray, np.ndarray]:
    with open(run / "learning_curve.csv") as f:
        rows = list(csv.DictReader(f))
    return (np.array([float(r["epoch"]) for r in rows]), np.array([float(r["mean_final_energy"]) for r in rows]))


#: second evaluations beside a run's main one (``optocool evaluate RUN --readout R`` -> metrics_R.json)
OTHER_READOUTS = DETERMINISTIC_READOUTS


def _metrics_file(run: Path, main: str | None) -> Path:
    return run / (f"metrics_{main}.json" if main else METRICS)


def run_record(run: str | Path, main: str | None = None) -> dict:
    """One seed's line of learned_seeds.json from its run folder (trained and evaluated).

    ``main``: take the evaluation ``metrics_<main>.json`` as the seed's result (default metrics.json);
    the others found are added as ``E_final_<readout>``."""
    run = Path(run)
    path = _metrics_file(run, main)
    if not path.is_file():
        how = f" --readout {main}" if main else ""
        raise FileNotFoundError(f"{path} not found (run `optocool evaluate {run}{how}` first)")
    m = json.loads(path.read_text())
    cfg = json.loads((run / "config.json").read_text())
    rec = {
        "seed": int(cfg["train"]["seed"]),
        "E_final": m["final"]["total"],
        "E_final_se": m["final"]["total_se"],
        "cooling_factor": m["cooling_factor"],
        "cooling_factor_se": m["cooling_factor_se"],
        "t_final": m["final_time"],
        "run": str(run),
        "epochs": int(m["settings"].get("checkpoint_epoch", -1)),
        "test_trajectories": m["settings"]["trajectories"],
        "test_seed": m["settings"]["seed"],
    }
    if (run / "learning_curve.csv").is_file():
        with open(run / "learning_curve.csv") as f:
            rows = list(csv.DictReader(f))
        if rows:
            rec["train_wall_s"] = float(rows[-1]["wall_time"])
            rec["s_per_epoch"] = rec["train_wall_s"] / len(rows)
    rec["readout"] = m["settings"].get("readout", "argmax" if m["settings"].get("greedy", True) else "sample")
    if m.get("actions"):
        rec["steady_mean_action"] = m["actions"]["steady_mean_action"]
    seen = {rec["readout"]}
    for p in [run / f"metrics_{r}.json" for r in OTHER_READOUTS] + [run / METRICS]:  # each file read once
        if p == path or not p.is_file():
            continue
        mo = json.loads(p.read_text())
        r = mo["settings"].get("readout")
        if r in OTHER_READOUTS and r not in seen:
            seen.add(r)
            rec[f"E_final_{r}"], rec[f"E_final_{r}_se"] = mo["final"]["total"], mo["final"]["total_se"]
    return rec


def summarise(name: str, config: str, runs, main: str | None = None) -> dict:
    """The learned_seeds.json entry of one config from its seeds' run folders."""
    seeds = sorted((run_record(r, main) for r in runs), key=lambda r: r["seed"])
    E = np.array([s["E_final"] for s in seeds])
    out = {
        "config": config,
        "readout": seeds[0]["readout"],
        "seeds": seeds,
        "median_E_final": float(np.median(E)),
        "min_E_final": float(E.min()),
        "max_E_final": float(E.max()),
    }
    for r in OTHER_READOUTS:
        if all(f"E_final_{r}" in s for s in seeds):
            Ea = np.array([s[f"E_final_{r}"] for s in seeds])
            out.update(
                {
                    f"median_E_final_{r}": float(np.median(Ea)),
                    f"min_E_final_{r}": float(Ea.min()),
                    f"max_E_final_{r}": float(Ea.max()),
                }
            )
    return out


def write_entry(out_dir: str | Path, name: str, entry: dict) -> Path:
    """Merge ``entry`` as ``name`` into OUT/learned_seeds.json (other configs' entries are kept)."""
    path = Path(out_dir) / SEEDS_JSON
    data = json.loads(path.read_text()) if path.is_file() else {}
    data[name] = entry
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_file(path, json.dumps(data, indent=1) + "\n")


def plot_seeds(
    name: str,
    runs,
    out_png: str | Path,
    baselines: dict | None = None,
    comparison: str | Path | None = None,
    scale: float | None = None,
    main: str | None = None,
) -> Path:
    """Learning curves over seeds (median, min-max band, every seed thin), action statistics and,
    with ``comparison`` (a comparison.json on the same test set), energy against time for every
    seed's policy beside the baseline controllers of the task with kick scale ``scale``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optocool.studies.plots import save_figure

    runs = [Path(r) for r in runs]
    fig, (ax, bx, cx) = plt.subplots(1, 3, figsize=(16, 4.6), gridspec_kw={"width_ratios": [1.3, 1, 1.3]})
    curves = [_curve(r) for r in runs]
    n = min(len(c[0]) for c in curves)
    Y = np.array([c[1][:n] for c in curves])
    x = curves[0][0][:n]
    for ep, y in curves:
        ax.plot(ep, y, lw=0.6, alpha=0.5)
    ax.fill_between(x, Y.min(0), Y.max(0), color="C0", alpha=0.2, lw=0, label="min-max over seeds")
    ax.plot(x, np.median(Y, 0), color="C0", lw=2, label=f"median of {len(runs)} seeds")
    for k, (lab, val) in enumerate((baselines or {}).items()):
        ax.axhline(val, color=f"C{k + 1}", ls="--", lw=1, label=f"{lab} (t = 1000, greedy test)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean total energy at the end of the training episodes [quanta]")
    ax.set_title(f"{name}: learning curves (sampled actions)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    width = 0.8 / max(1, len(runs))
    for k, r in enumerate(runs):
        m = json.loads(_metrics_file(r, main).read_text())
        a = m.get("actions")
        if not a:
            continue
        c = np.asarray(a["steady_counts"], float)
        seed = json.loads((r / "config.json").read_text())["train"]["seed"]
        bx.bar(
            np.arange(c.size) + (k - (len(runs) - 1) / 2) * width,
            c / c.sum(),
            width,
            label=f"seed {seed}: mean a = {a['steady_mean_action']:.2f}",
        )
    bx.set_yscale("log")
    bx.set_xlabel("action level a")
    bx.set_ylabel("share of steps (second half of the test)")
    bx.set_title("test policy (its readout): how often each level", fontsize=10)
    bx.legend(fontsize=7)
    bx.grid(alpha=0.3, axis="y", which="both")
    for k, (lab, val) in enumerate((baselines or {}).items()):
        cx.axhline(val, color=f"C{k + 1}", ls="--", lw=1, label=f"{lab}: E(t = 1000)")
    if comparison is not None:
        comp = json.loads(Path(comparison).read_text())
        tasks = comp["tasks"]
        task = next((t for t in tasks if scale is None or abs(t["scale"] - scale) < 1e-12), tasks[0])
        for cname, m in task["controllers"].items():
            if cname.startswith("learned"):
                continue
            cx.plot(m["curve"]["times"], m["curve"]["mean_total"], lw=1.2, ls="--", label=cname)
    for k, r in enumerate(runs):
        m = json.loads(_metrics_file(r, main).read_text())
        cx.plot(
            m["curve"]["times"],
            m["curve"]["mean_total"],
            lw=1.0,
            color="k",
            alpha=0.6,
            label="learned, every seed" if k == 0 else None,
        )
    if True:
        cx.set_yscale("log")
        cx.set_xlabel(r"time $t$ [$1/\omega_1$]")
        cx.set_ylabel("mean total energy [quanta]")
        cx.set_title("test set: learned policies beside the baselines", fontsize=10)
        cx.grid(alpha=0.3, which="both")
        cx.legend(fontsize=6)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, out_png)


#: the command's description (``optocool seeds``): the docstring's first paragraph
DESCRIPTION = " ".join(__doc__.split("\n\n")[0].split())


def add_arguments(top: argparse.ArgumentParser) -> None:
    """The arguments of ``optocool seeds`` (summarise) on ``top``."""
    sub = top.add_subparsers(dest="seeds_cmd", required=True, metavar="ACTION", help="summarise")
    ap = sub.add_parser("summarise", help="write learned_seeds.json and the seeds figure")
    ap.add_argument("name", help="entry name in learned_seeds.json (the config's name)")
    ap.add_argument("config", help="the config file the runs were trained from (recorded as given)")
    ap.add_argument("runs", nargs="+", help="run folders, one per seed, each trained and evaluated")
    ap.add_argument("--out", default="docs/results", help="folder of learned_seeds.json and the figure")
    ap.add_argument(
        "--metrics",
        default=None,
        metavar="READOUT",
        help="take each run's metrics_READOUT.json (optocool evaluate --readout READOUT) as its result",
    )
    ap.add_argument("--comparison", default=None, help="comparison.json on the same test set (baseline curves)")
    ap.add_argument("--scale", type=float, default=None, help="kick scale of the comparison's task")
    ap.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="LABEL=E",
        help="a baseline's E(t=1000) to draw as a line, e.g. 'cold damping=0.2414'",
    )


def run(a: argparse.Namespace) -> int:
    """``optocool seeds summarise``: learned_seeds.json's entry and the seeds figure."""
    try:
        entry = summarise(a.name, a.config, a.runs, a.metrics)
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    path = write_entry(a.out, a.name, entry)
    base = dict(b.split("=", 1) for b in a.baseline)
    png = plot_seeds(
        a.name,
        a.runs,
        Path(a.out) / f"{a.name}_seeds.png",
        {k: float(v) for k, v in base.items()},
        comparison=a.comparison,
        scale=a.scale,
        main=a.metrics,
    )
    E = [s["E_final"] for s in entry["seeds"]]
    print(
        f"{a.name}: E_final median {entry['median_E_final']:.4g}, min {min(E):.4g}, max {max(E):.4g} "
        f"quanta over seeds {[s['seed'] for s in entry['seeds']]}; written to {path}, {png}"
    )
    return 0


def main(argv=None) -> None:
    """``python -m optocool.studies.seeds``: the same command as ``optocool seeds``."""
    top = argparse.ArgumentParser(description=DESCRIPTION)
    add_arguments(top)
    run(top.parse_args(argv))


if __name__ == "__main__":
    main()
