"""One evaluation engine for every controller: the learned policy and all baselines.

A controller maps observations to actions; :func:`rollout` runs it on fresh thermal trajectories
through the FMU (``CoolingEnv``) and records what the figures and tables need. The test set is a
function of the seed only: chunk k of ``batch`` trajectories uses the k-th child of
``SeedSequence(seed)`` for its initial states and noise, so every controller evaluated with the
same seed and batch sees the same initial states and the same noise (common random numbers).

:func:`collect` is the trainer's rollout: one batch of the policy (sampled), or of a teacher, into the
rollout buffers (:class:`optocool.buffers.RolloutBuffers`), used by the engine and the warm start.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from optocool_plant.core import total_energy

from optocool.buffers import RolloutBuffers
from optocool.config import ExperimentConfig
from optocool.env import CoolingEnv, fmu_for
from optocool.files import exit_with_parent
from optocool.policy import Readout
from optocool.progress import tqdm


class Controller:
    """Base class: ``reset(env, obs)`` at the start of a batch, ``act(obs, env) -> actions (B,)``.

    ``act`` may instead return real drive values when ``quantised`` is False.
    """

    name = "controller"
    quantised = True

    def reset(self, env: CoolingEnv, obs: np.ndarray) -> None:
        pass

    def act(self, obs: np.ndarray, env: CoolingEnv) -> np.ndarray:
        raise NotImplementedError

    def observe(self, obs: np.ndarray, actions: np.ndarray, env: CoolingEnv) -> None:
        """Called after each step with the new observation (for filters)."""


class PolicyController(Controller):
    """A trained policy network, read out by argmax (the paper's greedy test), mean or sampling
    (:class:`optocool.policy.Readout`: argmax, mean, dither or sample).

    The policy's memory (``policy.kind = 'history'``) is carried step by step in its
    :class:`~optocool.policy.Stepper`, reset at the start of every batch of trajectories.
    """

    def __init__(
        self,
        policy,
        greedy: bool = True,
        seed: int = 0,
        name: str = "learned policy",
        readout: str | None = None,
        stepper=None,
        device: torch.device | None = None,
    ):
        # ``stepper``: a ready Stepper (training's validation: the engine's, on ``device``; policy
        # None), used for every batch; else one is made from ``policy`` per batch size
        self.policy = None if policy is None else policy.eval()
        self.readout = readout or ("argmax" if greedy else "sample")
        self.greedy = self.readout != "sample"
        self.gen = torch.Generator().manual_seed(seed)
        self.readout_fn = Readout(self.readout, self.gen)
        self.name = name
        self.stepper, self.batch = stepper, None
        self.fixed_stepper = stepper is not None
        self.device = device or torch.device("cpu")

    def __setstate__(self, state):  # a controller pickled by an older optocool has no readout_fn, device
        state = {"fixed_stepper": False, "device": torch.device("cpu"), **state}
        self.__dict__.update(state)
        if "readout_fn" not in state:
            self.readout_fn = Readout(self.readout, self.gen)

    def reset(self, env, obs):
        if self.batch != len(obs) and not self.fixed_stepper:
            self.stepper, self.batch = self.policy.stepper(len(obs)), len(obs)
        self.stepper.reset()
        self.readout_fn.reset(len(obs))

    def act(self, obs, env):
        if self.stepper is None:
            self.reset(env, obs)
        with torch.no_grad():
            logits = self.stepper.logits(torch.from_numpy(obs).to(self.device))
            a = self.readout_fn(logits)
            self.stepper.push(a)
            return a.cpu().numpy()


@dataclass
class RolloutResult:
    name: str
    times: np.ndarray  # (R,) [1/omega_1], R recording times incl. t = 0
    mean_energy: np.ndarray  # (R, N) mean per-mode energy [quanta]
    se_energy: np.ndarray  # (R, N) standard error of the mean
    mean_total: np.ndarray  # (R,)
    se_total: np.ndarray  # (R,)
    initial: np.ndarray  # (M, N, 2) initial (q, p) of every trajectory
    final: np.ndarray  # (M, N, 2) final (q, p)
    example_q: np.ndarray  # (S+1, K, N) q of the first K trajectories, every step
    example_p: np.ndarray  # (S+1, K, N)
    example_actions: np.ndarray  # (S, K) actions (or drive values) of those trajectories
    meta: dict = field(default_factory=dict)
    action_counts: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (A,) all steps, all trajectories
    steady_action_counts: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (A,) second half only
    steady_energy: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) each trajectory's mean
    # total energy over the second half's steps (k > steps/2) [quanta]: the settled window's time average

    def energy_at(self, t: float) -> tuple[float, float, np.ndarray, np.ndarray]:
        """(mean total, its SE, per-mode mean, per-mode SE) at the recording time nearest t."""
        i = int(np.argmin(np.abs(self.times - t)))
        return float(self.mean_total[i]), float(self.se_total[i]), self.mean_energy[i], self.se_energy[i]

    def time_to_cool(self, factor: float) -> float | None:
        """First recorded time at which the mean total energy is below initial/factor (None if never)."""
        below = np.flatnonzero(self.mean_total <= self.mean_total[0] / factor)
        return float(self.times[below[0]]) if below.size else None

    def to_npz(self, f):
        """Write the arrays as .npz into ``f`` (a path or an open binary file)."""
        np.savez_compressed(f, **{k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)})


def _run_chunk(
    env: CoolingEnv, controller: Controller, child, steps: int, rec: np.ndarray, K: int, A: int, tick=None
) -> dict:
    """One batch of trajectories (test-set chunk with SeedSequence ``child``): its partial sums.

    Sums over the batch of the per-mode and total energies (and squares) at the recording steps
    ``rec``, initial and final states, action counts, and the first ``K`` trajectories' paths."""
    R, N, B = len(rec), env.n_modes, env.batch
    out = {
        "s1": np.zeros((R, N)),
        "s2": np.zeros((R, N)),
        "st": np.zeros(R),
        "st2": np.zeros(R),
        "counts": np.zeros(A, np.int64),
        "steady": np.zeros(A, np.int64),
        "initial": np.zeros((B, N, 2)),
        "final": np.zeros((B, N, 2)),
        "steady_sum": np.zeros(B),  # each trajectory's total energy summed over the second half's steps
    }
    if K:
        out.update(ex_q=np.zeros((steps + 1, K, N)), ex_p=np.zeros((steps + 1, K, N)), ex_a=np.zeros((steps, K)))
    s1, s2, st, st2, counts, steady = (out[k] for k in ("s1", "s2", "st", "st2", "counts", "steady"))
    env.rng = np.random.Generator(np.random.PCG64(child))
    obs, _ = env.reset()
    controller.reset(env, obs)
    q, p = env.state()
    out["initial"][:, :, 0], out["initial"][:, :, 1] = q, p
    if K:
        out["ex_q"][0], out["ex_p"][0] = q[:K], p[:K]

    def record(r: int) -> None:  # the batch's sums of the energies and their squares at rec[r]
        e = env.energies()
        s1[r] += e.sum(0)
        s2[r] += (e * e).sum(0)
        et = total_energy(e)
        st[r] += et.sum()
        st2[r] += (et * et).sum()

    record(0)
    r = 1
    for k in range(1, steps + 1):
        a = controller.act(obs, env)
        obs, e_k = env.step(a) if controller.quantised else env.step_drive(a)
        controller.observe(obs, a, env)
        if 2 * k > steps:
            out["steady_sum"] += e_k
        if controller.quantised:
            c_k = np.bincount(np.asarray(a), minlength=A)
            counts += c_k
            if 2 * k > steps:
                steady += c_k
        if K:
            out["ex_a"][k - 1] = np.asarray(a)[:K]
            q, p = env.state()
            out["ex_q"][k], out["ex_p"][k] = q[:K], p[:K]
        if r < R and k == rec[r]:
            record(r)
            r += 1
        if tick is not None and k % 200 == 0:
            tick(200)
    if tick is not None:
        tick(steps % 200)
    q, p = env.state()
    out["final"][:, :, 0], out["final"][:, :, 1] = q, p
    return out


# ---------------------------------------------------------------------------- the trainer's rollouts
def collect(
    env: CoolingEnv,
    stepper,
    buf: RolloutBuffers,
    gen: torch.Generator,
    device: torch.device,
    gumbel: torch.Tensor,
    displaced: int = 0,
    cooled: int = 0,
    teacher=None,
    labels: np.ndarray | None = None,
) -> None:
    """Fill ``buf`` with one batched rollout of the policy behind ``stepper`` (sampled actions).

    Thermal initial states; with ``displaced`` > 0 that many start in a displaced state, with
    ``cooled`` > 0 that many in an already-cooled one (:meth:`CoolingEnv.displaced_states`).
    With ``teacher`` (a quantised :class:`~optocool.rollout.Controller`, told the
    applied actions) and no ``labels`` the teacher acts instead and its actions are recorded
    (``stepper``, ``gen`` and ``gumbel`` are then unused: no random numbers are drawn from ``gen``);
    with ``labels`` (T, B) the policy acts and the teacher's choice in each visited state is written
    there (DAgger): the warm start of :mod:`optocool.training.warmstart`. The trainer's rollout
    (:mod:`optocool.training.engine`), one per epoch."""
    T = buf.act.shape[0]
    special = displaced or cooled
    obs, buf.E[0] = env.reset(*env.displaced_states(displaced, cooled)) if special else env.reset()
    if buf.state is not None:
        q, p = env.state()
        buf.state[0] = np.concatenate([q, p], axis=1)
    policy_acts = teacher is None or labels is not None
    if teacher is not None:
        teacher.reset(env, obs)
    if policy_acts:
        stepper.reset()
        torch.rand(gumbel.shape, generator=gen, out=gumbel)
        gumbel.log_().neg_().log_().neg_()  # G = -log(-log U) ~ Gumbel(0, 1)
        g_dev = gumbel.to(device)
    obs_t, act_t = buf.obs_t, buf.act_t
    with torch.no_grad():
        for t in range(T):
            buf.obs[t] = obs
            if teacher is not None:
                (buf.act if labels is None else labels)[t] = teacher.act(obs, env)
            if policy_acts:
                logits = stepper.logits(obs_t[t].to(device))
                if device.type == "cpu":
                    torch.argmax(logits.add_(g_dev[t]), dim=1, out=act_t[t])
                else:
                    act_t[t] = torch.argmax(logits.add_(g_dev[t]), dim=1).cpu()
                stepper.push(act_t[t].to(device))
            obs, buf.E[t + 1] = env.step(buf.act[t])
            if teacher is not None:
                teacher.observe(obs, buf.act[t], env)
            if buf.state is not None:
                q, p = env.state()
                buf.state[t + 1, :, : q.shape[1]] = q
                buf.state[t + 1, :, q.shape[1] :] = p


def steady_energy(env: CoolingEnv, controller: Controller, seed: int, steps: int) -> float:
    """Mean total energy over the second half of ``steps`` steps of one batch of ``env`` [quanta],
    initial states and noise from PCG64(``seed``): the score of training's validation (a fixed
    validation set, one batch; the test set of :func:`rollout` is chunked by SeedSequence instead)."""
    return steady_energies(env, controller, seed, steps)[0]


def steady_energies(env: CoolingEnv, controller: Controller, seed: int, steps: int) -> tuple[float, np.ndarray]:
    """(:func:`steady_energy`, each trajectory's mean total energy over the second half (B,)).

    The trajectories are independent, so the score's standard error is the per-trajectory means'
    std / sqrt(B); two policies scored on the same seed see the same initial states and noise
    (common random numbers), so their difference has the SE of the per-trajectory differences."""
    env.rng = np.random.Generator(np.random.PCG64(seed))
    obs, _ = env.reset()
    controller.reset(env, obs)
    acc, n = 0.0, 0
    per = np.zeros(env.batch)
    for t in range(steps):
        a = controller.act(obs, env)
        obs, e = env.step(a) if controller.quantised else env.step_drive(a)
        controller.observe(obs, a, env)
        if 2 * (t + 1) > steps:
            acc += float(e.mean())
            per += e
            n += 1
    return acc / max(n, 1), per / max(n, 1)


# ============================================================================ worker processes
# Each worker keeps one environment per (config, batch, FMU) and one copy of each controller it was
# sent, made on first use: a pool serves every rollout of a comparison or a tuning sweep, so the
# processes (and their FMU instances) start once.
_WORKER: dict = {"envs": {}, "controllers": {}}


def _init_worker(parent: int) -> None:
    from optocool.plugins import load_inherited

    exit_with_parent(parent)  # a killed comparison leaves no workers behind
    torch.set_num_threads(1)
    load_inherited()  # the parent's plugins: their controllers unpickle, their names resolve


def _worker_chunk(cfg: ExperimentConfig, key: str, blob: bytes, batch: int, fmu_path, child, steps, rec, K, A) -> dict:
    import pickle

    ekey = (repr(cfg), batch, str(fmu_path))
    env = _WORKER["envs"].get(ekey)
    if env is None:
        env = _WORKER["envs"][ekey] = CoolingEnv(cfg, batch, seed=0, fmu_path=fmu_path, instance_name="eval-worker")
    controller = _WORKER["controllers"].get(key)
    if controller is None:
        if len(_WORKER["controllers"]) > 64:  # a long tuning sweep: keep the cache small
            _WORKER["controllers"].clear()
        controller = _WORKER["controllers"][key] = pickle.loads(blob)
    return _run_chunk(env, controller, child, steps, rec, K, A)


class ChunkPool:
    """``workers`` processes that run rollout chunks (:func:`rollouts` with ``pool=``).

    A context manager; the processes are spawned (not forked) so they start with one torch thread
    and their own FMU instances. Controllers are sent by value (plain pickle) and must be
    deterministic (no readout 'sample'). The results do not depend on which worker ran a chunk:
    every chunk starts from its own seed, and the sums are added in chunk order.
    """

    def __init__(self, workers: int):
        import multiprocessing
        import os
        from concurrent.futures import ProcessPoolExecutor

        self.workers = int(workers)
        self._ex = ProcessPoolExecutor(
            self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        self._n = 0

    def submit_controller(self, controller: Controller) -> tuple[str, bytes]:
        """(key, bytes) of a controller to send with its chunks: one key per submitted controller."""
        import pickle

        if getattr(controller, "readout", None) == "sample":
            raise ValueError(
                "workers > 1 needs a deterministic controller (sampled actions draw from one generator in chunk order)"
            )
        self._n += 1
        # plain pickle (tensors by value): torch's own reducers would pass them through shared
        # memory file descriptors, which a sandbox may not allow
        return f"{id(self)}-{self._n}", pickle.dumps(controller)

    def submit(self, *args):
        return self._ex.submit(_worker_chunk, *args)

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def rollout(
    cfg: ExperimentConfig,
    controller: Controller,
    trajectories: int,
    steps: int,
    batch: int,
    seed: int,
    record_every: int = 20,
    examples: int = 2,
    fmu_path=None,
    env: CoolingEnv | None = None,
    progress: bool = True,
    workers: int = 1,
    pool: ChunkPool | None = None,
) -> RolloutResult:
    """Run ``controller`` on ``trajectories`` thermal trajectories for ``steps`` steps of dt.

    ``workers > 1`` runs the chunks of ``batch`` trajectories in that many processes (each with its
    own FMU instance and a copy of the controller, which must then be deterministic: no readout
    'sample'); ``pool`` runs them in an existing :class:`ChunkPool` instead. The chunks' sums are
    added in chunk order, so the result is bit-identical to ``workers = 1``. The progress bar then
    advances per finished chunk.
    """
    return rollouts(
        [(cfg, controller)],
        trajectories,
        steps,
        batch,
        seed,
        record_every=record_every,
        examples=examples,
        fmu_path=fmu_path,
        env=env,
        progress=progress,
        workers=workers,
        pool=pool,
    )[0]


def rollouts(
    jobs: list[tuple[ExperimentConfig, Controller]],
    trajectories: int,
    steps: int,
    batch: int,
    seed: int,
    record_every: int = 20,
    examples: int = 2,
    fmu_path=None,
    env: CoolingEnv | None = None,
    progress: bool = True,
    workers: int = 1,
    pool: ChunkPool | None = None,
) -> list[RolloutResult]:
    """:func:`rollout` of several (config, controller) pairs on the same test set, one result each.

    With a pool (or ``workers > 1``) the chunks of every pair are queued at once, so the workers stay
    busy across controllers (a tuning sweep's candidates run side by side). ``env`` (serial only) is
    used for a single pair, or for every pair whose config is the env's.
    """
    if trajectories % batch:
        raise ValueError(f"trajectories = {trajectories}: must be a multiple of batch = {batch}")
    chunks = trajectories // batch
    rec = np.arange(0, steps + 1, record_every)
    if rec[-1] != steps:
        rec = np.append(rec, steps)
    K = min(examples, batch)
    children = np.random.SeedSequence(seed).spawn(chunks)
    if pool is None and workers > 1 and len(jobs) * chunks > 1:
        with ChunkPool(min(int(workers), len(jobs) * chunks)) as own_pool:
            return rollouts(
                jobs, trajectories, steps, batch, seed, record_every, examples, fmu_path, None, progress, 1, own_pool
            )
    name = jobs[0][1].name if len(jobs) == 1 else f"{len(jobs)} controllers"
    bar = tqdm(
        total=len(jobs) * chunks * steps,
        desc=f"evaluate {name}",
        unit="step",
        unit_scale=batch,
        disable=not progress,
        leave=False,
    )
    # the per-step policy forward is tiny: torch's intra-op threads only add synchronisation
    # (up to 40x slower on a loaded 2-core machine), so the rollout runs on one thread
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    results = []
    try:
        if pool is not None:
            # the FMU is found here: a spawned child may import optocool_plant from an FMU's
            # resources folder (on sys.path once an FMU is loaded) and look in another FMU folder
            futures = []
            for cfg, controller in jobs:
                fmu = fmu_for(cfg, batch, fmu_path)
                key, blob = pool.submit_controller(controller)
                A = cfg.action.n_actions
                futures.append(
                    [
                        pool.submit(cfg, key, blob, batch, fmu, children[c], steps, rec, K if c == 0 else 0, A)
                        for c in range(chunks)
                    ]
                )
            for (cfg, controller), futs in zip(jobs, futures):
                parts = []
                for f in futs:
                    parts.append(f.result())
                    bar.update(steps)
                results.append(_assemble(cfg, controller, parts, rec, steps, batch, seed, record_every))
        else:
            for cfg, controller in jobs:
                mine = env is not None and (len(jobs) == 1 or env.cfg is cfg)
                e = env if mine else None
                try:
                    if e is None:
                        e = CoolingEnv(cfg, batch, seed=0, fmu_path=fmu_path, instance_name=f"eval-{controller.name}")
                    A = cfg.action.n_actions
                    parts = [
                        _run_chunk(e, controller, children[c], steps, rec, K if c == 0 else 0, A, bar.update)
                        for c in range(chunks)
                    ]
                finally:
                    if e is not None and not mine:
                        e.close()
                results.append(_assemble(cfg, controller, parts, rec, steps, batch, seed, record_every))
    finally:
        torch.set_num_threads(threads_before)
        bar.close()
    return results


def _assemble(cfg, controller, parts, rec, steps, batch, seed, record_every) -> RolloutResult:
    """One RolloutResult from the chunks' partial sums (added in chunk order)."""
    N, A = cfg.plant.n_modes, cfg.action.n_actions
    s1, s2 = np.zeros((len(rec), N)), np.zeros((len(rec), N))
    st, st2 = np.zeros(len(rec)), np.zeros(len(rec))
    counts, steady = np.zeros(A, np.int64), np.zeros(A, np.int64)
    for part in parts:  # in chunk order, as the serial sums
        s1 += part["s1"]
        s2 += part["s2"]
        st += part["st"]
        st2 += part["st2"]
        counts += part["counts"]
        steady += part["steady"]
    initial = np.concatenate([part["initial"] for part in parts])
    steady_e = np.concatenate([part["steady_sum"] for part in parts]) / (steps - steps // 2)
    final = np.concatenate([part["final"] for part in parts])
    ex_q = parts[0].get("ex_q", np.zeros((steps + 1, 0, N)))
    ex_p = parts[0].get("ex_p", np.zeros((steps + 1, 0, N)))
    ex_a = parts[0].get("ex_a", np.zeros((steps, 0)))
    M = len(parts) * batch
    mean = s1 / M
    var = np.maximum(s2 / M - mean**2, 0.0) * M / max(M - 1, 1)
    mt = st / M
    vt = np.maximum(st2 / M - mt**2, 0.0) * M / max(M - 1, 1)
    return RolloutResult(
        name=controller.name,
        times=rec * cfg.plant.dt,
        mean_energy=mean,
        se_energy=np.sqrt(var / M),
        mean_total=mt,
        se_total=np.sqrt(vt / M),
        initial=initial,
        final=final,
        example_q=ex_q,
        example_p=ex_p,
        example_actions=ex_a,
        meta=dict(trajectories=M, steps=steps, batch=batch, seed=seed, record_every=record_every),
        action_counts=counts if controller.quantised else np.zeros(0),
        steady_action_counts=steady if controller.quantised else np.zeros(0),
        steady_energy=steady_e,
    )
