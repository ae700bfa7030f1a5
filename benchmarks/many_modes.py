"""Cost against the number of modes N: one FMU doStep at B trajectories (native binary) against the
in-process core and the time to open the FMU, at N = 4, 16, 64 (the training-epoch timing
issue 24 asks for is not here yet).

    python benchmarks/many_modes.py [--batch 1000] [--steps 200]

Prints medians and the growth with N (the plant ~ linear in N, the policy flat). Short runs; on a
shared machine say "under load" when quoting them.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np


def main(argv=None) -> int:
    from optocool_plant import core
    from optocool_plant.build import build_fmu
    from optocool_plant.params import preset_plant

    from optocool.fmi import FMUPlant

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--modes", type=int, nargs="+", default=[4, 16, 64])
    a = ap.parse_args(argv)
    out = tempfile.mkdtemp(prefix="optocool_bench_")
    rows = []
    for N in a.modes:
        cfg = preset_plant("membrane", N)
        path = build_fmu("membrane", a.batch, out=out, quiet=True, modes=N)
        t0 = time.perf_counter()
        plant = FMUPlant(path, cfg)
        plant.reset()
        t_open = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        d, xi = plant.inputs
        ts = []
        for _ in range(a.steps):
            rng.standard_normal(out=xi)
            t = time.perf_counter()
            plant.step_inputs()
            ts.append(time.perf_counter() - t)
        plant.close()
        ref = core.Plant(cfg, a.batch)
        tc = []
        for _ in range(a.steps):
            x = rng.standard_normal((a.batch, N, 2))
            t = time.perf_counter()
            ref.step(0.0, x)
            ref.observe()
            tc.append(time.perf_counter() - t)
        rows.append((N, t_open, statistics.median(ts), statistics.median(tc)))
    print(f"B = {a.batch}; medians of {a.steps} steps [ms]")
    print(f"{'N':>4} {'open [s]':>9} {'FMU step':>9} {'core step':>10} {'core/FMU':>9}")
    for N, to, fs, cs in rows:
        print(f"{N:>4} {to:>9.3f} {1e3 * fs:>9.3f} {1e3 * cs:>10.3f} {cs / fs:>9.2f}")
    n0, f0 = rows[0][0], rows[0][2]
    for N, _, fs, _ in rows[1:]:
        print(f"FMU step cost x{fs / f0:.2f} for N x{N / n0:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
