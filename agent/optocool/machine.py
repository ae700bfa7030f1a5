"""What this machine allows a config: threads per cpu and memory.

Applied to the files and dicts the user gives (:func:`optocool.loading.config_from_dict`), not to
the config stored in a checkpoint, which another machine may have written: ``train.threads`` at
most :data:`THREADS_PER_CPU` x cpu count, ``eval.workers`` as many, and the training's buffers and
networks (:func:`training_memory_bytes`) and an evaluation's arrays
(:func:`evaluation_buffer_bytes`) at most half the machine's memory.
"""

from __future__ import annotations

import os

from optocool.algorithms import CHUNK
from optocool.buffers import RolloutBuffers
from optocool.config import ConfigError, ExperimentConfig
from optocool.policy_spec import dense_weights, policy_weights, sequence_bytes_per_step

#: train.threads may be at most this many times the cpu count (torch crashes with 1e5 threads)
THREADS_PER_CPU = 4
#: bytes per network weight while training: the weight, its gradient, Adam's two moments (float32)
#: and its copy in the checkpoint being written
BYTES_PER_WEIGHT = 4 * 4 + 4 + 8


def cpu_count() -> int:
    """CPUs this process may use (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def memory_bytes() -> int | None:
    """Physical memory of the machine [bytes], or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def training_buffer_bytes(cfg: ExperimentConfig) -> int:
    """Memory [bytes] of one epoch's training buffers, allocated up front for T = train.steps steps of
    B = train.batch trajectories, with D observation entries, A actions and N modes, as their owners
    count them::

        T*B*(RolloutBuffers.bytes_per_step   the rollout (observations, actions, energies, noise)
             + 3*8 + 4  the update's rewards, returns, advantages (float64) and policy-gradient
                        weights (float32)
             + policy   the batched recomputation's inputs (optocool.policy_spec.sequence_bytes_per_step)
             + PPO's    train.algorithm = 'ppo': the full states (8 N, in the rollout buffers) and
                        24 N + 4 A + 72: the critic's features of them (with their parts,
                        8 (3 N + 1)), the old log-probabilities (4 A + 4), values (12), GAE
                        advantages and targets (float64 and float32, 24) and the sample's
                        permutations (24))

    (the networks, their activations and the chunked recomputations: :func:`network_bytes`).
    """
    N, A, D = cfg.plant.n_modes, cfg.action.n_actions, cfg.obs_dim
    ppo = cfg.train.algorithm == "ppo"
    per = RolloutBuffers.bytes_per_step(D, A, N, with_state=ppo) + 3 * 8 + 4
    per += sequence_bytes_per_step(cfg.policy, D)
    if ppo:
        per += 24 * N + 4 * A + 72
    return int(cfg.train.steps) * int(cfg.train.batch) * per


def network_bytes(weights: int, hidden, rows: int) -> int:
    """Memory [bytes] of a network being trained: :data:`BYTES_PER_WEIGHT` per weight, and the
    activations and their gradients (float32) of ``rows`` inputs at once in its hidden layers."""
    return BYTES_PER_WEIGHT * weights + 2 * 4 * rows * sum(int(h) for h in hidden)


def training_networks(cfg: ExperimentConfig) -> dict[str, tuple[int, int]]:
    """{config key of the widths: (weights, memory [bytes])} of the networks a training builds: the
    policy (policy.hidden) and with PPO the critic (ppo.critic_hidden). A batched recomputation
    runs CHUNK rows at once (REINFORCE's gradient), a PPO gradient step ppo.minibatch rows."""
    rows = min(CHUNK, cfg.train.steps * cfg.train.batch)
    w = policy_weights(cfg.policy, cfg.obs_dim, cfg.action.n_actions)
    out = {"policy.hidden": (w, network_bytes(w, cfg.policy.hidden, rows))}
    if cfg.train.algorithm == "ppo":
        w = dense_weights(3 * cfg.plant.n_modes + 1, cfg.ppo.critic_hidden, 1)
        out["ppo.critic_hidden"] = (w, network_bytes(w, cfg.ppo.critic_hidden, rows))
    return out


def training_memory_bytes(cfg: ExperimentConfig) -> int:
    """What a training needs [bytes]: its buffers and its networks."""
    return training_buffer_bytes(cfg) + sum(b for _, b in training_networks(cfg).values())


def evaluation_buffer_bytes(
    cfg: ExperimentConfig,
    trajectories: int | None = None,
    steps: int | None = None,
    batch: int | None = None,
    examples: int = 2,
) -> int:
    """Memory [bytes] of an evaluation's recording arrays (float64; M trajectories, S steps, N modes,
    K = min(examples, batch) example trajectories, R = S/eval.record_every + 2 recording times)::

        8*((S+1)*K*N*2 + S*K      every step of the example trajectories and their actions
           + R*(2 N + 2)          running sums of the recorded energies
           + M*N*4)               initial and final (q, p) of every trajectory
    """
    e = cfg.eval
    M = e.trajectories if trajectories is None else int(trajectories)
    S = e.steps if steps is None else int(steps)
    K = min(examples, e.batch if batch is None else int(batch))
    N = cfg.plant.n_modes
    R = S // e.record_every + 2
    return 8 * ((S + 1) * K * N * 2 + S * K + R * (2 * N + 2) + M * N * 4)


def check_memory(need: int, what: str, fix: str, memory: int | None = None) -> None:
    """Refuse (ConfigError) ``need`` bytes above half of ``memory`` (default: this machine's)."""
    memory = memory_bytes() if memory is None else memory
    if memory and need > memory // 2:
        raise ConfigError(
            f"{what}: needs {need / 2**30:.3g} GiB, more than half of this machine's {memory / 2**30:.3g} GiB; {fix}"
        )


def check_machine_limits(cfg: ExperimentConfig, memory: int | None = None, cpus: int | None = None) -> None:
    """Refuse (ConfigError) a thread count above THREADS_PER_CPU x cpus, or training buffers or
    evaluation arrays above half of ``memory`` (defaults: this machine's cpu count and memory)."""
    cpus = cpu_count() if cpus is None else cpus
    limit = THREADS_PER_CPU * cpus
    if cfg.train.threads > limit:
        raise ConfigError(
            f"train.threads = {cfg.train.threads}: must be in [0, {limit}] ({THREADS_PER_CPU} x "
            f"{cpus} cpus; 0 = automatic)"
        )
    if not 1 <= cfg.eval.workers <= limit:
        raise ConfigError(
            f"eval.workers = {cfg.eval.workers}: must be in [1, {limit}] ({THREADS_PER_CPU} x {cpus} cpus)"
        )
    t, e = cfg.train, cfg.eval
    for key, (weights, need) in training_networks(cfg).items():
        widths = list(cfg.policy.hidden if key == "policy.hidden" else cfg.ppo.critic_hidden)
        what = "the policy network" if key == "policy.hidden" else "the critic network"
        check_memory(need, f"{key} = {widths}: {what} ({weights:.2g} weights)", "use narrower layers", memory)
    check_memory(
        training_memory_bytes(cfg),
        f"train.steps = {t.steps} x train.batch = {t.batch}: the training buffers"
        + (" (PPO's included)" if t.algorithm == "ppo" else ""),
        "lower train.steps or train.batch",
        memory,
    )
    check_memory(
        evaluation_buffer_bytes(cfg),
        f"eval.steps = {e.steps}, eval.trajectories = {e.trajectories}: the evaluation's arrays",
        "lower eval.steps or eval.trajectories",
        memory,
    )
