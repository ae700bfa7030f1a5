"""The trainer's shared parts: every algorithm trains through these; only the update differs.

One epoch = one rollout + one algorithm update::

    draw B thermal initial states                                  (env rng, PCG64(seed))
    for t = 0..T-1:  a_t ~ pi_theta(.|memory, o_t),  o_{t+1}, E_{t+1} = FMU step(a_t)  (whole batch)
    algorithm.update(buffers)          REINFORCE (optocool.training.reinforce) or PPO (.ppo)

Shared here: the run folder and its resume rules, seeding, batched rollout collection into
preallocated buffers (:class:`RolloutBuffers`, :func:`collect`), checkpoints, the learning-curve CSV
and TensorBoard, the progress bar. An algorithm is a class with ``update(buffers, gen)``,
``state_dict()`` / ``load_state_dict()`` (merged into the checkpoint) and ``needs_state`` (whether
the rollout also records the full plant state, for a critic): the protocol
:class:`optocool.algorithms.Algorithm`, one row per algorithm in
:data:`optocool.algorithms.ALGORITHMS`.

Actions are *sampled* from the softmax during training (the policy gradient is a gradient of E[R]
only for actions drawn from pi_theta; the paper's argmax is the greedy test, ``optocool evaluate``).
Sampling uses the Gumbel-max trick: a_t = argmax_a (logit_a + G_a) with G iid Gumbel(0, 1), which is
distributed exactly as softmax(logits); the Gumbel noise for a whole epoch, (T, B, n_actions), is
drawn in one call from the run's torch generator, so the per-step cost is one small forward pass
(the policy's :class:`~optocool.policy.Stepper`: preallocated buffers, no autograd) on one torch
thread. The policy's memory (``policy.kind = 'history'``) lives in the stepper and is rebuilt
exactly by the batched ``features_sequence`` in the update.

Reproducibility: ``train.seed`` seeds the env's NumPy PCG64 (initial states and the noise normals fed
to the FMU), the torch generator for action sampling (and PPO's minibatches), and (through a forked
global torch RNG) the weight initialisation. Checkpoints store both generator states and the
algorithm's state (optimizer, return baseline or critic), so ``resume=True`` continues a killed run to the
same weights, bit for bit, as an uninterrupted run.

Run folder ``run_dir``::

    checkpoint.pt        every train.checkpoint_every epochs and at the end (optocool.training.checkpoint)
    config.json          the run's full ExperimentConfig (ExperimentConfig.to_dict())
    learning_curve.csv   epoch, mean_return, std_return, mean_final_energy, mean_initial_energy,
                         return_baseline (REINFORCE: b subtracted from the returns; PPO: the critic's
                         mean V(s_0)), wall_time [s since the start of training], entropy [nats]
    tb/                  TensorBoard event files (the same scalars, plus loss and timings)
    warm_start.json      with train.teacher: the behaviour-cloning warm start's stats (a new run
                         fits the policy to the teacher before epoch 1: optocool.training.warmstart)
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from optocool.algorithms import ALGORITHMS, CHUNK, Algorithm
from optocool.buffers import RolloutBuffers
from optocool.config import ConfigError, ExperimentConfig
from optocool.env import CoolingEnv, fmu_for
from optocool.files import RunFolderError, append_line, os_reason
from optocool.policy import make_policy
from optocool.progress import tqdm
from optocool.rollout import PolicyController, collect, steady_energies
from optocool.training import ppo, reinforce  # noqa: F401  (they register the built-in algorithms)
from optocool.training.checkpoint import (
    CheckpointError,
    check_resume_state,
    checkpoint_config,
    load_checkpoint,
    save_checkpoint,
)
from optocool.training.guard import check_finite
from optocool.training.runfolder import RunLock, write_file
from optocool.training.warmstart import make_teacher, warm_start

CURVE_COLUMNS = (
    "epoch",
    "mean_return",
    "std_return",
    "mean_final_energy",
    "mean_initial_energy",
    "return_baseline",
    "wall_time",
    "entropy",
)
#: Config keys that may differ between a checkpoint and the config it is resumed with (workers do
#: not change the results; another thread count changes them in the last bits).
RESUMABLE_CHANGES = ("train.epochs", "train.checkpoint_every", "train.threads", "train.workers", "eval.workers")
#: The greedy-validation checkpoint (RUN/best.pt): format, config, epoch, policy, validation.
BEST = "best.pt"
#: The behaviour-cloning warm start's stats (train.teacher; optocool.training.warmstart.warm_start)
WARM_START = "warm_start.json"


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


def learning_rate(tc, epoch: int) -> float:
    """train.lr of ``epoch`` (1-based): linear from lr to lr_final_factor x lr at train.epochs."""
    frac = (epoch - 1) / max(tc.epochs - 1, 1)
    return tc.lr * (1.0 - (1.0 - tc.lr_final_factor) * frac)


def torch_device(name: str) -> torch.device:
    """The torch device train.device names, tried with a small tensor there and back (ConfigError,
    one line, for a name torch does not know, a device this machine lacks, or one without data
    such as 'meta')."""
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"train.device = {name!r}: not a torch device (use 'cpu' or 'cuda')") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {name!r}: CUDA is not available here (use 'cpu')")
    if dev.type == "meta":
        raise ConfigError(
            f"train.device = {name!r}: the meta device holds no data, a policy cannot train there (use 'cpu')"
        )
    try:
        if not torch.equal(torch.arange(3.0, device=dev).cpu(), torch.arange(3.0)):
            raise RuntimeError("a tensor came back changed")
    except (RuntimeError, NotImplementedError, AssertionError) as e:
        why = " ".join(str(e).split())[:160] or type(e).__name__
        raise ConfigError(f"train.device = {name!r}: not usable here ({why}); use 'cpu'") from None
    return dev


def validate(env: CoolingEnv, stepper, seed: int, steps: int, device: torch.device, readout: str = "argmax") -> float:
    """Deterministic rollout (``readout``) of the policy behind ``stepper`` on the fixed validation set
    (PCG64(seed)): mean total energy over the second half [quanta]
    (:func:`optocool.rollout.steady_energy`, the one rollout engine)."""
    return validation(env, stepper, seed, steps, device, readout)[0]


def validation(
    env: CoolingEnv, stepper, seed: int, steps: int, device: torch.device, readout: str = "argmax"
) -> tuple[float, np.ndarray]:
    """(:func:`validate`'s score, the per-trajectory scores (B,)): their std / sqrt(B) is its SE."""
    ctrl = PolicyController(None, readout=readout, stepper=stepper, device=device, name="validation")
    return steady_energies(env, ctrl, seed, steps)


def paired_se(a: np.ndarray, b: np.ndarray | None = None) -> float:
    """Standard error of the mean of ``a`` (B,), or of the mean difference a - b on the same
    trajectories (common random numbers)."""
    d = np.asarray(a, float) - (0.0 if b is None else np.asarray(b, float))
    return float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")


# ---------------------------------------------------------------------------------- run folder
def warm_start_line(warm: dict, wall: float) -> str:
    """The console line of a finished warm start: the teacher, the fit's agreement and the
    warm-started policy's validation (what warm_start.json holds)."""
    line = (
        f"warm start from {warm['name']}: {warm['transitions']} transitions (teacher E(T) = "
        f"{warm['teacher_mean_final_energy']:.4g} quanta), held-out agreement {warm['held_out_agreement']:.3f}"
    )
    if "validation_energy" in warm:
        line += f", validation {warm['validation_energy']:.4g} +- {warm['validation_se']:.2g} quanta"
    return line + f" ({wall:.1f} s)"


@contextlib.contextmanager
def _tensorboard_errors(run_dir: Path):
    """TensorBoard's event writer (a background thread) reports a full disk at a later call as a
    bare OSError: one line naming RUN/tb instead."""
    try:
        yield
    except OSError as e:
        raise RunFolderError(f"cannot write {run_dir / 'tb'}: {os_reason(e)}") from None


def _write_curve(path: Path, history: list[dict]) -> None:
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(CURVE_COLUMNS)
    for h in history:
        w.writerow([h[c] for c in CURVE_COLUMNS])
    write_file(path, buf.getvalue())


def _open_checkpoint(ck_path: Path, run_dir: Path, cfg: ExperimentConfig, resume: bool) -> dict | None:
    """The resume rules: the checkpoint to continue from, or None for a new run."""
    if not resume:
        if ck_path.exists():
            raise CheckpointError(
                f"{run_dir} already holds a run ({ck_path.name}): continue it with "
                "--resume or train into another --run-dir"
            )
        return None
    if not ck_path.is_file():
        raise CheckpointError(f"--resume: no checkpoint in {run_dir} (start a new run without --resume)")
    ck = load_checkpoint(ck_path)
    diff = config_differences(checkpoint_config(ck), cfg)
    if diff:
        old, new = _flat(ck["config"]), _flat(cfg.to_dict())
        parts = ", ".join(f"{k} ({old.get(k)!r} in the checkpoint, {new.get(k)!r} now)" for k in diff)
        raise CheckpointError(
            f"cannot resume {ck_path}: the config differs in {parts}; resume "
            f"with the run's own config ({run_dir / 'config.json'}) or train "
            "into another --run-dir"
        )
    if ck["epoch"] > cfg.train.epochs:
        raise CheckpointError(
            f"cannot resume {ck_path}: it has {ck['epoch']} epochs, more than "
            f"train.epochs = {cfg.train.epochs} (raise train.epochs)"
        )
    check_resume_state(ck, ck_path, CURVE_COLUMNS)
    return ck


def _restore(ck: dict, ck_path: Path, policy, algo, env: CoolingEnv, gen: torch.Generator) -> None:
    """Load a resumed run's weights, algorithm state and generators; CheckpointError (one line,
    naming the file and the keys) for a state that does not fit this run's networks."""
    keys = ", ".join(repr(k) for k in algo.state_dict())
    groups = [{k: v for k, v in g.items() if k != "params"} for g in algo.optimizer.param_groups]
    for what, load in (
        ("key 'policy'", lambda: policy.load_state_dict(ck["policy"])),
        (f"keys {keys}", lambda: algo.load_state_dict(ck)),
        ("key 'optimizer'", lambda: _check_optimizer(algo.optimizer, groups)),
        ("key 'rng'", lambda: setattr(env.rng.bit_generator, "state", ck["rng"]["numpy"])),
        ("key 'rng'", lambda: gen.set_state(ck["rng"]["torch"])),
    ):
        try:
            load()
        except (KeyError, RuntimeError, ValueError, TypeError, OverflowError) as e:
            why = " ".join(str(e).split())[:200]
            raise CheckpointError(
                f"cannot resume {ck_path}: {what}: {type(e).__name__}: {why} (delete the run folder and retrain)"
            ) from None


def _check_optimizer(opt: torch.optim.Optimizer, fresh: list[dict]) -> None:
    """A loaded optimizer state fits its parameters: each hyperparameter of the type a new
    optimizer has (``fresh``: its groups), each moment the shape of its parameter (torch checks
    neither, and a wrong shape fails only at the next step)."""
    if len(opt.param_groups) != len(fresh):
        raise ValueError(f"{len(opt.param_groups)} parameter groups, expected {len(fresh)}")
    for g, f in zip(opt.param_groups, fresh):
        for k, v in f.items():
            w = g.get(k)
            same = isinstance(w, bool) == isinstance(v, bool) and (
                isinstance(w, type(v)) or (isinstance(w, (int, float)) and isinstance(v, (int, float)))
            )
            if not same or (isinstance(v, tuple) and len(w) != len(v)):
                raise TypeError(f"hyperparameter {k} = {w!r:.60}, expected a {type(v).__name__} like {v!r}")
        for p in g["params"]:
            for k, t in opt.state.get(p, {}).items():
                if not isinstance(t, torch.Tensor):
                    raise TypeError(f"state {k} is a {type(t).__name__}, expected a tensor")
                if t.dim() and t.shape != p.shape:
                    raise ValueError(f"state {k} has shape {tuple(t.shape)}, its parameter {tuple(p.shape)}")


def algorithm_class(name: str) -> type[Algorithm]:
    """The class of ``train.algorithm = name`` (:data:`~optocool.algorithms.ALGORITHMS`)."""
    if ALGORITHMS.get(name) is None:  # the built-ins are registered by their modules, imported above
        raise ConfigError(f"train.algorithm = {name!r}: must be one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]


def train(
    cfg: ExperimentConfig,
    run_dir: Path,
    resume: bool = False,
    progress: bool = True,
    fmu_path=None,
    epochs: int | None = None,
    on_epoch=None,
) -> dict:
    """Train a policy through the FMU with ``cfg.train.algorithm``; returns a summary dict.

    ``epochs`` overrides ``cfg.train.epochs`` (the run's total). ``resume`` continues the run in
    ``run_dir`` from its checkpoint (same config except the keys in ``RESUMABLE_CHANGES``); without
    it ``run_dir`` must not hold a checkpoint. ``fmu_path`` defaults to
    ``cfg.fmu_path(train.worker_batch)`` (the FMU each worker process steps).
    ``on_epoch(epoch, policy, record)``, if given, is called after every epoch's record is written
    (e.g. to snapshot the weights for a learning-curve benchmark), and with epoch 0 after the
    warm start (train.teacher; the record: its stats and ``wall_time``); it must not change the policy.
    """
    if epochs is not None:
        cfg = replace(cfg, train=replace(cfg.train, epochs=int(epochs)))
    tc = cfg.train
    if tc.epochs < 1:
        raise ConfigError(f"epochs = {tc.epochs}: must be >= 1")
    run_dir = Path(run_dir)
    # one training per run folder: a second one is refused while this one holds the lock
    with RunLock(run_dir):
        return _train_locked(cfg, run_dir, resume, progress, fmu_path, on_epoch)


def _train_locked(cfg: ExperimentConfig, run_dir: Path, resume: bool, progress: bool, fmu_path, on_epoch) -> dict:
    tc = cfg.train
    device = torch_device(tc.device)
    ck_path = run_dir / "checkpoint.pt"
    ck = _open_checkpoint(ck_path, run_dir, cfg, resume)
    Algo = algorithm_class(tc.algorithm)
    # FMUError with the build command if missing; with W workers each steps batch/W trajectories
    fmu = fmu_for(cfg, tc.worker_batch, fmu_path)

    # ------------------------------------------------------------------ seeding
    # env rng (NumPy PCG64): initial states + noise; torch generator: action sampling (and
    # minibatches); forked global torch RNG: weight initialisation (caller's global RNG untouched).
    D = cfg.obs_dim
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(tc.seed)
        policy = make_policy(cfg, D)
        policy.to(device)
        algo = Algo(cfg, policy, device)
    gen = torch.Generator().manual_seed(tc.seed)
    history: list[dict] = []
    start = 0
    # the warm start runs in a new run only (a resumed one continues from its checkpoint)
    teacher = make_teacher(cfg) if tc.teacher and ck is None else None

    T, B, A = tc.steps, tc.batch, cfg.action.n_actions
    threads_before = torch.get_num_threads()
    env = CoolingEnv(cfg, B, seed=tc.seed, fmu_path=fmu, instance_name="train", workers=tc.workers)
    writer = val_env = bar = None
    try:
        if ck is not None:
            _restore(ck, ck_path, policy, algo, env, gen)
            history = list(ck["history"])
            start = int(ck["epoch"])
        run_dir.mkdir(parents=True, exist_ok=True)
        write_file(run_dir / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
        curve_path = run_dir / "learning_curve.csv"
        _write_curve(curve_path, history)  # drops rows of epochs a killed run did after its checkpoint
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"), purge_step=start + 1)

        best = dict(ck.get("best", {})) if ck is not None else {}
        if tc.validate_every:
            val_env = CoolingEnv(
                cfg, B, seed=tc.validate_seed, fmu_path=fmu, instance_name="validate", workers=tc.workers
            )
            val_stepper = policy.stepper(B, device)

        buf = RolloutBuffers.allocate(T, B, D, cfg.plant.n_modes, algo.needs_state)
        gumbel = torch.empty((T, B, A), dtype=torch.float32)
        stepper = policy.stepper(B, device)

        def save(epoch: int):
            save_checkpoint(
                ck_path,
                {
                    "config": cfg.to_dict(),
                    "epoch": epoch,
                    "policy": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
                    **algo.state_dict(),
                    "rng": {"numpy": env.rng.bit_generator.state, "torch": gen.get_state()},
                    "history": history,
                    "best": best,
                },
            )

        best_per = None  # the best policy's per-trajectory validation scores (this session)

        def validate_and_keep(epoch: int) -> dict:
            """The greedy validation score, its SE and (once a best exists in this session) the SE of its
            difference to the best on the same trajectories; the policy goes to RUN/best.pt if it is
            the best so far."""
            nonlocal best, best_per
            torch.set_num_threads(1)
            steps = tc.validate_steps or T
            score, per = validation(val_env, val_stepper, tc.validate_seed, steps, device, cfg.eval.readout)
            out = {"validation_energy": score, "validation_se": paired_se(per)}
            if best_per is not None:
                out["validation_vs_best"] = score - float(best_per.mean())
                out["validation_vs_best_se"] = paired_se(per, best_per)
            if not best or score < best["energy"]:
                best = {"epoch": epoch, "energy": score, "se": out["validation_se"]}
                best_per = per
                save_checkpoint(
                    run_dir / BEST,
                    {
                        "config": cfg.to_dict(),
                        "epoch": epoch,
                        "validation": dict(best),
                        "policy": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
                    },
                )
            return out

        wall0 = history[-1]["wall_time"] if history else 0.0
        last_saved = start
        t_start = time.perf_counter()
        bar = tqdm(
            total=tc.epochs,
            initial=start,
            desc=f"train {cfg.name} ({cfg.plant_label}, {tc.algorithm})",
            unit="epoch",
            disable=not progress,
            smoothing=0,  # s/epoch: the mean over the session's epochs, as the summary line states it
        )
        warm = None
        if teacher is not None:
            torch.set_num_threads(tc.threads or 1)
            warm = warm_start(cfg, *teacher, policy, algo, env, gen, device, buf, stepper, gumbel)
            check_finite(warm["cross_entropy"], policy, algo.optimizer, epoch=0, last_good=0)
            if val_env is not None:  # the warm-started policy may stay the best (epoch 0 in RUN/best.pt)
                warm.update(validate_and_keep(0))
            warm["wall_time"] = wall0 + (time.perf_counter() - t_start)
            write_file(run_dir / WARM_START, json.dumps(warm, indent=2) + "\n")
            if progress:
                tqdm.write(warm_start_line(warm, time.perf_counter() - t_start))
                if not bar.disable:
                    bar.start_t = bar.last_print_t = time.time()  # the epochs' s/epoch leaves the warm start out
            if on_epoch is not None:
                on_epoch(0, policy, {"epoch": 0, **warm})
        t_epochs = time.perf_counter()
        # unbuffered: a row reaches the file whole or not at all (a full disk is one line naming it)
        with open(curve_path, "ab", buffering=0) as curve_f:
            row = io.StringIO(newline="")
            curve = csv.writer(row)
            for epoch in range(start + 1, tc.epochs + 1):
                t0 = time.perf_counter()
                torch.set_num_threads(1)
                collect(
                    env,
                    stepper,
                    buf,
                    gen,
                    device,
                    gumbel,
                    displaced=int(round(tc.displaced_starts * B)),
                    cooled=int(round(tc.cooled_starts * B)),
                )
                t1 = time.perf_counter()
                torch.set_num_threads(tc.threads or (max(1, min(4, os.cpu_count() or 1)) if T * B >= CHUNK else 1))
                if tc.lr_final_factor != 1.0:
                    for group in algo.optimizer.param_groups:
                        group["lr"] = learning_rate(tc, epoch)
                stats = algo.update(buf, gen)
                # stop at the first non-finite loss, gradient, weight or optimizer state, before
                # anything of this epoch is recorded or saved (the last checkpoint stays good)
                check_finite(stats["loss"], policy, algo.optimizer, epoch=epoch, last_good=last_saved)
                t2 = time.perf_counter()

                if val_env is not None and epoch % tc.validate_every == 0:
                    stats.update(validate_and_keep(epoch))
                t3 = time.perf_counter()
                E = buf.E
                rec = {
                    "epoch": epoch,
                    "mean_final_energy": float(E[T].mean()),
                    "mean_initial_energy": float(E[0].mean()),
                    "wall_time": wall0 + (t3 - t_start),
                    **stats,
                    "rollout_s": t1 - t0,
                    "update_s": t2 - t1,
                    "validate_s": t3 - t2,
                }
                history.append(rec)
                row.seek(0)
                row.truncate()
                curve.writerow([rec[c] for c in CURVE_COLUMNS])
                append_line(curve_f, curve_path, row.getvalue())
                with _tensorboard_errors(run_dir):
                    for k, v in rec.items():
                        if k not in ("epoch", "wall_time"):
                            writer.add_scalar(f"train/{k}", v, epoch)
                if on_epoch is not None:
                    on_epoch(epoch, policy, rec)
                bar.update(1)
                bar.set_postfix(R=f"{rec['mean_return']:.4g}", E_T=f"{rec['mean_final_energy']:.3g}")
                if epoch % tc.checkpoint_every == 0 or epoch == tc.epochs:
                    save(epoch)
                    last_saved = epoch
        t_end = time.perf_counter()
        bar.close()
        if start == tc.epochs:  # nothing left to do: still leave a consistent folder
            save(start)
    finally:
        if bar is not None:  # ends the progress line: an error or the interrupt line starts a line of its own
            bar.close()
        torch.set_num_threads(threads_before)
        env.close()
        if val_env is not None:
            val_env.close()
        if writer is not None:
            failing = sys.exc_info()[1] is not None
            try:
                with _tensorboard_errors(run_dir):
                    writer.close()
            except RunFolderError:
                if not failing:  # else the error that stopped the training is the one to report
                    raise

    done = history[start:]
    return {
        "run_dir": str(run_dir),
        "checkpoint": str(ck_path),
        "epochs": tc.epochs,
        "epochs_this_session": len(done),
        "history": history,
        "final": history[-1] if history else None,
        "best": best,
        "warm_start": warm,
        # wall time per epoch of this session, warm start aside (checkpoints and validation included):
        # the progress bar's s/epoch
        "seconds_per_epoch": (t_end - t_epochs) / len(done) if done else None,
        "rollout_share": (
            float(sum(h["rollout_s"] for h in done) / max(1e-12, sum(h["rollout_s"] + h["update_s"] for h in done)))
            if done
            else None
        ),
    }
