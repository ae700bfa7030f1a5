"""Ablation of the four-mode recipe: what each change buys alone and together, at a reduced budget.

    python scripts/ablation.py [--epochs 25] [--seeds 0 1] [--trajectories 400]
                                        [--runs runs/ablation] [--out docs/results] [--address ADDR]

Each variant is the recipe ``agent/optocool/configs/four_mode_linear_ppo.toml`` with one part changed back (or the
paper's own recipe), trained for ``--epochs`` epochs with each seed, then evaluated greedy on the
first ``--trajectories`` of the common test set (test seed 12345) for the full 20000 steps (t = 1000).
Every variant is one ``optocool sweep`` over the seeds (Ray: the seeds run in parallel, an
interrupted ablation resumes and nothing finished is recomputed; ``RUNS/v<k>`` is variant k's sweep
folder). A variant read out otherwise than by argmax also reports its argmax test. Writes
``OUT/ablation.json`` and ``OUT/ablation_table.md`` (median, min, max of E(t = 1000) over seeds).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from optocool.training.runfolder import write_files

RECIPE = "four_mode_linear_ppo"

#: name -> (base config, --set overrides)
VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "recipe: PPO + log-energy reward + memory (k = 16) + window normalisation; mean readout (argmax in brackets)": (
        RECIPE,
        (),
    ),
    "gaussian head instead of the softmax; argmax readout": (RECIPE, ("policy.head=gaussian", "eval.readout=argmax")),
    "no memory (history = 1: current (Q, Qdot) and last action, normalised)": (
        RECIPE,
        ("policy.history=1", "policy.stride=1"),
    ),
    "no normalisation (window fed at the fixed thermal scale)": (RECIPE, ("policy.normalize=fixed",)),
    "linear reward (energy_drop: E_t - E_{t+1})": (RECIPE, ("train.reward=energy_drop",)),
    "REINFORCE instead of PPO (reward-to-go, batch return baseline, normalised advantages)": (
        RECIPE,
        (
            "train.algorithm=reinforce",
            "train.reward_to_go=true",
            "train.return_baseline=batch",
            "train.normalize_advantages=true",
            "train.lr=1e-3",
        ),
    ),
    "paper recipe (REINFORCE, paper reward, memoryless MLP at the thermal scale; argmax)": ("four_mode_linear", ()),
}


def variant_overrides(name: str, epochs: int, trajectories: int) -> list[str]:
    """The --set overrides of a variant at the reduced budget (its own, then the budget's)."""
    base, own = VARIANTS[name]
    if base == RECIPE and not any(o.startswith("eval.readout=") for o in own):
        # one readout for every variant of the recipe: the nearest-level mean (argmax beside it)
        own = ("eval.readout=mean", *own)
    budget = [
        f"train.epochs={epochs}",
        "train.threads=1",
        f"eval.trajectories={trajectories}",
        f"eval.batch={min(trajectories, 1000)}",
    ]
    if base == RECIPE:  # the recipe's greedy validation, scaled to the budget (the paper has none)
        budget.append(f"train.validate_every={max(1, epochs // 3)}")
    return list(own) + budget


def run(
    epochs: int, seeds, trajectories: int, runs: Path, out: Path, progress: bool = True, address: str | None = None
) -> dict:
    from optocool.studies.sweep import start_ray, sweep

    results = {"epochs": epochs, "seeds": list(seeds), "test_trajectories": trajectories, "variants": {}}
    ray, started = start_ray(address)  # one Ray for every variant's sweep
    try:
        for k, name in enumerate(VARIANTS):
            base = VARIANTS[name][0]
            res = sweep(
                base,
                seeds,
                overrides=variant_overrides(name, epochs, trajectories),
                out=runs / f"v{k}",
                progress=progress,
                figures=False,
                run_figures=False,
            )
            rows = []
            for r in res["trials"]:
                if r["status"] != "done":
                    raise SystemExit(
                        f"error: ablation variant {k} ({name}) seed {r['seed']}: {r['status']} "
                        f"({r.get('error')}); rerun the same command to resume"
                    )
                rows.append(
                    {
                        "seed": r["seed"],
                        "E_final": r["E_final"],
                        "E_final_se": r["E_final_se"],
                        "E_final_argmax": r.get("E_final_argmax"),
                        "readout": r.get("readout"),
                        "run": str(runs / f"v{k}" / r["run_dir"]),
                        "train_wall_s": r["train_wall_time_s"],
                    }
                )
                if progress:
                    print(f"[{k}] {name} seed {r['seed']}: E(t=1000) = {r['E_final']:.4g}", flush=True)
            E = np.array([r["E_final"] for r in rows])
            results["variants"][name] = {
                "base": base,
                "overrides": list(VARIANTS[name][1]),
                "runs": rows,
                "median": float(np.median(E)),
                "min": float(E.min()),
                "max": float(E.max()),
            }
    finally:
        if started:
            ray.shutdown()
    out.mkdir(parents=True, exist_ok=True)
    write_files(
        {out / "ablation.json": json.dumps(results, indent=1) + "\n", out / "ablation_table.md": markdown(results)}
    )
    return results


def markdown(res: dict) -> str:
    lines = [
        "# Ablation: four modes, collective observation (Q, Qdot), kick scale s = 1",
        "",
        f"Each variant trained {res['epochs']} epochs (80 trajectories x 4000 steps each) per seed "
        f"{res['seeds']}, evaluated greedy on the first {res['test_trajectories']} trajectories of the "
        "common test set (seed 12345) for 20000 steps; E = mean total energy at t = 1000 [quanta], "
        "± its standard error. Variants of the recipe validate every epochs/3 epochs with their own readout. "
        "Reduced budget: the full recipe trains 80 epochs "
        "(docs/results/learned_seeds.json). Reproduce: `python scripts/ablation.py`.",
        "",
        "| variant | " + " | ".join(f"seed {s}" for s in res["seeds"]) + " | median | train time / seed |",
        "|---|" + "---|" * (len(res["seeds"]) + 2),
    ]
    for name, v in res["variants"].items():
        cells = [
            f"{r['E_final']:.4g} ± {r['E_final_se']:.2g}"
            + (f" ({r['E_final_argmax']:.4g})" if r.get("E_final_argmax") is not None else "")
            for r in v["runs"]
        ]
        wall = np.mean([r["train_wall_s"] for r in v["runs"]])
        lines.append(f"| {name} | " + " | ".join(cells) + f" | **{v['median']:.4g}** | {wall / 60:.1f} min |")
    lines += [
        "",
        "Baselines on the full test set (docs/results/compare_four_mode_linear): tuned cold damping "
        "0.2414 ± 0.0023, Kalman + LQR 0.2133 ± 0.0020, full-state oracle 0.1711 ± 0.0017.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Ablation of the four-mode recipe at a reduced budget.")
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--trajectories", type=int, default=400)
    ap.add_argument("--runs", default="runs/ablation")
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    a = ap.parse_args(argv)
    from optocool.config import ConfigError

    try:
        res = run(a.epochs, a.seeds, a.trajectories, Path(a.runs), Path(a.out), address=a.address)
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    print(markdown(res))


if __name__ == "__main__":
    main()
