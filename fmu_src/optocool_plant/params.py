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
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

COUPLINGS = ("linear", "quadratic")
INTEGRATORS = ("exact", "rk4")
NOISE_SOURCES = ("input", "internal", "off")
INITIAL_STATES = ("start", "thermal")
#: the largest number of modes N of a plant (and of an FMU: ``optocool build-fmu --modes``)
MODES_MAX = 1024


def _tuple(x) -> tuple[float, ...]:
    if isinstance(x, (int, float)):
        return (float(x),)
    return tuple(float(v) for v in x)


#: the simple range rules of :class:`Param` and the message each gives (after "name = value: ")
RULES = {
    "": "",
    "finite": "must be finite",
    ">0": "must be finite and > 0",
    ">=0": "must be finite and >= 0",
    "sign": "must be 1 or -1",
    "choice": "must be one of {choices}",
    "int": "must be an integer in [{lo}, {hi}]",
}
#: the FMU variable types of :class:`Param` (``real`` a scalar Real, ``per_mode`` one Real per mode)
FMU_TYPES = ("real", "per_mode", "string", "boolean", "integer")


@dataclass(frozen=True)
class Param:
    """What the plant declares about one of its parameters, once (the ``metadata`` of a
    :class:`PlantConfig` field): from it the FMU's variable (type, unit, description), the settable
    masks, the host-side setter (``optocool.fmi``) and the simple range checks are derived.

    A constraint between parameters (gamma_j < 2 omega_j, kappa > 0 with a cavity, ...) is not a
    rule of one parameter: :func:`check_plant_values` writes those out."""

    fmu: str
    """how the FMU holds it: one of :data:`FMU_TYPES`"""
    description: str
    """the FMU variable's description"""
    unit: str = "1"
    """the Real variable's unit (a key of the slave's UNITS); '1' for the other types"""
    rule: str = ""
    """the allowed range of each value: a key of :data:`RULES` ('' none)"""
    choices: tuple = ()
    """the allowed values of rule 'choice'"""
    bounds: tuple[int, int] = (0, 0)
    """[lo, hi] of rule 'int'"""
    generation: int = 0
    """the FMU variables' generation that added it: the value references run generation by
    generation (in each the plant's parameters in declaration order, then the slave's own variables:
    ``optocool_plant.variables``), so a parameter added later, in a new generation, leaves the older
    value references where they were"""

    def __post_init__(self):
        if self.fmu not in FMU_TYPES or self.rule not in RULES:
            raise ValueError(f"Param(fmu={self.fmu!r}, rule={self.rule!r}): unknown type or rule")

    @property
    def real(self) -> bool:
        """Held as Real variables (settable before initialisation through the Real buffer)."""
        return self.fmu in ("real", "per_mode")

    @property
    def python_type(self) -> type:
        return {"real": float, "per_mode": tuple, "string": str, "boolean": bool, "integer": int}[self.fmu]

    @property
    def allowed(self) -> str:
        """The allowed range in words ('' when the rule is none)."""
        lo, hi = self.bounds
        return RULES[self.rule].format(choices=self.choices, lo=lo, hi=hi)

    def problem(self, name: str, v) -> str | None:
        """The message when value ``v`` of ``name`` breaks the rule, else None."""
        r = self.rule
        if r == "finite":
            ok = _finite(v)
        elif r == ">0":
            ok = _finite(v) and v > 0
        elif r == ">=0":
            ok = _finite(v) and v >= 0
        elif r == "sign":
            ok = v in (1.0, -1.0)
        elif r == "choice":
            ok = v in self.choices
        elif r == "int":
            ok = isinstance(v, int) and self.bounds[0] <= v <= self.bounds[1]
        else:
            ok = True
        return None if ok else f"{name} = {v!r}: {self.allowed}"


def _param(default, **kw):
    return field(default=default, metadata={"param": Param(**kw)})


@dataclass(frozen=True)
class PlantConfig:
    """The plant's physical constants and options (defaults: the paper's four-mode linear task).

    Equations (per mode j, Ito form, drive held over a communication step)::

        dq_j = w_j p_j dt
        dp_j = (-(w_j + D_j) q_j - gamma_j p_j + F_j) dt + sqrt((2 nbar_j + 1) gamma_j) dW_j
        linear coupling:    F_j = -g_j I,      D_j = 0
        quadratic coupling: D_j = 2 g2_j I,    F_j = 0
        I = drive (free space / bad cavity)   or   I = alpha^2, alpha' = -kappa alpha + drive

    With ``cross_terms`` (quadratic coupling to the local displacement squared) the spring shift is
    the matrix D_ij = 2 I u_i u_j, u_j = g2_sign_j sqrt(g2_j): dp_j gains -2 I u_j (sum_k u_k q_k)
    instead of -D_j q_j (the diagonal, D_jj = 2 g2_j I, is the per-mode form).

    Each field is declared once, here: its default, its docstring (meaning and unit) and its
    :class:`Param` (FMU variable, unit, rule); :data:`PARAMETERS` collects them.
    """

    omega: tuple[float, ...] = _param(
        (1.0, 0.8, 1.2, 0.6), fmu="per_mode", unit="omega_1", rule=">0", description="mode frequency w_j"
    )
    """Mode frequencies w_j [omega_1]; each > 0."""
    gamma: tuple[float, ...] = _param(
        (4e-5, 3e-5, 5e-5, 2e-5),
        fmu="per_mode",
        unit="omega_1",
        rule=">=0",
        description="mechanical damping rate gamma_j (>= 0, < 2 w_j)",
    )
    """Mechanical energy damping rates gamma_j [omega_1]; each >= 0 and underdamped."""
    nbar: tuple[float, ...] = _param(
        (100.0, 100.0, 100.0, 100.0),
        fmu="per_mode",
        unit="quanta",
        rule=">=0",
        description="bath occupancy nbar_j (>= 0)",
    )
    """Thermal bath occupancies nbar_j [quanta]; each >= 0."""
    coupling: str = _param("linear", fmu="string", rule="choice", choices=COUPLINGS, description=f"one of {COUPLINGS}")
    """'linear' (radiation-pressure force F_j = -g_j I) or 'quadratic' (spring shift D_j = 2 g2_j I)."""
    g: tuple[float, ...] = _param(
        (0.3, 0.2, 0.4, 0.3),
        fmu="per_mode",
        unit="omega_1",
        rule="finite",
        description="linear coupling: force F_j = -g_j I per unit intensity",
    )
    """Linear coupling g_j: force on mode j per unit intensity [omega_1 per intensity unit]."""
    g2: tuple[float, ...] = _param(
        (1e-8, 1e-8, 1e-8, 1e-8),
        fmu="per_mode",
        unit="omega_1",
        rule="finite",
        description="quadratic coupling: spring shift D_j = 2 g2_j I",
    )
    """Quadratic coupling g2_j: half the frequency shift per unit intensity [omega_1 per unit]."""
    two_sided: bool = _param(False, generation=2, fmu="boolean", description="allow negative drive (free space only)")
    """Allow negative drives (paper Fig. 1a: kicks from either side). Free space only."""
    cavity: bool = _param(False, generation=1, fmu="boolean", description="finite cavity alpha' = -kappa alpha + drive")
    """Integrate a finite cavity alpha' = -kappa alpha + drive (I = alpha^2) instead of I = drive."""
    kappa: float = _param(10.0, fmu="real", unit="omega_1", description="cavity amplitude decay rate (> 0)")
    """Cavity amplitude decay rate [omega_1]; > 0. Used only when cavity is true."""
    drive_max: float = _param(
        10.0, fmu="real", unit="intensity", rule=">0", description="largest allowed |drive| (> 0)"
    )
    """Largest allowed |drive| [intensity units, or amplitude with a cavity]; > 0."""
    dt: float = _param(
        0.05,
        fmu="real",
        unit="1/omega_1",
        rule=">0",
        description="largest RK4 drift step (rk4 integrator only; exact is exact for any step)",
    )
    """Communication (control) step [1/omega_1]; > 0. The paper's value is 0.05."""
    integrator: str = _param(
        "exact", fmu="string", rule="choice", choices=INTEGRATORS, description=f"one of {INTEGRATORS}"
    )
    """'exact' (closed-form discretisation, default) or 'rk4' (the paper's RK4 + Wiener increment)."""
    rk4_substeps: int = _param(
        1, generation=5, fmu="integer", rule="int", bounds=(1, 10000), description="RK4 sub-steps per dt (1..10000)"
    )
    """RK4 drift sub-steps per dt, 1 to 10000 (a step h > dt takes ceil(h/dt) times as many)."""
    detect: tuple[float, ...] = _param(
        (), generation=3, fmu="per_mode", rule="finite", description="detection weight c_j of the signal"
    )
    """Detection weights c_j [1]: Q = sum_j c_j q_j, Qdot = sum_j c_j w_j p_j; default all 1 (a list
    of ones of any length is resized to the number of modes)."""
    imprecision: float = _param(
        0.0,
        generation=3,
        fmu="real",
        unit="1/omega_1",
        rule=">=0",
        description="detector imprecision noise S [Q^2 per unit 1/omega_1]: y = Q + sqrt(S/dt) xi_y (>= 0)",
    )
    """Imprecision noise S of the detector [Q^2 per unit 1/omega_1] (>= 0): the sampled signal is
    y_k = Q(t_k) + sqrt(S/dt) xi_k (docs/theory.md, section 8)."""
    backaction: float = _param(
        0.0,
        generation=3,
        fmu="real",
        unit="omega_1",
        rule=">=0",
        description="detector backaction force noise S_F: dp_j += c_j sqrt(S_F) dW_F (>= 0)",
    )
    """Backaction force noise S_F of the detector [omega_1] (>= 0): dp_j gains c_j sqrt(S_F) dW_F, one
    Wiener process per trajectory, common to all modes."""
    cross_terms: bool = _param(
        False,
        generation=4,
        fmu="boolean",
        description="quadratic coupling to (sum_j u_j q_j)^2 with its cross terms (else per mode)",
    )
    """Quadratic coupling to the local displacement squared (sum_j u_j q_j)^2, cross terms kept:
    D_ij = 2 I u_i u_j with u_j = g2_sign_j sqrt(g2_j) (needs coupling = 'quadratic', every g2_j >= 0);
    false: the per-mode form D_j = 2 g2_j I (docs/theory.md, section 7)."""
    g2_sign: tuple[float, ...] = _param(
        (),
        generation=4,
        fmu="per_mode",
        rule="sign",
        description="sign (+1 or -1) of u_j = g2_sign_j sqrt(g2_j): with cross_terms D_ij = 2 I u_i u_j",
    )
    """Signs (+1 or -1) of the modes' quadratic coupling amplitudes u_j (the sign of the mode shape at
    the drive spot); used only with cross_terms. Default all +1 (a list of ones of any length is
    resized to the number of modes)."""

    def __post_init__(self):
        for k, v in _normalised({k: getattr(self, k) for k in PER_MODE}).items():
            object.__setattr__(self, k, v)
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    @classmethod
    def from_values(cls, values: dict) -> tuple[PlantConfig | None, list[str]]:
        """(the configuration, []) from raw values (one per field), or (None, every problem):
        validated once (the FMU slave's way in; the constructor raises instead)."""
        vals = {**values, **_normalised(values)}
        problems = check_plant_values(vals)
        if problems:
            return None, problems
        cfg = object.__new__(cls)
        for k, v in vals.items():
            object.__setattr__(cfg, k, v)
        return cfg, []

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
        return check_plant_values({k: getattr(self, k) for k in PARAMETERS})

    @property
    def detector_noise(self) -> bool:
        """The detector adds noise (imprecision or backaction > 0): extra normals per step."""
        return self.imprecision > 0 or self.backaction > 0

    def with_modes(self, n: int) -> PlantConfig:
        """The first n modes of this configuration."""
        return replace(self, **{k: getattr(self, k)[:n] for k in PER_MODE})

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


#: every plant parameter and what it declares (:class:`Param`), in the order of PlantConfig's fields
PARAMETERS: dict[str, Param] = {f.name: f.metadata["param"] for f in fields(PlantConfig)}
#: the per-mode parameters (one entry per mode each)
PER_MODE = tuple(k for k, p in PARAMETERS.items() if p.fmu == "per_mode")


def _normalised(values: dict) -> dict:
    """The per-mode values of ``values`` as float tuples, an all-ones detect / g2_sign of any length
    resized to the number of modes."""
    out = {name: _tuple(values[name]) for name in PER_MODE}
    n = len(out["omega"])
    for name in ("detect", "g2_sign"):
        if len(out[name]) != n and all(c == 1.0 for c in out[name]):  # "all 1", any length
            out[name] = (1.0,) * n
    return out


def check_plant_values(values: dict) -> list[str]:
    """Every problem of raw plant values ``values`` (a value per :data:`PARAMETERS` key; per-mode
    values normalised), each naming the parameter and its allowed range: first each parameter's own
    rule (:class:`Param`), then the constraints between parameters. Empty when all are in range."""
    out: list[str] = []
    n = len(values["omega"])
    if n < 1:
        out.append("omega: need at least one mode")
    if n > MODES_MAX:
        out.append(f"omega: {n} modes, at most {MODES_MAX}")
    for name, par in PARAMETERS.items():
        v = values[name]
        if par.fmu != "per_mode":
            msg = par.problem(name, v)
            out.extend([msg] if msg else [])
            continue
        if len(v) != n:
            out.append(f"{name}: has {len(v)} entries, expected {n} (one per mode, like omega)")
        out.extend(m for j, x in enumerate(v) if (m := par.problem(f"{name}[{j + 1}]", x)))
    if out:  # the constraints below assume each value in its own range
        return out
    omega, gamma, g2 = values["omega"], values["gamma"], values["g2"]
    coupling, integrator, cavity, two_sided = (values[k] for k in ("coupling", "integrator", "cavity", "two_sided"))
    kappa, drive_max, backaction, cross_terms = (values[k] for k in ("kappa", "drive_max", "backaction", "cross_terms"))
    if cross_terms:
        out.extend(_cross_term_problems(omega, g2, coupling, two_sided, cavity, drive_max))
    imprecision, dt = values["imprecision"], values["dt"]
    if imprecision > 0 and not math.isfinite(imprecision / dt):  # y = Q + sqrt(S/dt) xi_y = +-inf
        out.append(
            f"imprecision = {imprecision!r} with dt = {dt!r}: the signal's noise sqrt(imprecision/dt) xi_y "
            f"overflows; imprecision must be < dt * {sys.float_info.max:.4g} = {dt * sys.float_info.max:.4g}"
        )
    if coupling == "quadratic" and integrator == "exact" and backaction > 0:
        out.append(
            "backaction > 0 with coupling = 'quadratic' and integrator = 'exact': the backaction's "
            "response depends on the held spring; use integrator = 'rk4'"
        )
    if cavity:
        if not (_finite(kappa) and kappa > 0):
            out.append(f"kappa = {kappa!r}: must be finite and > 0 when cavity is on")
            return out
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
    # the drive's extremes: the intensity I acting on the membrane ranges over i_ext
    if cavity:
        i_ext = (0.0, (drive_max / kappa) ** 2)
    else:
        i_ext = (-drive_max if two_sided else 0.0, drive_max)
    for j, (w, gm) in enumerate(zip(omega, gamma)):
        if gm >= 2 * w:
            out.append(
                f"gamma[{j + 1}] = {gm!r}: must be < 2*omega[{j + 1}] = {2 * w!r} "
                "(the exact integrator assumes underdamped modes)"
            )
        # the softest spring reachable must stay underdamped: w (w + D) > gamma^2 / 4
        if coupling == "quadratic" and not cross_terms:
            d_min = min(2 * g2[j] * i for i in i_ext)
            if w * (w + d_min) <= gm**2 / 4:
                out.append(
                    f"g2[{j + 1}] = {g2[j]!r} with drive_max = {drive_max!r}: the spring "
                    f"w(w + 2 g2 I) must stay > gamma^2/4 over the drive range"
                )
    return out


def _cross_term_problems(omega, g2, coupling, two_sided, cavity, drive_max) -> list[str]:
    """What forbids the cross terms D = 2 I u u^T: another coupling, a negative g2_j, or a spring
    W + D that is not positive definite at the softest drive (by the matrix determinant lemma, for
    W = diag(w) > 0: 1 + 2 I sum_j u_j^2 / w_j > 0). Each value is in its own range."""
    if coupling != "quadratic":
        return [f"cross_terms = true with coupling = {coupling!r}: cross terms belong to the quadratic coupling"]
    out = [f"g2[{j + 1}] = {v!r}: must be >= 0 with cross_terms = true" for j, v in enumerate(g2) if v < 0]
    if out:
        return out
    i_min = 0.0 if cavity else (-drive_max if two_sided else 0.0)
    if 1 + 2 * i_min * sum(v / w for v, w in zip(g2, omega)) <= 0:
        out.append(
            f"cross_terms with drive_max = {drive_max!r}: the spring W + 2 I u u^T must stay positive "
            "definite over the drive range (1 + 2 I sum_j g2_j / w_j > 0)"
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


# ---------------------------------------------------------------------------- the membrane
@dataclass(frozen=True)
class MembraneSpec:
    """A rectangular membrane (sides Lx, Ly; uniform tension), the N lowest drum modes (m, n).

    Mode shapes phi_mn(x, y) = sin(m pi x) sin(n pi y) (x, y in units of Lx, Ly), frequencies
    omega_mn = sqrt(m^2 + (n a)^2) / sqrt(1 + a^2) [omega_1] with a = Lx / Ly, so the fundamental
    (1, 1) is 1. docs/theory.md, section 7, derives every formula; the fields' units are given here.
    """

    aspect: float = 1.0
    """a = Lx / Ly [1], > 0. 1 = square: the pairs (m, n), (n, m) are degenerate (dark modes)."""
    quality: float = 25000.0
    """Mechanical quality factor Q [1] (> 0.5): gamma_j = omega_j / Q (gamma_1 = 4e-5 by default)."""
    nbar1: float = 100.0
    """Thermal occupancy of the fundamental [quanta] (>= 0); one bath temperature: nbar_j = nbar1 / omega_j."""
    coupling: str = "linear"
    """'linear' (g_j = g0 phi_j(drive spot) z_j) or 'quadratic' (g2_j = g2_0 phi_j(drive spot)^2 z_j^2),
    z_j = (omega_1 / omega_j)^(1/2) with :attr:`zero_point` (else 1)."""
    g0: float = 0.5
    """Linear coupling at an antinode [omega_1 per intensity unit]."""
    g2_0: float = 1e-8
    """Quadratic coupling at an antinode [omega_1 per intensity unit]."""
    drive_x: float = 0.37
    """Drive spot x0 [Lx], in (0, 1)."""
    drive_y: float = 0.23
    """Drive spot y0 [Ly], in (0, 1)."""
    detect_x: float = -1.0
    """Detection spot [Lx] in (0, 1); -1: the drive spot (co-located detection)."""
    detect_y: float = -1.0
    """Detection spot [Ly] in (0, 1); -1: the drive spot."""
    disorder: float = 0.0
    """Relative rms frequency disorder epsilon [1], in [0, 0.1]: omega_j -> omega_j (1 + epsilon r_j),
    r_j standard normals of Python's random.Random(disorder_seed), then renormalised to omega_1 = 1.
    Splits degenerate pairs (mode shapes kept)."""
    disorder_seed: int = 0
    """Seed of the disorder draws (>= 0)."""
    zero_point: bool = True
    """Weigh mode j's coupling and detection by its zero-point amplitude relative to the fundamental's,
    z_j = x_zpf,j / x_zpf,1 = (omega_1 / omega_j)^(1/2) (equal modal masses: a uniform membrane's sine
    modes; in quanta units a force F couples to q_j through F x_zpf,j and the detector reads
    sum_j phi_j x_zpf,j q_j): g_j = g0 phi_j z_j, c_j = phi_j(detection spot) z_j, g2_j = g2_0 phi_j^2
    z_j^2. False: the mode shape at the spot alone (the weights before issue 35). docs/theory.md, section 7."""
    cross_terms: bool = True
    """Quadratic coupling: to the local displacement squared (sum_j phi_j q_j)^2 with its cross terms
    (true, what a membrane in the middle has) or the per-mode form sum_j phi_j^2 q_j^2 (false).
    docs/theory.md, section 7, has the measurement that makes the cross terms the default."""

    def problems(self) -> list[str]:
        out = []
        if not (_finite(self.aspect) and self.aspect > 0):
            out.append(f"membrane.aspect = {self.aspect!r}: must be finite and > 0")
        if not (_finite(self.quality) and self.quality > 0.5):
            out.append(f"membrane.quality = {self.quality!r}: must be finite and > 0.5 (underdamped)")
        if not (_finite(self.nbar1) and self.nbar1 >= 0):
            out.append(f"membrane.nbar1 = {self.nbar1!r}: must be finite and >= 0")
        if self.coupling not in COUPLINGS:
            out.append(f"membrane.coupling = {self.coupling!r}: must be one of {COUPLINGS}")
        for k in ("g0", "g2_0"):
            if not _finite(getattr(self, k)):
                out.append(f"membrane.{k} = {getattr(self, k)!r}: must be finite")
        for k in ("drive_x", "drive_y"):
            v = getattr(self, k)
            if not (_finite(v) and 0 < v < 1):
                out.append(f"membrane.{k} = {v!r}: must be in (0, 1)")
        for k in ("detect_x", "detect_y"):
            v = getattr(self, k)
            if not (_finite(v) and (0 < v < 1 or v == -1)):
                out.append(f"membrane.{k} = {v!r}: must be in (0, 1), or -1 (the drive spot)")
        if not (_finite(self.disorder) and 0 <= self.disorder <= 0.1):
            out.append(f"membrane.disorder = {self.disorder!r}: must be in [0, 0.1]")
        if not (isinstance(self.disorder_seed, int) and self.disorder_seed >= 0):
            out.append(f"membrane.disorder_seed = {self.disorder_seed!r}: must be an integer >= 0")
        for k in ("zero_point", "cross_terms"):
            if not isinstance(getattr(self, k), bool):
                out.append(f"membrane.{k} = {getattr(self, k)!r}: must be true or false")
        return out


def check_modes(modes, what: str = "modes") -> int:
    """``modes`` as an int in [1, MODES_MAX]; ValueError naming the limit otherwise."""
    if isinstance(modes, bool) or not isinstance(modes, int) or not 1 <= modes <= MODES_MAX:
        raise ValueError(f"{what} = {modes!r}: must be an integer in [1, {MODES_MAX}]")
    return modes


def membrane_modes(n: int, aspect: float = 1.0) -> list[tuple[int, int, float]]:
    """The n lowest modes (m, n_y, omega) of a membrane of aspect ratio a, omega_11 = 1, sorted by
    (omega, m, n_y) (the order of a degenerate pair: the smaller m first)."""
    check_modes(n)
    a = float(aspect)
    r = 2.0
    while True:  # radius holding at least n modes: m^2 + (k a)^2 <= r^2
        cand = [(m, k) for m in range(1, int(r) + 1) for k in range(1, int(r / a) + 1) if m * m + (k * a) ** 2 <= r * r]
        if len(cand) >= n:
            break
        r *= 1.5
    norm = math.sqrt(1 + a * a)
    out = sorted((math.sqrt(m * m + (k * a) ** 2) / norm, m, k) for m, k in cand)[:n]
    return [(m, k, w) for w, m, k in out]


def mode_shape(m: int, k: int, x: float, y: float) -> float:
    """phi_mk(x, y) = sin(m pi x) sin(k pi y) [1]."""
    return math.sin(m * math.pi * x) * math.sin(k * math.pi * y)


def membrane_plant(modes: int = 8, spec: MembraneSpec | None = None, **plant) -> PlantConfig:
    """The PlantConfig of ``modes`` membrane modes (:class:`MembraneSpec`; other PlantConfig keys
    in ``plant``). ValueError naming the key when a value is out of range."""
    import random

    spec = MembraneSpec() if spec is None else spec
    bad = spec.problems()
    if bad:
        raise ValueError("; ".join(bad))
    labels = membrane_modes(check_modes(modes), spec.aspect)
    w = [om for _, _, om in labels]
    if spec.disorder > 0:
        rnd = random.Random(spec.disorder_seed)
        w = [om * (1 + spec.disorder * rnd.gauss(0.0, 1.0)) for om in w]
        w = [om / w[0] for om in w]
    x0, y0 = spec.drive_x, spec.drive_y
    xd = x0 if spec.detect_x == -1 else spec.detect_x
    yd = y0 if spec.detect_y == -1 else spec.detect_y
    z = [math.sqrt(w[0] / om) if spec.zero_point else 1.0 for om in w]  # x_zpf,j / x_zpf,1
    phi = [mode_shape(m, k, x0, y0) * zj for (m, k, _), zj in zip(labels, z)]  # phi_j z_j
    kw = dict(
        omega=tuple(w),
        gamma=tuple(om / spec.quality for om in w),
        nbar=tuple(spec.nbar1 / om for om in w),
        coupling=spec.coupling,
        g=tuple(spec.g0 * f for f in phi) if spec.coupling == "linear" else (0.0,) * modes,
        g2=tuple(spec.g2_0 * f * f for f in phi) if spec.coupling == "quadratic" else (0.0,) * modes,
        detect=tuple(mode_shape(m, k, xd, yd) * zj for (m, k, _), zj in zip(labels, z)),
    )
    if spec.coupling == "quadratic" and spec.cross_terms:
        kw.update(cross_terms=True, g2_sign=tuple(-1.0 if f < 0 else 1.0 for f in phi))
    if spec.coupling == "quadratic":
        kw["drive_max"] = 0.05 / spec.g2_0 if spec.g2_0 else 10.0  # 2 g2_0 I_max = 0.1 at an antinode
    kw.update(plant)
    return PlantConfig(**kw)


#: number of modes of each preset's default (the FMU built without --modes)
PRESET_MODES = {name: cfg.n_modes for name, cfg in PRESETS.items()}
#: the presets whose plant is a function of the number of modes (any N in [1, MODES_MAX])
PRESET_FUNCTIONS: dict[str, Callable[[int], PlantConfig]] = {}


def register_preset(name: str, plant: PlantConfig | Callable[[int], PlantConfig], modes: int | None = None) -> None:
    """Add a plant preset (docs/extending.md): a :class:`PlantConfig` (a smaller N takes its first
    modes) or a function N -> PlantConfig (any N in [1, MODES_MAX]; ``modes``: its default N).
    ``optocool build-fmu --preset NAME`` and ``plant.preset = NAME`` then find it; its agent
    defaults, if any, are a row of ``optocool.config.PRESET_DEFAULTS``. ValueError when the name is
    taken or the plant is not one."""
    if not (isinstance(name, str) and name.isidentifier()):
        raise ValueError(f"preset name {name!r}: must be an identifier (it names FMU files)")
    if name in PRESETS:
        raise ValueError(f"preset {name!r} is already registered")
    if callable(plant) and not isinstance(plant, PlantConfig):
        n = check_modes(modes, "modes")
        PRESET_FUNCTIONS[name] = plant
        plant = plant(n)
    if not isinstance(plant, PlantConfig):
        raise ValueError(f"preset {name!r}: the plant must be a PlantConfig or a function of N giving one")
    PRESETS[name] = plant
    PRESET_MODES[name] = plant.n_modes


register_preset("membrane", membrane_plant, modes=8)


def preset_max_modes(name: str) -> int:
    """The most modes preset ``name`` has: its own for a fixed plant, MODES_MAX for a function of N."""
    return MODES_MAX if name in PRESET_FUNCTIONS else PRESET_MODES[name]


def preset_plant(name: str, modes: int | None = None, membrane: MembraneSpec | None = None) -> PlantConfig:
    """The plant of preset ``name`` with ``modes`` modes (None: the preset's own count).

    A preset that is a function of N (the membrane) has any number of modes (1..MODES_MAX); the
    others have their own (fewer give their first modes). ``membrane``: the membrane's parameters
    (preset 'membrane' only). ValueError naming the limit otherwise."""
    if name not in PRESETS:
        raise ValueError(f"preset = {name!r}: must be one of {sorted(PRESETS)}")
    if modes is None:
        modes = PRESET_MODES[name]
    check_modes(modes)
    if name == "membrane":
        return membrane_plant(modes, membrane)
    if membrane is not None:
        raise ValueError(f"membrane parameters given with preset = {name!r}: use preset = 'membrane'")
    if name in PRESET_FUNCTIONS:
        return PRESET_FUNCTIONS[name](modes)
    top = PRESET_MODES[name]
    if modes > top:
        raise ValueError(
            f"modes = {modes}: preset {name!r} has {top} mode(s), so modes must be in [1, {top}] "
            f"(preset 'membrane' has up to {MODES_MAX})"
        )
    return PRESETS[name].with_modes(modes)


def quantum_limited_detector(strength: float) -> tuple[float, float]:
    """(imprecision S, backaction S_F) of an ideal (efficiency 1) continuous measurement of Q at
    measurement strength k [omega_1]: S = 1 / (8 k), S_F = 2 k, so S S_F = 1/4, the quantum limit in
    these units ([q_j, p_j] = i, time 1/omega_1; docs/theory.md, section 8). ValueError unless k > 0."""
    if isinstance(strength, bool) or not (_finite(strength) and strength > 0):
        raise ValueError(f"measurement_strength = {strength!r}: must be finite and > 0")
    return 1.0 / (8.0 * strength), 2.0 * strength
