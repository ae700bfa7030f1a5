"""Behaviour-cloning warm start from a model-based teacher (``train.teacher``), before PPO's epoch 1.

::

    teacher = registry spec train.teacher, make(cfg, **params)      params: train.teacher_params
    for r in 1..train.teacher_rollouts:                              (engine.collect, teacher acting)
        B trajectories x T steps through the training env, the training's start mix
        (train.cooled_starts, displaced_starts), initial states and noise from the env rng
    X = policy.features_sequence(obs, teacher actions)              what the policy sees in training
    train.teacher_updates Adam steps (lr train.teacher_lr) on minibatches of ppo.minibatch:
        L = CE(policy(X), a_teacher)  [+ 1/2 (V(phi(s)) - G)^2 for an algorithm with a critic]
    G_t = sum_k gamma^k R_{t+k}: the teacher's discounted returns of train.reward (truncated at T)

The teacher's action is its quantised drive level, an index into the same levels the policy
chooses from (cfg.action). The actor's features come from the batched ``features_sequence`` that
PPO's update also uses (equal to the rollout stepper's, tested in test_policy), with the teacher's
previous actions in the history rows: exactly the window the policy would see had it acted as the
teacher. One tenth of the trajectories (at least one) is held out of the fit; the agreement of the
actor's argmax with the teacher there is reported (``held_out_agreement``).

Random numbers: the rollouts draw from the env rng, the minibatches from the run's torch generator,
so a run with a teacher is reproducible from train.seed; the generator states after the warm start
are the ones the first checkpoint stores, so resume stays bit-identical (the engine runs the warm
start only in a new run). The warm start uses its own Adam; the algorithm's optimizer starts fresh.

The teacher's parameters (``train.teacher_params``): '' takes the registry's make() defaults
(untuned); a path names an ``optocool compare`` comparison.json, whose task with this
``action.scale`` lists the parameters tuned for the key (its ``controllers[...]["params"]``, the
fixed ones such as the switching law's cool_gain included). Tuning anew (controllers.tuning) takes
~20 min for the four-mode task, far more than the training it is meant to shorten.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from optocool.config import ConfigError, ExperimentConfig
from optocool.controllers.registry import CONTROLLERS
from optocool.training.algorithms import CHUNK
from optocool.training.ppo import critic_features
from optocool.training.returns import gae, step_rewards

#: share of the teacher's trajectories held out of the fit (at least one trajectory)
HELD_OUT = 0.1


def teacher_params(cfg: ExperimentConfig) -> dict:
    """The parameters of train.teacher: {} or the ones tuned in the comparison.json train.teacher_params."""
    tc = cfg.train
    if not tc.teacher_params:
        return {}
    where = f"train.teacher_params = {tc.teacher_params!r}"
    path = Path(tc.teacher_params)
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{where}: cannot read it ({type(e).__name__}: {e})") from None
    if not isinstance(out, dict) or out.get("preset") != cfg.preset:
        raise ConfigError(f"{where}: not a comparison of preset {cfg.preset!r}")
    scale = cfg.action.scale
    tasks = [t for t in out.get("tasks", []) if math.isclose(float(t.get("scale", -1)), scale, rel_tol=1e-9)]
    if not tasks:
        raise ConfigError(f"{where}: no task with action.scale = {scale:g}")
    rows = [m for m in tasks[0].get("controllers", {}).values() if m.get("key") == tc.teacher]
    if not rows:
        raise ConfigError(f"{where}: no controller {tc.teacher!r} in its task of scale {scale:g}")
    return dict(rows[0].get("params", {}))


def make_teacher(cfg: ExperimentConfig) -> tuple[object, dict]:
    """(the teacher controller of train.teacher, its parameters); ConfigError (one line) if the key
    is unknown, does not apply to the task or does not send the policy's quantised levels."""
    key = cfg.train.teacher
    spec = CONTROLLERS.get(key)
    if spec is None:
        raise ConfigError(f"train.teacher = {key!r}: must be '' or one of {', '.join(CONTROLLERS)}")
    if not spec.applies(cfg):
        raise ConfigError(f"train.teacher = {key!r}: does not apply to this task (plant {cfg.preset!r})")
    params = teacher_params(cfg)
    try:
        teacher = spec.make(cfg, **params)
    except TypeError as e:
        raise ConfigError(f"train.teacher = {key!r}: parameters {params}: {e}") from None
    if not getattr(teacher, "quantised", True):
        raise ConfigError(f"train.teacher = {key!r}: sends a continuous drive (use a quantised controller)")
    return teacher, params


def warm_start(
    cfg: ExperimentConfig,
    teacher,
    params: dict,
    policy: nn.Module,
    algo,
    env,
    gen: torch.Generator,
    device,
    collect,
    buf,
) -> dict:
    """Fit ``policy`` (and ``algo.critic``, if it has one) to ``teacher`` (:func:`make_teacher`);
    returns the stats (written to RUN/warm_start.json by the engine).

    ``collect`` is :func:`optocool.training.engine.collect` and ``buf`` the run's rollout buffers
    (B x T, with the state when the algorithm has a critic), passed in by the engine."""
    tc = cfg.train
    t0 = time.perf_counter()
    B, T = buf.act.shape[1], buf.act.shape[0]
    displaced, cooled = int(round(tc.displaced_starts * B)), int(round(tc.cooled_starts * B))
    critic = getattr(algo, "critic", None)
    X, A, C, G, final = [], [], [], [], []
    with torch.no_grad():
        for _ in range(tc.teacher_rollouts):
            collect(env, None, buf, gen, device, None, displaced, cooled, teacher=teacher)
            X.append(policy.features_sequence(buf.obs_t, buf.act_t))  # (T, B, F)
            A.append(buf.act_t.clone())
            final.append(float(buf.E[T].mean()))
            if critic is not None:
                C.append(critic_features(torch.from_numpy(buf.state[:T].copy()), cfg.plant.n_modes))
                r = step_rewards(buf.E, tc.reward, tc.reward_scale)
                _, ret = gae(r, np.zeros((T + 1, B)), tc.gamma, 1.0)  # discounted returns, V_T = 0
                G.append(torch.from_numpy(ret.astype(np.float32)))
    t1 = time.perf_counter()
    held = max(1, int(round(HELD_OUT * B)))
    if held >= B:
        raise ConfigError(f"train.teacher: train.batch = {B} leaves no trajectory to fit (needs >= 2)")

    def split(parts, rows):  # (T, B, ...) per rollout -> fitted rows or held-out rows, flat
        sel = [p[:, : B - held] if rows == "fit" else p[:, B - held :] for p in parts]
        return torch.cat([s.reshape(-1, *s.shape[2:]) for s in sel])

    Xf, Af = split(X, "fit"), split(A, "fit")
    Xh, Ah = split(X, "held"), split(A, "held")
    Cf, Gf = (split(C, "fit"), split(G, "fit")) if critic is not None else (None, None)
    params_fit = list(policy.parameters()) + (list(critic.parameters()) if critic is not None else [])
    opt = torch.optim.Adam(params_fit, lr=tc.teacher_lr, eps=1e-5)
    n, mb = Xf.shape[0], min(cfg.ppo.minibatch, Xf.shape[0])
    ce_sum = v_sum = 0.0
    tail = max(1, tc.teacher_updates // 10)  # the losses reported: mean over the last tenth of the steps
    for i in range(tc.teacher_updates):
        idx = torch.randint(n, (mb,), generator=gen)
        ce = nn.functional.cross_entropy(policy(Xf[idx].to(device)), Af[idx].to(device))
        loss = ce
        if critic is not None:
            v = critic(Cf[idx].to(device)).squeeze(-1)
            vloss = 0.5 * (v - Gf[idx].to(device)).square().mean()
            loss = loss + vloss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= tc.teacher_updates - tail:
            ce_sum += float(ce.detach())
            v_sum += float(vloss.detach()) if critic is not None else 0.0
    with torch.no_grad():

        def agreement(Xs, As):
            hits = sum(
                int((policy(Xs[c : c + CHUNK].to(device)).argmax(-1).cpu() == As[c : c + CHUNK]).sum())
                for c in range(0, Xs.shape[0], CHUNK)
            )
            return hits / max(1, Xs.shape[0])

        fit_agree, held_agree = agreement(Xf, Af), agreement(Xh, Ah)
    stats = {
        "teacher": tc.teacher,
        "name": getattr(teacher, "name", tc.teacher),
        "params": params,
        "rollouts": tc.teacher_rollouts,
        "transitions": int(Xf.shape[0]),
        "held_out_transitions": int(Xh.shape[0]),
        "updates": tc.teacher_updates,
        "teacher_mean_final_energy": float(np.mean(final)),
        "cross_entropy": ce_sum / tail,
        "value_loss": v_sum / tail if critic is not None else None,
        "fit_agreement": fit_agree,
        "held_out_agreement": held_agree,
        "rollout_s": t1 - t0,
        "fit_s": time.perf_counter() - t1,
    }
    return stats
