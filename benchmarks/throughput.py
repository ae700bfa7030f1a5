"""Throughput: the FMU path against per-instance stepping and in-process simulation.

    python benchmarks/throughput.py [--steps 400] [--repeats 11] [--per-instance-repeats 3]
                                    [--batch 80 1000] [--epoch] [--eval] [--workers 2]

Trajectory-steps per second (one trajectory advanced by dt = 0.05 with the policy's action applied)
on the four-mode task, exact integrator, noise fed as inputs, the paper's (2, 100, 100, 11) policy
choosing actions (sampled by Gumbel-max, as in training), measured side by side in one run:

1. per-instance: B separate FMU instances (batch 1 each), each stepped with fmpy's high-level
   ``setReal``/``doStep``/``getReal`` on Python lists (how FMU-RL wrappers usually do it);
2. optocool: the agent's batched FMU path as training uses it (``CoolingEnv`` + ``DenseForward``),
   once with each FMI library (``optocool native``: optocool's own, the default; ``optocool stock``:
   pythonfmu's); with ``--workers W`` also the native path with the batch split over W FMU worker
   processes;
3. in-process: the same physics core called directly (no FMI), same policy, same generator use.

Medians of ``--repeats`` repeats (modes interleaved within each repeat; per-instance in the first
``--per-instance-repeats`` only), the ratios 2/1 and 2/3, and the targets. The ratio 2/3 is the
median over repeats of the ratio within each repeat (the two modes run back to back, so a drift of
the machine's speed over seconds hits both), with its quartiles; the ratio 2/1 likewise over the
repeats that ran per-instance. ``--epoch`` also times one paper training epoch (80 x 4000, rollout + update) with
``optocool.training.engine.train``; ``--eval`` times the full evaluation (4000 x 20000, greedy, batch 1000)
through ``optocool.rollout``, serially and over ``--eval-workers`` processes (``eval.workers``;
``--eval-steps`` to shorten it, printed as such). Peak memory is the
process's maximum resident set size (plus worker processes', if any).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from optocool_plant.build import build_fmu
from optocool_plant.core import Plant, stationary_energy, thermal_state

from optocool.env import CoolingEnv
from optocool.loading import load_config
from optocool.policy import DenseForward, make_policy

PRESET = "four_mode_linear"


def ensure(batch: int, binary: str = "native") -> Path:
    """The FMU for (batch, binary), rebuilt so it matches the installed sources and C library."""
    return build_fmu(PRESET, batch, quiet=True, binary=binary)


class InProcessEnv:
    """CoolingEnv's interface over the physics core directly (no FMI): benchmark mode 3."""

    def __init__(self, cfg, batch: int, seed: int = 0):
        self.cfg, self.batch, self.n_modes = cfg, batch, cfg.plant.n_modes
        self.plant = Plant(cfg.plant, batch)
        self.levels = cfg.drive_levels()
        self.scale = cfg.obs_scale()
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self._ebar = stationary_energy(cfg.plant)

    def reset(self):
        q0, p0 = thermal_state(self.rng.standard_normal((self.batch, self.n_modes, 2)), self._ebar)
        self.plant.set_state(q0, p0)
        Q, Qd = self.plant.observe()
        return (np.stack([Q, Qd], 1) / self.scale).astype(np.float32), None

    def step(self, actions):
        normals = self.rng.standard_normal((self.batch, self.n_modes, 2))
        self.plant.step(self.levels[actions], normals)
        Q, Qd = self.plant.observe()
        return (np.stack([Q, Qd], 1) / self.scale).astype(np.float32), self.plant.energy_total()

    def close(self):
        pass


class PerInstanceEnv:
    """B fmpy FMU2Slave instances of the batch-1 FMU, high-level list API: benchmark mode 1."""

    def __init__(self, cfg, batch: int, seed: int = 0):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        path = ensure(1)
        md = read_model_description(str(path))
        self._dir = tempfile.mkdtemp(prefix="optocool_bench_")
        unzip = extract(str(path), unzipdir=self._dir)
        vr = {v.name: v.valueReference for v in md.modelVariables}
        N = cfg.plant.n_modes
        self.vr_in = [vr["drive[1]"]] + [vr[f"xi[1,{j},{k}]"] for j in range(1, N + 1) for k in (1, 2)]
        self.vr_out = [vr["Q[1]"], vr["Qdot[1]"], vr["energy_total[1]"]]
        self.vr_state = [vr[f"q[1,{j}]"] for j in range(1, N + 1)] + [vr[f"p[1,{j}]"] for j in range(1, N + 1)]
        self.fmus = []
        for i in range(batch):
            f = FMU2Slave(
                guid=md.guid,
                unzipDirectory=unzip,
                modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName=f"i{i}",
            )
            f.instantiate()
            self.fmus.append(f)
        self.vr_noise = vr["noise_source"]
        self.cfg, self.batch, self.n_modes = cfg, batch, N
        self.levels = cfg.drive_levels()
        self.scale = cfg.obs_scale()
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self._ebar = stationary_energy(cfg.plant)
        self.t = 0.0

    def reset(self):
        q0, p0 = thermal_state(self.rng.standard_normal((self.batch, self.n_modes, 2)), self._ebar)
        obs = np.zeros((self.batch, 2), np.float32)
        for i, f in enumerate(self.fmus):
            if self.t > 0:
                f.reset()
            f.setString([self.vr_noise], ["input"])
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            f.setReal(self.vr_state, list(q0[i]) + list(p0[i]))
            f.exitInitializationMode()
            Q, Qd, _ = f.getReal(self.vr_out)
            obs[i] = (Q / self.scale, Qd / self.scale)
        self.t = 0.0
        return obs, None

    def step(self, actions):
        normals = self.rng.standard_normal((self.batch, self.n_modes, 2))
        drive = self.levels[actions]
        obs = np.zeros((self.batch, 2), np.float32)
        e = np.zeros(self.batch)
        dt = self.cfg.plant.dt
        for i, f in enumerate(self.fmus):
            f.setReal(self.vr_in, [float(drive[i])] + normals[i].ravel().tolist())
            f.doStep(self.t, dt)
            Q, Qd, E = f.getReal(self.vr_out)
            obs[i] = (Q / self.scale, Qd / self.scale)
            e[i] = E
        self.t += dt
        return obs, e

    def close(self):
        for f in self.fmus:
            f.terminate()
            f.fmi2FreeInstance(f.component)  # no dlclose: see agent/optocool/fmi.py


def rollout_rate(env, cfg, steps: int, seed: int = 0) -> float:
    """Trajectory-steps per second of the training rollout loop (policy forward + Gumbel-max)."""
    torch.set_num_threads(1)
    B, A = env.batch, cfg.action.n_actions
    torch.manual_seed(seed)
    policy = make_policy(cfg, 2)
    forward = DenseForward(policy.net, B, torch.device("cpu"))
    gen = torch.Generator().manual_seed(seed)
    gumbel = torch.empty((steps, B, A))
    act = torch.empty((steps, B), dtype=torch.int64)
    obs, _ = env.reset()
    t0 = time.perf_counter()
    torch.rand((steps, B, A), generator=gen, out=gumbel)
    gumbel.log_().neg_().log_().neg_()
    with torch.no_grad():
        for t in range(steps):
            logits = forward(torch.from_numpy(obs))
            torch.argmax(logits.add_(gumbel[t]), dim=1, out=act[t])
            obs, _ = env.step(act[t].numpy())
    return B * steps / (time.perf_counter() - t0)


def peak_mb() -> float:
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return (self_kb + child_kb) / 1024


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--per-instance-repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, nargs="+", default=[80, 1000])
    ap.add_argument("--workers", type=int, default=2, help="also measure the batched path over W workers (1: skip)")
    ap.add_argument(
        "--per-instance-steps",
        type=int,
        default=None,
        help="steps for the (slow) per-instance mode (default: min(steps, 100))",
    )
    ap.add_argument("--epoch", action="store_true", help="time one paper training epoch")
    ap.add_argument("--eval", action="store_true", help="time the full paper evaluation")
    ap.add_argument("--eval-steps", type=int, default=20000)
    ap.add_argument("--eval-workers", type=int, default=2, help="also time the evaluation over W processes")
    a = ap.parse_args(argv)
    cfg = load_config(PRESET)
    print(
        f"four-mode task, exact integrator, noise as inputs, policy {cfg.policy.hidden}, "
        f"{a.steps} steps x {a.repeats} repeats (medians)\n"
    )
    targets = {80: (20, 0.7), 1000: (None, 0.9)}
    rows = []
    for B in a.batch:
        envs = {
            "per-instance": PerInstanceEnv(cfg, B),
            "optocool stock": CoolingEnv(cfg, B, seed=0, fmu_path=ensure(B, "stock")),
            "optocool native": CoolingEnv(cfg, B, seed=0, fmu_path=ensure(B, "native")),  # next to in-process
            "in-process": InProcessEnv(cfg, B),
        }
        if a.workers > 1:
            ensure(B // a.workers)
            envs[f"optocool {a.workers} workers"] = CoolingEnv(cfg, B, seed=0, workers=a.workers)
        rates = {k: [] for k in envs}
        for k in range(a.repeats):
            for name, env in envs.items():
                if name == "per-instance":  # slow and far from its target: fewer repeats
                    if k < a.per_instance_repeats:
                        rates[name].append(rollout_rate(env, cfg, max(a.per_instance_steps or min(a.steps, 100), 10)))
                    continue
                rates[name].append(rollout_rate(env, cfg, max(a.steps, 10)))
        for env in envs.values():
            env.close()
        med = {k: float(np.median(v)) for k, v in rates.items()}
        rows.append((B, med))
        print(f"B = {B}")
        for k, v in med.items():
            print(f"  {k:<22s} {v:12,.0f} trajectory-steps/s   ({1e6 * B / v:8.1f} us per batched step)")
        t_pi, t_ip = targets.get(B, (None, None))
        for binary in ("native", "stock"):
            # per-instance ran in the first repeats only: paired with the same repeats
            n_pi = len(rates["per-instance"])
            r_pi = float(np.median(np.array(rates[f"optocool {binary}"][:n_pi]) / np.array(rates["per-instance"])))
            # the machine's speed drifts over seconds: the ratio is taken within each repeat (the
            # two modes run back to back) and its median and quartiles over the repeats printed
            paired = np.array(rates[f"optocool {binary}"]) / np.array(rates["in-process"])
            q1, r_ip, q3 = np.percentile(paired, [25, 50, 75])
            print(f"  optocool {binary:<6s} / per-instance = {r_pi:6.2f}" + (f"   (target >= {t_pi})" if t_pi else ""))
            print(
                f"  optocool {binary:<6s} / in-process   = {r_ip:6.2f}   (quartiles {q1:.2f}-{q3:.2f} over "
                f"{paired.size} paired repeats)" + (f"   (target >= {t_ip})" if t_ip else "")
            )
        if a.workers > 1:
            k = f"optocool {a.workers} workers"
            print(f"  {k} / in-process = {med[k] / med['in-process']:6.2f}")
        print()
    if a.epoch:
        from optocool.training.engine import train

        ensure(cfg.train.worker_batch)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            s = train(cfg, Path(d) / "run", epochs=1, progress=False)
            wall = time.perf_counter() - t0
        h = s["history"][-1]
        print(
            f"one paper epoch (80 x 4000): {h['rollout_s'] + h['update_s']:.2f} s "
            f"(rollout {h['rollout_s']:.2f} s, update {h['update_s']:.2f} s; {wall:.1f} s with set-up)"
            f" -> 400 epochs ~ {400 * (h['rollout_s'] + h['update_s']) / 60:.1f} min (target <= 0.75 s per epoch;"
            " native binary)"
        )
    if a.eval:
        from optocool.rollout import PolicyController, rollout

        ensure(cfg.eval.batch)
        torch.manual_seed(0)
        pol = make_policy(cfg, cfg.obs_dim)
        torch.set_num_threads(1)
        label = "full evaluation" if a.eval_steps == cfg.eval.steps else f"evaluation with {a.eval_steps} steps"
        for w in sorted({1, a.eval_workers}):
            t0 = time.perf_counter()
            rollout(
                cfg,
                PolicyController(pol, greedy=True),
                cfg.eval.trajectories,
                a.eval_steps,
                cfg.eval.batch,
                cfg.eval.seed,
                cfg.eval.record_every,
                progress=False,
                workers=w,
            )
            wall = time.perf_counter() - t0
            print(
                f"{label} ({cfg.eval.trajectories} x {a.eval_steps}, greedy, batch {cfg.eval.batch}, "
                f"eval.workers = {w}): {wall:.1f} s (target for 4000 x 20000: <= 60 s; native binary)"
            )
    print(f"peak memory (max RSS, this process + largest child): {peak_mb():.0f} MB")


if __name__ == "__main__":
    main()
