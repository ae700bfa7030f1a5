"""Train CONFIG (engine.train) and keep the warm-started clone (epoch 0) as RUN/clone/best.pt.

python docs/results/learned_filter/train_keep_clone.py CONFIG RUN [k=v ...]
"""

import json
import sys
import time
from pathlib import Path

from optocool.loading import load_config
from optocool.training.checkpoint import save_checkpoint
from optocool.training.engine import train

name, run = sys.argv[1], Path(sys.argv[2])
sets = sys.argv[3:]  # k=v overrides
cfg = load_config(name, sets)
t0 = time.perf_counter()


def hook(epoch, policy, rec):
    if epoch == 0:
        save_checkpoint(
            run / "clone" / "best.pt",
            {
                "config": cfg.to_dict(),
                "epoch": 0,
                "validation": {k: rec.get(k) for k in ("validation_energy", "validation_se")},
                "policy": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
            },
        )
    print(
        f"epoch {epoch} wall {rec.get('wall_time', 0):.1f} val {rec.get('validation_energy')} se {rec.get('validation_se')}"
        f" vs_best {rec.get('validation_vs_best')} +- {rec.get('validation_vs_best_se')} anchor_kl {rec.get('anchor_kl')}",
        flush=True,
    )


out = train(cfg, run, progress=False, on_epoch=hook)
wall = time.perf_counter() - t0
summary = {
    "config": name,
    "sets": sets,
    "wall_s": wall,
    "best": out["best"],
    "warm_start": {k: v for k, v in (out["warm_start"] or {}).items() if k != "rounds"},
    "curve": [
        {
            k: h.get(k)
            for k in (
                "epoch",
                "wall_time",
                "mean_final_energy",
                "validation_energy",
                "validation_se",
                "validation_vs_best",
                "validation_vs_best_se",
                "anchor_kl",
                "entropy",
            )
        }
        for h in out["history"]
    ],
}
(run / "summary.json").write_text(json.dumps(summary, indent=1))
print(json.dumps({"wall_s": wall, "best": out["best"]}))
