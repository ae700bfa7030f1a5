"""Cost against the number of modes N (issue 24, item 5): opening the FMU, one FMU doStep at B
trajectories (native binary) against the in-process core, and one training epoch, side by side in
one run at N = 4, 16, 32, 64 (membrane preset, exact integrator, noise as inputs).

    python benchmarks/many_modes.py [--batch 1000] [--steps 100] [--repeats 7] [--modes 4 16 32 64]
                                    [--epoch-steps 4000] [--no-epoch] [--json out.json]

Per N:

* open: wall time of ``FMUPlant(path, cfg)`` + ``reset()`` (unzip, load the native library,
  instantiate B x N variables, set the parameters, initialise), the FMU already built; the first
  open of that FMU in this process (the cost a training run pays once) and the median of the
  later opens;
* FMU step: ``FMUPlant.step_inputs`` (normals already in the input buffer: fmi2SetReal of drive and
  noise, fmi2DoStep, fmi2GetReal of Q, Qdot), and core step: ``core.Plant.step`` + ``observe`` on
  the same inputs (the physics the FMU runs, without FMI); and the same with the total energy read
  each step (``step_inputs(with_energy=True)`` against the core's step + observe + ``energy_total``:
  what a training step asks for). Each repeat times ``--steps`` steps of
  each back to back (so machine load hits both alike); medians per step over all repeats, and
  core/FMU as the median of the per-repeat ratios with its quartiles. Target: >= 0.85 at N = 64,
  B = 1000; open <= 2 s;
* epoch: one training epoch (the membrane's default, train.batch x ``--epoch-steps`` steps,
  rollout + update) through ``optocool.training.engine.train``: the plant grows with N, the policy
  (it sees Q, Qdot) does not.

Then the growth of each cost from the smallest N. The machine's load average is recorded: the
figures are honest only under the load they were taken at.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _open(path, cfg):
    from optocool.fmi import FMUPlant

    t0 = time.perf_counter()
    plant = FMUPlant(path, cfg)
    plant.reset()
    return plant, time.perf_counter() - t0


def measure(N: int, a) -> dict:
    from optocool_plant import core
    from optocool_plant.build import build_fmu
    from optocool_plant.params import preset_plant

    cfg = preset_plant("membrane", N)
    path = build_fmu("membrane", a.batch, quiet=True, modes=N)
    plant, first_open = _open(path, cfg)
    opens = []
    for _ in range(2):
        plant.close()
        plant, t = _open(path, cfg)
        opens.append(t)
    rng = np.random.default_rng(0)
    d, xi = plant.inputs
    d[...] = rng.integers(0, 11, a.batch) * (cfg.drive_max / 10)
    ref = core.Plant(cfg, a.batch)
    drive = d.copy()

    def fmu_step(**kw):
        rng.standard_normal(out=xi)  # outside the timed call: the normals are the caller's
        return lambda: plant.step_inputs(**kw)

    def core_step(with_energy=False):
        x = rng.standard_normal((a.batch, N, 2))

        def call():
            ref.step(drive, x)
            ref.observe()
            if with_energy:
                ref.energy_total()

        return call

    def timed(make) -> list[float]:
        out = []
        for _ in range(a.steps):
            call = make()
            t = time.perf_counter()
            call()
            out.append(time.perf_counter() - t)
        return out

    fmu_t, core_t, ratios = [], [], []
    fmu_e, core_e, ratios_e = [], [], []
    for rep in range(a.repeats + 1):  # the first repeat warms up
        ts = timed(fmu_step)
        # what a training step asks for: Q, Qdot and the total energy
        te = timed(lambda: fmu_step(with_energy=True))
        tc = timed(core_step)
        tce = timed(lambda: core_step(with_energy=True))
        if rep:
            fmu_t += ts
            core_t += tc
            ratios.append(statistics.median(tc) / statistics.median(ts))
            fmu_e += te
            core_e += tce
            ratios_e.append(statistics.median(tce) / statistics.median(te))
    plant.close()
    q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
    qe = statistics.quantiles(ratios_e, n=4) if len(ratios_e) > 1 else [ratios_e[0]] * 3
    row = dict(
        modes=N,
        batch=a.batch,
        open_first_s=first_open,
        open_later_s=statistics.median(opens),
        fmu_step_ms=1e3 * statistics.median(fmu_t),
        core_step_ms=1e3 * statistics.median(core_t),
        core_over_fmu=statistics.median(ratios),
        core_over_fmu_iqr=[q[0], q[2]],
        fmu_step_energy_ms=1e3 * statistics.median(fmu_e),
        core_step_energy_ms=1e3 * statistics.median(core_e),
        core_over_fmu_energy=statistics.median(ratios_e),
        core_over_fmu_energy_iqr=[qe[0], qe[2]],
    )
    if a.epoch:
        row.update(epoch(N, a.epoch_steps))
    return row


def epoch(N: int, steps: int) -> dict:
    from optocool.env import fmu_for
    from optocool.loading import config_from_dict
    from optocool.training.engine import train

    cfg = config_from_dict({"plant": {"preset": "membrane", "modes": N}})
    cfg = replace(cfg, train=replace(cfg.train, steps=steps))
    fmu_for(cfg, cfg.train.batch, quiet=True)
    with tempfile.TemporaryDirectory() as d:
        s = train(cfg, Path(d) / "run", epochs=1, progress=False)
    h = s["history"][-1]
    return dict(
        epoch_batch=cfg.train.batch,
        epoch_steps=steps,
        epoch_s=h["rollout_s"] + h["update_s"],
        epoch_rollout_s=h["rollout_s"],
        epoch_update_s=h["update_s"],
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--modes", type=int, nargs="+", default=[4, 16, 32, 64])
    ap.add_argument("--epoch-steps", type=int, default=4000)
    ap.add_argument("--no-epoch", dest="epoch", action="store_false")
    ap.add_argument("--json", default=None, help="also write the rows and the load to this JSON file")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()
    rows = [measure(N, a) for N in a.modes]
    load1 = os.getloadavg()
    out = [
        f"membrane preset, exact integrator, noise as inputs, native binary; B = {a.batch}; "
        f"step medians of {a.repeats} x {a.steps} steps; load average (1, 5, 15 min) before "
        f"{tuple(round(x, 2) for x in load0)}, after {tuple(round(x, 2) for x in load1)} on {os.cpu_count()} cores",
        f"{'N':>4} {'open 1st [s]':>12} {'open [s]':>9} {'FMU step [ms]':>14} {'core step [ms]':>15} "
        f"{'core/FMU':>9} {'(IQR)':>12}" + (f" {'epoch [s]':>10} {'rollout':>8} {'update':>8}" if a.epoch else ""),
    ]
    for r in rows:
        line = (
            f"{r['modes']:>4} {r['open_first_s']:>12.3f} {r['open_later_s']:>9.3f} {r['fmu_step_ms']:>14.3f} "
            f"{r['core_step_ms']:>15.3f} {r['core_over_fmu']:>9.2f} "
            f"{r['core_over_fmu_iqr'][0]:>5.2f}-{r['core_over_fmu_iqr'][1]:<5.2f}"
        )
        if a.epoch:
            line += f" {r['epoch_s']:>10.2f} {r['epoch_rollout_s']:>8.2f} {r['epoch_update_s']:>8.2f}"
        out.append(line)
    r0 = rows[0]
    for r in rows[1:]:
        grow = (
            f"N x{r['modes'] / r0['modes']:g}: FMU step x{r['fmu_step_ms'] / r0['fmu_step_ms']:.2f}, "
            f"core step x{r['core_step_ms'] / r0['core_step_ms']:.2f}, open x{r['open_first_s'] / r0['open_first_s']:.2f}"
        )
        if a.epoch:
            grow += f", epoch x{r['epoch_s'] / r0['epoch_s']:.2f} (update x{r['epoch_update_s'] / r0['epoch_update_s']:.2f})"
        out.append(grow)
    out.append("with the total energy read each step (what a training step asks for: step_inputs(with_energy=True) vs")
    out.append("the core's step + observe + energy_total):")
    for r in rows:
        out.append(
            f"{r['modes']:>4} FMU {r['fmu_step_energy_ms']:.3f} ms, core {r['core_step_energy_ms']:.3f} ms, core/FMU "
            f"{r['core_over_fmu_energy']:.2f} ({r['core_over_fmu_energy_iqr'][0]:.2f}-{r['core_over_fmu_energy_iqr'][1]:.2f})"
        )
    top = max(rows, key=lambda r: r["modes"])
    out.append(
        f"targets at N = {top['modes']}, B = {a.batch}: open <= 2 s: {top['open_first_s']:.2f} s "
        f"({'met' if top['open_first_s'] <= 2 else 'NOT met'}); core/FMU >= 0.85: {top['core_over_fmu']:.2f} "
        f"({'met' if top['core_over_fmu'] >= 0.85 else 'NOT met'})"
    )
    print("\n".join(out))
    if a.json:
        Path(a.json).write_text(
            json.dumps(dict(load_before=load0, load_after=load1, args=vars(a), rows=rows), indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
