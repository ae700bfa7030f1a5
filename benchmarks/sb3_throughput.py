"""SB3 PPO throughput: optocool's VecEnv adapter (one batched FMU) vs SB3's DummyVecEnv of single FMU envs.

    python benchmarks/sb3_throughput.py [--n-envs 16 80] [--rollouts 2] [--repeats 3] [--no-recurrent]

Env-steps per second of ``PPO.learn`` (rollouts *and* updates) on the four-mode task, side by side
in one run, for each ``n_envs``:

1. adapter: :func:`optocool.envs.sb3.make_vec_env` (``n_envs`` trajectories in one FMU instance,
   one ``fmi2DoStep`` per vector step, VecMonitor on top);
2. DummyVecEnv: SB3's own ``make_vec_env`` with ``n_envs`` single ``gymnasium.make`` envs (one FMU
   instance and one ``fmi2DoStep`` per trajectory, Monitor on each; ``render_mode=None``, so the
   single envs record no frames);
3. (unless ``--no-recurrent``) sb3-contrib ``RecurrentPPO`` on the adapter.

The same PPO settings for every path (those of examples/sb3_ppo_cooling.py: n_steps = 128,
batch_size = 1024, n_epochs = 5, MLP 64x64, one torch thread, CPU), ``--rollouts`` rollouts of
n_envs x 128 steps per measurement; medians of ``--repeats`` (paths interleaved within each
repeat) and the ratio adapter / DummyVecEnv (target: >= 10 at n_envs = 80). Also the env alone
(random actions, no learning), for reference. Set-up (FMU instance creation) is not timed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from optocool.envs.sb3 import make_vec_env
from optocool.fmus import ensure_fmu
from optocool.loading import load_config

ENV_ID = "optocool/FourModeCooling-v0"
PPO_KW = dict(n_steps=128, batch_size=1024, n_epochs=5, learning_rate=3e-4, device="cpu", verbose=0)


def ensure(batch: int) -> Path:
    """build/fmus' FMU of the four-mode task for this batch, (re)built unless up to date."""
    return ensure_fmu(load_config("four_mode_linear"), batch)


def adapter(n: int):
    return make_vec_env(ENV_ID, n_envs=n, seed=0, env_kwargs=dict(fmu_path=ensure(n)))


def dummy(n: int):
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    return sb3_make_vec_env(ENV_ID, n_envs=n, seed=0, env_kwargs=dict(fmu_path=ensure(1), render_mode=None))


def time_learn(make_env, n: int, rollouts: int, algo: str = "ppo") -> float:
    """Env-steps/s of learn() over ``rollouts`` rollouts (model construction not timed)."""
    from stable_baselines3 import PPO

    venv = make_env(n)
    try:
        if algo == "ppo":
            model = PPO("MlpPolicy", venv, seed=0, **PPO_KW)
        else:
            from sb3_contrib import RecurrentPPO

            model = RecurrentPPO("MlpLstmPolicy", venv, seed=0, **PPO_KW)
        steps = rollouts * n * PPO_KW["n_steps"]
        t = time.perf_counter()
        model.learn(steps)
        return steps / (time.perf_counter() - t)
    finally:
        venv.close()


def time_env(make_env, n: int, steps: int = 200) -> float:
    venv = make_env(n)
    try:
        venv.reset()
        acts = np.random.default_rng(0).integers(0, 11, (steps, n))
        t = time.perf_counter()
        for a in acts:
            venv.step(a)
        return steps * n / (time.perf_counter() - t)
    finally:
        venv.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-envs", type=int, nargs="+", default=[16, 80])
    ap.add_argument("--rollouts", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-recurrent", action="store_true")
    args = ap.parse_args(argv)
    for k in ("rollouts", "repeats"):
        if getattr(args, k) < 1:
            print(f"error: --{k} = {getattr(args, k)}: must be an integer >= 1", file=sys.stderr)
            return 2
    if any(n < 1 for n in args.n_envs):
        print(f"error: --n-envs = {args.n_envs}: must be integers >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    print(
        f"SB3 PPO env-steps/s (rollouts + updates), {args.rollouts} rollouts x n_envs x "
        f"{PPO_KW['n_steps']} steps, median of {args.repeats}; PPO {PPO_KW}"
    )
    print("| n_envs | path | PPO.learn steps/s | env only steps/s |")
    print("|---|---|---|---|")
    for n in args.n_envs:
        res: dict[str, list[float]] = {}
        for _ in range(args.repeats):
            paths = [("adapter", adapter, "ppo"), ("DummyVecEnv", dummy, "ppo")]
            if not args.no_recurrent:
                paths.append(("adapter, RecurrentPPO", adapter, "recurrent"))
            for name, make, algo in paths:
                res.setdefault(name, []).append(time_learn(make, n, args.rollouts, algo))
                if algo == "ppo":
                    res.setdefault(name + " env", []).append(time_env(make, n))
        med = {k: float(np.median(v)) for k, v in res.items()}
        for name in [k for k in med if not k.endswith(" env")]:
            env_only = med.get(name + " env")
            print(f"| {n} | {name} | {med[name]:,.0f} | {'' if env_only is None else f'{env_only:,.0f}'} |")
        ratio = med["adapter"] / med["DummyVecEnv"]
        target = " (target >= 10)" if n == 80 else ""
        print(
            f"| {n} | ratio adapter / DummyVecEnv | {ratio:.1f}x{target} | "
            f"{med['adapter env'] / med['DummyVecEnv env']:.1f}x |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
