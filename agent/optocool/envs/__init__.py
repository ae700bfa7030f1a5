"""Environments for RL libraries: Gymnasium (single and vector) over the batched FMU.

Importing this package registers the Gymnasium ids (optocool/FourModeCooling-v0, ...; see
:func:`optocool.envs.gym_env.register_envs`), so ``import optocool.envs`` before
``gymnasium.make("optocool/...")``, or name the module in the id:
``gymnasium.make("optocool.envs:optocool/FourModeCooling-v0")``.
"""

from optocool.envs import gym_env  # noqa: F401  (registers the ids on import)
