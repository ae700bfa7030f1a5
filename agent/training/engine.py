"""REINFORCE through the plant FMU (paper: Reinforcement learning, Methods C, Table A1).

One epoch = one policy update::

    draw B thermal initial states                                  (env rng, PCG64(seed))
    for t = 0..T-1:  a_t ~ pi_theta(.|s_t),  s_{t+1}, E_{t+1} = FMU step(a_t)   (whole batch at once)
    R_t from the energies (optocool.training.returns), R = sum_t R_t  (or reward-to-go G_t)
    A = R - b  (baseline: paper running mean / batch mean / none; optionally / std(A))
    loss = -(1/B) sum_b sum_t A_{b,t} log pi_theta(a_{b,t}|s_{b,t});  one Adam step

Actions are *sampled* from the softmax during training. The paper's pseudo-code writes
``a_t = argmax pi``, but the policy-gradient estimator (paper Eq. 4, Williams 1992) is only an
unbiased gradient of E[R] for actions drawn from pi_theta, and a deterministic argmax rollout gives no
exploration; the greedy argmax is what the paper (and ``optocool evaluate``) uses at test time.
Sampling uses the Gumbel-max trick: a_t = argmax_a (logit_a + G_a) with G iid Gumbel(0, 1), which is
distributed exactly as softmax(logits); the Gumbel noise for a whole epoch, (T, B, n_actions), is
drawn in one call from the run's torch generator, so the per-step cost is one small forward pass
(:class:`RolloutForward`: preallocated buffers, no autograd) on one torch thread. The gradient then
comes from one batched recomputation of log pi for all T*B (obs, action) pairs, in chunks of
``CHUNK`` rows, on ``train.threads`` threads.

Reproducibility: ``train.seed`` seeds the env's NumPy PCG64 (initial states and the noise normals fed
to the FMU), the torch generator for action sampling, and (through a forked global torch RNG) the
weight initialisation. Checkpoints store both generator states, the Adam state and the baseline, so
``resume=True`` continues a killed run to the same weights, bit for bit, as an uninterrupted run.

Run folder ``run_dir``::

    checkpoint.pt        every train.checkpoint_every epochs and at the end (optocool.training.checkpoint)
    config.json          the run's full ExperimentConfig (ExperimentConfig.to_dict())
    learning_curve.csv   epoch, mean_return, std_return, mean_final_energy, mean_initial_energy,
                         baseline, wall_time [s since the start of training], entropy [nats]
    tb/                  TensorBoard event files (the same scalars, plus loss and timings)
"""
from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from optocool.training.checkpoint import CheckpointError, checkpoint_config, load_checkpoint, obs_dim, save_checkpoint
from optocool.config import ConfigError, ExperimentConfig
from optocool.env import CoolingEnv, fmu_for
from optocool.policy import make_policy
from optocool.training.returns import PaperBaseline, advantages, batch_baseline, reward_to_go, step_rewards

CURVE_COLUMNS = ("epoch", "mean_return", "std_return", "mean_final_energy", "mean_initial_energy",
                 "baseline", "wall_time", "entropy")
#: Config keys that may differ between a checkpoint and the config it is resumed with (workers do
#: not change the results; another thread count changes them in the last bits).
RESUMABLE_CHANGES = ("train.epochs", "train.checkpoint_every", "train.threads", "train.workers")
#: Rows per chunk of the batched log-prob recomputation (bounds memory to ~100 MB).
CHUNK = 65536


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(a: ExperimentConfig, b: ExperimentConfig, ignore=RESUMABLE_CHANGES) -> list[str]:
    """Keys ("section.key") whose values differ between two configs, except ``ignore``."""
    fa, fb = _flat(a.to_dict()), _flat(b.to_dict())
    return sorted(k for k in fa.keys() | fb.keys() if k not in ignore and fa.get(k) != fb.get(k))


def _device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"train.device = {name!r}: not a torch device (use 'cpu' or 'cuda')") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {name!r}: CUDA is not available here (use 'cpu')")
    return dev


class RolloutForward:
    """The policy's logits for one (B, obs_dim) batch, into preallocated buffers.

    The per-step forward pass of the rollout: the same ``addmm(bias, x, W^T)`` / in-place ReLU ops
    as ``policy(x)`` (so the logits are bit-identical), but with no autograd bookkeeping and no
    allocation per step. Falls back to ``policy(x)`` for a network that is not Linear/ReLU layers.
    """

    def __init__(self, policy: torch.nn.Module, batch: int, device: torch.device):
        self.policy = policy
        self.ops: list | None = []
        for m in getattr(policy, "net", []):
            if isinstance(m, torch.nn.Linear):
                out = torch.empty((batch, m.out_features), device=device)
                self.ops.append((m.weight.detach().t(), m.bias.detach(), out))  # views: follow updates
            elif isinstance(m, torch.nn.ReLU):
                self.ops.append(None)
            else:
                self.ops = None
                break
        if self.ops and self.ops[0] is None:   # an in-place ReLU would write into the caller's input
            self.ops = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if not self.ops:
            return self.policy(x)
        for op in self.ops:
            if op is None:
                x.relu_()
            else:
                x = torch.addmm(op[1], x, op[0], out=op[2])
        return x


def _write_curve(path: Path, history: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CURVE_COLUMNS)
        for h in history:
            w.writerow([h[c] for c in CURVE_COLUMNS])


def train(cfg: ExperimentConfig, run_dir: Path, resume: bool = False, progress: bool = True,
          fmu_path=None, epochs: int | None = None) -> dict:
    """Train a policy by REINFORCE through the FMU; returns a summary dict (see the end).

    ``epochs`` overrides ``cfg.train.epochs`` (the run's total). ``resume`` continues the run in
    ``run_dir`` from its checkpoint (same config except the keys in ``RESUMABLE_CHANGES``); without
    it ``run_dir`` must not hold a checkpoint. ``fmu_path`` defaults to
    ``cfg.fmu_path(train.batch // train.workers)`` (the FMU each worker process steps).
    """
    if epochs is not None:
        cfg = replace(cfg, train=replace(cfg.train, epochs=int(epochs)))
    tc = cfg.train
    if tc.epochs < 1:
        raise ConfigError(f"epochs = {tc.epochs}: must be >= 1")
    device = _device(tc.device)
    run_dir = Path(run_dir)
    ck_path = run_dir / "checkpoint.pt"

    # ------------------------------------------------------------------ run folder rules
    ck = None
    if resume:
        if not ck_path.is_file():
            raise CheckpointError(f"--resume: no checkpoint in {run_dir} (start a new run without "
                                  "--resume)")
        ck = load_checkpoint(ck_path)
        diff = config_differences(checkpoint_config(ck), cfg)
        if diff:
            old = _flat(ck["config"])
            new = _flat(cfg.to_dict())
            parts = ", ".join(f"{k} ({old.get(k)!r} in the checkpoint, {new.get(k)!r} now)" for k in diff)
            raise CheckpointError(f"cannot resume {ck_path}: the config differs in {parts}; resume "
                                  f"with the run's own config ({run_dir / 'config.json'}) or train "
                                  "into another --run-dir")
        if ck["epoch"] > tc.epochs:
            raise CheckpointError(f"cannot resume {ck_path}: it has {ck['epoch']} epochs, more than "
                                  f"train.epochs = {tc.epochs} (raise train.epochs)")
    elif ck_path.exists():
        raise CheckpointError(f"{run_dir} already holds a run ({ck_path.name}): continue it with "
                              "--resume or train into another --run-dir")
    # FMUError with the build command if missing; with W workers each steps batch/W trajectories
    fmu = fmu_for(cfg, tc.batch // tc.workers, fmu_path)

    # ------------------------------------------------------------------ seeding
    # env rng (NumPy PCG64): initial states + noise; torch generator: action sampling;
    # forked global torch RNG: weight initialisation (the caller's global RNG is left untouched).
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(tc.seed)
        policy = make_policy(cfg, obs_dim(cfg))
    policy.to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=tc.lr)
    gen = torch.Generator().manual_seed(tc.seed)
    paper_b = PaperBaseline()
    history: list[dict] = []
    start = 0

    T, B, A = tc.steps, tc.batch, cfg.action.n_actions
    D = obs_dim(cfg)
    threads_before = torch.get_num_threads()
    # threads for the update: small updates are faster on one (thread start-up and sync dominate)
    update_threads = tc.threads or (max(1, min(4, os.cpu_count() or 1)) if T * B >= CHUNK else 1)
    env = CoolingEnv(cfg, B, seed=tc.seed, fmu_path=fmu, instance_name="train", workers=tc.workers)
    writer = None
    try:
        if ck is not None:
            try:
                policy.load_state_dict(ck["policy"])
                optimizer.load_state_dict(ck["optimizer"])
                paper_b.load_state_dict(ck["baseline"])
                env.rng.bit_generator.state = ck["rng"]["numpy"]
                gen.set_state(ck["rng"]["torch"])
            except (KeyError, RuntimeError, ValueError, TypeError) as e:
                raise CheckpointError(f"cannot resume {ck_path}: {type(e).__name__}: {e} "
                                      "(delete the run folder and retrain)") from None
            history = list(ck["history"])
            start = int(ck["epoch"])
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        curve_path = run_dir / "learning_curve.csv"
        _write_curve(curve_path, history)   # drops rows of epochs a killed run did after its checkpoint
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(str(run_dir / "tb"), purge_step=start + 1)

        # ------------------------------------------------------------------ buffers (no per-step allocation)
        obs_buf = np.empty((T, B, D), dtype=np.float32)
        act_buf = np.empty((T, B), dtype=np.int64)
        E = np.empty((T + 1, B), dtype=np.float64)
        obs_t = torch.from_numpy(obs_buf)       # shares memory with the NumPy buffers
        act_t = torch.from_numpy(act_buf)
        gumbel = torch.empty((T, B, A), dtype=torch.float32)
        forward = RolloutForward(policy, B, device)

        def save(epoch: int):
            save_checkpoint(ck_path, {
                "config": cfg.to_dict(), "epoch": epoch,
                "policy": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
                "optimizer": optimizer.state_dict(), "baseline": paper_b.state_dict(),
                "rng": {"numpy": env.rng.bit_generator.state, "torch": gen.get_state()},
                "history": history,
            })

        wall0 = history[-1]["wall_time"] if history else 0.0
        t_start = time.perf_counter()
        bar = tqdm(total=tc.epochs, initial=start, desc=f"train {cfg.name}", unit="epoch",
                   disable=not progress)
        with open(curve_path, "a", newline="") as curve_f:
            curve = csv.writer(curve_f)
            for epoch in range(start + 1, tc.epochs + 1):
                # ---------------------------------------------------------- rollout
                t0 = time.perf_counter()
                torch.set_num_threads(1)
                obs, E[0] = env.reset()
                torch.rand((T, B, A), generator=gen, out=gumbel)
                gumbel.log_().neg_().log_().neg_()          # G = -log(-log U) ~ Gumbel(0, 1)
                g_dev = gumbel.to(device)
                with torch.no_grad():
                    for t in range(T):
                        obs_buf[t] = obs
                        logits = forward(obs_t[t].to(device))
                        if device.type == "cpu":
                            torch.argmax(logits.add_(g_dev[t]), dim=1, out=act_t[t])
                        else:
                            act_t[t] = torch.argmax(logits.add_(g_dev[t]), dim=1).cpu()
                        obs, E[t + 1] = env.step(act_buf[t])
                t1 = time.perf_counter()

                # ---------------------------------------------------------- returns and advantages
                r = step_rewards(E, tc.reward, tc.reward_scale)      # (T, B)
                R = r.sum(axis=0)                                     # (B,)
                g = reward_to_go(r) if tc.reward_to_go else R         # (T, B) or (B,)
                if tc.baseline == "paper":
                    b = paper_b.value()
                elif tc.baseline == "batch":
                    b = batch_baseline(g)
                else:
                    b = 0.0
                adv = advantages(g, b, tc.normalize_advantages)
                if tc.baseline == "paper":
                    paper_b.update(g.mean(axis=1) if tc.reward_to_go else R.mean())
                w = np.broadcast_to(adv, (T, B)) if adv.ndim == 1 else adv
                w_t = torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32)).reshape(-1)
                b_report = float(np.ravel(b)[0]) if np.ndim(b) else float(b)

                # ---------------------------------------------------------- one policy update
                torch.set_num_threads(update_threads)
                optimizer.zero_grad(set_to_none=True)
                x_all, a_all = obs_t.reshape(T * B, D), act_t.reshape(T * B)
                loss_sum = ent_sum = 0.0
                for c in range(0, T * B, CHUNK):
                    sl = slice(c, c + CHUNK)
                    logp = torch.log_softmax(policy(x_all[sl].to(device)), dim=1)
                    lp_a = logp.gather(1, a_all[sl].to(device)[:, None]).squeeze(1)
                    loss = -(w_t[sl].to(device) * lp_a).sum() / B
                    loss.backward()
                    loss_sum += float(loss.detach())
                    with torch.no_grad():
                        ent_sum += float(-(logp.exp() * logp).sum())
                optimizer.step()
                t2 = time.perf_counter()

                # ---------------------------------------------------------- record
                rec = {"epoch": epoch, "mean_return": float(R.mean()),
                       "std_return": float(R.std(ddof=1)) if B > 1 else 0.0,
                       "mean_final_energy": float(E[T].mean()), "mean_initial_energy": float(E[0].mean()),
                       "baseline": b_report, "wall_time": wall0 + (t2 - t_start),
                       "entropy": ent_sum / (T * B), "loss": loss_sum,
                       "rollout_s": t1 - t0, "update_s": t2 - t1}
                history.append(rec)
                curve.writerow([rec[c] for c in CURVE_COLUMNS])
                curve_f.flush()
                for k in ("mean_return", "std_return", "mean_final_energy", "mean_initial_energy",
                          "baseline", "entropy", "loss", "rollout_s", "update_s"):
                    writer.add_scalar(f"train/{k}", rec[k], epoch)
                bar.update(1)
                bar.set_postfix(R=f"{rec['mean_return']:.4g}", E_T=f"{rec['mean_final_energy']:.3g}")
                if epoch % tc.checkpoint_every == 0 or epoch == tc.epochs:
                    save(epoch)
        bar.close()
        if start == tc.epochs:   # nothing left to do: still leave a consistent folder
            save(start)
    finally:
        torch.set_num_threads(threads_before)
        env.close()
        if writer is not None:
            writer.close()

    done = history[start:]
    return {
        "run_dir": str(run_dir), "checkpoint": str(ck_path), "epochs": tc.epochs,
        "history": history, "final": history[-1] if history else None,
        "seconds_per_epoch": (float(np.mean([h["rollout_s"] + h["update_s"] for h in done]))
                              if done else None),
    }
