"""PPO, GAE, the log-energy reward and policies with memory: hand-computed values, rollout/batch
agreement, bit-identical resume, checkpoints, and a short training that cools."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import optocool.training.ppo as ppo_mod
from optocool.config import ConfigError, default_config
from optocool.loading import config_from_dict
from optocool.policy import HistoryPolicy, Policy, make_policy
from optocool.returns import gae, step_rewards
from optocool.rollout import PolicyController, rollout
from optocool.training.checkpoint import load_policy
from optocool.training.engine import train

B = 16


# ------------------------------------------------------------------ returns
def test_log_energy_reward_telescopes_to_the_log_cooling_factor():
    rng = np.random.default_rng(3)
    E = rng.exponential(100.0, size=(51, 7)) + 1e-3
    r = step_rewards(E, "log_energy")
    assert r.shape == (50, 7)
    np.testing.assert_allclose(r.sum(axis=0), np.log(E[0] / E[-1]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(r[3], np.log(E[3]) - np.log(E[4]))
    # scale-free: the same relative steps at 1000x lower energy give the same rewards
    np.testing.assert_allclose(step_rewards(E * 1e-3, "log_energy"), r, atol=1e-12)


def test_gae_against_hand_computed_values():
    r = np.array([[1.0], [0.0], [2.0]])
    v = np.array([[0.5], [1.0], [-1.0], [3.0]])
    g, lam = 0.9, 0.5
    d0 = 1.0 + g * 1.0 - 0.5  # 1.4
    d1 = 0.0 + g * (-1.0) - 1.0  # -1.9
    d2 = 2.0 + g * 3.0 - (-1.0)  # 5.7
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    adv, tgt = gae(r, v, g, lam)
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-14)
    np.testing.assert_allclose(tgt[:, 0], [a0 + 0.5, a1 + 1.0, a2 - 1.0], rtol=1e-14)
    # lambda = 1: discounted Monte-Carlo return bootstrapped with V_T; lambda = 0: one-step TD
    adv1, _ = gae(r, v, g, 1.0)
    assert adv1[0, 0] == pytest.approx(1.0 + g * 0.0 + g**2 * 2.0 + g**3 * 3.0 - 0.5)
    adv0, _ = gae(r, v, g, 0.0)
    np.testing.assert_allclose(adv0[:, 0], [d0, d1, d2])
    with pytest.raises(ValueError, match="values shape"):
        gae(r, v[:3], g, lam)


def test_ppo_loss_against_hand_computed_values():
    logits = torch.tensor([[0.0, math.log(3.0)], [math.log(2.0), 0.0]])  # pi = (1/4, 3/4), (2/3, 1/3)
    actions = torch.tensor([1, 0])
    old_logp = torch.log(torch.tensor([0.5, 0.5]))
    adv = torch.tensor([1.0, -2.0])
    values, targets = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 2.0])
    clip, cv, ce = 0.2, 0.5, 0.01
    loss, parts = ppo_mod.ppo_loss(logits, actions, old_logp, adv, values, targets, clip, cv, ce)
    # ratios 1.5 and 4/3: sample 0 (A > 0) clipped at 1.2; sample 1 (A < 0) min(-8/3, -2.4) = -8/3
    pg = -(1.2 * 1.0 + (4 / 3) * -2.0) / 2
    vl = 0.5 * (1.0 + 4.0) / 2
    h = lambda p: -sum(x * math.log(x) for x in p)  # noqa: E731
    ent = (h([0.25, 0.75]) + h([2 / 3, 1 / 3])) / 2
    assert parts["policy_loss"] == pytest.approx(pg, rel=1e-6)
    assert parts["value_loss"] == pytest.approx(vl, rel=1e-6)
    assert parts["entropy"] == pytest.approx(ent, rel=1e-6)
    assert parts["clipfrac"] == pytest.approx(1.0)
    assert float(loss) == pytest.approx(pg + cv * vl - ce * ent, rel=1e-6)


# ------------------------------------------------------------------ policies with memory
@pytest.mark.parametrize("normalize", ["window", "fixed"])
def test_history_policy_step_by_step_equals_batched_recomputation(normalize):
    torch.manual_seed(1)
    pol = HistoryPolicy(2, (32, 32), 11, history=5, stride=3, normalize=normalize)
    T, Bn = 40, 6
    obs = torch.randn(T, Bn, 2) * torch.logspace(1, -1, T)[:, None, None]  # energies spanning decades
    act = torch.randint(0, 11, (T, Bn))
    batched = pol(pol.features_sequence(obs, act))
    st = pol.stepper(Bn)
    st.reset()
    with torch.no_grad():
        for t in range(T):
            step = st.logits(obs[t].clone()).clone()
            torch.testing.assert_close(step, batched[t].detach(), rtol=1e-5, atol=1e-6)
            st.push(act[t])
    # the window really is memory: changing an observation k*stride-1 steps back changes the logits,
    # one further back does not
    obs2 = obs.clone()
    obs2[T - 1 - 12] += 1.0
    out2 = pol(pol.features_sequence(obs2, act))
    assert not torch.allclose(out2[T - 1], batched[T - 1])
    obs3 = obs.clone()
    obs3[T - 1 - 13] += 1.0
    torch.testing.assert_close(pol(pol.features_sequence(obs3, act))[T - 1], batched[T - 1])
    # and a reset forgets the episode
    st.reset()
    with torch.no_grad():
        torch.testing.assert_close(st.logits(obs[0].clone()), batched[0].detach(), rtol=1e-5, atol=1e-6)


def test_window_normalisation_is_scale_free():
    torch.manual_seed(2)
    pol = HistoryPolicy(2, (16,), 5, history=4, stride=2, normalize="window")
    obs, act = torch.randn(10, 3, 2), torch.randint(0, 5, (10, 3))
    f1 = pol.features_sequence(obs, act)[pol.span :]  # full windows (no zero padding)
    f2 = pol.features_sequence(obs * 1e-3, act)[pol.span :]
    torch.testing.assert_close(f1[..., :-1], f2[..., :-1], rtol=1e-5, atol=1e-6)  # shape and actions
    torch.testing.assert_close(
        f1[..., -1] - f2[..., -1], torch.full(f1.shape[:2], math.log(1e3)), rtol=1e-5, atol=1e-5
    )  # ln r moves


def test_policy_kinds_from_the_config_and_their_errors():
    cfg = config_from_dict({"policy": {"kind": "history", "history": 8, "stride": 2}})
    pol = make_policy(cfg, 2)
    assert isinstance(pol, HistoryPolicy) and pol.feature_dim == 8 * 3 + 1 and pol.span == 15
    assert isinstance(make_policy(default_config(), 2), Policy)
    for bad, msg in [
        ({"policy": {"kind": "gru"}}, "policy.kind"),
        ({"policy": {"history": 0}}, "policy.history"),
        ({"train": {"algorithm": "sac"}}, "train.algorithm"),
        ({"train": {"gamma": 1.5}}, "train.gamma"),
        ({"ppo": {"clip": 0}}, "ppo.clip"),
        ({"ppo": {"sample_fraction": 2.0}}, "ppo.sample_fraction"),
        ({"eval": {"workers": 0}}, r"eval.workers = 0: must be >= 1"),
        ({"eval": {"workers": 10**4}}, r"eval.workers = 10000: must be in \[1, "),
        ({"eval": {"readout": "sample"}}, "eval.readout = 'sample': must be 'argmax', 'mean' or 'dither'"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            config_from_dict(bad)


def test_gaussian_head_against_hand_computed_logits_and_its_greedy_action():
    torch.manual_seed(3)
    pol = Policy(2, (8,), 11, head="gaussian")
    head = pol.net[-1]
    with torch.no_grad():
        head.log_sigma.fill_(math.log(1.5))
        x = torch.randn(5, 2)
        u = pol.net[:-1](x)  # the dense layers' one output
        mu = 5.0 * (1.0 + u[:, 0])
        want = -((torch.arange(11.0)[None, :] - mu[:, None]) ** 2) / (2 * 1.5**2)
        torch.testing.assert_close(pol(x), want)
        # unimodal: the greedy (argmax) action is the level nearest mu, clipped to the range
        torch.testing.assert_close(pol(x).argmax(-1), mu.round().clamp(0, 10).long())
        # far inside the range the mean action is mu (to 0.01 level: the levels are discrete and the
        # tails cut at 0 and 10)
        inside = pol.net[-1](torch.tensor([[0.1]]))
        p = torch.softmax(inside, -1)
        assert abs(float(p @ torch.arange(11.0)) - 5.5) < 0.01
        # sigma is bounded: no infinite logits however far training pushes it
        head.log_sigma.fill_(-50.0)
        assert torch.isfinite(pol(x)).all()
    # the dense fast path used in rollouts gives the same logits as the module
    from optocool.policy import DenseForward

    with torch.no_grad():
        head.log_sigma.fill_(0.3)
        torch.testing.assert_close(DenseForward(pol.net, 5, torch.device("cpu"))(x.clone()), pol(x))
    with pytest.raises(ConfigError, match="policy.head"):
        config_from_dict({"policy": {"head": "beta"}})


# ------------------------------------------------------------------ training through the FMU
def ppo_cfg(anchor: float = 0.0, **train_kw):
    cfg = config_from_dict(
        {
            "policy": {"kind": "history", "history": 4, "stride": 2, "hidden": [32, 32]},
            "train": {"algorithm": "ppo", "reward": "log_energy", "gamma": 0.99, "lr": 1e-3, "batch": B},
            "ppo": {"minibatch": 256, "sample_fraction": 0.5, "update_epochs": 2, "critic_hidden": [32]},
        }
    )
    return replace(cfg, train=replace(cfg.train, **train_kw), ppo=replace(cfg.ppo, anchor=anchor, anchor_decay=0.7))


@pytest.fixture(scope="module")
def fmu16(build_fmu):
    return build_fmu("four_mode_linear", B)


@pytest.mark.parametrize("lr_final_factor, anchor", [(1.0, 0.0), (0.25, 0.0), (1.0, 1.0)])
def test_ppo_resume_after_a_kill_is_bit_identical(fmu16, tmp_path, monkeypatch, lr_final_factor, anchor):
    """Also with the anchor (ppo.anchor > 0), whose weights and update count are checkpoint state."""
    kw = dict(steps=60, epochs=4, checkpoint_every=2, seed=5, lr_final_factor=lr_final_factor, anchor=anchor)
    straight = train(ppo_cfg(**kw), tmp_path / "straight", progress=False, fmu_path=fmu16)
    real, calls = ppo_mod.gae, {"n": 0}

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(ppo_mod, "gae", dying)
    with pytest.raises(KeyboardInterrupt):
        train(ppo_cfg(**kw), tmp_path / "killed", progress=False, fmu_path=fmu16)
    monkeypatch.setattr(ppo_mod, "gae", real)
    resumed = train(ppo_cfg(**kw), tmp_path / "killed", resume=True, progress=False, fmu_path=fmu16)
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "killed" / "checkpoint.pt", weights_only=True)
    for part in ("policy", "critic") + (("anchor",) if anchor else ()):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part])
    assert a.get("anchor_updates") == b.get("anchor_updates") == (4 if anchor else None)
    assert [h["mean_return"] for h in straight["history"]] == [h["mean_return"] for h in resumed["history"]]
    assert set(a) >= {"format", "config", "epoch", "policy", "critic", "optimizer", "rng", "history"}
    # the schedule: the last epoch's Adam step used lr_final_factor x train.lr (constant for 1)
    lr = ppo_cfg(**kw).train.lr
    assert [g["lr"] for g in a["optimizer"]["param_groups"]] == [pytest.approx(lr * lr_final_factor, rel=1e-12)]


def test_learning_rate_schedule_is_linear_from_lr_to_its_final_factor():
    from optocool.training.engine import learning_rate

    tc = replace(default_config("four_mode_linear").train, lr=1e-3, epochs=5, lr_final_factor=0.2)
    assert [learning_rate(tc, e) for e in range(1, 6)] == pytest.approx([1e-3, 8e-4, 6e-4, 4e-4, 2e-4], rel=1e-12)
    one = replace(tc, epochs=1)
    assert learning_rate(one, 1) == 1e-3
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ConfigError, match=r"lr_final_factor = .*: must be a finite number"):
            config_from_dict({"plant": {"preset": "four_mode_linear"}, "train": {"lr_final_factor": bad}})


@pytest.mark.parametrize(
    "kind,head", [("mlp", "softmax"), ("history", "softmax"), ("history", "gaussian"), ("mlp", "gaussian")]
)
def test_checkpoints_of_every_policy_kind_load_weights_only_and_evaluate(fmu16, tmp_path, kind, head):
    cfg = ppo_cfg(steps=20, epochs=1)
    cfg = replace(cfg, policy=replace(cfg.policy, kind=kind, head=head))
    train(cfg, tmp_path / kind, progress=False, fmu_path=fmu16)
    torch.load(tmp_path / kind / "checkpoint.pt", weights_only=True)  # no pickle needed
    cfg2, pol, _ = load_policy(tmp_path / kind)
    assert pol.kind == kind and cfg2.policy.kind == kind and cfg2.policy.head == head
    if head == "gaussian":  # the trained log sigma came back from the checkpoint
        ck = torch.load(tmp_path / kind / "checkpoint.pt", weights_only=True)
        (name,) = [k for k in ck["policy"] if k.endswith("log_sigma")]
        assert torch.equal(pol.state_dict()[name], ck["policy"][name])
    # the greedy controller carries the memory through an evaluation rollout: same actions as the
    # batched recomputation of the recorded observations
    res = rollout(
        cfg2,
        PolicyController(pol),
        trajectories=B,
        steps=30,
        batch=B,
        seed=1,
        fmu_path=fmu16,
        progress=False,
        examples=B,
    )
    from optocool.env import CoolingEnv

    with CoolingEnv(cfg2, B, fmu_path=fmu16) as env:  # replay the recorded actions, record obs
        env.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(1).spawn(1)[0]))
        obs, _ = env.reset()
        O = []
        for k in range(30):
            O.append(obs)
            obs, _ = env.step(res.example_actions[k].astype(int))
    O_t = torch.from_numpy(np.stack(O))
    A_t = torch.from_numpy(res.example_actions.astype(np.int64))
    with torch.no_grad():
        greedy = pol(pol.features_sequence(O_t, A_t)).argmax(-1)
    assert torch.equal(greedy, A_t)


def test_short_ppo_training_cools_by_a_margin_of_its_standard_error(fmu16, tmp_path):
    # 12 PPO epochs of 16 trajectories x 300 steps with the log-energy reward: the mean log
    # cooling factor ln(E_0/E_T) of the trajectories rises from ~0 (random policy) by > 5 SE
    cfg = ppo_cfg(steps=300, epochs=12, seed=0)
    h = train(cfg, tmp_path / "run", progress=False, fmu_path=fmu16)["history"]
    R = np.array([x["mean_return"] for x in h])
    S = np.array([x["std_return"] for x in h])
    k = 3
    rise = R[-k:].mean() - R[:k].mean()
    se = np.sqrt((S[:k] ** 2).sum() / B + (S[-k:] ** 2).sum() / B) / k
    assert rise > 5 * se, f"log cooling factor rose by {rise:.3g}, standard error {se:.3g}"


def test_greedy_validation_keeps_the_best_policy_and_evaluate_uses_it(fmu16, tmp_path):
    cfg = ppo_cfg(steps=40, epochs=4, seed=2)
    cfg = replace(cfg, train=replace(cfg.train, validate_every=1))
    out = train(cfg, tmp_path / "run", progress=False, fmu_path=fmu16)
    scores = [h["validation_energy"] for h in out["history"]]
    assert len(scores) == 4 and all(np.isfinite(scores))
    k = int(np.argmin(scores))
    ses = [h["validation_se"] for h in out["history"]]
    assert out["best"] == {"epoch": k + 1, "energy": scores[k], "se": ses[k]}
    assert all(0 < se < s for se, s in zip(ses, scores))
    for j in range(1, 4):  # the paired difference to the best so far, on the same trajectories
        assert out["history"][j]["validation_vs_best"] == pytest.approx(scores[j] - min(scores[:j]), rel=1e-9)
        assert out["history"][j]["validation_vs_best_se"] > 0
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert best["epoch"] == k + 1
    _, pol, ck = load_policy(tmp_path / "run")  # the run folder's policy is the validated one
    assert ck["epoch"] == k + 1
    assert all(torch.equal(pol.state_dict()[n], best["policy"][n]) for n in best["policy"])
    # validation does not touch the training: the same weights as a run without it
    plain = train(ppo_cfg(steps=40, epochs=4, seed=2), tmp_path / "plain", progress=False, fmu_path=fmu16)
    a = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["policy"]
    b = torch.load(tmp_path / "plain" / "checkpoint.pt", weights_only=True)["policy"]
    assert all(torch.equal(a[n], b[n]) for n in a)
    assert [h["mean_return"] for h in plain["history"]] == [h["mean_return"] for h in out["history"]]


def test_displaced_training_starts_sit_at_a_held_kick_equilibrium(fmu16):
    from optocool_plant.core import stationary_energy, thermal_state

    from optocool.env import CoolingEnv, equilibrium_state

    cfg = ppo_cfg()
    # the equilibrium of a held drive is a fixed point of the FMU's own step (no noise: nbar = 0
    # and gamma small, so one step with zero noise input must not move it)
    q_eq, p_eq = equilibrium_state(cfg.plant, 10.0)
    np.testing.assert_allclose(q_eq, -np.array(cfg.plant.g) * 10.0 / np.array(cfg.plant.omega), rtol=1e-9)
    with CoolingEnv(cfg, B, fmu_path=fmu16) as env:
        env.plant.reset(np.tile(q_eq, (B, 1)), np.tile(p_eq, (B, 1)))
        env.plant.step(np.full(B, 10.0), np.zeros((B, 4, 2)), with_energy=True)
        q1, p1 = env.state()
        np.testing.assert_allclose(q1, np.tile(q_eq, (B, 1)), atol=1e-12)
        np.testing.assert_allclose(p1, np.tile(p_eq, (B, 1)), atol=1e-12)
        # rows >= k are the plain thermal draw; rows < k are displaced thermal states
        env.seed(4)
        rng = np.random.Generator(np.random.PCG64(4))
        normals = rng.standard_normal((B, 4, 2))
        q, p = env.displaced_states(5)
        qt, pt = thermal_state(normals, stationary_energy(cfg.plant))
        np.testing.assert_array_equal(q[5:], qt[5:])
        np.testing.assert_array_equal(p[5:], pt[5:])
        levels = rng.integers(1, 11, size=5)
        f = np.sqrt(10.0 ** rng.uniform(-3.0, 0.0, size=(5, 1)))
        for i in range(5):  # thermal fluctuation of 1e-3..1 times the energy around the equilibrium
            qe, pe = equilibrium_state(cfg.plant, cfg.drive_levels()[levels[i]])
            np.testing.assert_allclose(q[i], f[i] * qt[i] + qe, rtol=1e-12)
            np.testing.assert_allclose(p[i], f[i] * pt[i] + pe, rtol=1e-12, atol=1e-12)
            assert np.all(qe < 0) and 1e-3 <= f[i, 0] ** 2 <= 1


def test_policy_readouts_against_hand_computed_values():
    from optocool.policy import readout_actions

    # pi = (0.45, 0, ..., 0, 0.55) over 11 levels: argmax holds the top kick, the mean readout is the
    # level nearest 0.55 * 10 = 5.5 -> 6 (round half to even gives 6), sampling draws both ends
    p = torch.zeros(1, 11)
    p[0, 0], p[0, 10] = 0.45, 0.55
    logits = torch.log(p.clamp_min(1e-30))
    assert readout_actions(logits, "argmax").item() == 10
    assert readout_actions(logits, "mean").item() == 6
    q = torch.softmax(torch.tensor([[0.0, 1.0, 0.5]]), -1)
    assert readout_actions(torch.log(q), "mean").item() == round(float(q[0, 1] + 2 * q[0, 2]))
    g = torch.Generator().manual_seed(0)
    draws = readout_actions(logits.expand(4000, 11), "sample", generator=g)
    assert set(draws.unique().tolist()) == {0, 10}
    share = float((draws == 10).float().mean())
    assert abs(share - 0.55) < 5 * math.sqrt(0.55 * 0.45 / 4000)
    with pytest.raises(ValueError, match="readout"):
        readout_actions(logits, "median")


def test_dither_readout_follows_the_mean_action_with_a_bounded_residual():
    from optocool.policy import Readout, mean_action

    torch.manual_seed(4)
    A, T = 11, 1000
    logits = torch.randn(3, A) * 2.0
    logits[0] = torch.full((A,), -30.0)
    logits[0, 0], logits[0, 1] = 0.0, math.log(0.35 / 0.65)  # pi = 0.65 a=0, 0.35 a=1: mean 0.35
    m = mean_action(logits)
    assert abs(float(m[0]) - 0.35) < 1e-6
    read = Readout("dither")
    read.reset(3)
    acts = torch.stack([read(logits) for _ in range(T)])  # (T, 3)
    # error diffusion: the running sum of the actions stays within 1/2 of the running sum of m
    run = acts.double().cumsum(0) - torch.arange(1, T + 1, dtype=torch.float64)[:, None] * m.double()
    assert float(run.abs().max()) <= 0.5 + 1e-3
    # hand-computed start for m = 0.35: u = 0.35, 0.70, 0.05, 0.40, 0.75, 0.10 (no ties)
    assert acts[:6, 0].tolist() == [0, 1, 0, 0, 1, 0]
    assert set(acts[:, 0].tolist()) == {0, 1} and int(acts[:, 0].sum()) == 350
    read.reset(3)  # an episode start forgets the residual
    torch.testing.assert_close(read(logits), torch.stack([acts[0]])[0])
    with pytest.raises(ValueError, match="Readout"):
        from optocool.policy import readout_actions

        readout_actions(logits, "dither")


def test_cooled_training_starts_draw_from_the_documented_distribution(fmu16):
    # rows k..k+c-1 of displaced_states(k, c) are thermal states with every mode's energy scaled by
    # one f = 10^U(L, 0) per row (L = COOLED_LOG10_MIN): given f, q_j and p_j are Gaussian with
    # variance f (nbar_j + 1/2). Moments of x = q_j / sqrt(nbar_j + 1/2): E[x^2] = E[f],
    # E[x^4] = 3 E[f^2], E[x] = 0, with E[f^m] = (1 - 10^(m L)) / (m |L| ln 10); the ratio of two
    # modes' energies in a row does not depend on f. Each moment within 4 standard errors.
    from optocool_plant.core import stationary_energy

    from optocool.env import COOLED_LOG10_MIN, CoolingEnv

    cfg = ppo_cfg()
    L = COOLED_LOG10_MIN
    Ef = [(1 - 10.0 ** (m * L)) / (m * -L * np.log(10)) for m in (1, 2)]
    ebar = stationary_energy(cfg.plant)  # (N,) nbar_j + 1/2
    k, c = 3, 10
    with CoolingEnv(cfg, B, fmu_path=fmu16, seed=7) as env:
        draws = [env.displaced_states(k, c) for _ in range(600)]
        env.seed(7)
        d0 = env.displaced_states(k)  # the displaced rows come first: the same as without cooled rows
    q0, p0 = draws[0]
    np.testing.assert_array_equal(q0[:k], d0[0][:k])
    np.testing.assert_array_equal(p0[:k], d0[1][:k])
    x = np.concatenate([np.concatenate([q[k : k + c], p[k : k + c]]) for q, p in draws]) / np.sqrt(ebar)
    thermal = np.concatenate([np.concatenate([q[k + c :], p[k + c :]]) for q, p in draws]) / np.sqrt(ebar)

    def within(sample, expect, what):
        se = sample.std(ddof=1) / np.sqrt(sample.size)
        assert abs(sample.mean() - expect) < 4 * se, f"{what}: {sample.mean():.4g} vs {expect:.4g} (SE {se:.2g})"

    within(x.ravel(), 0.0, "E[x]")
    within((x**2).ravel(), Ef[0], "E[x^2]")
    within((x**4).ravel(), 3 * Ef[1], "E[x^4]")
    within((thermal**2).ravel(), 1.0, "thermal rows E[x^2]")
    # one factor per row: log energies of the rows are spread over |L| decades (variance L^2/12 of
    # log10 f plus the chi-square's), far more than a thermal row's
    e = np.array([0.5 * (q[k : k + c] ** 2 + p[k : k + c] ** 2).sum(1) for q, p in draws]).ravel()
    et = np.array([0.5 * (q[k + c :] ** 2 + p[k + c :] ** 2).sum(1) for q, p in draws]).ravel()
    assert np.var(np.log10(e)) - np.var(np.log10(et)) > 0.8 * L**2 / 12
    with pytest.raises(ValueError, match="at most the batch"):
        CoolingEnv.displaced_states(env, B, 1)


# ------------------------------------------------------------------ the anchor to the warm start
def _toy_buffers(T=40, Bt=8, D=2, N=4, seed=0):
    """A synthetic rollout (random observations, actions, energies and states) for PPO.update."""
    from optocool.training.engine import RolloutBuffers

    rng = np.random.default_rng(seed)
    buf = RolloutBuffers.allocate(T, Bt, D, N, True)
    buf.obs[...] = rng.standard_normal(buf.obs.shape)
    buf.act[...] = rng.integers(0, 11, buf.act.shape)
    buf.E[...] = rng.exponential(10.0, buf.E.shape) + 0.1
    buf.state[...] = rng.standard_normal(buf.state.shape)
    return buf


def _toy_ppo(anchor=0.0, decay=1.0, lr=3e-3):
    cfg = config_from_dict(
        {
            "policy": {"hidden": [16]},
            "train": {"algorithm": "ppo", "lr": lr},
            "ppo": {"minibatch": 64, "sample_fraction": 1.0, "update_epochs": 2, "critic_hidden": [8]},
        }
    )
    cfg = replace(cfg, ppo=replace(cfg.ppo, anchor=anchor, anchor_decay=decay))
    torch.manual_seed(0)
    policy = make_policy(cfg, cfg.obs_dim)
    return ppo_mod.PPO(cfg, policy, torch.device("cpu")), policy


def _kl_to(policy, anchor, obs):
    with torch.no_grad():
        return float(ppo_mod.anchor_kl(policy(obs), torch.log_softmax(anchor(obs), dim=-1)))


def test_anchor_weight_zero_computes_nothing_and_changes_nothing():
    """ppo.anchor = 0: no anchor is frozen or checkpointed, and the update does not depend on the
    (unused) decay: the same weights bit for bit."""
    buf = _toy_buffers()
    out = []
    for decay in (1.0, 0.5):
        algo, policy = _toy_ppo(0.0, decay)
        stats = algo.update(buf, torch.Generator().manual_seed(1))
        assert algo.anchor is None and "anchor_kl" not in stats
        assert set(algo.state_dict()) == {"optimizer", "critic"}
        out.append([p.detach().clone() for p in policy.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*out))


def test_anchor_kl_against_hand_computed_value_and_its_schedule():
    logp0 = torch.log(torch.tensor([[0.5, 0.5], [0.9, 0.1]]))
    logits = torch.log(torch.tensor([[0.25, 0.75], [0.5, 0.5]]))
    kl = lambda p, q: sum(a * math.log(a / b) for a, b in zip(p, q))  # noqa: E731
    want = (kl([0.5, 0.5], [0.25, 0.75]) + kl([0.9, 0.1], [0.5, 0.5])) / 2
    assert float(ppo_mod.anchor_kl(logits, logp0)) == pytest.approx(want, rel=1e-6)
    algo, _ = _toy_ppo(2.0, 0.5)
    buf = _toy_buffers()
    ws = [algo.update(buf, torch.Generator().manual_seed(k))["anchor_weight"] for k in range(3)]
    assert ws == [2.0, 1.0, 0.5]
    assert algo.state_dict()["anchor_updates"] == 3


def test_anchor_pulls_a_perturbed_policy_back_toward_its_warm_start():
    """The anchor is frozen at the first update (the warm start); the policy is then pushed away
    (its weights perturbed); further updates on the same rollout with the anchor bring its KL to
    the warm start down to a small fraction, without the anchor (weight 0, same start) they do not."""
    buf = _toy_buffers()
    obs = torch.from_numpy(buf.obs.reshape(-1, buf.obs.shape[-1]))
    kls = {}
    for w in (0.0, 5.0):
        algo, policy = _toy_ppo(anchor=5.0, decay=1.0)
        algo.update(buf, torch.Generator().manual_seed(0))  # freezes pi_0, one anchored update
        anchor = algo.anchor
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.5 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
        start = _kl_to(policy, anchor, obs)
        algo.cfg = replace(algo.cfg, ppo=replace(algo.cfg.ppo, anchor=w))
        algo.anchor = anchor if w else None
        for k in range(15):
            algo.update(buf, torch.Generator().manual_seed(10 + k))
        kls[w] = (start, _kl_to(policy, anchor, obs))
    (s0, e0), (s1, e1) = kls[0.0], kls[5.0]
    assert s0 == s1 and s0 > 0.1  # the same perturbed start, well away from the warm start
    assert e1 < 0.25 * s1, kls
    assert e0 > 0.6 * s0, kls


def test_validation_se_matches_the_spread_over_seeds(fmu16):
    """The validation estimator's SE (per-trajectory std / sqrt(B)) is its actual spread: over K
    validation seeds of one fixed controller, the variance of the K scores over the mean squared
    SE is chi^2_{K-1} / (K-1) distributed; it lies within that law's 0.1 % and 99.9 % quantiles."""
    from scipy.stats import chi2

    from optocool.controllers.baselines import ColdDamping
    from optocool.env import CoolingEnv
    from optocool.rollout import steady_energies

    cfg = ppo_cfg()
    K = 24
    with CoolingEnv(cfg, B, fmu_path=fmu16) as env:
        runs = [steady_energies(env, ColdDamping(cfg, 1.7), seed, 300) for seed in range(K)]
    scores = np.array([m for m, _ in runs])
    se2 = np.mean([per.var(ddof=1) / len(per) for _, per in runs])
    np.testing.assert_allclose(scores, [per.mean() for _, per in runs], rtol=1e-12)
    ratio = scores.var(ddof=1) / se2
    lo, hi = chi2.ppf([0.001, 0.999], K - 1) / (K - 1)
    assert lo < ratio < hi, (ratio, lo, hi)
