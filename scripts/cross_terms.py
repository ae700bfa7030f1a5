"""Do the quadratic coupling's cross terms matter? The measurement behind ``membrane.cross_terms``.

A membrane in the middle couples to the local displacement squared, (sum_j phi_j q_j)^2; the
per-mode form keeps only sum_j phi_j^2 q_j^2 (docs/theory.md, section 7). This runs the standard
model-free baselines of the quadratic coupling (bang-bang, phase switching, cold damping) through
the FMU on a few-mode quadratic membrane, with the cross terms and without, on the same test set
(same seed: same initial states and noise), and prints the mean total energy at the end with its
SE and the paired difference with its SE.

    python scripts/cross_terms.py [--modes 4] [--aspects 1 1.1] [--steps 8000]
        [--trajectories 500] [--seed 7] [--out docs/results/cross_terms.txt]
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from optocool.controllers.baselines import BangBang, ColdDamping, PhaseSwitch
from optocool.loading import config_from_dict
from optocool.rollout import rollout

#: the cold-damping gain in units of drive_max / (omega_1 (nbar_1 + 1/2)) (the tuning grid's reference)
COLD_GAIN = 1.0
#: the phase switching's lead [rad]
LEAD = 0.2


def controllers(cfg):
    p = cfg.plant
    ref = p.drive_max / (p.omega[0] * (p.nbar[0] + 0.5))
    return [BangBang(cfg), PhaseSwitch(cfg, lead=LEAD), ColdDamping(cfg, COLD_GAIN * ref)]


def final_energies(cfg, ctl, trajectories, steps, seed) -> np.ndarray:
    """Total energy of every trajectory at the end, (M,) [quanta]."""
    r = rollout(
        cfg, ctl, trajectories, steps, min(trajectories, 500), seed, record_every=steps, examples=0, progress=False
    )
    q, p = r.final[:, :, 0], r.final[:, :, 1]
    return 0.5 * (q * q + p * p).sum(1)


def measure(modes: int, aspect: float, steps: int, trajectories: int, seed: int) -> list[dict]:
    rows = []
    cfgs = {
        cross: config_from_dict(
            {
                "plant": {
                    "preset": "membrane",
                    "modes": modes,
                    "membrane": {"coupling": "quadratic", "aspect": aspect, "cross_terms": cross},
                }
            }
        )
        for cross in (False, True)
    }
    for k, name in enumerate(c.name for c in controllers(cfgs[True])):
        e = {cross: final_energies(cfg, controllers(cfg)[k], trajectories, steps, seed) for cross, cfg in cfgs.items()}
        d = e[True] - e[False]  # paired: same initial states and noise
        se = {cross: x.std(ddof=1) / math.sqrt(len(x)) for cross, x in e.items()}
        rows.append(
            dict(
                aspect=aspect,
                controller=name,
                per_mode=float(e[False].mean()),
                per_mode_se=float(se[False]),
                cross=float(e[True].mean()),
                cross_se=float(se[True]),
                diff=float(d.mean()),
                diff_se=float(d.std(ddof=1) / math.sqrt(len(d))),
            )
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modes", type=int, default=4)
    ap.add_argument("--aspects", type=float, nargs="+", default=[1.0, 1.1])
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--trajectories", type=int, default=500)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default=None, help="also write the table to this file")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()
    rows = [r for asp in a.aspects for r in measure(a.modes, asp, a.steps, a.trajectories, a.seed)]
    dt = config_from_dict({}).plant.dt
    lines = [
        "# python scripts/cross_terms.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        f"# quadratic membrane, {a.modes} modes, t = {a.steps * dt:g} (thermal start), {a.trajectories} "
        f"trajectories, seed {a.seed}; the same test set with and without the cross terms",
        f"# load average (1, 5, 15 min) before {tuple(round(x, 2) for x in load0)}, after "
        f"{tuple(round(x, 2) for x in os.getloadavg())} (2 cores, shared: timing-free, results unaffected)",
        f"{'aspect':>6}  {'controller':<40} {'per-mode E':>16} {'cross terms E':>16} {'difference':>18} {'diff/SE':>8}",
    ]
    for r in rows:
        lines.append(
            f"{r['aspect']:>6g}  {r['controller']:<40} {r['per_mode']:>8.2f} ± {r['per_mode_se']:<5.2f} "
            f"{r['cross']:>8.2f} ± {r['cross_se']:<5.2f} {r['diff']:>+9.2f} ± {r['diff_se']:<6.2f} "
            f"{r['diff'] / r['diff_se']:>8.1f}"
        )
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
