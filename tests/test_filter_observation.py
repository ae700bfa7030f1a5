"""The filter observation (policy.observation = 'filter'): the policy sees the posterior mean of the
one Kalman filter of the plant's model (optocool.kalman), the same filter the model-based
controllers run."""

from __future__ import annotations

import numpy as np
import pytest

from optocool.config import ConfigError
from optocool.controllers.registry import CONTROLLERS
from optocool.env import CoolingEnv
from optocool.loading import load_config

TEACHER = {"rho": 0.0132, "offset": 0.125, "gain": 3.64, "e_switch": 1.32, "cool_gain": 1.73}


def _as_policy_sees(m: np.ndarray, env: CoolingEnv) -> np.ndarray:
    n = env.n_modes
    return (np.concatenate([m[:, :n], m[:, n:] * env.omega], axis=1) / env.scale).astype(np.float32)


def test_filter_input_is_the_registry_filters_posterior(fmu_b64):
    """On a seeded run, with the switching LQG (the registry's filter) choosing the actions, the
    filter env's observation equals that controller's posterior mean at every step, bit for bit,
    and the controller acts exactly as it does on the collective env of the same seed (it decodes
    the measurement, not the estimate)."""
    cfg_f = load_config("four_mode_linear", ["policy.observation='filter'"])
    cfg_c = load_config("four_mode_linear")
    spec = CONTROLLERS["lqg_switching"]
    runs = {}
    for name, cfg in (("filter", cfg_f), ("collective", cfg_c)):
        ctrl = spec.make(cfg, **TEACHER)
        acts, seen = [], []
        with CoolingEnv(cfg, 64, seed=7, fmu_path=fmu_b64) as env:
            obs, _ = env.reset()
            ctrl.reset(env, obs)
            for _ in range(300):
                seen.append((obs.copy(), _as_policy_sees(ctrl.m, env)))
                a = ctrl.act(obs, env)
                acts.append(a)
                obs, _ = env.step(a)
                ctrl.observe(obs, a, env)
        runs[name] = np.array(acts), seen
    acts_f, seen_f = runs["filter"]
    np.testing.assert_array_equal(acts_f, runs["collective"][0])
    assert len(np.unique(acts_f)) > 3  # the run exercises the drive
    for obs, posterior in seen_f:
        assert obs.shape == (64, 2 * cfg_f.plant.n_modes)
        np.testing.assert_array_equal(obs, posterior)


def test_filter_estimate_tracks_the_state(fmu_b64):
    """The estimate is informative: after 200 steps of random drive its error is far below the
    state's own spread (the filter is fed the applied drive: with the drive wrong it is not)."""
    cfg = load_config("four_mode_linear", ["policy.observation='filter'"])
    rng = np.random.default_rng(1)
    with CoolingEnv(cfg, 64, seed=3, fmu_path=fmu_b64) as env:
        env.reset()
        for _ in range(200):
            obs, _ = env.step(rng.integers(0, cfg.action.n_actions, 64))
        q, p = env.state()
        x = np.concatenate([q, p * env.omega], axis=1) / env.scale
    err = np.sqrt(np.mean((obs - x) ** 2))
    assert err < 0.1 * np.sqrt(np.mean(x**2)), err


def test_filter_needs_the_linear_model():
    with pytest.raises(ConfigError, match=r"^policy.observation = 'filter': .*linear.*cavity = false$"):
        load_config("single_mode_parametric", ["policy.observation='filter'"])
