"""A wrong model: the plant a physicist builds a law on, when the lab's plant (the FMU) differs.

A model-based controller (Kalman filter, LQ gains, lookahead) is built from a config's plant
parameters; the FMU is the truth. :class:`ModelError` turns the true :class:`PlantConfig` into the
model the law is built on (:meth:`ModelError.apply`), with the errors a lab has (issue 33):

- ``delta``: relative frequency errors, omega_model_j = omega_j (1 + s_j delta), a sign s_j = +-1
  per mode drawn from (``seed``, ``draw``) (the sign pattern matters: each draw is its own point);
- ``coupling``: relative errors of the couplings g_j (linear) and g2_j (quadratic),
  g_model_j = g_j (1 + r_j coupling), a sign r_j = +-1 per mode from the same draw;
- ``detect``: relative errors of the detection weights c_j, c_model_j = c_j (1 + t_j detect);
- ``missing``: the model leaves out this many of the most weakly coupled modes (smallest
  |g_j c_j|, linear; |g2_j c_j| quadratic), so it has N - missing modes.

Everything else (drive limits, step, baths, detector noise) is the plant's. ``ModelError()`` (all
zero) returns the plant itself, so the law is the exact one bit for bit. The drawn signs and the
model's values are recorded (:meth:`ModelError.to_dict`).

Only laws that see the observation can run on a model with fewer modes (a full-state law reads
the true state); :func:`applies` says which.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from optocool_plant.params import PER_MODE, PlantConfig

from optocool.config import ConfigError

#: the relative errors are below 1 (a sign flip of a frequency or a coupling is another plant)
ERROR_MAX = 0.9


@dataclass(frozen=True)
class ModelError:
    """How the model differs from the plant (module docstring); all zero: the exact model."""

    delta: float = 0.0
    """Relative frequency error |omega_model_j / omega_j - 1|, in [0, 0.9]."""
    coupling: float = 0.0
    """Relative error of each coupling g_j (g2_j), in [0, 0.9]."""
    detect: float = 0.0
    """Relative error of each detection weight c_j, in [0, 0.9]."""
    missing: int = 0
    """Most weakly coupled modes left out of the model, in [0, N - 1]."""
    draw: int = 0
    """Which sign pattern (with ``seed``)."""
    seed: int = 33

    def __post_init__(self):
        for name in ("delta", "coupling", "detect"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= ERROR_MAX):
                raise ConfigError(f"model error {name} = {v!r}: must be in [0, {ERROR_MAX:g}]")
        for name in ("missing", "draw", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"model error {name} = {v!r}: must be an integer >= 0")

    @property
    def exact(self) -> bool:
        return self.delta == 0 and self.coupling == 0 and self.detect == 0 and self.missing == 0

    def signs(self, n_modes: int) -> dict[str, np.ndarray]:
        """The draw's signs (+1 or -1) per mode for the frequencies, couplings and detection weights."""
        rng = np.random.Generator(np.random.PCG64([self.seed, self.draw]))
        return {k: rng.choice((-1.0, 1.0), size=n_modes) for k in ("omega", "coupling", "detect")}

    def dropped(self, plant: PlantConfig) -> list[int]:
        """The modes (0-based) the model leaves out: the ``missing`` most weakly coupled ones."""
        if not 0 <= self.missing < plant.n_modes:
            raise ConfigError(
                f"model error missing = {self.missing}: must be in [0, {plant.n_modes - 1}] for {plant.n_modes} modes"
            )
        g = np.asarray(plant.g if plant.coupling == "linear" else plant.g2, float)
        weight = np.abs(g * np.asarray(plant.detect, float))
        return sorted(int(j) for j in np.argsort(weight, kind="stable")[: self.missing])

    def apply(self, plant: PlantConfig) -> PlantConfig:
        """The model of ``plant`` the law is built on (``plant`` itself when exact)."""
        if self.exact:
            return plant
        n = plant.n_modes
        s = self.signs(n)
        vals = {
            "omega": np.asarray(plant.omega) * (1 + s["omega"] * self.delta),
            "g": np.asarray(plant.g) * (1 + s["coupling"] * self.coupling),
            "g2": np.asarray(plant.g2) * (1 + s["coupling"] * self.coupling),
            "detect": np.asarray(plant.detect) * (1 + s["detect"] * self.detect),
        }
        keep = [j for j in range(n) if j not in set(self.dropped(plant))]
        per_mode = {k: np.asarray(vals.get(k, getattr(plant, k)), float)[keep] for k in PER_MODE}
        try:
            return replace(plant, **{k: tuple(map(float, v)) for k, v in per_mode.items()})
        except ValueError as e:  # e.g. a frequency pushed onto another's (degenerate) or below 0
            raise ConfigError(f"model error {self.describe()}: the model is no valid plant: {e}") from None

    def describe(self) -> str:
        """A short label, e.g. 'delta 0.01 (draw 1)', 'g 20 %, missing 1', 'exact'."""
        if self.exact:
            return "exact model"
        parts = []
        if self.delta:
            parts.append(f"delta {self.delta:g}")
        if self.coupling:
            parts.append(f"g {100 * self.coupling:g} %")
        if self.detect:
            parts.append(f"c {100 * self.detect:g} %")
        if self.missing:
            parts.append(f"{self.missing} mode{'s' if self.missing > 1 else ''} missing")
        randomised = self.delta or self.coupling or self.detect
        return ", ".join(parts) + (f" (draw {self.draw})" if randomised else "")

    def to_dict(self, plant: PlantConfig | None = None) -> dict:
        """The error's fields, and with ``plant`` the drawn signs, the dropped modes and the model's values."""
        out = asdict(self)
        if plant is not None:
            model = self.apply(plant)
            out["signs"] = {k: v.tolist() for k, v in self.signs(plant.n_modes).items()}
            out["dropped"] = self.dropped(plant)
            out["model"] = {k: list(getattr(model, k)) for k in ("omega", "g", "g2", "detect")}
        return out


def model_task(task, error: ModelError | None):
    """The config a law is built from: ``task`` with its plant replaced by the error's model."""
    if error is None or error.exact:
        return task
    return replace(task, plant=error.apply(task.plant))


def applies(information: str, error: ModelError | None) -> bool:
    """Whether a law seeing ``information`` can run on this model: a model with fewer modes
    cannot drive a full-state law (it reads the true state)."""
    return error is None or error.missing == 0 or information != "full state"
