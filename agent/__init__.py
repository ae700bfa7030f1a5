"""optocool: learn feedback controllers that cool many mechanical modes, through an FMI plant."""

__version__ = "0.1.0"

# registers optocool/FourModeCooling-v0, optocool/ParametricCooling-v0, ... with Gymnasium
from optocool.envs import gym_env as _gym_env  # noqa: E402,F401
