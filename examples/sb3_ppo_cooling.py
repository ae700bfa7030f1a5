"""Stable-Baselines3 PPO on the batched FMU cooling the four-mode task, next to the baselines.

    python examples/sb3_ppo_cooling.py [--timesteps 600000] [--n-envs 80] [--eval-trajectories 400]

Trains SB3's PPO on :func:`optocool.envs.sb3.make_vec_env` (all ``n_envs`` trajectories in one
FMU instance, one ``fmi2DoStep`` per vector step), then evaluates the greedy policy with
optocool's own evaluation engine (:func:`optocool.rollout.rollout`: the same thermal
starts and noise for every controller) next to no feedback, bang-bang on Qdot and cold damping
(G = 2, the tuned gain of ``optocool compare four_mode_linear``), and prints a Markdown table.

Settings that work (the paper's task: four modes, kick scale s = 1, 11 levels, observes (Q, Qdot)):

* observation (Q, Qdot) / 2 (config ``four_mode_linear_obs2``): with the paper's / 20 the cold
  modes' signals are ~0.05 and a small network cannot resolve them (README: "the change that
  reaches the target");
* reward ``energy_drop`` scaled by 1 / sum_j (nbar_j + 1/2) = 1/402 (rewards of order one; the
  paper's reward turns negative once E > E_0 and pushes a random, heating policy away from cooling
  steps, see tests/test_gym.py::test_ppo_learns_to_cool), gamma = 0.98;
* episodes of 1000 steps (50 / omega_1; the modes cool in ~40 / omega_1 under feedback).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from optocool.controllers.baselines import BangBang, ColdDamping, NoFeedback
from optocool.envs.sb3 import make_vec_env
from optocool.fmus import ensure_fmu
from optocool.loading import load_config
from optocool.rollout import Controller, rollout

CONFIG = "four_mode_linear_obs2"
REWARD = dict(reward="energy_drop", reward_scale=1 / 402.0)


class SB3Controller(Controller):
    """An SB3 model as an optocool controller (greedy: ``deterministic=True``)."""

    def __init__(self, model, name: str = "SB3 PPO"):
        self.model, self.name = model, name

    def act(self, obs, env):
        return np.asarray(self.model.predict(obs, deterministic=True)[0], dtype=np.int64)


def fmu(cfg, batch: int):
    """build/fmus' FMU for this config and batch, (re)built unless up to date."""
    return ensure_fmu(cfg, batch)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=600_000, help="training env-steps (default 600k)")
    ap.add_argument("--n-envs", type=int, default=80)
    ap.add_argument("--episode-steps", type=int, default=1000)
    ap.add_argument("--eval-trajectories", type=int, default=400)
    ap.add_argument("--eval-steps", type=int, default=4000, help="evaluation length (default 4000 = 200 / omega_1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    for k in ("timesteps", "n_envs", "episode_steps", "eval_trajectories", "eval_steps"):
        if getattr(args, k) < 1:
            print(f"error: --{k.replace('_', '-')} = {getattr(args, k)}: must be an integer >= 1", file=sys.stderr)
            return 2
    from stable_baselines3 import PPO

    torch.set_num_threads(1)  # tiny networks: more threads only contend on shared cores
    cfg = load_config(CONFIG)
    venv = make_vec_env(
        "optocool/FourModeCooling-v0",
        n_envs=args.n_envs,
        seed=args.seed,
        env_kwargs=dict(config=CONFIG, max_episode_steps=args.episode_steps, fmu_path=fmu(cfg, args.n_envs), **REWARD),
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=128,
        batch_size=1024,
        n_epochs=5,
        learning_rate=1e-3,
        gamma=0.98,
        ent_coef=0.0,
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(args.timesteps)
    train_s = time.perf_counter() - t0
    venv.close()

    batch = min(args.eval_trajectories, 200)
    if args.eval_trajectories % batch:
        print(f"error: --eval-trajectories = {args.eval_trajectories}: must be a multiple of {batch}", file=sys.stderr)
        return 2
    controllers = [NoFeedback(cfg), BangBang(cfg), ColdDamping(cfg, 2.0), SB3Controller(model)]
    t_end = args.eval_steps * cfg.plant.dt
    t_mid = min(50.0, t_end / 2)  # the early column: t = 50, or half way in a shorter evaluation
    print(
        f"SB3 PPO: {args.timesteps} env-steps in {train_s:.0f} s ({args.timesteps / train_s:.0f} steps/s, "
        f"updates included); evaluation {args.eval_trajectories} thermal trajectories x "
        f"{args.eval_steps} steps, seed 12345\n"
    )
    print(f"| controller | E(0) | E(t={t_mid:g}) | E(t={t_end:g}) | cooling factor E(0)/E(t={t_end:g}) |")
    print("|---|---|---|---|---|")
    for c in controllers:
        res = rollout(
            cfg, c, args.eval_trajectories, args.eval_steps, batch, seed=12345, fmu_path=fmu(cfg, batch), progress=False
        )
        e0, s0 = res.energy_at(0.0)[:2]
        e50, s50 = res.energy_at(t_mid)[:2]
        e1, s1 = res.energy_at(t_end)[:2]
        print(f"| {c.name} | {e0:.1f} ± {s0:.1f} | {e50:.3g} ± {s50:.2g} | {e1:.3g} ± {s1:.2g} | {e0 / e1:.3g} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
