"""Time to target: how many seconds of training until the policy cools below a given energy.

    python benchmarks/time_to_target.py [CONFIG] [--seeds 0 1 2] [--set section.key=value ...]
        [--checkpoint-s 15] [--every-epoch] [--val-trajectories 100] [--val-steps 20000]
        [--lqg 0.196] [--final-target 0.200] [--no-sb3] [--sb3-budget-s S]
        [--runs runs/time_to_target] [--out docs/results/bench_time_to_target]

For each seed: trains CONFIG from scratch with :func:`optocool.training.engine.train` (the one
training loop; its ``on_epoch`` hook snapshots the policy's weights at the end of the first epoch
past every ``--checkpoint-s`` seconds of training wall time, or of every epoch with
``--every-epoch``, and of the last epoch; with ``train.teacher`` also the warm-started policy, as
epoch 0). The training's clock (``wall_time`` of
learning_curve.csv) is the time axis; snapshotting costs ~1 ms and the evaluation runs after the
training, so neither is on it. Each snapshot is then evaluated with the config's deterministic
readout (``eval.readout``) by :func:`optocool.training.engine.validate` on a fixed validation set:
``--val-trajectories`` thermal trajectories x ``--val-steps`` steps from seed ``train.validate_seed``
(99991; not the test seed 12345). E(t = 1000) is estimated by the mean energy over the second half
of those 20000 steps (t = 500..1000: the policy's steady state, reached by t ~ 150; a time average
over the stationary window has a far smaller standard error than the one-time value at t = 1000).

Printed per seed and as medians: the wall time [s] at which this estimate first falls below cold
damping and the best baseline seeing the observation (``--lqg``; both read from the committed
comparison, docs/results/compare_four_mode_linear/comparison.json: 0.2348 and the switching LQG
0.1945) and ``--final-target`` (default 0.200: the four-mode recipe's final
quality, median 0.1998 over 5 seeds on the test set, docs/results/learned_seeds.json), and E_final
(the last snapshot); plus the shares of training wall time in the simulation (FMU step),
the policy forward (the rest of the rollout: features, forward, sampling, recording) and the
update. The rollout's split into FMU step and policy is measured once per seed after the training:
one :func:`~optocool.rollout.collect` of min(T, 400) steps with the trained policy through
an env whose ``step`` is timed.

Side by side (unless ``--no-sb3``): SB3 PPO, what a user would pick instead: ``MlpPolicy`` over
optocool's SB3 VecEnv adapter (:func:`optocool.envs.sb3.make_vec_env`, n_envs = 80, one FMU), the
log-energy reward and a frame stack of 16 observations (``VecFrameStack``, memory for the partial
observation), PPO settings of examples/sb3_ppo_cooling.py, trained for the same wall budget (the
median training wall time of the seeds, or ``--sb3-budget-s``) and evaluated with its
deterministic (argmax) readout on the same validation set (the Gymnasium env seeded with 99991
draws the same initial states and noise as ``validate``).

A seed's training is kept in its run folder (RUNS/<config>/seed<S>/snapshots.pt: the snapshots and
timings) before the evaluation; a re-run with the same config re-evaluates it instead of retraining
(``--fresh`` retrains), so an interrupted evaluation loses no training.

Writes OUT.txt (the table, the thresholds, the machine load from ``os.getloadavg``) and OUT.json
with the keys ``config``, ``idle`` (1-minute load average below 0.5 before the start), ``seeds``
(per seed ``seed``, ``t_below_cold_damping_s``, ``t_below_lqg_s``, ``t_final_s``, ``E_final``; a
time is null when the target was not reached), ``median_t_below_cold_damping_s``,
``median_t_final_s``, ``median_E_final`` and ``sb3`` (``wall_s``, ``E_final``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from optocool.buffers import RolloutBuffers
from optocool.config import ConfigError
from optocool.env import CoolingEnv
from optocool.fmus import ensure_fmu
from optocool.loading import load_config
from optocool.policy import make_policy
from optocool.rollout import collect
from optocool.training.engine import train, validate

#: the committed four-mode comparison (test set, t = 1000): where the baselines' energies are read
COMPARISON = Path(__file__).resolve().parents[1] / "docs/results/compare_four_mode_linear/comparison.json"


def baseline_targets(path: Path = COMPARISON) -> tuple[float, float]:
    """(tuned cold damping, best baseline seeing the observation) E(t = 1000) [quanta] of ``path``."""
    task = json.loads(path.read_text())["tasks"][0]
    cold = next(m for m in task["controllers"].values() if m.get("key") == "cold_damping")
    return cold["final"]["total"], task["best"]["observation"]["E"]


COLD_DAMPING, LQG = baseline_targets()
#: the four-mode recipe's final quality bound (its median over 5 seeds: 0.1998, learned_seeds.json)
FINAL = 0.200
#: SB3 side by side: the PPO settings of examples/sb3_ppo_cooling.py, 80 envs, 16 stacked frames
SB3_PPO = dict(n_steps=128, batch_size=1024, n_epochs=5, learning_rate=3e-4, device="cpu", verbose=0)
SB3_ENVS, SB3_STACK = 80, 16
SB3_ENV_ID = "optocool/FourModeCooling-v0"
#: a seed's finished training (snapshots, timings) in its run folder: re-evaluated, not retrained
SNAPSHOTS = "snapshots.pt"
#: below this 1-minute load average the machine counts as idle
IDLE_LOAD = 0.5


# ------------------------------------------------------------------------------ the parser
def time_to_target(curve, threshold: float) -> float | None:
    """First wall time [s] of a learning curve ``[(wall_s, E), ...]`` (any order) at which E < threshold.

    None if E never falls below it. Non-finite energies (a diverged policy) count as above."""
    for wall, e in sorted((float(w), float(e)) for w, e in curve):
        if math.isfinite(e) and e < threshold:
            return wall
    return None


def median_or_none(xs):
    """Median of the values that are not None; None if any is None (a seed that never got there)."""
    xs = list(xs)
    return None if not xs or any(x is None for x in xs) else float(np.median(xs))


# ------------------------------------------------------------------------------ snapshots
class Snapshots:
    """``on_epoch`` hook for :func:`train`: the policy's weights at fixed wall-clock checkpoints."""

    def __init__(self, every_s: float, total_epochs: int, every_epoch: bool = False):
        self.every_s, self.total, self.every_epoch = float(every_s), int(total_epochs), every_epoch
        self.next = self.every_s
        self.items: list[tuple[float, int, dict]] = []  # (wall_s, epoch, weights)

    def __call__(self, epoch: int, policy, rec: dict) -> None:
        wall = float(rec["wall_time"])
        if self.every_epoch or wall >= self.next or epoch in (0, self.total):  # 0: after a warm start
            self.items.append((wall, epoch, {k: v.detach().clone() for k, v in policy.state_dict().items()}))
            while self.next <= wall:
                self.next += self.every_s


class TimedEnv:
    """A CoolingEnv whose ``step`` is timed (the rollout's FMU share); the rest is delegated."""

    def __init__(self, env: CoolingEnv):
        self.env, self.step_s = env, 0.0

    def step(self, actions):
        t = time.perf_counter()
        out = self.env.step(actions)
        self.step_s += time.perf_counter() - t
        return out

    def __getattr__(self, name):
        return getattr(self.env, name)


def rollout_split(cfg, policy, fmu: Path, steps: int = 400) -> float:
    """Share of a training rollout's time spent in the FMU step (one collect of min(T, steps) steps)."""
    T, B = min(cfg.train.steps, steps), cfg.train.batch
    D = cfg.obs_dim
    buf = RolloutBuffers.allocate(T, B, D, cfg.plant.n_modes, True)
    gumbel = torch.empty((T, B, cfg.action.n_actions))
    gen = torch.Generator().manual_seed(0)
    with CoolingEnv(cfg, B, seed=0, fmu_path=fmu) as env:
        timed = TimedEnv(env)
        t = time.perf_counter()
        collect(timed, policy.stepper(B), buf, gen, torch.device("cpu"), gumbel)
        total = time.perf_counter() - t
    return timed.step_s / total


def evaluate_snapshots(cfg, snaps: Snapshots, V: int, steps: int) -> list[tuple[float, int, float]]:
    """(wall_s, epoch, E) of every snapshot on the validation set (deterministic readout)."""
    fmu = ensure_fmu(cfg, V, quiet=True)
    policy = make_policy(cfg, cfg.obs_dim)
    out = []
    torch.set_num_threads(1)
    with CoolingEnv(cfg, V, seed=cfg.train.validate_seed, fmu_path=fmu, instance_name="ttt") as env:
        for wall, epoch, weights in snaps.items:
            policy.load_state_dict(weights)
            stepper = policy.stepper(V)
            e = validate(env, stepper, cfg.train.validate_seed, steps, torch.device("cpu"), cfg.eval.readout)
            out.append((wall, epoch, e))
            print(f"    epoch {epoch:4d}  wall {wall:7.1f} s  E = {e:.4f}", flush=True)
    return out


def one_seed(cfg, seed: int, args, run_root: Path) -> dict:
    from dataclasses import replace

    cfg = replace(cfg, train=replace(cfg.train, seed=seed))
    run = run_root / f"seed{seed}"
    saved = run / SNAPSHOTS
    fmu = ensure_fmu(cfg, cfg.train.worker_batch, quiet=True)
    done = torch.load(saved, weights_only=True) if saved.is_file() and not args.fresh else None
    if done is not None and done["config"] == json.dumps(cfg.to_dict(), sort_keys=True):
        print(f"seed {seed}: re-evaluating the finished training in {run} (--fresh retrains)", flush=True)
        snaps = Snapshots(args.checkpoint_s, cfg.train.epochs, args.every_epoch)
        snaps.items = [(w, int(e), weights) for w, e, weights in done["items"]]
        h, share = done["history"], float(done["rollout_share"])
    else:
        shutil.rmtree(run, ignore_errors=True)
        snaps = Snapshots(args.checkpoint_s, cfg.train.epochs, args.every_epoch)
        print(f"seed {seed}: training {cfg.name} ({cfg.train.epochs} epochs) into {run}", flush=True)
        out = train(cfg, run, progress=False, fmu_path=fmu, on_epoch=snaps)
        h = [{k: x[k] for k in ("wall_time", "rollout_s", "update_s")} for x in out["history"]]
        policy = make_policy(cfg, cfg.obs_dim)
        policy.load_state_dict(snaps.items[-1][2])
        torch.set_num_threads(1)
        share = rollout_split(cfg, policy, fmu)
        # the training is kept before the (long) evaluation: a crash there loses nothing
        keep = {"config": json.dumps(cfg.to_dict(), sort_keys=True), "items": snaps.items, "history": h}
        torch.save({**keep, "rollout_share": share}, saved.with_suffix(".tmp"))
        os.replace(saved.with_suffix(".tmp"), saved)
    wall = h[-1]["wall_time"]
    rollout_s = sum(x["rollout_s"] for x in h)
    update_s = sum(x["update_s"] for x in h)
    print(f"  trained in {wall:.1f} s; evaluating {len(snaps.items)} snapshots", flush=True)
    curve = evaluate_snapshots(cfg, snaps, args.val_trajectories, args.val_steps)
    pts = [(w, e) for w, _, e in curve]
    return {
        "seed": seed,
        "t_below_cold_damping_s": time_to_target(pts, COLD_DAMPING),
        "t_below_lqg_s": time_to_target(pts, args.lqg),
        "t_final_s": time_to_target(pts, args.final_target),
        "E_final": curve[-1][2],
        # extras for the text report (not in the JSON)
        "_wall_s": wall,
        "_epochs": len(h),
        "_fmu": share * rollout_s / wall,
        "_policy": (1 - share) * rollout_s / wall,
        "_update": update_s / wall,
        "_curve": curve,
    }


# ------------------------------------------------------------------------------ SB3
def sb3_side_by_side(budget_s: float, V: int, steps: int, seed: int = 0) -> dict:
    """SB3 PPO (MlpPolicy, frame stack, log-energy reward) for ``budget_s`` of wall time, then its
    argmax readout on the validation set: {'wall_s', 'E_final', 'env_steps'}."""
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecFrameStack
    from stable_baselines3.common.vec_env.stacked_observations import StackedObservations

    from optocool.envs.sb3 import make_vec_env

    cfg = load_config("four_mode_linear")
    fmu = ensure_fmu(cfg, SB3_ENVS, quiet=True)
    venv = VecFrameStack(
        make_vec_env(SB3_ENV_ID, n_envs=SB3_ENVS, seed=seed, env_kwargs=dict(reward="log_energy", fmu_path=fmu)),
        n_stack=SB3_STACK,
    )

    class WallBudget(BaseCallback):
        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()

        def _on_step(self) -> bool:
            return time.perf_counter() - self.t0 < budget_s

    torch.set_num_threads(1)
    try:
        model = PPO("MlpPolicy", venv, seed=seed, **SB3_PPO)
        t0 = time.perf_counter()
        model.learn(10**9, callback=WallBudget())
        wall = time.perf_counter() - t0
        env_steps = int(model.num_timesteps)
    finally:
        venv.close()
    # deterministic readout on the validation set (seed 99991: the same states and noise as validate)
    env = gymnasium.make_vec(
        SB3_ENV_ID,
        num_envs=V,
        vectorization_mode="vector_entry_point",
        max_episode_steps=None,
        reward="log_energy",
        fmu_path=ensure_fmu(cfg, V, quiet=True),
    )
    try:
        obs, info = env.reset(seed=cfg.train.validate_seed)
        stack = StackedObservations(V, SB3_STACK, env.single_observation_space)
        x = stack.reset(obs)
        acc, n, no_done, no_info = 0.0, 0, np.zeros(V, bool), [{} for _ in range(V)]
        for t in range(steps):
            a, _ = model.predict(x, deterministic=True)
            obs, _, _, _, info = env.step(a)
            x, _ = stack.update(obs, no_done, no_info)
            if 2 * (t + 1) > steps:
                acc += float(info["energy_total"].mean())
                n += 1
    finally:
        env.close()
    return {"wall_s": wall, "E_final": acc / max(n, 1), "env_steps": env_steps}


# ------------------------------------------------------------------------------ report
def _fmt(x, spec=".1f"):
    return "never" if x is None else format(x, spec)


def report(cfg_name: str, rows: list[dict], sb3: dict | None, args, load: tuple, idle: bool) -> tuple[dict, str]:
    res = {
        "config": cfg_name,
        "idle": idle,
        "seeds": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
        "median_t_below_cold_damping_s": median_or_none(r["t_below_cold_damping_s"] for r in rows),
        "median_t_final_s": median_or_none(r["t_final_s"] for r in rows),
        "median_E_final": float(np.median([r["E_final"] for r in rows])),
        "sb3": None if sb3 is None else {"wall_s": sb3["wall_s"], "E_final": sb3["E_final"]},
    }
    L = [
        f"time to target: {cfg_name}, seeds {[r['seed'] for r in rows]}",
        f"machine: {'idle' if idle else 'under load'} (load average 1/5/15 min before the start: "
        + ", ".join(f"{x:.2f}" for x in load)
        + f"; {os.cpu_count()} cores)",
        f"validation: {args.val_trajectories} trajectories x {args.val_steps} steps, seed 99991, readout "
        f"{args.readout}; E = mean energy over t = {args.val_steps * args.dt / 2:g}..{args.val_steps * args.dt:g} "
        "(the steady state: the estimate of E(t = 1000)) [quanta]",
        f"targets: cold damping {COLD_DAMPING:.4f}, best observation baseline {args.lqg:.4f}, final {args.final_target}",
        f"snapshots: {'every epoch' if args.every_epoch else f'every {args.checkpoint_s:g} s of training'}",
        "",
        "| seed | epochs | train wall [s] | t < cold damping [s] | t < LQG [s] | t < final [s] | E_final "
        "| FMU step | policy | update | other |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        other = 1 - r["_fmu"] - r["_policy"] - r["_update"]
        L.append(
            f"| {r['seed']} | {r['_epochs']} | {r['_wall_s']:.1f} | {_fmt(r['t_below_cold_damping_s'])} | "
            f"{_fmt(r['t_below_lqg_s'])} | {_fmt(r['t_final_s'])} | {r['E_final']:.4f} | {r['_fmu']:.0%} | "
            f"{r['_policy']:.0%} | {r['_update']:.0%} | {other:.0%} |"
        )
    L.append(
        f"| median | | {np.median([r['_wall_s'] for r in rows]):.1f} | "
        f"{_fmt(res['median_t_below_cold_damping_s'])} | {_fmt(median_or_none(r['t_below_lqg_s'] for r in rows))} | "
        f"{_fmt(res['median_t_final_s'])} | {res['median_E_final']:.4f} | | | | |"
    )
    if sb3 is not None:
        L += ["", sb3_line(sb3)]
    L += ["", "learning curves (wall s, epoch, E):"]
    for r in rows:
        L.append(f"  seed {r['seed']}: " + ", ".join(f"({w:.0f}, {ep}, {e:.4f})" for w, ep, e in r["_curve"]))
    return res, "\n".join(L) + "\n"


def sb3_line(sb3: dict) -> str:
    return (
        f"SB3 PPO (MlpPolicy, {SB3_ENVS} envs on one FMU, log-energy reward, {SB3_STACK} stacked frames, "
        f"{SB3_PPO}): {sb3['wall_s']:.1f} s, {sb3['env_steps']:,} env steps -> E_final = "
        f"{sb3['E_final']:.4f} (argmax readout, same validation set)"
    )


def add_sb3(out: Path, args) -> int:
    """--sb3-only: the SB3 side by side for the budget of an earlier run's OUT.json, merged into it."""
    path = out.with_suffix(".json")
    if not path.is_file():
        print(f"error: --sb3-only: {path} not found (run the benchmark first)", file=sys.stderr)
        return 2
    res = json.loads(path.read_text())
    if not args.sb3_budget_s:
        print("error: --sb3-only needs --sb3-budget-s (the training wall time to match)", file=sys.stderr)
        return 2
    budget = args.sb3_budget_s
    print(f"SB3 PPO for {budget:.0f} s", flush=True)
    sb3 = sb3_side_by_side(budget, args.val_trajectories, args.val_steps)
    res["sb3"] = {"wall_s": sb3["wall_s"], "E_final": sb3["E_final"]}
    path.write_text(json.dumps(res, indent=1) + "\n")
    txt = out.with_suffix(".txt")
    txt.write_text(txt.read_text() + "\n" + sb3_line(sb3) + f" (added by --sb3-only; load {os.getloadavg()[0]:.2f})\n")
    print(sb3_line(sb3))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="four_mode_linear_ppo")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--checkpoint-s", type=float, default=15.0)
    ap.add_argument("--every-epoch", action="store_true")
    ap.add_argument("--val-trajectories", type=int, default=100)
    ap.add_argument("--val-steps", type=int, default=20000)
    ap.add_argument("--lqg", type=float, default=LQG)
    ap.add_argument("--final-target", type=float, default=FINAL)
    ap.add_argument("--no-sb3", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="retrain seeds whose run folder holds a finished training")
    ap.add_argument("--sb3-budget-s", type=float, default=None)
    ap.add_argument(
        "--sb3-only",
        action="store_true",
        help="only the SB3 side by side for --sb3-budget-s, added to an existing OUT.json/OUT.txt",
    )
    ap.add_argument("--runs", default="runs/time_to_target")
    ap.add_argument("--out", default="docs/results/bench_time_to_target")
    args = ap.parse_args(argv)
    for k in ("checkpoint_s", "lqg", "final_target"):
        v = getattr(args, k)
        if not (math.isfinite(v) and v > 0):
            print(f"error: --{k.replace('_', '-')} = {v}: must be a finite number > 0", file=sys.stderr)
            return 2
    for k in ("val_trajectories", "val_steps"):
        if getattr(args, k) < 1:
            print(f"error: --{k.replace('_', '-')} = {getattr(args, k)}: must be an integer >= 1", file=sys.stderr)
            return 2
    if any(s < 0 for s in args.seeds):
        print(f"error: --seeds = {args.seeds}: must be integers >= 0", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.readout, args.dt = cfg.eval.readout, cfg.plant.dt
    out = Path(args.out)
    if args.sb3_only:
        return add_sb3(out, args)
    load = os.getloadavg()
    idle = load[0] < IDLE_LOAD
    rows = [one_seed(cfg, s, args, Path(args.runs) / cfg.name) for s in args.seeds]
    sb3 = None
    if not args.no_sb3:
        budget = args.sb3_budget_s or float(np.median([r["_wall_s"] for r in rows]))
        print(f"SB3 PPO for {budget:.0f} s", flush=True)
        sb3 = sb3_side_by_side(budget, args.val_trajectories, args.val_steps)
    res, text = report(cfg.name, rows, sb3, args, load, idle)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".txt").write_text(text)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
