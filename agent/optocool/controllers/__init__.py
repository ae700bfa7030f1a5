"""Controllers: the evaluation engine (``rollout``), the physicist's baseline controllers and the
physical limits they are measured against."""
