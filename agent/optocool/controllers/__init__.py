"""Controllers: the physicist's baseline controllers, their tuning and the physical limits they are
measured against (all stepped by the one rollout engine, :mod:`optocool.rollout`)."""
