"""Rendering (Gymnasium conventions), the SB3 VecEnv adapter over one batched FMU
(optocool.envs.sb3), the FMU's Real-valued noise seed, and the fmugym recipe."""

from __future__ import annotations

import json
import math
import os
import subprocess
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from optocool_plant.params import PRESETS
from optocool_plant.slave import noise_generator

from optocool.envs.gym_env import CoolingGymEnv, CoolingVectorEnv, FrameRenderer
from optocool.fmi import FMUError, FMUInstance
from optocool.returns import step_rewards

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize  # noqa: E402

from conftest import B_ENV, THERMAL4  # noqa: E402
from optocool.envs.sb3 import CoolingSB3VecEnv, make_vec_env  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FOUR = "optocool/FourModeCooling-v0"


@pytest.fixture
def one_thread():
    """Tiny networks: torch's intra-op threads only contend on shared cores (10x slower under load)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def closing():
    opened = []
    yield lambda e: opened.append(e) or e
    for e in opened:
        e.close()


def dot_centre(frame: np.ndarray, renderer: FrameRenderer, j: int) -> tuple[float, float]:
    """Centre (x, y) of the red current-state disk in mode j's panel."""
    P = renderer.panel
    y0, x0 = (j // renderer.cols) * P, (j % renderer.cols) * P
    tile = frame[y0 : y0 + P, x0 : x0 + P].astype(int)
    ys, xs = np.nonzero((tile[..., 0] == 200) & (tile[..., 1] == 40) & (tile[..., 2] == 40))
    assert ys.size, f"no current-state disk in panel {j}"
    return xs.mean(), ys.mean()


# ------------------------------------------------------------------------------------ rendering
def test_check_env_with_render_modes(fmu_b1, closing):
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1, max_episode_steps=50, render_mode="rgb_array"))
    assert env.metadata["render_modes"] == ["rgb_array"] and env.metadata["render_fps"] > 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # render check included (and per render mode)
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert other == []


def test_frame_shows_the_state_and_costs_nothing_when_off(fmu_b1, closing):
    env = closing(gymnasium.make(FOUR, fmu_path=fmu_b1, render_mode="rgb_array"))
    off = closing(gymnasium.make(FOUR, fmu_path=fmu_b1))
    off.reset(seed=4)
    assert off.unwrapped._ep.frames is None and off.render() is None  # nothing recorded when off
    env.reset(seed=4)
    for k in range(30):
        env.step(k % 11)
    frame = env.render()
    r = env.unwrapped._ep.frames
    assert frame.dtype == np.uint8 and frame.shape == (r.height, r.width, 3)
    q, p = env.unwrapped._ep.env.state()
    rms = np.sqrt(np.array(PRESETS["four_mode_linear"].nbar) + 0.5)
    half = r.panel / 2 - 2
    for j in range(4):  # the disk sits at (q_j, p_j) / rms scaled to +-3 rms (clipped at the edge)
        x, y = dot_centre(frame, r, j)
        xq = np.clip(round(r.panel / 2 + q[0, j] / rms[j] / 3 * half), 2, r.panel - 3)
        yp = r.panel - 1 - np.clip(round(r.panel / 2 + p[0, j] / rms[j] / 3 * half), 2, r.panel - 3)
        assert (x, y) == (xq, yp)
    # the action bar: last action 29 % 11 = 7 of 10 -> 70 % of the bar height
    x_a = r._bar_x(r.n_modes + 1) + r.bar_w // 2
    h = int(np.sum(np.all(frame[:, x_a] == (230, 140, 20), axis=1)))
    assert h == round(0.7 * (r.height - 4))


def test_vector_frames_one_per_trajectory(fmu_b1, fmu_b16, closing):
    envs = closing(CoolingVectorEnv(B_ENV, fmu_path=fmu_b16, max_episode_steps=5, render_mode="rgb_array"))
    envs.reset(seed=1)
    envs.step(np.arange(B_ENV) % 11)
    frames = envs.render()
    r = envs._ep.frames
    assert len(frames) == B_ENV and not np.array_equal(frames[0], frames[1])
    q, p = envs._ep.env.state()
    for i in (0, B_ENV - 1):  # frame i shows trajectory i (mode 1's disk)
        x, _ = dot_centre(frames[i], r, 0)
        assert x == np.clip(round(r.panel / 2 + q[i, 0] / math.sqrt(100.5) / 3 * (r.panel / 2 - 2)), 2, r.panel - 3)
    with pytest.raises(ValueError, match="render_mode = 'human': must be None or 'rgb_array'"):
        CoolingGymEnv(fmu_path=fmu_b1, render_mode="human")


def test_record_video(fmu_b1, tmp_path):
    pytest.importorskip("moviepy")
    T = 20
    env = gymnasium.wrappers.RecordVideo(
        gymnasium.make(FOUR, fmu_path=fmu_b1, max_episode_steps=T, render_mode="rgb_array"), str(tmp_path / "videos")
    )
    env.reset(seed=0)
    for _ in range(T):
        env.step(0)
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


# ------------------------------------------------------------------------------- SB3 defaults
def test_sb3_make_vec_env_with_its_defaults(fmu_b1):
    """The issue's failing call: SB3's own make_vec_env asks every env for rgb_array frames."""
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    venv = sb3_make_vec_env(FOUR, n_envs=2, seed=0, env_kwargs=dict(fmu_path=fmu_b1))
    try:
        assert isinstance(venv, DummyVecEnv) and venv.render_mode == "rgb_array"
        obs = venv.reset()
        assert obs.shape == (2, 2)
        venv.step(np.array([0, 10]))
        img = venv.render()
        r = venv.envs[0].unwrapped._ep.frames
        assert img.dtype == np.uint8 and img.shape == (2 * r.height, r.width, 3)  # SB3 tiles 2 frames
    finally:
        venv.close()


def test_render_mode_in_env_kwargs_as_sb3_users_give_it(fmu_b16):
    """issue 22.9: SB3's usual env_kwargs=dict(render_mode="rgb_array") raised make_vec's TypeError."""
    venv = make_vec_env(FOUR, n_envs=B_ENV, seed=0, env_kwargs=dict(fmu_path=fmu_b16, render_mode="rgb_array"))
    try:
        assert venv.render_mode == "rgb_array" and len(venv.get_images()) == B_ENV
    finally:
        venv.close()
    with pytest.raises(
        ValueError, match="render_mode = 'rgb_array' and env_kwargs\\['render_mode'\\] = 'human': give it once"
    ):
        make_vec_env(
            FOUR, n_envs=B_ENV, render_mode="rgb_array", env_kwargs=dict(fmu_path=fmu_b16, render_mode="human")
        )


# ----------------------------------------------------------------------------- the VecEnv adapter
def test_vec_video_recorder_on_the_adapter(fmu_b16, tmp_path):
    """SB3's VecVideoRecorder: get_images() gives one frame per trajectory, SB3 tiles them."""
    pytest.importorskip("moviepy")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    venv = make_vec_env(FOUR, n_envs=B_ENV, seed=0, render_mode="rgb_array", env_kwargs=dict(fmu_path=fmu_b16))
    frames = venv.get_images()
    r = venv.unwrapped.venv._ep.frames
    assert len(frames) == B_ENV and frames[0].shape == (r.height, r.width, 3)
    rec = VecVideoRecorder(venv, str(tmp_path / "v"), record_video_trigger=lambda k: k == 0, video_length=10)
    try:
        rec.reset()
        for _ in range(12):
            rec.step(np.zeros(B_ENV, dtype=np.int64))
        big = rec.render()
        assert big.shape == (4 * r.height, 4 * r.width, 3)  # 16 frames tiled 4 x 4
    finally:
        rec.close()
    assert len(list((tmp_path / "v").glob("*.mp4"))) == 1


def test_adapter_follows_sb3_vecenv_conventions(fmu_b16):
    T = 5
    venv = make_vec_env(
        FOUR, n_envs=B_ENV, seed=3, monitor=False, env_kwargs=dict(fmu_path=fmu_b16, max_episode_steps=T)
    )
    try:
        assert isinstance(venv, CoolingSB3VecEnv) and venv.num_envs == B_ENV
        assert venv.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        assert venv.action_space == gymnasium.spaces.Discrete(11)
        obs = venv.reset()
        assert obs.shape == (B_ENV, 2) and obs.dtype == np.float32
        rng = np.random.default_rng(0)
        for k in range(2 * T + 1):
            obs, rew, dones, infos = venv.step(rng.integers(0, 11, B_ENV))
            assert obs.shape == (B_ENV, 2) and rew.shape == (B_ENV,) and rew.dtype == np.float32
            assert dones.dtype == np.bool_ and isinstance(infos, list) and len(infos) == B_ENV
            assert dones.all() == ((k + 1) % T == 0) and dones.any() == dones.all()
            for i in range(B_ENV):
                if dones[i]:
                    assert infos[i]["TimeLimit.truncated"] is True
                    assert venv.observation_space.contains(infos[i]["terminal_observation"])
                    assert not np.array_equal(infos[i]["terminal_observation"], obs[i])  # auto-reset
                else:
                    assert infos[i] == {}
        assert venv.get_attr("max_episode_steps") == [T] * B_ENV
        assert venv.get_attr("thermal_energy", indices=[2, 3]) == [THERMAL4] * 2
        assert venv.env_is_wrapped(gymnasium.Wrapper) == [False] * B_ENV
        with pytest.raises(ValueError, match="needs indices=None"):
            venv.set_attr("max_episode_steps", 9, indices=[0])
        venv.set_attr("max_episode_steps", 9)
        assert venv.get_attr("max_episode_steps") == [9] * B_ENV
        assert venv.env_method("render") == [None] * B_ENV  # render_mode None
        assert venv.seed(11) == list(range(11, 11 + B_ENV))
    finally:
        venv.close()
    for bad, msg in [
        (dict(env_id="CartPole-v1"), "env_id = 'CartPole-v1'"),
        (dict(n_envs=0), "n_envs = 0"),
        (dict(env_kwargs=dict(autoreset_mode="NextStep")), "autoreset_mode"),
    ]:
        with pytest.raises(ValueError, match=msg):
            make_vec_env(**{"env_id": FOUR, "n_envs": B_ENV, **bad})


def test_adapter_trajectories_equal_cooling_vector_env(fmu_b16, closing):
    """Same seed and actions: the adapter's observations, rewards and ends equal CoolingVectorEnv's
    (SAME_STEP, bit for bit, over 2.5 episodes), and NEXT_STEP's within the first episode."""
    T, steps, seed = 6, 15, 21
    acts = np.random.default_rng(5).integers(0, 11, (steps, B_ENV))
    venv = make_vec_env(FOUR, n_envs=B_ENV, seed=seed, env_kwargs=dict(fmu_path=fmu_b16, max_episode_steps=T))
    ref = closing(
        CoolingVectorEnv(B_ENV, fmu_path=fmu_b16, max_episode_steps=T, autoreset_mode=AutoresetMode.SAME_STEP)
    )
    nxt = closing(CoolingVectorEnv(B_ENV, fmu_path=fmu_b16, max_episode_steps=T))
    try:
        o = venv.reset()
        o_ref, _ = ref.reset(seed=seed)
        o_nxt, _ = nxt.reset(seed=seed)
        assert np.array_equal(o, o_ref) and np.array_equal(o, o_nxt)
        for k in range(steps):
            o, r, d, infos = venv.step(acts[k])
            o_ref, r_ref, term, trunc, info = ref.step(acts[k])
            assert np.array_equal(o, o_ref) and np.array_equal(r, r_ref.astype(np.float32))
            assert np.array_equal(d, term | trunc)
            if d.any():
                for i in np.flatnonzero(d):
                    assert np.array_equal(infos[i]["terminal_observation"], info["final_obs"][i])
            if k < T:  # NEXT_STEP: the same first episode; its last obs is SAME_STEP's final_obs
                o_n, r_n, _, trunc_n, _ = nxt.step(acts[k])
                assert np.array_equal(o_n, o_ref if k < T - 1 else np.stack(info["final_obs"]))
                assert np.array_equal(r_n, r_ref) and np.array_equal(trunc_n, trunc)
        assert venv.episode_count == 2 * B_ENV  # VecMonitor on top counted both episodes
    finally:
        venv.close()


def test_vecnormalize_and_vecmonitor_on_the_adapter(fmu_b16):
    T = 4
    venv = VecNormalize(
        make_vec_env(FOUR, n_envs=B_ENV, seed=0, env_kwargs=dict(fmu_path=fmu_b16, max_episode_steps=T))
    )
    try:
        venv.reset()
        rets = np.zeros(B_ENV)
        raw = venv.venv  # the VecMonitor
        for k in range(T):
            _, _, d, infos = venv.step(np.full(B_ENV, k % 11))
            rets += venv.get_original_reward()
        assert d.all()
        ep = [i["episode"] for i in infos]
        assert [e["l"] for e in ep] == [T] * B_ENV
        np.testing.assert_allclose([e["r"] for e in ep], rets, rtol=1e-5)
        assert venv.obs_rms.count > B_ENV and isinstance(raw, VecMonitor)
    finally:
        venv.close()


def test_ppo_on_the_adapter_cools(fmu_b16, closing, one_thread):
    """SB3 PPO, 16 trajectories in one FMU, 8192 env-steps: the trained greedy policy must beat the
    untrained one by more than 5 standard errors of the paired difference of mean episode energies
    (same thermal starts and noise), and cool below the no-feedback mean by > 20 %.
    Settings as test_gym.py::test_ppo_learns_to_cool (s = 2, energy_drop / 402, 500-step episodes)."""
    from stable_baselines3 import PPO

    T, kw = 500, dict(action_scale=2.0, reward="energy_drop", reward_scale=1 / THERMAL4)
    venv = make_vec_env(FOUR, n_envs=B_ENV, seed=0, env_kwargs=dict(fmu_path=fmu_b16, max_episode_steps=T, **kw))
    evalenv = closing(CoolingVectorEnv(B_ENV, fmu_path=fmu_b16, max_episode_steps=T, **kw))

    def mean_episode_energy(policy, seeds=(101, 102, 103, 104)):
        out = []
        for s in seeds:  # 4 x 16 = 64 evaluation trajectories
            obs, info = evalenv.reset(seed=s)
            e = []
            for _ in range(T):
                obs, _, _, _, info = evalenv.step(policy(obs))
                e.append(info["energy_total"])
            out.append(np.mean(e, axis=0))
        return np.concatenate(out)

    try:
        model = PPO(
            "MlpPolicy",
            venv,
            seed=0,
            n_steps=64,
            batch_size=256,
            n_epochs=5,
            learning_rate=1e-3,
            gamma=0.98,
            device="cpu",
            verbose=0,
        )
        greedy = lambda o: model.predict(o, deterministic=True)[0].astype(np.int64)  # noqa: E731
        e_before = mean_episode_energy(greedy)
        model.learn(8192)
        e_after = mean_episode_energy(greedy)
    finally:
        venv.close()
    e_off = mean_episode_energy(lambda o: np.zeros(B_ENV, dtype=np.int64))
    d = e_before - e_after
    se = d.std(ddof=1) / np.sqrt(d.size)
    print(f"untrained {e_before.mean():.1f}, trained {e_after.mean():.1f}, off {e_off.mean():.1f} quanta")
    assert d.mean() > 5 * se, (e_before.mean(), e_after.mean(), se)
    d_off = e_off - e_after
    assert d_off.mean() > 5 * d_off.std(ddof=1) / np.sqrt(d.size) and d_off.mean() > 0.2 * e_off.mean()


def test_recurrent_ppo_runs_on_the_adapter(fmu_b16, one_thread):
    """sb3-contrib RecurrentPPO (the partial-observation case): episode boundaries reach its LSTM
    resets and VecMonitor (every finished episode has the configured length), and the recurrent
    state has one row per trajectory."""
    sb3_contrib = pytest.importorskip("sb3_contrib")
    T = 32
    venv = make_vec_env(FOUR, n_envs=B_ENV, seed=0, env_kwargs=dict(fmu_path=fmu_b16, max_episode_steps=T))
    try:
        model = sb3_contrib.RecurrentPPO(
            "MlpLstmPolicy",
            venv,
            n_steps=T,
            batch_size=128,
            n_epochs=1,
            policy_kwargs=dict(lstm_hidden_size=16),
            seed=0,
            device="cpu",
        )
        model.learn(4 * T * B_ENV)
        assert model.num_timesteps == 4 * T * B_ENV
        lengths = [ep["l"] for ep in model.ep_info_buffer]
        assert len(lengths) == min(4 * B_ENV, model.ep_info_buffer.maxlen) and set(lengths) == {T}
        obs = venv.reset()
        a, state = model.predict(obs, episode_start=np.ones(B_ENV, bool), deterministic=True)
        assert a.shape == (B_ENV,) and state[0].shape == (1, B_ENV, 16)
    finally:
        venv.close()


# ------------------------------------------------------------------- FMU: Real-valued noise seed
def run_reals_only(inst: FMUInstance, noise_seed: float, steps: int = 20) -> np.ndarray:
    """fmugym's sequence (setupExperiment, enterInit, setReal, exitInit, doStep ...) on the FMU's
    start values, setting only the Real ``noise_seed``; returns q (steps, N); ends with fmi2Reset."""
    inst.initialise(0.0)
    inst.set_real(inst.vrs("noise_seed"), np.array([noise_seed]))
    inst.exit_initialisation()
    vr_q, out = inst.vrs("q"), np.zeros(inst.batch * inst.n_modes)
    qs, t = [], 0.0
    for _ in range(steps):
        inst.do_step(t, 0.05)
        t += 0.05
        qs.append(inst.get_real(vr_q, out).copy())
    inst.reset()
    return np.array(qs)


def test_noise_seed_gives_fresh_reproducible_noise(fmu_b1, open_fmu):
    """The Real parameter noise_seed: same value -> same noise (across fmi2Reset), another value ->
    other noise, and the stream is exactly noise_generator(seed, noise_seed)'s normals (checked by
    feeding those as input noise to a second instance); 0 keeps PCG64(seed)."""
    cfg, steps = PRESETS["four_mode_linear"], 20
    inst = open_fmu(fmu_b1)
    a, b = run_reals_only(inst, 0.0, steps), run_reals_only(inst, 0.0, steps)
    c, d = run_reals_only(inst, 123.75, steps), run_reals_only(inst, 123.75, steps)
    assert np.array_equal(a, b) and np.array_equal(c, d) and not np.allclose(a, c)
    plant = open_fmu(fmu_b1, cfg, noise_source="input")
    for x, got in ((0.0, a), (123.75, c), (-1e-300, run_reals_only(inst, -1e-300, steps))):
        gen = noise_generator(0, x)
        plant.reset(np.zeros((1, 4)), np.zeros((1, 4)))
        ref = []
        for _ in range(steps):
            plant.step(np.zeros(1), gen.standard_normal((1, 4, 2)))
            ref.append(plant.state()[0][0])
        np.testing.assert_array_equal(got, np.array(ref))
    assert np.array_equal(
        noise_generator(5, 0.0).standard_normal(4), np.random.Generator(np.random.PCG64(5)).standard_normal(4)
    )


def test_noise_seed_must_be_finite(fmu_b1, open_fmu):
    inst = open_fmu(fmu_b1)
    inst.initialise(0.0)
    inst.set_real(inst.vrs("noise_seed"), np.array([math.inf]))
    with pytest.raises(FMUError, match="noise_seed = inf: must be finite"):
        inst.exit_initialisation()


# ---------------------------------------------------------------------------------- fmugym recipe
def test_fmugym_recipe(fmu_b1):
    """examples/fmugym_recipe.py in fmugym's own venv (fmugym pins gymnasium < 0.30, optocool 1.4),
    named by OPTOCOOL_FMUGYM_PYTHON; its rewards must be optocool's paper reward of its energies."""
    py = os.environ.get("OPTOCOOL_FMUGYM_PYTHON")
    if not py:
        pytest.skip("OPTOCOOL_FMUGYM_PYTHON not set (a Python with fmugym==0.2.0; see examples/fmugym_recipe.py)")
    out = subprocess.run(
        [py, str(ROOT / "examples" / "fmugym_recipe.py"), str(fmu_b1), "--steps", "60", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr + out.stdout
    res = json.loads(out.stdout)
    assert all(res["checks"].values()), res["checks"]
    assert res["c"] == pytest.approx(1 / THERMAL4)
    for energies, rewards in res["runs"].values():
        E = np.array(energies)[:, None]
        np.testing.assert_allclose(rewards, step_rewards(E, "paper", res["c"])[:, 0], rtol=1e-12, atol=1e-15)


def test_the_sb3_example_labels_the_times_it_evaluates(tmp_path):
    """issue 31.9: examples/sb3_ppo_cooling.py labelled a column E(t=50) for an evaluation that ends
    at t = 10 (its energy was read at the last step): the early column is t = 50 or half way."""
    import sys

    example = Path(__file__).resolve().parents[1] / "examples" / "sb3_ppo_cooling.py"
    tiny = ["--timesteps", "256", "--n-envs", "2", "--episode-steps", "50", "--eval-trajectories", "4"]
    r = subprocess.run(
        [sys.executable, str(example), *tiny, "--eval-steps", "200"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [line for line in r.stdout.splitlines() if line.startswith("| ")]
    assert rows[0] == "| controller | E(0) | E(t=5) | E(t=10) | cooling factor E(0)/E(t=10) |"
    cold = next(line for line in rows if line.startswith("| cold damping"))
    assert cold.split(" | ")[2] != cold.split(" | ")[3]  # E(5) is not E(10)
