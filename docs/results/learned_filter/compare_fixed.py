"""The tuned switching LQG (committed parameters, no tuning) and learned runs on the same test set.

python docs/results/learned_filter/compare_fixed.py OUT TRAJECTORIES RUN [RUN ...]
"""

import json
import sys
from pathlib import Path

import numpy as np

import optocool.studies.compare as cmpmod
from optocool.loading import load_config
from optocool.studies.compare import compare
from optocool.studies.evaluate import mode_energy, total_energy

FINAL = {}  # controller name -> per-trajectory total energy at t_final (for paired SEs)
_rollouts = cmpmod.rollouts


def _stash(pairs, *a, **kw):
    out = _rollouts(pairs, *a, **kw)
    for (_, ctrl), r in zip(pairs, out):
        FINAL[ctrl.name] = total_energy(mode_energy(r.final[..., 0], r.final[..., 1]))
    np.savez(OUT / "final_energies.partial.npz", **FINAL)  # kept as each controller finishes
    return out


cmpmod.rollouts = _stash

if __name__ == "__main__":
    out, n, runs = Path(sys.argv[1]), int(sys.argv[2]), [Path(r) for r in sys.argv[3:]]
    OUT = out
    out.mkdir(parents=True, exist_ok=True)
    committed = json.loads(Path("docs/results/compare_four_mode_linear/comparison.json").read_text())
    ctrl = committed["tasks"][0]["controllers"]
    params = {m["key"]: m["params"] for m in ctrl.values() if m.get("key") in ("cold_damping", "lqg_switching")}
    cfg = load_config("four_mode_linear")
    res = compare(
        cfg,
        policy_run=runs or None,
        out_dir=out,
        trajectories=n,
        only=["cold_damping", "lqg_switching"],
        fixed=params,
        figures=False,
        extended=True,
    )
    for k, m in res["tasks"][0]["controllers"].items():
        print(f"{k}: {m['final']['total']:.5f} +- {m['final']['total_se']:.5f} ({m.get('wall_time_s')} s)")
    print(json.dumps(res["tasks"][0]["verdicts"], indent=1, default=str))
    teacher = next(k for k in FINAL if k.startswith("cold damping -> LQG"))
    paired = {}
    for k, e in FINAL.items():
        d = e - FINAL[teacher]
        paired[k] = {
            "E": float(e.mean()),
            "se": float(e.std(ddof=1) / np.sqrt(len(e))),
            "minus_teacher": float(d.mean()),
            "paired_se": float(d.std(ddof=1) / np.sqrt(len(d))),
        }
        print(f"{k}: E {e.mean():.5f}, minus teacher {d.mean():+.5f} +- {paired[k]['paired_se']:.5f} (paired)")
    (out / "paired.json").write_text(json.dumps(paired, indent=1))
    np.savez(out / "final_energies.npz", **{k: v for k, v in FINAL.items()})
