"""Recipe: optocool's plant FMU under fmugym (the FMU-to-Gymnasium wrapper of Fraunhofer IIS).

fmugym 0.2.0 pins ``gymnasium<0.30`` and optocool pins ``gymnasium==1.4.*``, so they cannot share a
virtual environment: run this in one of its own (it needs only fmugym, fmpy and the FMU file; the
FMU's Python needs NumPy, which fmugym's venv has)::

    optocool build-fmu --preset four_mode_linear --batch 1          # in optocool's venv
    python -m venv /tmp/fmugym-venv && /tmp/fmugym-venv/bin/pip install fmugym==0.2.0 fmpy==0.3.32
    /tmp/fmugym-venv/bin/python examples/fmugym_recipe.py "$(optocool build-fmu --where)/MembraneCavity_four_mode_linear_b1.fmu"

It runs a few short episodes with the paper's bang-bang-like feedback (drive when Qdot > 0) and
with no drive, checks that ``reset(seed=k)`` reproduces an episode bit for bit and that successive
episodes get fresh noise, and prints one JSON line (``--json``: the energies and rewards of every
step, for ``tests/test_sb3.py``, which runs this script when ``OPTOCOOL_FMUGYM_PYTHON`` names such
an interpreter). Exit code 0 if the checks pass, 1 if not, 2 on bad arguments.

Fresh noise per episode. fmugym sets only Real variables (its ``random_vars`` and ``_noisy_init``
write Reals between fmi2EnterInitializationMode and fmi2ExitInitializationMode), so it cannot set
the Integer ``seed``; every episode would repeat the same noise. The FMU's Real parameter
``noise_seed`` is for this: any finite value other than 0 seeds the internal noise source with
``SeedSequence([seed, bits of noise_seed])``. The recipe draws it, and the thermal start q_j, p_j
~ N(0, nbar_j + 1/2) (Real start values; ``initial_state`` is a String fmugym cannot set), from
the env's ``np_random``, so ``reset(seed=k)`` fixes the episode.

fmugym 0.2.0 issues this recipe works around (all in the subclass below):

1. ``FMUGym.__init__`` reads ``config.random_vars.variables`` unguarded: passing ``random_vars=None``
   (documented as optional) raises AttributeError, so an empty ``VarSpace`` is passed.
2. The default ``_noisy_init`` writes to ``self.init_states``, an attribute nothing creates
   (AttributeError when ``random_vars`` is not empty), and samples with the spaces' own generators,
   not the env's ``np_random`` (``reset(seed=...)`` would not reproduce an episode): overridden.
3. The default ``_get_terminated`` calls ``self.reset()`` inside ``step`` once the time limit is
   passed (the step then continues in the new episode) and reports the time limit as
   ``terminated`` (Gymnasium: ``truncated``), one step late: overridden to truncate the step
   that reaches ``stop_time``.
4. ``reset`` re-extracts the FMU archive and instantiates a new FMU every episode (a workaround of
   theirs for OpenModelica FMUs): correct, just slow (~ms per episode).
5. The action space is a float Box over the Real input ``drive[1]``; optocool's 11 drive levels
   are ``Discrete(11)`` here (``_create_action_space``/``_process_action`` overridden).

The reward is the paper's, R_t = c (E_0 - E_{t+dt}) theta(E_t - E_{t+dt}), c = 1 / sum_j (nbar_j + 1/2)
(``optocool.returns.step_rewards`` with ``reward_scale`` = c; restated here because
optocool cannot be imported beside fmugym's gymnasium; the test checks the two agree).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

try:
    import gymnasium as gym
    from fmpy import read_model_description
    from fmugym import FMUGym, FMUGymConfig, VarSpace
except ImportError as exc:  # the recipe's own venv is missing something
    print(
        f"error: {exc.name or exc}: not importable (install fmugym==0.2.0 fmpy==0.3.32 in this venv)", file=sys.stderr
    )
    sys.exit(2)

DT = 0.05  # the control step [1/omega_1]
N_LEVELS = 11  # the paper's action set: drive s * a, a = 0..10


class OptocoolFMUGym(FMUGym):
    """optocool's four-mode FMU (batch 1) as an fmugym env observing (Q, Qdot) / sigma."""

    def __init__(self, fmu_path: str, episode_steps: int = 200, drive_scale: float = 1.0):
        md = read_model_description(fmu_path)
        self.start = {v.name: v.start for v in md.modelVariables}
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        if "noise_seed" not in self.vr:
            raise ValueError(f"{fmu_path}: has no Real parameter noise_seed (rebuild it with this optocool)")
        self.n_modes = int(self.start["n_modes"])
        if int(self.start["batch_size"]) != 1:
            raise ValueError(f"{fmu_path}: batch {self.start['batch_size']}, this recipe needs a batch-1 build")
        self.ebar = np.array([float(self.start[f"nbar[{j + 1}]"]) + 0.5 for j in range(self.n_modes)])
        self.sigma = math.sqrt(self.ebar.sum())  # optocool's obs_scale (thermal rms)
        self.c = 1.0 / self.ebar.sum()
        self.levels = drive_scale * np.arange(N_LEVELS)
        inputs = VarSpace("inputs")
        inputs.add_var_box("drive[1]", 0.0, float(self.levels[-1]))
        outputs = VarSpace("outputs")
        for name in ("Q[1]", "Qdot[1]", "energy_total[1]"):
            outputs.add_var_box(name, -np.inf, np.inf)
        config = FMUGymConfig(
            fmu_path=fmu_path,
            start_time=0.0,
            stop_time=episode_steps * DT,
            sim_step_size=DT,
            action_step_size=DT,
            inputs=inputs,
            outputs=outputs,
            random_vars=VarSpace("random_vars"),
        )  # issue 1: None fails
        self.e0 = self.e = 0.0
        super().__init__(config)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)

    # --- fmugym hooks
    def _noisy_init(self):  # issue 2: fresh, seeded Reals only
        rng = self.np_random
        init = {self.vr["noise_seed"]: float(rng.integers(1, 2**53))}
        qp = rng.standard_normal((self.n_modes, 2)) * np.sqrt(self.ebar)[:, None]
        for j in range(self.n_modes):
            init[self.vr[f"q[1,{j + 1}]"]] = float(qp[j, 0])
            init[self.vr[f"p[1,{j + 1}]"]] = float(qp[j, 1])
        self.e0 = self.e = 0.5 * float(np.square(qp).sum())
        return init

    def _get_terminated(self):  # issue 3: truncate the step that reaches stop_time
        return False, bool(self.time + self.dt_action >= self.stop_time - 1e-9 * self.dt_action)

    def _create_action_space(self, inputs):  # issue 5
        return gym.spaces.Discrete(N_LEVELS)

    def _process_action(self, action):
        return [float(self.levels[int(action)])]

    def _get_obs(self):
        self._get_fmu_output()
        return np.array([self.observation["Q[1]"][0], self.observation["Qdot[1]"][0]], dtype=np.float32) / np.float32(
            self.sigma
        )

    def _get_info(self):
        return {"energy_total": float(self.fmu.getReal([self.vr["energy_total[1]"]])[0]), "E0": self.e0}

    def compute_reward(self, obs, info):
        e_new = info["energy_total"]
        r = self.c * (self.e0 - e_new) * (self.e - e_new > 0)
        self.e = e_new
        return float(r)


def episode(env: OptocoolFMUGym, seed: int | None, policy: str):
    """One episode: lists of E_t (T+1) and R_t (T)."""
    obs, info = env.reset(seed=seed)
    energies, rewards = [info["energy_total"]], []
    while True:
        a = (N_LEVELS - 1 if obs[1] > 0 else 0) if policy == "feedback" else 0
        obs, r, terminated, truncated, info = env.step(a)
        energies.append(info["energy_total"]), rewards.append(r)
        if terminated or truncated:
            return energies, rewards


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fmu", help="a batch-1 four_mode_linear FMU built by `optocool build-fmu`")
    ap.add_argument("--steps", type=int, default=200, help="steps per episode (default 200)")
    ap.add_argument("--json", action="store_true", help="print every step's energies and rewards")
    args = ap.parse_args(argv)
    if args.steps < 1:
        print(f"error: --steps = {args.steps}: must be an integer >= 1", file=sys.stderr)
        return 2
    env = OptocoolFMUGym(args.fmu, episode_steps=args.steps)
    try:
        runs = {
            "feedback_seed7_a": episode(env, 7, "feedback"),
            "feedback_seed7_b": episode(env, 7, "feedback"),
            "feedback_next": episode(env, None, "feedback"),
            "off_seed7": episode(env, 7, "off"),
        }
    finally:
        env.close()
    a, b, nxt = runs["feedback_seed7_a"], runs["feedback_seed7_b"], runs["feedback_next"]
    checks = {
        "steps": len(a[1]) == args.steps,
        "same_seed_same_episode": a == b,
        "next_episode_fresh": a[0][1:] != nxt[0][1:] and a[0][0] != nxt[0][0],
    }
    out = {
        "checks": checks,
        "final_energy": {k: v[0][-1] for k, v in runs.items()},
        "c": env.c,
        "thermal_energy": float(env.ebar.sum()),
    }
    if args.json:
        out["runs"] = runs
    print(json.dumps(out))
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
