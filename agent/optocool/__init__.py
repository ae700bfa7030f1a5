"""optocool: learn feedback controllers that cool many mechanical modes, through an FMI plant.

``import optocool`` loads nothing else; the Gymnasium ids (``optocool/FourModeCooling-v0``, ...) are
registered by ``import optocool.envs`` (:mod:`optocool.envs.gym_env`).
"""

__version__ = "0.1.0"
