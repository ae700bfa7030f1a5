"""The FMI 2.0 co-simulation slave (pythonfmu): registration, validation, calls into the core.

The physics lives in :mod:`optocool_plant.core`; this module only exposes it through FMI.

Layout. Every Real variable lives in one flat float64 buffer indexed by its value reference, so
``fmi2GetReal``/``fmi2SetReal`` on thousands of variables are one NumPy gather/scatter each (no
per-variable Python getters). The number of modes N and the batch size B are fixed when the FMU is
built (``optocool build-fmu``); variables are named with FMI structured names, 1-based:
``q[b,j]``, ``xi[b,j,k]``.

Status of bad input (pythonfmu maps every Python exception to fmi2Fatal and ``do_step`` returning
False to fmi2Discard; it has no fmi2Error path):

=====================================================  =============================================
case                                                   result
=====================================================  =============================================
non-finite input (drive, xi) or drive out of range     logged (error) at setReal; next doStep
                                                       returns fmi2Discard, state unchanged
doStep with step <= 0 or non-finite                    fmi2Discard, logged, state unchanged
doStep at a time other than the FMU's current time     fmi2Discard, logged, state unchanged
out-of-range parameter or non-finite start state       logged; fmi2ExitInitializationMode -> fmi2Fatal
unknown string option (integrator, coupling, ...)      logged; fmi2ExitInitializationMode -> fmi2Fatal
setting a parameter after initialisation, an output,   logged; fmi2SetXXX -> fmi2Fatal
or an unknown value reference
=====================================================  =============================================
"""
from __future__ import annotations

import copy
import pickle

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, String

from . import core
from .params import (COUPLINGS, INITIAL_STATES, INTEGRATORS, NOISE_SOURCES, PRESETS, PlantConfig,
                     check_plant_values)

UNITS = {
    "omega_1": "frequency or rate in units of the first mode's frequency omega_1",
    "1/omega_1": "time in units of 1/omega_1",
    "quanta": "energy in quanta (hbar omega_j)",
    "1": "dimensionless",
    "intensity": "drive / intensity units (free space: I = drive; cavity: drive = input amplitude)",
}


def noise_generator(seed: int, noise_seed: float = 0.0) -> np.random.Generator:
    """The internal noise source (and thermal initial-state draw) of an instance.

    ``PCG64(seed)`` when ``noise_seed`` is 0 (its start value), else
    ``PCG64(SeedSequence([seed, u]))`` with u the IEEE-754 bits of ``noise_seed`` as an unsigned
    64-bit integer: every finite Real gives its own reproducible stream, so a host that can set
    only Real variables (fmugym) draws a fresh ``noise_seed`` per episode and gets fresh noise.
    """
    if noise_seed == 0.0:
        return np.random.Generator(np.random.PCG64(int(seed)))
    bits = int(np.array(float(noise_seed), dtype=np.float64).view(np.uint64))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), bits])))


def _names(prefix: str, *dims: int) -> list[str]:
    if len(dims) == 1:
        return [f"{prefix}[{i + 1}]" for i in range(dims[0])]
    idx = np.indices(dims).reshape(len(dims), -1).T + 1
    return [f"{prefix}[{','.join(map(str, row))}]" for row in idx]


class MembraneCavityBase(Fmi2Slave):
    """Membrane modes + optional cavity, B independent trajectories per instance."""

    #: set by the generated build script
    N_MODES = 4
    BATCH_SIZE = 1
    PRESET = "four_mode_linear"

    author = "optocool developers"
    license = "MIT"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        N, B = int(self.N_MODES), int(self.BATCH_SIZE)
        self.n, self.b = N, B
        preset = PRESETS[self.PRESET]
        if preset.n_modes < N:
            raise ValueError(f"preset {self.PRESET!r} has {preset.n_modes} modes, build asked for {N}")
        cfg = preset.with_modes(N)
        self.description = (f"optocool membrane-plus-cavity plant: {N} mode(s), batch {B} "
                            f"(start values: preset {self.PRESET}). Dimensionless units: time "
                            "1/omega_1, energy in quanta. Noise enters as inputs xi[b,j,k] "
                            "(standard normals) or from an internal seeded PCG64 source.")
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0e5, step_size=50.0)
        self._meta: dict[int, tuple[str, str | None]] = {}  # vr -> (unit, ...)
        self._slices: dict[str, slice] = {}
        reals: list[tuple] = []  # (name, start, causality, variability, initial, unit, description)

        def block(key, names, start, caus, var, init, unit, desc):
            a = len(reals)
            for nm, st in zip(names, np.broadcast_to(np.asarray(start, float), (len(names),))):
                reals.append((nm, float(st), caus, var, init, unit, desc))
            self._slices[key] = slice(a, len(reals))

        P, I, O = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output
        fixed, cont = Fmi2Variability.fixed, Fmi2Variability.continuous
        ex, calc = Fmi2Initial.exact, Fmi2Initial.calculated
        block("omega", _names("omega", N), cfg.omega, P, fixed, ex, "omega_1", "mode frequency w_j")
        block("gamma", _names("gamma", N), cfg.gamma, P, fixed, ex, "omega_1",
              "mechanical damping rate gamma_j (>= 0, < 2 w_j)")
        block("nbar", _names("nbar", N), cfg.nbar, P, fixed, ex, "quanta", "bath occupancy nbar_j (>= 0)")
        block("g", _names("g", N), cfg.g, P, fixed, ex, "omega_1",
              "linear coupling: force F_j = -g_j I per unit intensity")
        block("g2", _names("g2", N), cfg.g2, P, fixed, ex, "omega_1",
              "quadratic coupling: spring shift D_j = 2 g2_j I")
        block("kappa", ["kappa"], cfg.kappa, P, fixed, ex, "omega_1", "cavity amplitude decay rate (> 0)")
        block("drive_max", ["drive_max"], cfg.drive_max, P, fixed, ex, "intensity",
              "largest allowed |drive| (> 0)")
        block("dt", ["dt"], cfg.dt, P, fixed, ex, "1/omega_1",
              "largest RK4 drift step (rk4 integrator only; exact is exact for any step)")
        block("drive", _names("drive", B), 0.0, I, cont, None, "intensity",
              "drive held over the step: intensity (free space) or cavity input amplitude")
        block("xi", _names("xi", B, N, 2), 0.0, I, cont, None, "1",
              "standard-normal noise input for the step (used when noise_source = 'input')")
        block("q", _names("q", B, N), 0.0, O, cont, ex, "1", "mode position quadrature q_j (settable start)")
        block("p", _names("p", B, N), 0.0, O, cont, ex, "1", "mode momentum quadrature p_j (settable start)")
        block("alpha", _names("alpha", B), 0.0, O, cont, ex, "1", "cavity amplitude alpha (settable start)")
        block("Q", _names("Q", B), 0.0, O, cont, calc, "1", "collective position Q = sum_j q_j")
        block("Qdot", _names("Qdot", B), 0.0, O, cont, calc, "omega_1",
              "collective velocity Qdot = sum_j w_j p_j")
        block("energy", _names("energy", B, N), 0.0, O, cont, calc, "quanta",
              "mode energy E_j = (q_j^2 + p_j^2)/2")
        block("energy_total", _names("energy_total", B), 0.0, O, cont, calc, "quanta", "sum_j E_j")
        block("intensity", _names("intensity", B), 0.0, O, cont, calc, "intensity",
              "intensity I acting on the membrane at the end of the step")
        # last, so that the value references above stay as they were before it existed
        block("noise_seed", ["noise_seed"], 0.0, P, fixed, ex, "1",
              "Real-valued seed of the internal source for hosts that set only Reals: 0 = PCG64(seed); "
              "any other finite value x: PCG64(SeedSequence([seed, float64 bits of x]))")

        self._r = np.array([r[1] for r in reals], dtype=float)
        self._n_real = len(reals)
        for name, start, caus, var, init, unit, desc in reals:
            v = Real(name, start=start if init != calc else None, causality=caus, variability=var,
                     initial=init, description=desc, getter=_NOGET, setter=None)
            self.register_variable(v, nested=False)
            self._meta[v.value_reference] = unit
        # views
        s = self._slices
        self.q = self._r[s["q"]].reshape(B, N)
        self.p = self._r[s["p"]].reshape(B, N)
        self.alpha = self._r[s["alpha"]]
        self.drive = self._r[s["drive"]]
        self.xi = self._r[s["xi"]].reshape(B, N, 2)
        # settable masks: before initialisation / during stepping
        self._settable_init = np.zeros(self._n_real, bool)
        self._settable_step = np.zeros(self._n_real, bool)
        for k in ("omega", "gamma", "nbar", "g", "g2", "kappa", "drive_max", "dt", "q", "p", "alpha",
                  "noise_seed"):
            self._settable_init[s[k]] = True
        for k in ("drive", "xi"):
            self._settable_init[s[k]] = True
            self._settable_step[s[k]] = True

        # non-Real variables (pythonfmu's attribute mechanism)
        self.coupling = cfg.coupling
        self.integrator = cfg.integrator
        self.noise_source = "internal"
        self.initial_state = "start"
        self.cavity = cfg.cavity
        self.two_sided = cfg.two_sided
        self.rk4_substeps = cfg.rk4_substeps
        self.seed = 0
        self.n_modes = N
        self.batch_size = B
        self.core_hash = core.core_source_hash()
        self.register_variable(String("coupling", causality=P, variability=fixed, description=f"one of {COUPLINGS}"))
        self.register_variable(String("integrator", causality=P, variability=fixed, description=f"one of {INTEGRATORS}"))
        self.register_variable(String("noise_source", causality=P, variability=fixed,
                                      description=f"one of {NOISE_SOURCES}: inputs xi, internal PCG64(seed), or no noise"))
        self.register_variable(String("initial_state", causality=P, variability=fixed,
                                      description=f"one of {INITIAL_STATES}: start values of q, p, alpha or thermal draw from the internal source"))
        self.register_variable(Boolean("cavity", causality=P, variability=fixed, description="finite cavity alpha' = -kappa alpha + drive"))
        self.register_variable(Boolean("two_sided", causality=P, variability=fixed, description="allow negative drive (free space only)"))
        self.register_variable(Integer("rk4_substeps", causality=P, variability=fixed, description="RK4 sub-steps per dt (1..10000)"))
        self.register_variable(Integer("seed", causality=P, variability=fixed, description="seed of the internal PCG64 noise source"))
        self.register_variable(Integer("n_modes", causality=Fmi2Causality.local, variability=Fmi2Variability.constant, description="number of modes N (build-time)"))
        self.register_variable(Integer("batch_size", causality=Fmi2Causality.local, variability=Fmi2Variability.constant, description="trajectories per instance B (build-time)"))
        self.register_variable(String("core_hash", causality=Fmi2Causality.local, variability=Fmi2Variability.constant, description="hash of the physics sources this FMU was built from"))

        self._mode = "instantiated"
        self._time = 0.0
        self._dirty = True
        self._bad: dict[int, str] = {}  # vr -> message for non-finite / out-of-range values
        self._plant_cfg: PlantConfig | None = None
        self._solver = None
        self._rng = None

    # ------------------------------------------------------------------ FMI life cycle
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._time = float(start_time)

    def enter_initialization_mode(self):
        self._mode = "init"

    def exit_initialization_mode(self):
        problems = self._parameter_problems()
        if problems:
            for msg in problems:
                self.log(msg, Fmi2Status.error)
            raise ValueError("invalid parameters: " + "; ".join(problems))
        self._solver = core.make_solver(self._plant_cfg)
        self._rng = noise_generator(int(self.seed), float(self._r[self._slices["noise_seed"]][0]))
        if self.initial_state == "thermal":
            qq, pp = core.thermal_state(self._rng.standard_normal((self.b, self.n, 2)),
                                        core.stationary_energy(self._plant_cfg))
            self.q[...] = qq
            self.p[...] = pp
        self._mode = "step"
        self._dirty = True

    def _parameter_problems(self) -> list[str]:
        s, r = self._slices, self._r
        out = []
        for k, opts in (("coupling", COUPLINGS), ("integrator", INTEGRATORS),
                        ("noise_source", NOISE_SOURCES), ("initial_state", INITIAL_STATES)):
            if getattr(self, k) not in opts:
                out.append(f"{k} = {getattr(self, k)!r}: must be one of {opts}")
        if out:
            return out
        # .tolist(): Python floats, so messages read "gamma[1] = -1.0", not "np.float64(-1.0)"
        vals = dict(omega=tuple(r[s["omega"]].tolist()), gamma=tuple(r[s["gamma"]].tolist()),
                    nbar=tuple(r[s["nbar"]].tolist()), g=tuple(r[s["g"]].tolist()),
                    g2=tuple(r[s["g2"]].tolist()), coupling=self.coupling,
                    integrator=self.integrator, two_sided=bool(self.two_sided), cavity=bool(self.cavity),
                    kappa=float(r[s["kappa"]][0]), drive_max=float(r[s["drive_max"]][0]),
                    dt=float(r[s["dt"]][0]), rk4_substeps=int(self.rk4_substeps))
        out = check_plant_values(**vals)
        if not (isinstance(self.seed, int) and self.seed >= 0):
            out.append(f"seed = {self.seed!r}: must be an integer >= 0")
        if not np.isfinite(r[s["noise_seed"]][0]):
            out.append(f"noise_seed = {float(r[s['noise_seed']][0])!r}: must be finite")
        for k in ("q", "p", "alpha"):
            bad = ~np.isfinite(r[s[k]])
            if bad.any():
                out.append(f"{self.vars[s[k].start + int(np.flatnonzero(bad)[0])].name} = "
                           f"{float(r[s[k]][bad][0])!r}: start state must be finite")
        if not out:
            self._plant_cfg = PlantConfig(**vals)
        return out

    def do_step(self, current_time, step_size):
        if self._mode != "step":
            self.log("doStep called before fmi2ExitInitializationMode", Fmi2Status.error)
            return False
        if not (np.isfinite(step_size) and step_size > 0):
            self.log(f"communication step size = {step_size!r}: must be finite and > 0", Fmi2Status.error)
            return False
        if abs(current_time - self._time) > 1e-9 * max(1.0, abs(self._time)):
            self.log(f"doStep at t = {current_time!r}, but the FMU is at t = {self._time!r} "
                     "(mismatched communication point)", Fmi2Status.error)
            return False
        msg = self._input_problem()
        if msg:
            self.log(msg, Fmi2Status.error)
            return False
        if self.noise_source == "input":
            normals = self.xi
        elif self.noise_source == "internal":
            normals = self._rng.standard_normal((self.b, self.n, 2))
        else:
            normals = None
        qn, pn, an = self._solver.step(self.q, self.p, self.alpha, self.drive, normals, float(step_size))
        if not (np.isfinite(qn).all() and np.isfinite(pn).all() and np.isfinite(an).all()):
            self.log("the step produced a non-finite state (unstable step size for rk4?); "
                     "state left unchanged", Fmi2Status.error)
            return False
        self.q[...] = qn
        self.p[...] = pn
        self.alpha[...] = an
        self._time = current_time + step_size
        self._dirty = True
        return True

    def _input_problem(self) -> str | None:
        s, r = self._slices, self._r
        d = r[s["drive"]]
        cfg = self._plant_cfg
        ok = np.isfinite(d) & (d >= cfg.drive_min) & (d <= cfg.drive_max)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            return (f"{self.vars[s['drive'].start + i].name} = {float(d[i])!r}: must be finite and in "
                    f"[{cfg.drive_min!r}, {cfg.drive_max!r}]")
        if self.noise_source == "input":
            x = r[s["xi"]]
            fin = np.isfinite(x)
            if not fin.all():
                i = int(np.flatnonzero(~fin)[0])
                return f"{self.vars[s['xi'].start + i].name} = {float(x[i])!r}: noise input must be finite"
        return None

    # ------------------------------------------------------------------ vectorised get/set
    def _update_outputs(self):
        s, r = self._slices, self._r
        Q, Qd = core.observe(self.q, self.p, r[s["omega"]])
        r[s["Q"]] = Q
        r[s["Qdot"]] = Qd
        e = core.energy(self.q, self.p)
        r[s["energy"]] = e.ravel()
        r[s["energy_total"]] = e.sum(axis=1)
        r[s["intensity"]] = self.alpha ** 2 if self.cavity else self.drive
        self._dirty = False

    def _real_index(self, vrs) -> np.ndarray:
        idx = np.asarray(vrs, dtype=np.intp)
        if idx.size and (idx.min() < 0 or idx.max() >= self._n_real):
            bad = int(idx[(idx < 0) | (idx >= self._n_real)][0])
            msg = f"valueReference {bad} is not a Real variable of this FMU"
            self.log(msg, Fmi2Status.error)
            raise TypeError(msg)
        return idx

    def get_real(self, vrs):
        idx = self._real_index(vrs)
        if self._dirty:
            self._update_outputs()
        return self._r[idx].tolist()

    def set_real(self, vrs, values):
        idx = self._real_index(vrs)
        vals = np.asarray(values, dtype=float)
        allowed = self._settable_step if self._mode == "step" else self._settable_init
        ok = allowed[idx]
        if not ok.all():
            name = self.vars[int(idx[~ok][0])].name
            when = "after initialisation" if self._mode == "step" else "(it is calculated)"
            msg = f"{name} cannot be set {when}"
            self.log(msg, Fmi2Status.error)
            raise ValueError(msg)
        fin = np.isfinite(vals)
        if not fin.all():
            i = int(np.flatnonzero(~fin)[0])
            self.log(f"{self.vars[int(idx[i])].name} = {float(vals[i])!r}: must be finite "
                     "(the next doStep will refuse)", Fmi2Status.error)
        self._r[idx] = vals
        self._dirty = True

    # ------------------------------------------------------------------ FMU state (RNG included)
    def _get_fmu_state(self):
        return {
            "r": self._r.copy(),
            "attrs": {k: getattr(self, k) for k in ("coupling", "integrator", "noise_source",
                                                     "initial_state", "cavity", "two_sided",
                                                     "rk4_substeps", "seed")},
            "mode": self._mode,
            "time": self._time,
            "rng": None if self._rng is None else copy.deepcopy(self._rng.bit_generator.state),
            "cfg": self._plant_cfg,
        }

    def _set_fmu_state(self, state):
        self._r[...] = state["r"]
        for k, v in state["attrs"].items():
            setattr(self, k, v)
        self._mode = state["mode"]
        self._time = state["time"]
        self._plant_cfg = state["cfg"]
        self._solver = None if self._plant_cfg is None else core.make_solver(self._plant_cfg)
        if state["rng"] is None:
            self._rng = None
        else:
            self._rng = np.random.Generator(np.random.PCG64())
            self._rng.bit_generator.state = copy.deepcopy(state["rng"])
        self._dirty = True

    @staticmethod
    def _fmu_state_to_bytes(state) -> bytes:
        return pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)

    @staticmethod
    def _fmu_state_from_bytes(state: bytes):
        return pickle.loads(state)

    # ------------------------------------------------------------------ model description extras
    def to_xml(self, model_options=dict()):
        from xml.etree.ElementTree import Element, SubElement
        root = super().to_xml(model_options)
        # units on Real variables
        units = Element("UnitDefinitions")
        for u in UNITS:
            SubElement(units, "Unit", {"name": u})
        root.insert(1, units)  # right after <CoSimulation>
        mv = root.find("ModelVariables")
        calculated = []
        for i, sv in enumerate(mv.findall("ScalarVariable")):
            vr = int(sv.get("valueReference"))
            real = sv.find("Real")
            if real is not None and vr in self._meta:
                real.set("unit", self._meta[vr])
            if sv.get("causality") == "output" and sv.get("initial") == "calculated":
                calculated.append(i + 1)
        ms = root.find("ModelStructure")
        ini = SubElement(ms, "InitialUnknowns")
        for i in calculated:
            SubElement(ini, "Unknown", {"index": str(i)})
        return root


def _NOGET():  # Real getters are never called: get_real reads the flat buffer
    raise RuntimeError("Real variables are read through get_real")
