"""Gymnasium environments over the FMU (optocool.envs.gym_env): registration, API checks, the reward and
observation against closed forms, seeding, vector autoreset semantics, and a short PPO run that must
cool the modes by far more than its statistical noise."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from optocool_plant.params import PRESETS

from conftest import B_ENV, THERMAL4  # noqa: E402
from optocool.config import ConfigError
from optocool.envs import gym_env
from optocool.envs.gym_env import CoolingGymEnv, CoolingVectorEnv
from optocool.loading import config_from_dict

FOUR = "optocool/FourModeCooling-v0"
NE = 64  # evaluation trajectories of the PPO test


@pytest.fixture(scope="session")
def fmu_eval(build_fmu):
    return build_fmu("four_mode_linear", NE)


@pytest.fixture(scope="session")
def fmu_param1(build_fmu):
    return build_fmu("single_mode_parametric", 1)


@pytest.fixture
def closing():
    opened = []
    yield lambda e: opened.append(e) or e
    for e in opened:
        e.close()


def rollout(env, actions, seed):
    """Reset with ``seed``, apply ``actions``; returns obs (T+1, d), rewards (T,), E (T+1,)."""
    obs, info = env.reset(seed=seed)
    os_, rs, es = [obs], [], [info["energy_total"]]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        assert not term
        os_.append(obs), rs.append(r), es.append(info["energy_total"])
    return np.array(os_), np.array(rs), np.array(es)


# --------------------------------------------------------------------------- registration, API
def test_the_ids_register_on_import_of_optocool_envs_not_of_optocool(fmu_b1):
    """``import optocool`` loads no Gymnasium; ``import optocool.envs`` (or the id's module prefix
    ``optocool.envs:``) registers every id."""
    import json
    import subprocess
    import sys

    code = (
        "import json, sys, optocool\n"
        "light = 'gymnasium' not in sys.modules\n"
        "import gymnasium\n"
        "from gymnasium.envs.registration import registry\n"
        "before = sorted(i for i in registry if i.startswith('optocool/'))\n"
        "env = gymnasium.make('optocool.envs:optocool/FourModeCooling-v0', fmu_path=sys.argv[1])\n"
        "after = sorted(i for i in registry if i.startswith('optocool/'))\n"
        "print(json.dumps([light, before, after, env.spec.id]))\n"
        "env.close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(fmu_b1)], capture_output=True, text=True, check=True).stdout
    assert json.loads(out.splitlines()[-1]) == [True, [], sorted(gym_env.ENV_IDS), FOUR]


def test_registered_ids_make_and_make_vec(fmu_b1, fmu_b16, fmu_param1, closing):
    for env_id in gym_env.ENV_IDS:
        assert gymnasium.spec(env_id).max_episode_steps == 4000  # the paper's episode
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1))
    assert isinstance(env.unwrapped, CoolingGymEnv)
    assert env.action_space == gymnasium.spaces.Discrete(11)
    assert env.observation_space.shape == (2,) and env.observation_space.dtype == np.float32
    full = closing(gymnasium.make("optocool/FourModeCoolingFullState-v0", fmu_path=fmu_b1))
    assert full.observation_space.shape == (8,)
    par = closing(gymnasium.make("optocool/ParametricCooling-v0", fmu_path=fmu_param1))
    assert par.unwrapped.cfg.plant.coupling == "quadratic" and par.observation_space.shape == (2,)

    envs = closing(gymnasium.make_vec(FOUR, num_envs=B_ENV, fmu_path=fmu_b16, max_episode_steps=7))
    assert isinstance(envs, CoolingVectorEnv) and envs.num_envs == B_ENV
    assert envs.max_episode_steps == 7
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert envs.single_action_space == gymnasium.spaces.Discrete(11)
    assert envs.observation_space.shape == (B_ENV, 2)
    sync = closing(gymnasium.make_vec(FOUR, num_envs=2, vectorization_mode="sync", fmu_path=fmu_b1))
    obs, _ = sync.reset(seed=0)
    assert obs.shape == (2, 2)


def test_time_limit_truncates(fmu_b1, closing):
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1, max_episode_steps=5))
    env.reset(seed=0)
    flags = [env.step(0)[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]


@pytest.mark.parametrize("env_id", [FOUR, "optocool/FourModeCoolingFullState-v0", "optocool/ParametricCooling-v0"])
def test_check_env_passes(env_id, fmu_b1, fmu_param1, closing):
    fmu = fmu_param1 if "Parametric" in env_id else fmu_b1
    env = closing(gymnasium.make(env_id, fmu_path=fmu, max_episode_steps=50))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    # the only complaint allowed: the observation Box is unbounded (thermal motion is Gaussian)
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert other == []


def test_bad_inputs_have_clear_errors(fmu_b1, fmu_b16, closing):
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1))
    with pytest.raises(RuntimeError, match="before reset"):
        env.unwrapped.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action = 11: must be an integer in \[0, 10\]"):
        env.step(11)
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"q_start": 1})
    with pytest.raises(ValueError, match="q0, p0: must be arrays of 4 values"):
        env.reset(options={"q0": [1.0, 2.0]})
    with pytest.raises(ConfigError, match="observation = 'partial'"):
        gymnasium.make(FOUR, fmu_path=fmu_b1, observation="partial")
    with pytest.raises(ConfigError, match="action_scale"):
        gymnasium.make(FOUR, fmu_path=fmu_b1, action_scale=-1.0)
    with pytest.raises(ConfigError, match="reward = 'fast'"):
        gymnasium.make(FOUR, fmu_path=fmu_b1, reward="fast")
    envs = closing(CoolingVectorEnv(num_envs=B_ENV, fmu_path=fmu_b16))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=f"expected {B_ENV} integers"):
        envs.step(np.zeros(B_ENV - 1, int))
    with pytest.raises(ValueError, match="action = -1"):
        envs.step(np.full(B_ENV, -1))
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.zeros(B_ENV, bool)})
    with pytest.raises(ValueError, match="autoreset_mode = 'later'"):
        CoolingVectorEnv(num_envs=B_ENV, fmu_path=fmu_b16, autoreset_mode="later")


def test_fmu_built_on_first_use(monkeypatch, tmp_path, closing):
    """Without fmu_path the env builds cfg.fmu_path(B) itself, and replaces an unusable file."""
    from optocool_plant import build

    monkeypatch.setattr(build, "fmu_dir", lambda: tmp_path)
    path = tmp_path / "MembraneCavity_four_mode_linear_b1.fmu"
    env = closing(gymnasium.make(FOUR))
    assert path.is_file()
    env.reset(seed=0)
    path.write_bytes(b"not an FMU")
    env2 = closing(gymnasium.make(FOUR))
    assert env2.reset(seed=0)[0].shape == (2,) and path.stat().st_size > 10000


# ----------------------------------------------------------------- closed forms and seeding
@pytest.mark.parametrize("reward,scale", [("paper", 1.0), ("energy_drop", 1.0), ("paper", 1 / THERMAL4)])
def test_reward_is_the_papers(reward, scale, fmu_b1, closing):
    """R_t = c (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}) (or c (E_t - E_{t+dt})) from the FMU's energies."""
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1, reward=reward, reward_scale=scale))
    actions = np.random.default_rng(1).integers(0, 11, 300)
    _, r, E = rollout(env, actions, seed=4)
    drop = E[:-1] - E[1:]
    want = (E[0] - E[1:]) * (drop > 0) if reward == "paper" else drop
    np.testing.assert_allclose(r, scale * want, rtol=1e-12, atol=1e-12)
    assert (drop > 0).any() and (drop < 0).any()


def test_observation_and_energy_from_given_state(fmu_b1, closing):
    """reset(options={q0, p0}): obs = (sum q, sum w p)/sigma (collective) or (q, w p)/sigma (full),
    E_0 = sum (q^2 + p^2)/2, sigma = sqrt(sum_j (nbar_j + 1/2))."""
    q0, p0 = np.array([3.0, -1.0, 0.5, 2.0]), np.array([1.0, 4.0, -2.0, 0.25])
    w = np.array(PRESETS["four_mode_linear"].omega)
    sigma = np.sqrt(THERMAL4)
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1))
    obs, info = env.reset(seed=0, options={"q0": q0, "p0": p0})
    assert env.unwrapped.obs_scale == pytest.approx(sigma)
    np.testing.assert_allclose(obs, np.array([q0.sum(), w @ p0]) / sigma, rtol=1e-6)
    np.testing.assert_allclose(info["energies"], 0.5 * (q0**2 + p0**2), rtol=1e-12)
    assert info["E0"] == pytest.approx(0.5 * (q0 @ q0 + p0 @ p0), rel=1e-12)
    full = closing(gymnasium.make("optocool/FourModeCoolingFullState-v0", fmu_path=fmu_b1))
    obs, _ = full.reset(seed=0, options={"q0": q0, "p0": p0})
    np.testing.assert_allclose(obs, np.concatenate([q0, w * p0]) / sigma, rtol=1e-6)


def test_seed_reproduces_initial_state_and_noise(fmu_b1, closing):
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1))
    actions = np.random.default_rng(0).integers(0, 11, 200)
    a = rollout(env, actions, seed=11)
    b = rollout(env, actions, seed=11)
    c = rollout(env, actions, seed=12)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)  # bit for bit
    assert not np.allclose(a[0][0], c[0][0])  # another seed: another start
    # same start, other seed's noise: reset with a given state, the trajectories must part
    q0 = np.full(4, 5.0)
    env.reset(seed=1, options={"q0": q0})
    x1 = [env.step(0)[0] for _ in range(50)]
    env.reset(seed=2, options={"q0": q0})
    x2 = [env.step(0)[0] for _ in range(50)]
    assert np.abs(np.array(x1) - np.array(x2)).max() > 1e-3


def test_thermal_start_statistics(fmu_b16, closing):
    """Initial mode energies are exponential with mean nbar + 1/2 (checked within 4 standard errors)."""
    envs = closing(CoolingVectorEnv(num_envs=B_ENV, fmu_path=fmu_b16))
    e = np.concatenate([envs.reset(seed=s)[1]["energies"] for s in range(40)])  # (640, 4)
    mean, se = e.mean(axis=0), e.std(axis=0, ddof=1) / np.sqrt(len(e))
    ebar = np.array(PRESETS["four_mode_linear"].nbar) + 0.5
    assert np.all(np.abs(mean - ebar) < 4 * se), (mean, se)
    # exponential: std = mean; the sample std's relative standard error is sqrt((kurtosis - 1)/(4 n))
    # = sqrt(2/n) for the exponential (kurtosis 9): within 4 of those
    np.testing.assert_allclose(e.std(axis=0), ebar, rtol=4 * np.sqrt(2 / len(e)))


# -------------------------------------------------------------------------------- vector env
def test_vector_next_step_autoreset(fmu_b16, closing):
    T = 6
    envs = closing(CoolingVectorEnv(num_envs=B_ENV, fmu_path=fmu_b16, max_episode_steps=T, reward="energy_drop"))
    envs.reset(seed=3)
    rng = np.random.default_rng(0)
    for k in range(T):
        obs, r, term, trunc, info = envs.step(rng.integers(0, 11, B_ENV))
        assert not term.any() and trunc.all() == (k == T - 1) and not (trunc.any() and k < T - 1)
    final_obs, final_e = obs.copy(), info["energy_total"].copy()
    np.testing.assert_allclose(info["time"], T * 0.05)
    obs, r, term, trunc, info = envs.step(np.full(B_ENV, 10))  # the autoreset step
    assert (r == 0).all() and not trunc.any() and (info["time"] == 0).all()
    np.testing.assert_array_equal(info["E0"], info["energy_total"])  # fresh thermal starts
    assert not np.allclose(info["energy_total"], final_e) and not np.allclose(obs, final_obs)
    assert info["_energies"].all()
    obs, r, term, trunc, info = envs.step(np.zeros(B_ENV, int))  # stepping again
    assert (info["time"] == 0.05).all() and (r != 0).all()


def test_vector_same_step_and_disabled_autoreset(fmu_b16, closing):
    T = 4
    same = closing(CoolingVectorEnv(num_envs=B_ENV, fmu_path=fmu_b16, max_episode_steps=T, autoreset_mode="SameStep"))
    same.reset(seed=5)
    for _ in range(T):
        obs, r, term, trunc, info = same.step(np.zeros(B_ENV, int))
    assert trunc.all() and info["_final_obs"].all()
    assert (info["final_info"]["time"] == T * 0.05).all() and (info["time"] == 0).all()
    assert not np.allclose(np.stack(info["final_obs"]), obs)
    np.testing.assert_array_equal(info["E0"], info["energy_total"])

    off = closing(
        CoolingVectorEnv(num_envs=B_ENV, fmu_path=fmu_b16, max_episode_steps=T, autoreset_mode=AutoresetMode.DISABLED)
    )
    off.reset(seed=5)
    for _ in range(T):
        off.step(np.zeros(B_ENV, int))
    with pytest.raises(RuntimeError, match="reset_mask"):
        off.step(np.zeros(B_ENV, int))
    off.reset(options={"reset_mask": np.ones(B_ENV, bool)})
    off.step(np.zeros(B_ENV, int))


@pytest.mark.parametrize("cavity", [False, True])
def test_partial_reset_carries_the_other_trajectories(cavity, fmu_b16, closing):
    """reset_mask restarts only the masked rows; the others keep their exact state (cavity field
    included) and their episode clock."""
    cfg = config_from_dict({"plant": {"preset": "four_mode_linear", "cavity": cavity}})
    envs = closing(CoolingVectorEnv(num_envs=B_ENV, config=cfg, fmu_path=fmu_b16, autoreset_mode="Disabled"))
    envs.reset(seed=8)
    for _ in range(10):
        _, _, _, _, info = envs.step(np.full(B_ENV, 3))
    fmu = envs._ep.env.plant.fmu

    def alpha():
        return fmu.get_real(fmu.vrs("alpha"), np.zeros(B_ENV)).copy()

    mask = np.zeros(B_ENV, bool)
    mask[[1, 4]] = True
    before, alpha_before = info["energies"].copy(), alpha()
    assert (alpha_before != 0).all() == cavity
    obs, info = envs.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(info["energies"][~mask], before[~mask])
    np.testing.assert_array_equal(alpha()[~mask], alpha_before[~mask])
    assert (alpha()[mask] == 0).all()  # restarted: empty cavity
    assert not np.allclose(info["energies"][mask], before[mask])
    np.testing.assert_allclose(info["time"], np.where(mask, 0.0, 0.5))
    np.testing.assert_array_equal(info["E0"][mask], info["energy_total"][mask])


# ------------------------------------------------------------------------------------- learning
def test_ppo_learns_to_cool(fmu_b1, fmu_eval, closing):
    """Stable-Baselines3 PPO, 8192 steps on the FMU-backed env, must cool far beyond the noise.

    Settings, chosen for a fast and robust test (the paper's own setting is 4000-step episodes
    trained by REINFORCE for 400 x 80 episodes):
    * episodes of 500 steps (25 / omega_1, ~4 periods of the slowest mode) instead of 4000;
    * kick scale s = 2 (drive up to 20): s = 1 cools less per step, s = 5 kicks so hard that the
      mean one-sided force displaces the modes and a sign-of-Qdot controller no longer cools;
    * reward 'energy_drop' scaled by 1/402 (rewards of order one). The paper's reward
      (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}) turns negative once E > E_0, so an initially random,
      heating policy is pushed to *avoid* energy-lowering steps: PPO with it got worse
      (measured: 1140 vs 480 quanta no-feedback at 16k steps); it suits REINFORCE from thermal starts.
    Evaluation: the greedy policy and the no-feedback plant (a = 0) on the same 64 thermal starts
    and the same noise (common random numbers, one batched FMU); the mean-episode-energy drop must
    exceed 5 standard errors of the paired differences, and the no-feedback mean must agree with the
    stationary value sum_j (nbar_j + 1/2) = 402 quanta within 4 standard errors.
    """
    import torch
    from stable_baselines3 import PPO

    T, scale, kw = 500, 2.0, dict(action_scale=2.0, reward="energy_drop", reward_scale=1 / THERMAL4)
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1, max_episode_steps=T, **kw))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: threads only contend on shared cores
    try:
        model = PPO(
            "MlpPolicy",
            env,
            seed=0,
            n_steps=512,
            batch_size=64,
            learning_rate=1e-3,
            gamma=0.98,
            device="cpu",
            verbose=0,
        )
        model.learn(8192)
    finally:
        torch.set_num_threads(threads)

    envs = closing(CoolingVectorEnv(num_envs=NE, fmu_path=fmu_eval, max_episode_steps=T, **kw))
    assert envs.cfg.action.scale == scale

    def mean_episode_energy(policy):
        obs, info = envs.reset(seed=2024)
        e = []
        for _ in range(T):
            obs, _, _, trunc, info = envs.step(policy(obs))
            e.append(info["energy_total"])
        assert trunc.all()
        return np.mean(e, axis=0)  # (NE,)

    e_off = mean_episode_energy(lambda o: np.zeros(NE, dtype=np.int64))
    e_ppo = mean_episode_energy(lambda o: model.predict(o, deterministic=True)[0].astype(np.int64))
    d = e_off - e_ppo
    se = d.std(ddof=1) / np.sqrt(NE)
    print(f"no feedback {e_off.mean():.1f}, PPO {e_ppo.mean():.1f}, drop {d.mean():.1f} +- {se:.1f} quanta")
    assert d.mean() > 5 * se, (e_off.mean(), e_ppo.mean(), d.mean(), se)
    assert d.mean() > 0.2 * e_off.mean()  # and a sizeable cooling: > 20 %
    se_off = e_off.std(ddof=1) / np.sqrt(NE)
    assert abs(e_off.mean() - THERMAL4) < 4 * se_off, (e_off.mean(), se_off)
