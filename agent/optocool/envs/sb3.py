"""Stable-Baselines3 over the batched FMU: the whole vector of environments is one FMU step.

SB3 cannot use a Gymnasium ``VectorEnv``; its own ``make_vec_env`` builds a ``DummyVecEnv`` of
single environments, i.e. one FMU instance and one ``fmi2DoStep`` per trajectory.
:class:`CoolingSB3VecEnv` is an SB3 ``VecEnv`` over one :class:`~optocool.envs.gym_env.CoolingVectorEnv`
(one FMU instance of batch ``n_envs``), so SB3's algorithms and wrappers (``VecNormalize``,
``VecMonitor``, ``VecVideoRecorder``, ...) step every trajectory with one FMU call::

    from stable_baselines3 import PPO
    from optocool.envs.sb3 import make_vec_env

    venv = make_vec_env("optocool/FourModeCooling-v0", n_envs=80, seed=0)   # VecMonitor on top
    PPO("MlpPolicy", venv).learn(100_000)

SB3's conventions, as ``DummyVecEnv`` follows them:

* auto-reset: a trajectory that ends (truncation after ``max_episode_steps``; there is no
  termination) returns ``done = True`` and the first observation of its next episode; the last
  observation is ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` is
  True. The info of the last step also carries ``energy_total``, ``E0`` and ``energies`` [quanta].
  Other steps' infos are empty dicts (building per-step infos for every trajectory would cost more
  than the step).
* ``seed(k)`` then ``reset()``: the batch's one generator (initial states and noise of every
  trajectory) is seeded with k, exactly as ``CoolingVectorEnv.reset(seed=k)``: the same seed and
  actions give ``CoolingVectorEnv``'s trajectories bit for bit (SB3's per-env seeds k + i are not
  used: the trajectories of one FMU share one generator).
* ``get_attr(name)``: the attribute of the vector env (shared by all trajectories), one entry per
  index. ``set_attr`` and ``env_method`` act on the one vector env, so they need ``indices=None``
  (all trajectories); ``env_method("render")`` returns its tuple of frames in each entry.
* rendering: ``render_mode="rgb_array"`` makes ``get_images()`` return one frame per trajectory
  (SB3's ``render()`` tiles them).

This module needs the ``sb3`` extra (``pip install 'optocool[sb3]'``: stable-baselines3, sb3-contrib).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode

from optocool.envs.gym_env import CoolingVectorEnv

try:
    from stable_baselines3.common.vec_env import VecEnv, VecMonitor
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("optocool.envs.sb3 needs stable-baselines3: pip install 'optocool[sb3]'") from exc


class CoolingSB3VecEnv(VecEnv):
    """An SB3 ``VecEnv`` over one :class:`CoolingVectorEnv` (created with ``autoreset_mode=SAME_STEP``)."""

    def __init__(self, venv: CoolingVectorEnv):
        if not isinstance(venv, CoolingVectorEnv):
            raise TypeError(f"venv: must be a CoolingVectorEnv, got {type(venv).__name__}")
        if venv.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"venv.autoreset_mode = {venv.autoreset_mode}: must be AutoresetMode.SAME_STEP (SB3's convention)"
            )
        self.venv = venv
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self.metadata = {**self.metadata, "render_fps": venv.metadata.get("render_fps")}

    # ------------------------------------------------------------------------------ stepping
    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        obs, _ = self.venv.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(): call step(actions)")
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final_obs, final = info["final_obs"], info["final_info"]
            for i in np.flatnonzero(dones):
                infos[i] = {
                    "terminal_observation": final_obs[i],
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                    "energy_total": float(final["energy_total"][i]),
                    "E0": float(final["E0"][i]),
                    "energies": final["energies"][i],
                }
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    # ---------------------------------------------------------------------- attributes, methods
    def _all_indices(self, indices, what: str) -> None:
        idx = list(self._get_indices(indices))
        if sorted(idx) != list(range(self.num_envs)):
            raise ValueError(
                f"indices = {indices!r}: {what} acts on the one batched FMU env, so it "
                "needs indices=None (all trajectories)"
            )

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        self._all_indices(indices, "set_attr")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        self._all_indices(indices, "env_method")
        out = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [out for _ in range(self.num_envs)]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return [None] * self.num_envs if frames is None else list(frames)


def make_vec_env(
    env_id: str = "optocool/FourModeCooling-v0",
    n_envs: int = 1,
    seed: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    monitor: bool = True,
    monitor_file: str | None = None,
    render_mode: str | None = None,
) -> VecEnv:
    """SB3's ``make_vec_env`` for the optocool ids, on one batched FMU instance of ``n_envs``.

    ``env_kwargs`` go to :class:`CoolingVectorEnv` (``config``, ``observation``, ``reward``,
    ``reward_scale``, ``max_episode_steps``, ``fmu_path`` (a batch-``n_envs`` build), ...).
    ``seed``: the next ``reset()`` seeds the batch's generator with it. ``monitor``: wrap in SB3's
    ``VecMonitor`` (episode returns and lengths for SB3's logger; ``monitor_file`` names its CSV),
    as SB3's ``make_vec_env`` wraps each env in ``Monitor``. ``render_mode`` (``"rgb_array"``) may
    also come in ``env_kwargs``, where SB3's ``make_vec_env`` takes it.
    """
    from optocool.envs.gym_env import ENV_IDS

    if env_id not in ENV_IDS:
        raise ValueError(f"env_id = {env_id!r}: must be one of {sorted(ENV_IDS)}")
    if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
        raise ValueError(f"n_envs = {n_envs!r}: must be an integer >= 1")
    kwargs = dict(env_kwargs or {})
    if "autoreset_mode" in kwargs:
        raise ValueError("env_kwargs['autoreset_mode']: fixed to SAME_STEP (SB3's auto-reset convention)")
    if "render_mode" in kwargs:  # SB3's own make_vec_env takes it there: accept it, as make_vec_env(render_mode=)
        given = kwargs.pop("render_mode")
        if render_mode is not None and given != render_mode:
            raise ValueError(f"render_mode = {render_mode!r} and env_kwargs['render_mode'] = {given!r}: give it once")
        render_mode = given
    venv = gymnasium.make_vec(
        env_id,
        num_envs=int(n_envs),
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.SAME_STEP,
        render_mode=render_mode,
        **kwargs,
    )
    env: VecEnv = CoolingSB3VecEnv(venv)
    if seed is not None:
        env.seed(seed)
    if monitor:
        env = VecMonitor(env, filename=monitor_file)
    return env
