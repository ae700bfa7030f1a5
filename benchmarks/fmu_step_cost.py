"""Cost of one batched plant step through the FMU: fmi2SetReal (drive and noise inputs) +
fmi2DoStep + fmi2GetReal (Q, Qdot), via FMUPlant.step, for B = 1, 80 and 1000.

    python benchmarks/fmu_step_cost.py [--steps 300] [--batch 1 80 1000]

Builds the four_mode_linear FMUs it needs into build/fmus (build/build_fmu.py) and prints the
median and interquartile range of the wall time per step, for noise from inputs (the default:
the caller's normals, B*N*2 extra inputs per step) and from the FMU's internal source.
"""
from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import numpy as np

from optocool.fmi import FMUPlant
from optocool_plant.params import PRESETS

ROOT = Path(__file__).resolve().parents[1]


def _build_fmu():
    spec = importlib.util.spec_from_file_location("optocool_build_fmu", ROOT / "build" / "build_fmu.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.build_fmu


def step_times(path: Path, noise_source: str, steps: int, warmup: int = 20) -> np.ndarray:
    cfg = PRESETS["four_mode_linear"]
    with FMUPlant(path, cfg, noise_source=noise_source, seed=1) as plant:
        B, N = plant.batch, plant.n_modes
        rng = np.random.default_rng(0)
        drives = rng.uniform(0, cfg.drive_max, (warmup + steps, B))
        normals = rng.standard_normal((warmup + steps, B, N, 2))
        xi = (lambda k: normals[k]) if noise_source == "input" else (lambda k: None)
        plant.reset()
        out = np.empty(steps)
        for k in range(warmup + steps):
            t0 = time.perf_counter()
            plant.step(drives[k], xi(k))
            if k >= warmup:
                out[k - warmup] = time.perf_counter() - t0
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 80, 1000])
    a = ap.parse_args(argv)
    build = _build_fmu()
    print(f"{'B':>6} {'noise':>8} {'median ms/step':>15} {'IQR ms':>15} {'us/trajectory':>14}")
    for B in a.batch:
        path = build("four_mode_linear", B, quiet=True)
        for noise in ("input", "internal"):
            t = step_times(path, noise, a.steps) * 1e3
            q1, med, q3 = np.percentile(t, [25, 50, 75])
            print(f"{B:>6} {noise:>8} {med:>15.3f} {f'{q1:.3f}-{q3:.3f}':>15} {1e3 * med / B:>14.2f}")


if __name__ == "__main__":
    main()
