"""Physical parameters of the membrane-plus-cavity plant, with their allowed ranges.

Units are dimensionless throughout: frequencies and rates in units of omega_1 (the first mode's
frequency), time in units of 1/omega_1, energies in quanta (hbar omega_j = 1 per mode, so
E_j = (q_j^2 + p_j^2)/2 counts quanta). The drive is in "intensity units": in free space (or in the
bad-cavity limit) the intensity that acts on the membrane equals the drive; with a finite cavity
the drive is the input amplitude E(t) and the intensity is |alpha|^2 with alpha' = -kappa alpha + E.

This module is NumPy-free and dependency-free so the FMU, the agent and the tests all read the same
defaults. ``PlantConfig`` is frozen and validates itself: a bad value raises ``ValueError`` whose
message names the parameter and its allowed range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

COUPLINGS = ("linear", "quadratic")
INTEGRATORS = ("exact", "rk4")
NOISE_SOURCES = ("input", "internal", "off")
INITIAL_STATES = ("start", "thermal")


def _tuple(x) -> tuple[float, ...]:
    if isinstance(x, (int, float)):
        return (float(x),)
    return tuple(float(v) for v in x)


@dataclass(frozen=True)
class PlantConfig:
    """The plant's physical constants and options (defaults: the paper's four-mode linear task).

    Equations (per mode j, Ito form, drive held over a communication step)::

        dq_j = w_j p_j dt
        dp_j = (-(w_j + D_j) q_j - gamma_j p_j + F_j) dt + sqrt((2 nbar_j + 1) gamma_j) dW_j
        linear coupling:    F_j = -g_j I,      D_j = 0
        quadratic coupling: D_j = 2 g2_j I,    F_j = 0
        I = drive (free space / bad cavity)   or   I = alpha^2, alpha' = -kappa alpha + drive
    """

    omega: tuple[float, ...] = (1.0, 0.8, 1.2, 0.6)
    """Mode frequencies w_j [omega_1]; each > 0."""
    gamma: tuple[float, ...] = (4e-5, 3e-5, 5e-5, 2e-5)
    """Mechanical energy damping rates gamma_j [omega_1]; each >= 0 and underdamped."""
    nbar: tuple[float, ...] = (100.0, 100.0, 100.0, 100.0)
    """Thermal bath occupancies nbar_j [quanta]; each >= 0."""
    coupling: str = "linear"
    """'linear' (radiation-pressure force F_j = -g_j I) or 'quadratic' (spring shift D_j = 2 g2_j I)."""
    g: tuple[float, ...] = (0.3, 0.2, 0.4, 0.3)
    """Linear coupling g_j: force on mode j per unit intensity [omega_1 per intensity unit]."""
    g2: tuple[float, ...] = (1e-8, 1e-8, 1e-8, 1e-8)
    """Quadratic coupling g2_j: half the frequency shift per unit intensity [omega_1 per unit]."""
    two_sided: bool = False
    """Allow negative drives (paper Fig. 1a: kicks from either side). Free space only."""
    cavity: bool = False
    """Integrate a finite cavity alpha' = -kappa alpha + drive (I = alpha^2) instead of I = drive."""
    kappa: float = 10.0
    """Cavity amplitude decay rate [omega_1]; > 0. Used only when cavity is true."""
    drive_max: float = 10.0
    """Largest allowed |drive| [intensity units, or amplitude with a cavity]; > 0."""
    dt: float = 0.05
    """Communication (control) step [1/omega_1]; > 0. The paper's value is 0.05."""
    integrator: str = "exact"
    """'exact' (closed-form discretisation, default) or 'rk4' (the paper's RK4 + Wiener increment)."""
    rk4_substeps: int = 1
    """RK4 drift sub-steps per dt, 1 to 10000 (a step h > dt takes ceil(h/dt) times as many)."""

    def __post_init__(self):
        for name in ("omega", "gamma", "nbar", "g", "g2"):
            object.__setattr__(self, name, _tuple(getattr(self, name)))
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    # ------------------------------------------------------------------ derived quantities
    @property
    def n_modes(self) -> int:
        return len(self.omega)

    @property
    def drive_min(self) -> float:
        """Smallest allowed drive: -drive_max with two-sided kicks, else 0."""
        return -self.drive_max if self.two_sided else 0.0

    def problems(self) -> list[str]:
        """Every violated constraint, each naming the parameter and its allowed range."""
        return check_plant_values(
            omega=self.omega,
            gamma=self.gamma,
            nbar=self.nbar,
            g=self.g,
            g2=self.g2,
            coupling=self.coupling,
            integrator=self.integrator,
            two_sided=self.two_sided,
            cavity=self.cavity,
            kappa=self.kappa,
            drive_max=self.drive_max,
            dt=self.dt,
            rk4_substeps=self.rk4_substeps,
        )

    def with_modes(self, n: int) -> PlantConfig:
        """The first n modes of this configuration."""
        return replace(self, **{k: getattr(self, k)[:n] for k in ("omega", "gamma", "nbar", "g", "g2")})

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def check_plant_values(
    *, omega, gamma, nbar, g, g2, coupling, integrator, two_sided, cavity, kappa, drive_max, dt, rk4_substeps
) -> list[str]:
    """Validate raw plant values (shared by PlantConfig and the FMU slave).

    Returns a list of messages, empty when everything is in range.
    """
    out: list[str] = []
    n = len(omega)
    if n < 1:
        out.append("omega: need at least one mode")
    for name, vals in (("gamma", gamma), ("nbar", nbar), ("g", g), ("g2", g2)):
        if len(vals) != n:
            out.append(f"{name}: has {len(vals)} entries, expected {n} (one per mode, like omega)")
    if coupling not in COUPLINGS:
        out.append(f"coupling = {coupling!r}: must be one of {COUPLINGS}")
    if integrator not in INTEGRATORS:
        out.append(f"integrator = {integrator!r}: must be one of {INTEGRATORS}")
    if not (_finite(drive_max) and drive_max > 0):
        out.append(f"drive_max = {drive_max!r}: must be finite and > 0")
    if not (_finite(dt) and dt > 0):
        out.append(f"dt = {dt!r}: must be finite and > 0")
    if not (isinstance(rk4_substeps, int) and 1 <= rk4_substeps <= 10000):
        out.append(f"rk4_substeps = {rk4_substeps!r}: must be an integer in [1, 10000]")
    if cavity:
        if not (_finite(kappa) and kappa > 0):
            out.append(f"kappa = {kappa!r}: must be finite and > 0 when cavity is on")
        if two_sided:
            out.append(
                "two_sided = true with cavity = true: a cavity's radiation pressure "
                "-g|alpha|^2 has one sign; use cavity = false for two-sided kicks"
            )
        if integrator == "exact" and coupling == "quadratic":
            out.append(
                "integrator = 'exact' with cavity = true and coupling = 'quadratic': the "
                "spring constant varies within a step, no closed form; use integrator = 'rk4'"
            )
    for j in range(n):
        w = omega[j]
        if not (_finite(w) and w > 0):
            out.append(f"omega[{j + 1}] = {w!r}: must be finite and > 0")
            continue
        if j < len(gamma):
            gm = gamma[j]
            if not (_finite(gm) and gm >= 0):
                out.append(f"gamma[{j + 1}] = {gm!r}: must be finite and >= 0")
            elif gm >= 2 * w:
                out.append(
                    f"gamma[{j + 1}] = {gm!r}: must be < 2*omega[{j + 1}] = {2 * w!r} "
                    "(the exact integrator assumes underdamped modes)"
                )
        if j < len(nbar) and not (_finite(nbar[j]) and nbar[j] >= 0):
            out.append(f"nbar[{j + 1}] = {nbar[j]!r}: must be finite and >= 0")
        if j < len(g) and not _finite(g[j]):
            out.append(f"g[{j + 1}] = {g[j]!r}: must be finite")
        if j < len(g2) and not _finite(g2[j]):
            out.append(f"g2[{j + 1}] = {g2[j]!r}: must be finite")
        # the softest spring reachable must stay underdamped: w (w + D) > gamma^2 / 4
        if (
            coupling == "quadratic"
            and j < len(g2)
            and j < len(gamma)
            and _finite(g2[j])
            and _finite(drive_max)
            and _finite(gamma[j])
        ):
            if cavity:
                i_ext = ((drive_max / kappa) ** 2,) if _finite(kappa) and kappa > 0 else (0.0,)
                i_ext = (0.0,) + i_ext
            else:
                i_ext = (-drive_max if two_sided else 0.0, drive_max)
            d_min = min(2 * g2[j] * i for i in i_ext)
            if w * (w + d_min) <= gamma[j] ** 2 / 4:
                out.append(
                    f"g2[{j + 1}] = {g2[j]!r} with drive_max = {drive_max!r}: the spring "
                    f"w(w + 2 g2 I) must stay > gamma^2/4 over the drive range"
                )
    return out


#: The paper's four-mode task (Fig. 3): one-sided linear kicks, F_j = -g_j a, a in {0..10}.
FOUR_MODE_LINEAR = PlantConfig()

#: The paper's single-mode parametric task (Fig. 2): 2 g2 I_max = 0.1 omega.
SINGLE_MODE_PARAMETRIC = PlantConfig(
    omega=(1.0,),
    gamma=(4e-5,),
    nbar=(100.0,),
    coupling="quadratic",
    g=(0.0,),
    g2=(1e-8,),
    drive_max=0.5e7,
)

#: Paper Fig. A1: a single mode thermalising (no feedback).
THERMALIZATION = PlantConfig(omega=(1.0,), gamma=(4e-5,), nbar=(100.0,), g=(0.0,), g2=(0.0,))

PRESETS = {
    "four_mode_linear": FOUR_MODE_LINEAR,
    "single_mode_parametric": SINGLE_MODE_PARAMETRIC,
    "thermalization": THERMALIZATION,
}
