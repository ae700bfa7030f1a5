"""The behaviour-cloning warm start (train.teacher, optocool.training.warmstart): the actor imitates
the teacher on held-out trajectories, the default leaves training alone, resume does not repeat it,
and the keys are checked with one-line errors."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import optocool.training.engine as engine_mod
import optocool.training.ppo as ppo_mod
from conftest import B_BATCH, ROOT
from optocool.buffers import RolloutBuffers
from optocool.config import ConfigError
from optocool.env import CoolingEnv
from optocool.loading import load_config
from optocool.policy import make_policy
from optocool.rollout import collect
from optocool.training.checkpoint import load_policy
from optocool.training.engine import train
from optocool.training.warmstart import make_teacher

COMPARISON = ROOT / "docs/results/compare_four_mode_linear/comparison.json"


def bc_cfg(**train_kw):
    """The fast four-mode recipe (history policy, PPO) at test size, the switching LQG as teacher."""
    cfg = load_config("four_mode_linear_fast")
    kw = dict(
        batch=B_BATCH,
        steps=300,
        epochs=1,
        validate_every=0,
        teacher="lqg_switching",
        teacher_params=str(COMPARISON),
        teacher_updates=150,
        seed=3,
    )
    kw.update(train_kw)
    return replace(cfg, train=replace(cfg.train, **kw))


def teacher_batch(cfg, fmu: Path, seed: int):
    """(features, teacher actions) of one teacher rollout on fresh trajectories (seed ``seed``)."""
    teacher, _ = make_teacher(cfg)
    policy = make_policy(cfg, cfg.obs_dim)
    T, B = cfg.train.steps, cfg.train.batch
    buf = RolloutBuffers.allocate(T, B, cfg.obs_dim, cfg.plant.n_modes, False)
    with CoolingEnv(cfg, B, seed=seed, fmu_path=fmu) as env:
        collect(env, None, buf, None, torch.device("cpu"), None, cooled=B // 2, teacher=teacher)
    with torch.no_grad():
        X = policy.features_sequence(buf.obs_t, buf.act_t)
    return X.reshape(T * B, -1), buf.act_t.reshape(T * B).clone()


def agreement(weights, cfg, X, A) -> float:
    policy = make_policy(cfg, cfg.obs_dim)
    policy.load_state_dict(weights)
    with torch.no_grad():
        return float((policy(X).argmax(-1) == A).double().mean())


def test_the_warm_started_actor_agrees_with_the_teacher_on_held_out_trajectories(fmu_b64, tmp_path):
    # measured (run seeds 3, 4, 5; held-out teacher batch of seed 12345): 0.76 after 150 updates
    # (reported on the run's own held-out tenth: 0.75-0.78); the untrained actor 0.02-0.07; the
    # teacher's most common level (the one-sided drive's lowest: cold damping clipped at 0) 0.57
    cfg = bc_cfg(validate_every=1, validate_steps=100)
    snaps = {}

    def keep(epoch, policy, rec):
        snaps.setdefault(epoch, {k: v.clone() for k, v in policy.state_dict().items()})

    out = train(cfg, tmp_path / "run", progress=False, fmu_path=fmu_b64, on_epoch=keep)
    assert sorted(snaps) == [0, 1]
    X, A = teacher_batch(cfg, fmu_b64, seed=12345)
    common = float(torch.bincount(A).max()) / len(A)  # always the teacher's most common level
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.train.seed)
        fresh = make_policy(cfg, cfg.obs_dim)  # the run's initial weights
    before = agreement(fresh.state_dict(), cfg, X, A)
    after = agreement(snaps[0], cfg, X, A)
    assert after >= 0.7 and after > common + 0.12 and before < 0.3, (after, before, common)
    ws = out["warm_start"]
    assert abs(ws["held_out_agreement"] - after) < 0.05, (ws["held_out_agreement"], after)
    assert ws["transitions"] + ws["held_out_transitions"] == cfg.train.steps * cfg.train.batch
    assert (tmp_path / "run" / engine_mod.WARM_START).is_file()
    # validated after the warm start too: epoch 0 may stay the best policy (RUN/best.pt)
    e0 = ws["validation_energy"]
    assert 0 < e0 < float("inf") and out["best"]["energy"] <= e0
    assert out["best"]["epoch"] in (0, 1) and load_policy(tmp_path / "run")[2]["epoch"] == out["best"]["epoch"]


def test_no_teacher_never_runs_the_warm_start(fmu_b64, tmp_path, monkeypatch):
    # teacher = '' is the default: the same weights as a config without the key, and the warm start
    # is not called (checked by hand against the commit before it: bit-identical weights)
    def boom(*a, **kw):
        raise AssertionError("warm start called")

    cfg = bc_cfg(teacher="", teacher_params="", epochs=2)
    monkeypatch.setattr(engine_mod, "warm_start", boom)
    a = train(cfg, tmp_path / "a", progress=False, fmu_path=fmu_b64)
    base = load_config("four_mode_linear_fast")
    plain = replace(cfg, train=replace(base.train, batch=B_BATCH, steps=300, epochs=2, validate_every=0, seed=3))
    train(plain, tmp_path / "b", progress=False, fmu_path=fmu_b64)
    assert a["warm_start"] is None and not (tmp_path / "a" / engine_mod.WARM_START).exists()
    sa, sb = load_policy(tmp_path / "a")[1].state_dict(), load_policy(tmp_path / "b")[1].state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_resume_after_a_kill_is_bit_identical_and_does_not_repeat_the_warm_start(fmu_b64, tmp_path, monkeypatch):
    cfg = bc_cfg(epochs=3, checkpoint_every=1, teacher_updates=20)
    straight = train(cfg, tmp_path / "straight", progress=False, fmu_path=fmu_b64)
    real = ppo_mod.step_rewards
    calls = {"n": 0}

    def dying(*a, **kw):  # the third epoch's update dies: the checkpoint holds epoch 2
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(ppo_mod, "step_rewards", dying)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "killed", progress=False, fmu_path=fmu_b64)
    monkeypatch.setattr(ppo_mod, "step_rewards", real)
    ran = []
    real_ws = engine_mod.warm_start
    monkeypatch.setattr(engine_mod, "warm_start", lambda *a, **kw: ran.append(1) or real_ws(*a, **kw))
    out = train(cfg, tmp_path / "killed", resume=True, progress=False, fmu_path=fmu_b64)
    assert ran == [] and out["warm_start"] is None
    sa, sb = load_policy(tmp_path / "straight")[1].state_dict(), load_policy(tmp_path / "killed")[1].state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert [h["mean_return"] for h in out["history"]] == [h["mean_return"] for h in straight["history"]]


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(teacher="nope"), "train.teacher = 'nope': must be '' or one of"),
        (dict(teacher="lqg_continuous", teacher_params=""), "train.teacher = 'lqg_continuous': sends a continuous"),
        (dict(teacher="dp_optimal", teacher_params=""), "train.teacher = 'dp_optimal': does not apply"),
        (dict(teacher_params="no/such.json"), "train.teacher_params = 'no/such.json': cannot read it"),
        (dict(teacher_params='{"gain": 1'), "train.teacher_params = '{\"gain\": 1': not a JSON object"),
        (dict(teacher_params='{"gain": "x"}'), 'train.teacher_params = \'{"gain": "x"}\': must map parameter'),
    ],
)
def test_a_bad_teacher_is_named_in_one_line(kw, words):
    with pytest.raises(ConfigError, match="^" + words.replace("(", r"\(")) as e:
        make_teacher(bc_cfg(**kw))
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "override, words",
    [
        ("train.teacher_rollouts=0", "train.teacher_rollouts = 0: must be in [1, 100]"),
        ("train.teacher_updates=0", "train.teacher_updates = 0: must be in [1, 1e6]"),
        ("train.teacher_lr=0.0", "train.teacher_lr = 0.0: must be a finite number in (0, 1]"),
        ("train.teacher_params='x.json'", "train.teacher_params = 'x.json': needs a train.teacher"),
    ],
)
def test_the_teacher_keys_are_checked(override, words):
    with pytest.raises(ConfigError) as e:
        load_config("four_mode_linear_fast", [override])
    assert str(e.value).startswith(words) and "\n" not in str(e.value)


def test_a_dagger_rollout_is_the_policys_own_with_the_teachers_labels(fmu_b64):
    # collect(teacher=, labels=): the policy acts exactly as without a teacher (same actions,
    # energies, generator draws); the teacher only writes its choice in each visited state
    cfg = bc_cfg()
    T, B = cfg.train.steps, cfg.train.batch
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        policy = make_policy(cfg, cfg.obs_dim)
    runs = []
    for with_teacher in (False, True):
        buf = RolloutBuffers.allocate(T, B, cfg.obs_dim, cfg.plant.n_modes, False)
        gen = torch.Generator().manual_seed(1)
        labels = np.full((T, B), -1, np.int64)
        teacher = make_teacher(cfg)[0] if with_teacher else None
        with CoolingEnv(cfg, B, seed=2, fmu_path=fmu_b64) as env:
            gumbel = torch.empty((T, B, cfg.action.n_actions))
            collect(env, policy.stepper(B), buf, gen, torch.device("cpu"), gumbel, cooled=B // 2, teacher=teacher,
                    labels=labels if with_teacher else None)  # fmt: skip
        runs.append((buf, gen.get_state(), labels))
    (a, ga, _), (b, gb, labels) = runs
    assert np.array_equal(a.act, b.act) and np.array_equal(a.E, b.E) and np.array_equal(a.obs, b.obs)
    assert torch.equal(ga, gb)
    assert labels.min() >= 0 and labels.max() < cfg.action.n_actions
    assert 0.0 < (labels == b.act).mean() < 0.9  # the untrained policy acts, not the teacher


def test_the_shipped_config_carries_the_committed_comparisons_tuned_teacher():
    """four_mode_linear_bc gives the teacher's parameters inline (it runs from any folder): they are the
    ones tuned in the committed comparison, to the last digit."""
    from optocool.training.warmstart import teacher_params

    shipped = load_config("four_mode_linear_bc")
    from_file = replace(shipped, train=replace(shipped.train, teacher_params=str(COMPARISON)))
    assert teacher_params(shipped) == teacher_params(from_file) != {}


# ----------------------------------------------------------------------------- issue 31
def _all_tasks(edit):
    def apply(d):
        for t in d["tasks"]:
            edit(t)

    return apply


def _teacher_rows(edit):
    return _all_tasks(lambda t: [edit(m) for m in t["controllers"].values() if m.get("key") == "lqg_switching"])


#: hand edits of a comparison.json given as train.teacher_params -> the start of the one-line error
EDITED = {
    "tasks 'abc'": (lambda d: d.update(tasks="abc"), "its 'tasks' must be a list of tables"),
    "tasks [1]": (lambda d: d.update(tasks=[1]), "its 'tasks' must be a list of tables"),
    "scale 'abc'": (_all_tasks(lambda t: t.update(scale="abc")), "no task with action.scale"),
    "controllers [1]": (_all_tasks(lambda t: t.update(controllers=[1])), "its task's 'controllers' must map"),
    "controllers {'x': 5}": (_all_tasks(lambda t: t.update(controllers={"x": 5})), "its task's 'controllers' must"),
    "params [1, 2]": (_teacher_rows(lambda m: m.update(params=[1, 2])), "the params of 'lqg_switching' must be"),
    "rho 'abc'": (_teacher_rows(lambda m: m["params"].update(rho="abc")), "must map parameter names to finite"),
    "a 400-digit parameter": (
        _teacher_rows(lambda m: m["params"].update(rho=10**400)),
        "must map parameter names to finite numbers",
    ),
}


@pytest.mark.parametrize("edit", list(EDITED))
def test_a_hand_edited_comparison_as_teacher_params_is_one_line(edit, tmp_path):
    """issue 31 hostile 2: AttributeError / ValueError / TypeError / OverflowError tracebacks before."""
    import json

    change, words = EDITED[edit]
    d = json.loads(COMPARISON.read_text())
    change(d)
    f = tmp_path / "comparison.json"
    f.write_text(json.dumps(d))
    with pytest.raises(ConfigError) as e:
        make_teacher(bc_cfg(teacher_params=str(f)))
    msg = str(e.value)
    assert msg.startswith(f"train.teacher_params = {str(f)!r}: {words}") and "\n" not in msg, msg


@pytest.mark.parametrize("kind", ["/dev/zero", "a FIFO"])
def test_teacher_params_are_read_bounded_and_never_from_a_pipe(kind, tmp_path):
    """issue 31 hostile 1: '/dev/zero' was read whole (MemoryError) and a FIFO hung the start."""
    import os

    path = "/dev/zero"
    if kind == "a FIFO":
        path = str(tmp_path / "fifo")
        os.mkfifo(path)
    with pytest.raises(ConfigError, match="^train.teacher_params = .*: (larger than|a named pipe or socket)"):
        make_teacher(bc_cfg(teacher_params=path))


def test_a_value_warm_up_of_an_algorithm_without_a_critic_is_no_error(fmu_b64, tmp_path):
    """issue 31 hostile 3: REINFORCE with teacher_rollouts = 2, teacher_dagger = false raised KeyError 'C'
    (the value warm-up round has nothing to fit without a critic): it runs, the actor as cloned."""
    cfg = bc_cfg(algorithm="reinforce", teacher_rollouts=2, teacher_dagger=False, teacher_updates=20, steps=100)
    out = train(cfg, tmp_path / "run", progress=False, fmu_path=fmu_b64)
    ws = out["warm_start"]
    assert [r["acting"] for r in ws["rounds"]] == ["teacher", "policy (value warm-up)"]
    assert ws["rounds"][1]["fit_agreement"] == ws["rounds"][0]["fit_agreement"]  # round 2 fitted nothing
