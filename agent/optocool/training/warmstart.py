"""Behaviour-cloning warm start from a model-based teacher (``train.teacher``), before PPO's epoch 1.

::

    teacher = registry spec train.teacher, make(cfg, **params)      params: train.teacher_params
    for round r = 1..train.teacher_rollouts:                         (optocool.rollout.collect, one rollout each)
        B trajectories x T steps through the training env, the training's start mix
        (train.cooled_starts, displaced_starts), initial states and noise from the env rng;
        round 1: the teacher acts; later rounds (DAgger): the warm-started policy acts (sampled,
        as in training) and the teacher, its filter fed the applied actions, labels every state
        X = policy.features_sequence(obs, applied actions)           what the policy sees in training
        train.teacher_updates Adam steps (lr train.teacher_lr) on minibatches of ppo.minibatch
        drawn from all rounds so far:
            L = CE(policy(X), teacher's action)  [+ 1/2 (V(phi(s)) - G)^2 for an algorithm with a critic]
    G_t = sum_k gamma^k R_{t+k}: the discounted returns of train.reward of that rollout (truncated
    at T: V_T = 0), so the critic starts from the value of the teacher and of the warm-started policy

The teacher's action is its quantised drive level, an index into the same levels the policy
chooses from (cfg.action). The actor's features come from the batched ``features_sequence`` that
PPO's update also uses (equal to the rollout stepper's, tested in test_policy), with the teacher's
previous actions in the history rows: exactly the window the policy would see had it acted as the
teacher. One tenth of every rollout's trajectories (at least one) is held out of the fit; the
agreement of the actor's argmax with the teacher there is reported (``held_out_agreement``; per
round in ``rounds``). With ``train.teacher_dagger = false`` the later rounds are a value warm-up
instead: the policy acts and only the critic is refitted, to the returns of the policy's own
rollout (the policy PPO starts from, not the teacher's). A DAgger round corrects the compounding errors of pure cloning: the policy
is taught what the teacher would do in the states the policy itself drives the plant into.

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

from optocool.algorithms import CHUNK
from optocool.config import ConfigError, ExperimentConfig
from optocool.controllers.registry import CONTROLLERS
from optocool.returns import gae, step_rewards
from optocool.rollout import collect

#: share of the teacher's trajectories held out of the fit (at least one trajectory)
HELD_OUT = 0.1


def teacher_params(cfg: ExperimentConfig) -> dict:
    """The parameters of train.teacher: {}, the JSON object train.teacher_params, or the ones tuned in
    the comparison.json at that path."""
    tc = cfg.train
    if not tc.teacher_params:
        return {}
    where = f"train.teacher_params = {tc.teacher_params!r}"
    if tc.teacher_params.lstrip().startswith("{"):  # the parameters themselves, a JSON object
        try:
            out = json.loads(tc.teacher_params)
        except (ValueError, RecursionError) as e:
            raise ConfigError(f"{where}: not a JSON object of parameters ({e})") from None
        return _numbers(out, where)
    from optocool.files import FileTooLargeError, read_bounded

    path = Path(tc.teacher_params)
    try:
        out = json.loads(read_bounded(path, COMPARISON_MAX_BYTES, "comparison.json").decode("utf-8"))
    except FileTooLargeError as e:
        raise ConfigError(f"{where}: {e}") from None
    except (OSError, ValueError, RecursionError) as e:
        raise ConfigError(f"{where}: cannot read it ({type(e).__name__}: {e})") from None
    if not isinstance(out, dict) or out.get("preset") != cfg.preset:
        raise ConfigError(f"{where}: not a comparison of preset {cfg.preset!r}")
    scale = cfg.action.scale
    tasks = out.get("tasks", [])
    if not isinstance(tasks, list) or not all(isinstance(t, dict) for t in tasks):
        raise ConfigError(
            f"{where}: its 'tasks' must be a list of tables (a comparison.json written by optocool compare)"
        )
    tasks = [t for t in tasks if _number(t.get("scale")) and math.isclose(float(t["scale"]), scale, rel_tol=1e-9)]
    if not tasks:
        raise ConfigError(f"{where}: no task with action.scale = {scale:g}")
    ctrl = tasks[0].get("controllers", {})
    if not isinstance(ctrl, dict) or not all(isinstance(m, dict) for m in ctrl.values()):
        raise ConfigError(f"{where}: its task's 'controllers' must map names to tables")
    rows = [m for m in ctrl.values() if m.get("key") == tc.teacher]
    if not rows:
        raise ConfigError(f"{where}: no controller {tc.teacher!r} in its task of scale {scale:g}")
    got = rows[0].get("params", {})
    if not isinstance(got, dict):
        raise ConfigError(f"{where}: the params of {tc.teacher!r} must be a table of numbers, not {got!r:.60}")
    return _numbers(got, where)


#: the largest comparison.json read as train.teacher_params
COMPARISON_MAX_BYTES = 16 << 20


def _number(v) -> bool:
    """A finite JSON number (not a bool, not an integer beyond float's range)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _numbers(params, where: str) -> dict:
    """``params`` if it maps names to finite numbers, else a one-line ConfigError."""
    if not isinstance(params, dict):
        raise ConfigError(f"{where}: must map parameter names to numbers")
    for k, v in params.items():
        if not _number(v):
            raise ConfigError(f"{where}: must map parameter names to finite numbers ({k!r}: {str(v)[:40]!r})")
    return dict(params)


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
    buf,
    stepper,
    gumbel: torch.Tensor,
) -> dict:
    """Fit ``policy`` (and ``algo.critic``, if it has one) to ``teacher`` (:func:`make_teacher`);
    returns the stats (written to RUN/warm_start.json by the engine).

    Each round is one :func:`optocool.rollout.collect`; ``buf``, ``stepper`` and ``gumbel``
    the run's rollout buffers (B x T, with the state when the algorithm has a critic), rollout
    stepper and Gumbel buffer, passed in by the engine."""
    tc = cfg.train
    T, B = buf.act.shape
    held = max(1, int(round(HELD_OUT * B)))
    if held >= B:
        raise ConfigError(f"train.teacher: train.batch = {B} leaves no trajectory to fit (needs >= 2)")
    displaced, cooled = int(round(tc.displaced_starts * B)), int(round(tc.cooled_starts * B))
    critic = algo.critic  # the algorithm's value network (Algorithm protocol), or None
    fitted = list(policy.parameters()) + (list(critic.parameters()) if critic is not None else [])
    opt = torch.optim.Adam(fitted, lr=tc.teacher_lr, eps=1e-5)
    labels = np.empty((T, B), np.int64)
    parts: dict[str, list] = {"X": [], "A": [], "C": [], "G": []}  # per rollout, (T, B, ...)
    rounds = []
    for r in range(tc.teacher_rollouts):
        t0 = time.perf_counter()
        dagger = r > 0  # the warm-started policy acts, the teacher labels the states it visits
        collect(env, stepper, buf, gen, device, gumbel, displaced, cooled, teacher, labels if dagger else None)
        with torch.no_grad():
            parts["X"].append(policy.features_sequence(buf.obs_t, buf.act_t))  # what the policy saw
            parts["A"].append(torch.from_numpy(labels.copy()) if dagger else buf.act_t.clone())
            if critic is not None:
                parts["C"].append(algo.critic_features(torch.from_numpy(buf.state[:T].copy())))
                rew = step_rewards(buf.E, tc.reward, tc.reward_scale)
                _, ret = gae(rew, np.zeros((T + 1, B)), tc.gamma, 1.0)  # discounted returns, V_T = 0
                parts["G"].append(torch.from_numpy(ret.astype(np.float32)))
        t1 = time.perf_counter()
        value_only = dagger and not tc.teacher_dagger
        if value_only:  # the policy's own returns only; no labels for the actor
            fit = {"C": _rows(parts["C"][-1:], 0, B), "G": _rows(parts["G"][-1:], 0, B)} if critic is not None else {}
            fit.update({k: _rows(parts[k][:1], 0, B - held) for k in ("X", "A")})  # for the agreement only
        else:
            fit = {k: _rows(v, 0, B - held) for k, v in parts.items() if v}
        ce, vloss = _fit(
            None if value_only else policy, critic, opt, fit, tc.teacher_updates, cfg.ppo.minibatch, gen, device
        )
        with torch.no_grad():
            out = {k: _rows(parts[k], B - held, B) for k in ("X", "A")}
            rounds.append(
                {
                    "acting": ("policy (value warm-up)" if value_only else "policy (DAgger)") if dagger else "teacher",
                    "mean_final_energy": float(buf.E[T].mean()),
                    "cross_entropy": ce,
                    "value_loss": vloss,
                    "fit_agreement": _agreement(policy, fit["X"], fit["A"], device),
                    "held_out_agreement": _agreement(policy, out["X"], out["A"], device),
                    "rollout_s": t1 - t0,
                    "fit_s": time.perf_counter() - t1,
                }
            )
    last = dict(rounds[-1])
    last["cross_entropy"] = [x["cross_entropy"] for x in rounds if x["cross_entropy"] is not None][-1]
    return {
        "teacher": tc.teacher,
        "name": getattr(teacher, "name", tc.teacher),
        "params": params,
        "rollouts": tc.teacher_rollouts,
        "transitions": int(fit["X"].shape[0]),
        "held_out_transitions": int(out["X"].shape[0]),
        "updates": tc.teacher_updates * tc.teacher_rollouts,
        "teacher_mean_final_energy": rounds[0]["mean_final_energy"],
        **{k: last[k] for k in ("cross_entropy", "value_loss", "fit_agreement", "held_out_agreement")},
        "rollout_s": sum(x["rollout_s"] for x in rounds),
        "fit_s": sum(x["fit_s"] for x in rounds),
        "rounds": rounds,
    }


def _rows(parts: list[torch.Tensor], lo: int, hi: int) -> torch.Tensor:
    """Trajectories lo..hi-1 of every rollout's (T, B, ...) tensor, as one flat (n, ...) tensor."""
    return torch.cat([p[:, lo:hi].reshape(-1, *p.shape[2:]) for p in parts])


def _fit(policy, critic, opt, data: dict, updates: int, minibatch: int, gen, device) -> tuple[float, float | None]:
    """``updates`` Adam steps on minibatches drawn from ``gen``: cross-entropy of the actor on the
    labels (``policy`` None: the critic alone), plus 1/2 the squared error of the critic on the
    returns; the losses' means over the last tenth of the steps."""
    if policy is None and critic is None:  # a value warm-up round of an algorithm without a critic
        return None, None
    n = data["X"].shape[0] if policy is not None else data["C"].shape[0]
    mb = min(minibatch, n)
    tail = max(1, updates // 10)
    ce_sum = v_sum = 0.0
    for i in range(updates):
        idx = torch.randint(n, (mb,), generator=gen)
        ce = loss = torch.zeros(())
        if policy is not None:
            ce = nn.functional.cross_entropy(policy(data["X"][idx].to(device)), data["A"][idx].to(device))
            loss = ce
        if critic is not None:
            vloss = 0.5 * (critic(data["C"][idx].to(device)).squeeze(-1) - data["G"][idx].to(device)).square().mean()
            loss = loss + vloss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= updates - tail:
            ce_sum += float(ce.detach())
            v_sum += float(vloss.detach()) if critic is not None else 0.0
    return (ce_sum / tail if policy is not None else None), (v_sum / tail if critic is not None else None)


@torch.no_grad()
def _agreement(policy, X: torch.Tensor, A: torch.Tensor, device) -> float:
    """Share of the rows on which the actor's argmax is the label."""
    hits = sum(
        int((policy(X[c : c + CHUNK].to(device)).argmax(-1).cpu() == A[c : c + CHUNK]).sum())
        for c in range(0, X.shape[0], CHUNK)
    )
    return hits / max(1, X.shape[0])
