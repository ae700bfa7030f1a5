"""optocool's plant: the membrane-plus-cavity physics core and its FMI 2.0 slave.

Installed as the package ``optocool_plant``; bundled unchanged into every built FMU.
"""

from .params import PRESETS, PlantConfig  # noqa: F401
