"""Ablation of the four-mode recipe: what each change buys alone and together, at a reduced budget.

    python -m optocool.studies.ablation [--epochs 15] [--seeds 0 1] [--trajectories 400]
                                        [--runs runs/ablation] [--out docs/results]

Each variant is the recipe ``configs/four_mode_linear_ppo.toml`` with one part changed back (or the
paper's own recipe), trained for ``--epochs`` epochs with each seed, then evaluated greedy on the
first ``--trajectories`` of the common test set (test seed 12345) for the full 20000 steps (t = 1000).
A variant whose run folder already holds metrics.json is not recomputed. Writes
``OUT/ablation.json`` and ``OUT/ablation.md`` (median, min, max of E(t = 1000) over seeds).
"""
from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import numpy as np

from optocool.config import CONFIG_DIR, config_from_dict

RECIPE = "four_mode_linear_ppo"

#: name -> (base config, overrides merged into its TOML tables)
VARIANTS: dict[str, tuple[str, dict]] = {
    "recipe: PPO + log-energy reward + memory (k = 16) + window normalisation, mean readout": (RECIPE, {}),
    "recipe with the argmax readout (the paper's greedy test)": (RECIPE, {"eval": {"readout": "argmax"}}),
    "no memory (history = 1: current (Q, Qdot) and last action, normalised)":
        (RECIPE, {"policy": {"history": 1, "stride": 1}}),
    "no normalisation (window fed at the fixed thermal scale)": (RECIPE, {"policy": {"normalize": "fixed"}}),
    "linear reward (energy_drop: E_t - E_{t+1})": (RECIPE, {"train": {"reward": "energy_drop"}}),
    "REINFORCE instead of PPO (reward-to-go, batch baseline, normalised advantages)":
        (RECIPE, {"train": {"algorithm": "reinforce", "reward_to_go": True, "baseline": "batch",
                            "normalize_advantages": True, "lr": 1e-3}}),
    "paper recipe (REINFORCE, paper reward, memoryless MLP at the thermal scale)": ("four_mode_linear", {}),
}


def _merge(base: dict, over: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for sec, kv in over.items():
        out.setdefault(sec, {}).update(kv)
    return out


def variant_config(name: str, epochs: int, seed: int):
    base, over = VARIANTS[name]
    data = tomllib.loads((CONFIG_DIR / f"{base}.toml").read_text())
    data = _merge(data, over)
    data = _merge(data, {"train": {"epochs": epochs, "seed": seed, "threads": 1,
                                   "validate_every": max(1, epochs // 3) if base == RECIPE else 0}})
    return config_from_dict(data, where=f"ablation variant {name!r}", name=base)


def run(epochs: int, seeds, trajectories: int, runs: Path, out: Path, progress: bool = True) -> dict:
    from optocool.studies.evaluate import METRICS, evaluate
    from optocool.training.engine import train

    results = {"epochs": epochs, "seeds": list(seeds), "test_trajectories": trajectories, "variants": {}}
    for k, name in enumerate(VARIANTS):
        rows = []
        for seed in seeds:
            cfg = variant_config(name, epochs, seed)
            d = runs / f"v{k}" / f"seed{seed}"
            if not (d / METRICS).is_file():
                out_t = train(cfg, d, resume=(d / "checkpoint.pt").is_file(), progress=progress)
                del out_t
                evaluate(d, trajectories=trajectories, batch=min(trajectories, cfg.eval.batch),
                         progress=progress, figures=False)
            m = json.loads((d / METRICS).read_text())
            curve = (d / "learning_curve.csv").read_text().strip().splitlines()
            wall = float(curve[-1].split(",")[6]) if len(curve) > 1 else float("nan")
            rows.append({"seed": seed, "E_final": m["final"]["total"], "E_final_se": m["final"]["total_se"],
                         "run": str(d), "train_wall_s": wall})
            if progress:
                print(f"[{k}] {name} seed {seed}: E(t=1000) = {rows[-1]['E_final']:.4g}", flush=True)
        E = np.array([r["E_final"] for r in rows])
        results["variants"][name] = {"base": VARIANTS[name][0], "overrides": VARIANTS[name][1], "runs": rows,
                                     "median": float(np.median(E)), "min": float(E.min()), "max": float(E.max())}
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "ablation.md").write_text(markdown(results))
    return results


def markdown(res: dict) -> str:
    lines = ["# Ablation: four modes, collective observation (Q, Qdot), kick scale s = 1", "",
             f"Each variant trained {res['epochs']} epochs (80 trajectories x 4000 steps each) per seed "
             f"{res['seeds']}, evaluated greedy on the first {res['test_trajectories']} trajectories of the "
             "common test set (seed 12345) for 20000 steps; E = mean total energy at t = 1000 [quanta], "
             "± its standard error. Variants of the recipe validate every epochs/3 epochs with their own readout. "
             "Reduced budget: the full recipe trains 80 epochs "
             "(docs/results/learned_seeds.json). Reproduce: `python -m optocool.studies.ablation`.", "",
             "| variant | " + " | ".join(f"seed {s}" for s in res["seeds"]) + " | median | train time / seed |",
             "|---|" + "---|" * (len(res["seeds"]) + 2)]
    for name, v in res["variants"].items():
        cells = [f"{r['E_final']:.4g} ± {r['E_final_se']:.2g}" for r in v["runs"]]
        wall = np.mean([r["train_wall_s"] for r in v["runs"]])
        lines.append(f"| {name} | " + " | ".join(cells) + f" | **{v['median']:.4g}** | {wall / 60:.1f} min |")
    lines += ["", "Baselines on the full test set (docs/results/compare_four_mode_linear): tuned cold damping "
              "0.2414 ± 0.0023, Kalman + LQR 0.2133 ± 0.0020, full-state oracle 0.1711 ± 0.0017.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="Ablation of the four-mode recipe at a reduced budget.")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--trajectories", type=int, default=400)
    ap.add_argument("--runs", default="runs/ablation")
    ap.add_argument("--out", default="docs/results")
    a = ap.parse_args(argv)
    res = run(a.epochs, a.seeds, a.trajectories, Path(a.runs), Path(a.out))
    print(markdown(res))


if __name__ == "__main__":
    main()
