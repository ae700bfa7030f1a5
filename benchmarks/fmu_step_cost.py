"""Cost of one batched plant step through the FMU: fmi2SetReal (drive and noise inputs) +
fmi2DoStep + fmi2GetReal (Q, Qdot), via FMUPlant.step, for B = 1, 80 and 1000, with optocool's
native FMI library and pythonfmu's stock one side by side, against the in-process core's step.

    python benchmarks/fmu_step_cost.py [--steps 300] [--batch 1 80 1000] [--repeats 3]

Builds the four_mode_linear FMUs it needs (both binaries) into the default FMU folder
(:func:`optocool_plant.build.fmu_dir`) and prints, per B, noise source and binary, the median and
interquartile range of the wall time per step, and the FMI cost per trajectory-step:
(median FMU step - median core step) / B, where the core step is ``optocool_plant.core.Plant``'s
step + observe for the same inputs (the physics the FMU runs, without FMI). Target (issue 10):
FMI cost <= 0.15 us per trajectory-step at B = 1000 with noise as inputs. The modes are
interleaved within each repeat so machine load hits them alike.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from optocool_plant.build import build_fmu
from optocool_plant.core import Plant
from optocool_plant.params import PRESETS

from optocool.fmi import FMUPlant

CFG = PRESETS["four_mode_linear"]


def _inputs(B: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, CFG.drive_max, (n, B)), rng.standard_normal((n, B, CFG.n_modes, 2))


def fmu_step_times(path: Path, noise_source: str, steps: int, warmup: int = 20) -> np.ndarray:
    with FMUPlant(path, CFG, noise_source=noise_source, seed=1) as plant:
        drives, normals = _inputs(plant.batch, warmup + steps)
        xi = (lambda k: normals[k]) if noise_source == "input" else (lambda k: None)
        plant.reset()
        out = np.empty(steps)
        for k in range(warmup + steps):
            t0 = time.perf_counter()
            plant.step(drives[k], xi(k))
            if k >= warmup:
                out[k - warmup] = time.perf_counter() - t0
    return out


def core_step_times(B: int, noise_source: str, steps: int, warmup: int = 20) -> np.ndarray:
    plant = Plant(CFG, B)
    plant.set_state(np.zeros((B, CFG.n_modes)), np.zeros((B, CFG.n_modes)))
    drives, normals = _inputs(B, warmup + steps)
    rng = np.random.Generator(np.random.PCG64(1))
    out = np.empty(steps)
    for k in range(warmup + steps):
        t0 = time.perf_counter()
        xi = normals[k] if noise_source == "input" else rng.standard_normal((B, CFG.n_modes, 2))
        plant.step(drives[k], xi)
        plant.observe()
        if k >= warmup:
            out[k - warmup] = time.perf_counter() - t0
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 80, 1000])
    a = ap.parse_args(argv)
    print(
        f"{'B':>6} {'noise':>8} {'mode':>7} {'median ms/step':>15} {'IQR ms':>15} "
        f"{'us/trajectory':>14} {'FMI cost us/traj-step':>22}"
    )
    for B in a.batch:
        paths = {b: build_fmu("four_mode_linear", B, quiet=True, binary=b) for b in ("native", "stock")}
        for noise in ("input", "internal"):
            t = {k: [] for k in ("core", "native", "stock")}
            for _ in range(a.repeats):
                t["core"].append(core_step_times(B, noise, a.steps))
                for b, p in paths.items():
                    t[b].append(fmu_step_times(p, noise, a.steps))
            core_med = float(np.median(np.concatenate(t["core"]))) * 1e3
            for mode in ("core", "native", "stock"):
                x = np.concatenate(t[mode]) * 1e3
                q1, med, q3 = np.percentile(x, [25, 50, 75])
                cost = "" if mode == "core" else f"{1e3 * (med - core_med) / B:.3f}"
                print(
                    f"{B:>6} {noise:>8} {mode:>7} {med:>15.3f} {f'{q1:.3f}-{q3:.3f}':>15} "
                    f"{1e3 * med / B:>14.3f} {cost:>22}"
                )
    print("target: FMI cost <= 0.15 us per trajectory-step at B = 1000, noise as inputs (native)")


if __name__ == "__main__":
    main()
