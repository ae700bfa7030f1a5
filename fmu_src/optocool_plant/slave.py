"""The FMI 2.0 co-simulation slave (pythonfmu): registration, validation, calls into the core.

The physics lives in :mod:`optocool_plant.core`; this module only exposes it through FMI.

Layout. Every Real variable lives in one flat float64 buffer indexed by its value reference, so
``fmi2GetReal``/``fmi2SetReal`` on thousands of variables are one NumPy gather/scatter each (no
per-variable Python getters). The number of modes N and the batch size B are fixed when the FMU is
built (``optocool build-fmu``); variables are named with FMI structured names, 1-based:
``q[b,j]``, ``xi[b,j,k]``.

Status of bad input. ``do_step`` returning False is fmi2Discard under both binaries; a Python
exception (a refusal below) is fmi2Error with optocool's native library (the default; the instance
then enters the error state, docs/native_fmi.md) and fmi2Fatal with pythonfmu's stock binary
(which has no fmi2Error path). After a refused step ``fmi2GetBooleanStatus(fmi2Terminated)`` is
true until a step is accepted (a master that retries discarded steps stops). Every reason goes to
the FMI logger; the stock binary calls it only when the host instantiated with ``loggingOn =
fmi2True`` (fmpy: ``--debug-logging``), the native one passes error messages whatever loggingOn
says. "Refuse" below is that exception:

=====================================================  =============================================
case                                                   result
=====================================================  =============================================
drive non-finite or out of range, or xi non-finite    next doStep returns fmi2Discard, logged,
with noise_source = 'input'                            state unchanged (a non-finite value is also
                                                       logged at setReal by the list path; a
                                                       non-finite xi with another noise source is
                                                       not used and not refused)
doStep with step <= 0 or non-finite                    fmi2Discard, logged, state unchanged
doStep at a time other than the FMU's current time     fmi2Discard, logged, state unchanged
doStep before initialisation or after fmi2Terminate    stock: fmi2Discard, logged; native: fmi2Error
                                                       from its state machine, logged; state unchanged
a step whose state or outputs would be non-finite      fmi2Discard, logged, state unchanged
(e.g. energy_total overflowing to inf)
out-of-range parameter, non-finite start state or      logged; fmi2ExitInitializationMode refused
a start state with non-finite outputs
unknown string option (integrator, coupling, ...)      logged; fmi2ExitInitializationMode refused
setting a parameter after initialisation (any type),  logged; fmi2SetXXX refused
an output, a constant, anything after fmi2Terminate,
or an unknown value reference
FMU state bytes that are malformed, changed (digest),  fmi2DeSerializeFMUstate refused, reason
of another build (core hash, N, B) or format           logged (native: the instance keeps its
                                                       state); nothing is executed
a state of another build given to fmi2SetFMUstate      logged; fmi2SetFMUstate refused
this build's code not the code that runs (another     fmi2Instantiate returns NULL, reason logged
build's optocool_plant already imported in the process)
=====================================================  =============================================

FMU state format (``fmi2SerializeFMUstate``): data only, never pickle. ``STATE_MAGIC``, then two
little-endian uint32 (format version ``STATE_VERSION``, length L of the header), an L-byte UTF-8
JSON header (core hash, N, B, number of Reals, life-cycle mode, time, the string/integer/boolean
parameters, the PCG64 state as integers), the flat float64 buffer of every Real variable
('<f8', by value reference) and a 32-byte BLAKE2b digest of all the bytes before it (a changed
bit anywhere is refused, as checkpoints' checksums do). Deserialising checks the digest, then
parses and checks every field; restoring a stepping
state re-validates its parameters and state like fmi2ExitInitializationMode does.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from pathlib import Path

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, String

from . import core
from .params import INITIAL_STATES, NOISE_SOURCES, PARAMETERS, Param, PlantConfig, preset_plant

#: the hash of the optocool_plant sources this process runs (read once, when the slave is imported)
RUNNING_CORE_HASH = core.core_source_hash()

STATE_MAGIC = b"optocool-fmu-state\n"
STATE_VERSION = 2
_STATE_HEAD = struct.Struct("<II")
#: bytes of the BLAKE2b digest that ends a serialised state (of every byte before it)
_STATE_DIGEST = 32
#: the slave's own parameters (the plant's are :data:`optocool_plant.params.PARAMETERS`)
OWN_PARAMETERS = {
    "noise_source": Param(
        fmu="string",
        rule="choice",
        choices=NOISE_SOURCES,
        description=f"one of {NOISE_SOURCES}: inputs xi, internal PCG64(seed), or no noise",
    ),
    "initial_state": Param(
        fmu="string",
        rule="choice",
        choices=INITIAL_STATES,
        description=f"one of {INITIAL_STATES}: start values of q, p, alpha or thermal draw from the internal source",
    ),
    "seed": Param(fmu="integer", description="seed of the internal PCG64 noise source"),
    "noise_seed": Param(
        fmu="real",
        rule="finite",
        description="Real-valued seed of the internal source for hosts that set only Reals: 0 = PCG64(seed); "
        "any other finite value x: PCG64(SeedSequence([seed, float64 bits of x]))",
    ),
}
#: the string / integer / boolean variables after the Reals, in value-reference order: parameters
#: (the plant's and the slave's own) and three build-time constants
OTHER_LAYOUT = (
    "coupling",
    "integrator",
    "noise_source",
    "initial_state",
    "cavity",
    "two_sided",
    "cross_terms",
    "rk4_substeps",
    "seed",
    "n_modes",
    "batch_size",
    "core_hash",
)
#: the build-time constants (after the parameters in OTHER_LAYOUT): type, description
_CONSTANTS = {
    "n_modes": (Integer, "number of modes N (build-time)"),
    "batch_size": (Integer, "trajectories per instance B (build-time)"),
    "core_hash": (String, "hash of the physics sources this FMU was built from"),
}
#: the non-Real parameters, held as attributes (pythonfmu's mechanism), with their Python types
_ATTR_TYPES = {
    k: p.python_type
    for k in OTHER_LAYOUT
    if (p := PARAMETERS.get(k) or OWN_PARAMETERS.get(k)) is not None and not p.real
}
_MODES = ("instantiated", "init", "step", "terminated")
_META_KEYS = {"core_hash", "n_modes", "batch_size", "n_real", "mode", "time", "attrs", "rng"}
_RNG_KEYS = {"bit_generator", "state", "has_uint32", "uinteger"}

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


def _names(prefix: str, *dims: int) -> tuple[str, tuple[int, ...]]:
    """A family of structured names, ``prefix[i,j,...]`` (1-based) over ``dims``: (prefix, dims)."""
    return prefix, tuple(int(d) for d in dims)


def _name(prefix: str, dims: tuple[int, ...], i: int) -> str:
    """The i-th (C order) name of the family (prefix, dims); a scalar (dims ()) is ``prefix``."""
    if not dims:
        return prefix
    idx = np.unravel_index(i, dims)
    return f"{prefix}[{','.join(str(int(k) + 1) for k in idx)}]"


#: the Real variables, block by block in value-reference order (a block added later goes last, so the
#: older value references stay): parameters (:data:`optocool_plant.params.PARAMETERS`,
#: :data:`OWN_PARAMETERS`) and the slave's inputs and outputs (:func:`_own_reals`)
REAL_LAYOUT = (
    "omega",
    "gamma",
    "nbar",
    "g",
    "g2",
    "kappa",
    "drive_max",
    "dt",
    "drive",
    "xi",
    "q",
    "p",
    "alpha",
    "Q",
    "Qdot",
    "energy",
    "energy_total",
    "intensity",
    "noise_seed",
    "detect",  # the detector (issue 24)
    "imprecision",
    "backaction",
    "xi_y",
    "xi_F",
    "y",
    "g2_sign",  # the quadratic coupling's cross terms (issue 24)
)


def _own_reals(N: int, B: int) -> dict[str, tuple]:
    """The inputs and outputs: key -> ((prefix, dims), start, causality, variability, initial, unit,
    description). State outputs (initial exact) are settable start values; the others calculated."""
    I, O, cont = Fmi2Causality.input, Fmi2Causality.output, Fmi2Variability.continuous
    ex, calc = Fmi2Initial.exact, Fmi2Initial.calculated
    return {
        "drive": (
            _names("drive", B),
            0.0,
            I,
            cont,
            None,
            "intensity",
            "drive held over the step: intensity (free space) or cavity input amplitude",
        ),
        "xi": (
            _names("xi", B, N, 2),
            0.0,
            I,
            cont,
            None,
            "1",
            "standard-normal noise input for the step (used when noise_source = 'input')",
        ),
        "q": (_names("q", B, N), 0.0, O, cont, ex, "1", "mode position quadrature q_j (settable start)"),
        "p": (_names("p", B, N), 0.0, O, cont, ex, "1", "mode momentum quadrature p_j (settable start)"),
        "alpha": (_names("alpha", B), 0.0, O, cont, ex, "1", "cavity amplitude alpha (settable start)"),
        "Q": (_names("Q", B), 0.0, O, cont, calc, "1", "collective position Q = sum_j q_j"),
        "Qdot": (_names("Qdot", B), 0.0, O, cont, calc, "omega_1", "collective velocity Qdot = sum_j w_j p_j"),
        "energy": (_names("energy", B, N), 0.0, O, cont, calc, "quanta", "mode energy E_j = (q_j^2 + p_j^2)/2"),
        "energy_total": (_names("energy_total", B), 0.0, O, cont, calc, "quanta", "sum_j E_j"),
        "intensity": (
            _names("intensity", B),
            0.0,
            O,
            cont,
            calc,
            "intensity",
            "intensity I acting on the membrane at the end of the step",
        ),
        "xi_y": (
            _names("xi_y", B),
            0.0,
            I,
            cont,
            None,
            "1",
            "standard normal of the detector's imprecision noise in the signal y after the step (noise_source = 'input')",
        ),
        "xi_F": (
            _names("xi_F", B, core.BACKACTION_NORMALS),
            0.0,
            I,
            cont,
            None,
            "1",
            "standard normals of the detector's backaction noise over the step (noise_source = 'input')",
        ),
        "y": (
            _names("y", B),
            0.0,
            O,
            cont,
            calc,
            "1",
            "detector signal y = Q + sqrt(imprecision/dt) xi_y, Q = sum_j c_j q_j",
        ),
    }


class _RealTable:
    """The Real variables of one slave class, by block: their start values, slices, and the
    pythonfmu Real objects made only when asked for (an error message names one; the model
    description, written at build time, asks for all). At B = 1000, N = 64 that is ~330 000
    variables: making them all took seconds at every fmi2Instantiate."""

    def __init__(self, blocks: list[tuple]):
        # blocks: (key, prefix, dims, start (n,), causality, variability, initial, unit, description)
        self.blocks = blocks
        sizes = [len(b[3]) for b in blocks]
        self.first = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.n = int(self.first[-1])
        self.starts = np.concatenate([b[3] for b in blocks]) if blocks else np.zeros(0)
        self.slices = {b[0]: slice(int(a), int(a + n)) for b, a, n in zip(blocks, self.first, sizes)}
        self._objs: dict[int, Real] = {}

    def _block(self, vr: int) -> int:
        return int(np.searchsorted(self.first, vr, side="right") - 1)

    def unit(self, vr: int) -> str:
        return self.blocks[self._block(vr)][7]

    def real(self, vr: int) -> Real:
        v = self._objs.get(vr)
        if v is None:
            k = self._block(vr)
            _, prefix, dims, start, caus, var, init, _, desc = self.blocks[k]
            i = vr - int(self.first[k])
            v = Real(
                _name(prefix, dims, i),
                start=float(start[i]) if init != Fmi2Initial.calculated else None,
                causality=caus,
                variability=var,
                initial=init,
                description=desc,
                getter=_NOGET,
                setter=None,
            )
            v.value_reference = vr
            self._objs[vr] = v
        return v


class _Variables(dict):
    """A slave's ``vars`` (value reference -> variable): the Reals 0..n_real-1 come from the class's
    :class:`_RealTable` on first use, the other variables are registered by pythonfmu as usual
    (their value references n_real, n_real + 1, ...: ``len`` counts the Reals)."""

    def __init__(self, table: _RealTable):
        super().__init__()
        self.table = table

    def __missing__(self, vr):
        if isinstance(vr, int) and 0 <= vr < self.table.n:
            return self.table.real(vr)
        raise KeyError(vr)

    def get(self, vr, default=None):
        try:
            return self[vr]
        except KeyError:
            return default

    def __contains__(self, vr):
        return (isinstance(vr, int) and 0 <= vr < self.table.n) or super().__contains__(vr)

    def __len__(self):
        return self.table.n + super().__len__()

    def __bool__(self):
        return len(self) > 0

    def keys(self):
        return list(range(len(self)))

    def __iter__(self):
        return iter(range(len(self)))

    def values(self):
        return [self[vr] for vr in range(len(self))]

    def items(self):
        return [(vr, self[vr]) for vr in range(len(self))]


class MembraneCavityBase(Fmi2Slave):
    """Membrane modes + optional cavity, B independent trajectories per instance."""

    #: set by the generated build script
    N_MODES = 4
    BATCH_SIZE = 1
    PRESET = "four_mode_linear"
    #: hash of the sources bundled into the FMU (set by the generated build script; None: not built)
    BUILD_CORE_HASH: str | None = None

    #: start values of the slave's own non-Real parameters (the plant's come from the preset)
    _noise_source_start = "internal"
    _initial_state_start = "start"
    _seed_start = 0

    author = "optocool developers"
    license = "MIT"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        built = type(self).BUILD_CORE_HASH
        if built is not None and built != RUNNING_CORE_HASH:
            # Python shares modules by name: another optocool FMU (or an installed optocool_plant)
            # imported first, so this FMU would run that build's physics under its own description.
            raise RuntimeError(
                f"this FMU was built from optocool_plant {built}, but the process already runs "
                f"optocool_plant {RUNNING_CORE_HASH} from {Path(core.__file__).parent} (another build "
                "imported first, Python shares modules by name, or those sources changed since): load "
                "FMUs of one build per process, or rebuild this FMU from the same sources"
            )
        N, B = int(self.N_MODES), int(self.BATCH_SIZE)
        self.n, self.b = N, B
        cfg = preset_plant(self.PRESET, N)
        self.description = (
            f"optocool membrane-plus-cavity plant: {N} mode(s), batch {B} "
            f"(start values: preset {self.PRESET}). Dimensionless units: time "
            "1/omega_1, energy in quanta. Noise enters as inputs xi[b,j,k] "
            "(standard normals) or from an internal seeded PCG64 source. Why a call "
            "failed is reported only through the FMI logger with loggingOn = true "
            "(fmpy simulate --debug-logging)."
        )
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0e5, step_size=50.0)
        # The Real variables depend only on the class (N_MODES, BATCH_SIZE, PRESET): their table and
        # pythonfmu Real objects are made once per class and registered by every instance (an
        # fmi2Reset makes a new instance: at B = 1000 that is 26 000 variables). The first instance
        # registers them (pythonfmu sets each value reference, to its index, once); later ones
        # enter the same objects into their own ``vars``. The objects hold no reference to an
        # instance (getter _NOGET, no setter).
        table = type(self).__dict__.get("_REAL_TABLE")
        if table is None:
            table = type(self)._REAL_TABLE = self._real_table(cfg, N, B)
        if self.vars:
            raise RuntimeError("the Reals must be the first variables registered")
        self.vars = _Variables(table)
        self._slices = dict(table.slices)
        self._table = table
        self._r = table.starts.copy()
        self._n_real = table.n
        # views
        s = self._slices
        self.q = self._r[s["q"]].reshape(B, N)
        self.p = self._r[s["p"]].reshape(B, N)
        self.alpha = self._r[s["alpha"]]
        self.drive = self._r[s["drive"]]
        self.xi = self._r[s["xi"]].reshape(B, N, 2)
        self.xi_F = self._r[s["xi_F"]].reshape(B, core.BACKACTION_NORMALS)
        self.xi_y = self._r[s["xi_y"]]
        # the imprecision normals the signal uses: xi_y (input) or the internal source's last draw
        self._xi_y_int = np.zeros(B)
        # the calculated outputs, written in place by _write_outputs; two sums tell whether all
        # are finite:
        self._out = {k: self._r[s[k]] for k in ("Q", "Qdot", "energy_total", "intensity", "y")}
        self._out["energy"] = self._r[s["energy"]].reshape(B, N)
        # Q, Qdot | energy | energy_total, intensity: energy_total finite means every energy is
        if not (s["Q"].stop == s["Qdot"].start and s["energy_total"].stop == s["intensity"].start):
            raise RuntimeError("the calculated outputs are not laid out as do_step expects")
        self._out_blocks = (
            self._r[s["Q"].start : s["Qdot"].stop],
            self._r[s["energy_total"].start : s["intensity"].stop],
        )
        # value ranges of the inputs for the native library's direct path (real_buffers): rows
        # [first vr, stop vr, lo, hi]; the drive's range is known from exit_initialization_mode on
        self._input_ranges = np.array([[s["drive"].start, s["drive"].stop, -math.inf, math.inf]])
        # settable masks, from the table (FMI 2.0, 4.2.2): before initialisation every parameter,
        # input and start value (initial exact); during stepping the inputs
        self._settable_init = np.zeros(self._n_real, bool)
        self._settable_step = np.zeros(self._n_real, bool)
        for key, _, _, _, caus, _, init, _, _ in table.blocks:
            self._settable_init[s[key]] = caus == Fmi2Causality.input or init == Fmi2Initial.exact
            self._settable_step[s[key]] = caus == Fmi2Causality.input

        # non-Real variables (pythonfmu's attribute mechanism), in OTHER_LAYOUT order
        for key in _ATTR_TYPES:
            setattr(self, key, getattr(cfg, key) if key in PARAMETERS else getattr(self, f"_{key}_start"))
        self.n_modes = N
        self.batch_size = B
        self.core_hash = built or RUNNING_CORE_HASH
        kinds = {"string": String, "boolean": Boolean, "integer": Integer}
        for key in OTHER_LAYOUT:
            par = PARAMETERS.get(key) or OWN_PARAMETERS.get(key)
            if par is not None:
                var = kinds[par.fmu](
                    key,
                    causality=Fmi2Causality.parameter,
                    variability=Fmi2Variability.fixed,
                    description=par.description,
                )
            else:
                typ, desc = _CONSTANTS[key]
                var = typ(key, causality=Fmi2Causality.local, variability=Fmi2Variability.constant, description=desc)
            self.register_variable(var)

        self._mode = "instantiated"
        self._time = 0.0
        #: False when every calculated output in the Real buffer belongs to the current state and
        #: inputs; True (or "observation": only Q and Qdot are) after a set or a refused step. The
        #: native library reads and sets it (docs/native_fmi.md, the direct path).
        self.outputs_stale = True
        # True once do_step found every input valid (drive finite and in range, noise finite) and
        # only the native library's direct path, which writes only values valid by real_buffers()'s
        # ranges, wrote inputs since; every other write clears it
        self._inputs_checked = False
        #: why the last doStep was refused (fmi2Discard), None after an accepted step or a reset:
        #: the native library reports fmi2Terminated = true while it is set (FMI 2.0, 4.2.3)
        self.step_refused: str | None = None
        self._plant_cfg: PlantConfig | None = None
        self._solver = None
        self._rng = None

    def _real_table(self, cfg: PlantConfig, N: int, B: int) -> _RealTable:
        """The Reals, block by block in :data:`REAL_LAYOUT` order (:class:`_RealTable`): a parameter
        from its :class:`Param` (a fixed parameter, start value from ``cfg``), the slave's own
        inputs and outputs from :func:`_own_reals`."""
        P, fixed, ex = Fmi2Causality.parameter, Fmi2Variability.fixed, Fmi2Initial.exact
        own = _own_reals(N, B)
        blocks: list[tuple] = []
        for key in REAL_LAYOUT:
            par = PARAMETERS.get(key) or OWN_PARAMETERS.get(key)
            if par is not None:
                names = _names(key, N) if par.fmu == "per_mode" else _names(key)
                start = getattr(cfg, key) if key in PARAMETERS else 0.0
                row = (names, start, P, fixed, ex, par.unit, par.description)
            else:
                row = own[key]
            (prefix, dims), start, caus, var, init, unit, desc = row
            st = np.array(np.broadcast_to(np.asarray(start, float), (math.prod(dims),)))
            blocks.append((key, prefix, dims, st, caus, var, init, unit, desc))
        return _RealTable(blocks)

    # ------------------------------------------------------------------ FMI life cycle
    def _refuse(self, msg: str, exc=ValueError):
        """Log ``msg`` as an error and raise (pythonfmu turns the exception into fmi2Fatal)."""
        self.log(msg, Fmi2Status.error)
        raise exc(msg)

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        if not np.isfinite(start_time):
            self._refuse(f"start time = {start_time!r}: must be finite")
        self._time = float(start_time)

    def enter_initialization_mode(self):
        if self._mode != "instantiated":
            self._refuse(
                f"fmi2EnterInitializationMode called in mode {self._mode!r} (allowed only "
                "after fmi2Instantiate or fmi2Reset)"
            )
        self._mode = "init"

    def exit_initialization_mode(self):
        if self._mode != "init":
            self._refuse(
                f"fmi2ExitInitializationMode called in mode {self._mode!r} (allowed only "
                "after fmi2EnterInitializationMode)"
            )
        attrs = {k: getattr(self, k) for k in _ATTR_TYPES}
        problems, cfg = self._parameter_problems(self._r, attrs)
        if problems:
            for msg in problems:
                self.log(msg, Fmi2Status.error)
            raise ValueError("invalid parameters: " + "; ".join(problems))
        self._plant_cfg = cfg
        self._set_input_ranges(cfg)
        self._solver = core.make_solver(cfg)
        self._rng = noise_generator(int(self.seed), float(self._r[self._slices["noise_seed"]][0]))
        if self.initial_state == "thermal":
            qq, pp = core.thermal_state(self._rng.standard_normal((self.b, self.n, 2)), core.stationary_energy(cfg))
            self.q[...] = qq
            self.p[...] = pp
        if self.noise_source == "internal" and cfg.imprecision > 0:
            self._xi_y_int[...] = self._rng.standard_normal(self.b)  # the signal's noise at the start
        bad = self._nonfinite_outputs(self._outputs(self.q, self.p, self.alpha, self._r, cfg.cavity), cfg.cavity)
        if bad:
            self._refuse(f"the start state gives {bad}: the start state's outputs must be finite")
        self._mode = "step"
        self.outputs_stale = True

    def terminate(self):
        self._mode = "terminated"

    def _parameter_problems(self, r: np.ndarray, attrs: dict) -> tuple[list[str], PlantConfig | None]:
        """Every problem of the parameters and start state in buffer ``r`` with the string/integer/
        boolean parameters ``attrs``, and the plant configuration when there is none."""
        s = self._slices
        out = [m for k in ("noise_source", "initial_state") if (m := OWN_PARAMETERS[k].problem(k, attrs[k]))]
        # .tolist(): Python floats, so messages read "gamma[1] = -1.0", not "np.float64(-1.0)"
        vals = {
            k: tuple(r[s[k]].tolist())
            if par.fmu == "per_mode"
            else float(r[s[k]][0])
            if par.real
            else par.python_type(attrs[k])
            for k, par in PARAMETERS.items()
        }
        cfg, problems = PlantConfig.from_values(vals)
        out += problems
        seed = attrs["seed"]
        if not (isinstance(seed, int) and seed >= 0):
            out.append(f"seed = {seed!r}: must be an integer >= 0")
        if msg := OWN_PARAMETERS["noise_seed"].problem("noise_seed", float(r[s["noise_seed"]][0])):
            out.append(msg)
        for k in ("q", "p", "alpha"):
            bad = ~np.isfinite(r[s[k]])
            if bad.any():
                out.append(
                    f"{self.vars[s[k].start + int(np.flatnonzero(bad)[0])].name} = "
                    f"{float(r[s[k]][bad][0])!r}: start state must be finite"
                )
        return out, (None if out else cfg)

    def do_step(self, current_time, step_size):
        # one chained comparison per condition on the hot path; the reasons are written out below
        if (
            self._mode != "step"
            or not 0.0 < step_size < math.inf
            or not abs(current_time - self._time) <= 1e-9 * max(1.0, abs(self._time))  # NaN: refused
        ):
            return self._refuse_step(self._step_refusal(current_time, step_size))
        if not self._inputs_checked:
            msg = self._input_problem()
            if msg:
                return self._refuse_step(msg)
            self._inputs_checked = True
        cfg = self._plant_cfg
        backaction = None
        if cfg.backaction > 0:
            msg = self._solver.backaction_problem(float(step_size))
            if msg:
                return self._refuse_step(msg)
        if self.noise_source == "input":
            normals = self.xi
            backaction = self.xi_F
        elif self.noise_source == "internal":
            normals = self._rng.standard_normal((self.b, self.n, 2))
            # the detector's normals after the thermal ones, drawn only when used (so a plant without
            # detector noise draws exactly the stream it always did)
            if cfg.backaction > 0:
                backaction = self._rng.standard_normal((self.b, core.BACKACTION_NORMALS))
            if cfg.imprecision > 0:
                xi_y_before = self._xi_y_int.copy()
                self._xi_y_int[...] = self._rng.standard_normal(self.b)
        else:
            normals = None
        qn, pn, an = self._solver.step(self.q, self.p, self.alpha, self.drive, normals, float(step_size), backaction)
        cavity = cfg.cavity
        # the outputs go straight into the Real buffer, marked stale until the step is accepted (a
        # refused or failed step leaves them to be recomputed from the unchanged state when read)
        self.outputs_stale = True
        self._write_outputs(qn, pn, an, self._r, cavity, self._out)
        b1, b2 = self._out_blocks
        if not math.isfinite(np.add.reduce(b1) + np.add.reduce(b2)):  # fast path: every output finite
            bad = self._nonfinite_outputs(self._out, cavity)
            if bad:
                if self.noise_source == "internal" and cfg.imprecision > 0:
                    self._xi_y_int[...] = xi_y_before  # the refused step draws nothing
                return self._refuse_step(
                    f"the step from t = {current_time!r} by {step_size!r} gave {bad} (state or "
                    "outputs overflow: a drive or parameter too large, or an unstable rk4 step); "
                    "state left unchanged"
                )
        self.q[...] = qn
        self.p[...] = pn
        if an is not self.alpha:
            self.alpha[...] = an
        self.outputs_stale = False
        self._time = current_time + step_size
        self.step_refused = None
        return True

    def _refuse_step(self, msg: str) -> bool:
        """Log why a doStep is refused (fmi2Discard, state unchanged) and keep the reason: the
        native library then reports fmi2Terminated = true (fmi2GetBooleanStatus) with it, so a
        master that retries a discarded step (fmpy) stops instead of retrying forever."""
        self.log(msg, Fmi2Status.error)
        self.step_refused = msg
        return False

    def _step_refusal(self, current_time, step_size) -> str:
        """Why do_step refuses a call before looking at the inputs."""
        if self._mode != "step":
            when = "after fmi2Terminate" if self._mode == "terminated" else "before fmi2ExitInitializationMode"
            return f"doStep called {when}"
        if not (np.isfinite(step_size) and step_size > 0):
            return f"communication step size = {step_size!r}: must be finite and > 0"
        return f"doStep at t = {current_time!r}, but the FMU is at t = {self._time!r} (mismatched communication point)"

    def _input_problem(self) -> str | None:
        s, r = self._slices, self._r
        d = r[s["drive"]]
        cfg = self._plant_cfg
        # the noise inputs in use: xi, and the detector's xi_y, xi_F (one block: adjacent)
        noise = ()
        if self.noise_source == "input":
            noise = (r[s["xi"]], r[s["xi_y"].start : s["xi_F"].stop]) if cfg.detector_noise else (r[s["xi"]],)
        # fast path: min/max propagate NaN (a comparison with NaN is False), a finite sum means
        # finite values; anything else is located exactly below
        if (
            cfg.drive_min <= np.minimum.reduce(d)
            and np.maximum.reduce(d) <= cfg.drive_max
            and all(math.isfinite(np.add.reduce(x)) for x in noise)
        ):
            return None
        ok = np.isfinite(d) & (d >= cfg.drive_min) & (d <= cfg.drive_max)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            return (
                f"{self.vars[s['drive'].start + i].name} = {float(d[i])!r}: must be finite and in "
                f"[{cfg.drive_min!r}, {cfg.drive_max!r}]"
            )
        for x, start in zip(noise, (s["xi"].start, s["xi_y"].start)):
            fin = np.isfinite(x)
            if not fin.all():
                i = int(np.flatnonzero(~fin)[0])
                return f"{self.vars[start + i].name} = {float(x[i])!r}: noise input must be finite"
        return None

    # ------------------------------------------------------------------ outputs
    def _write_outputs(self, q, p, alpha, r, cavity: bool, out: dict[str, np.ndarray]) -> None:
        """The calculated outputs of state (q, p, alpha) with the parameters and drive in ``r``,
        written into ``out`` (name -> array: Q, Qdot, energy_total, intensity (B,), energy (B, N))."""
        s = self._slices
        core.observe(q, p, r[s["omega"]], out=(out["Q"], out["Qdot"]), detect=r[s["detect"]])
        self._write_signal(r, out)
        core.total_energy(core.energy(q, p, out=out["energy"]), out=out["energy_total"])
        if cavity:
            np.multiply(alpha, alpha, out=out["intensity"])
        else:
            np.copyto(out["intensity"], r[s["drive"]])

    def _outputs(self, q, p, alpha, r, cavity: bool) -> dict[str, np.ndarray]:
        """The calculated outputs of state (q, p, alpha) as new arrays (see :meth:`_write_outputs`)."""
        B, N = self.b, self.n
        out = {k: np.empty(B) for k in ("Q", "Qdot", "energy_total", "intensity", "y")}
        out["energy"] = np.empty((B, N))
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is checked by the callers
            self._write_outputs(q, p, alpha, r, cavity, out)
        return out

    def _nonfinite_outputs(self, outs, cavity: bool) -> str | None:
        """'name = value' of the first non-finite state-derived output, None when all are finite.

        energy_total finite implies every q, p and energy finite; intensity = alpha^2 with a
        cavity covers alpha (without a cavity the intensity is the drive, an input checked before)."""
        keys = ("energy_total", "Q", "Qdot") + (("intensity",) if cavity else ())
        if math.isfinite(sum([np.add.reduce(outs[k]) for k in keys])):  # fast path: all finite
            return None
        for k in keys:
            v = outs[k]
            fin = np.isfinite(v)
            if not fin.all():
                i = int(np.flatnonzero(~fin)[0])
                return f"{self.vars[self._slices[k].start + i].name} = {float(v[i])!r}"
        return None

    def _update_outputs(self):
        self._write_outputs(self.q, self.p, self.alpha, self._r, bool(self.cavity), self._out)
        self.outputs_stale = False

    # ------------------------------------------------------------------ vectorised get/set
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
        if self.outputs_stale:
            self._update_outputs()
        return self._r[idx].tolist()

    def set_real(self, vrs, values):
        idx = self._real_index(vrs)
        vals = np.asarray(values, dtype=float)
        if not idx.size:
            return
        if self._mode == "terminated":
            self._refuse(f"{self.vars[int(idx[0])].name} cannot be set after fmi2Terminate (fmi2Reset first)")
        allowed = self._settable_step if self._mode == "step" else self._settable_init
        ok = allowed[idx]
        if not ok.all():
            name = self.vars[int(idx[~ok][0])].name
            when = "after initialisation" if self._mode == "step" else "(it is calculated)"
            self._refuse(f"{name} cannot be set {when}")
        fin = np.isfinite(vals)
        if not fin.all():
            i = int(np.flatnonzero(~fin)[0])
            self.log(
                f"{self.vars[int(idx[i])].name} = {float(vals[i])!r}: must be finite (a doStep that uses it is refused)",
                Fmi2Status.error,
            )
        self._r[idx] = vals
        self.outputs_stale = True
        self._inputs_checked = False

    def _check_settable(self, vrs):
        """Integer/Boolean/String variables: parameters only, and only before initialisation."""
        for vr in vrs:
            v = self.vars.get(int(vr))
            if v is None:
                self._refuse(f"valueReference {vr} is not a variable of this FMU", TypeError)
            if v.causality != Fmi2Causality.parameter:
                self._refuse(f"{v.name} cannot be set (it is a {v.variability.name} {v.causality.name})")
            if self._mode in ("step", "terminated"):
                when = "after fmi2Terminate" if self._mode == "terminated" else "after initialisation"
                self._refuse(f"{v.name} cannot be set {when}")

    def set_integer(self, vrs, values):
        self._check_settable(vrs)
        super().set_integer(vrs, values)

    def set_boolean(self, vrs, values):
        self._check_settable(vrs)
        super().set_boolean(vrs, values)

    def set_string(self, vrs, values):
        self._check_settable(vrs)
        super().set_string(vrs, values)

    # ------------------------------------------------------------------ buffer path (native binary)
    # optocool's native FMI library (optocool_plant/native/optocool_fmi2.c) calls these two with
    # memoryviews over the host's C arrays (docs/native_fmi.md): vrs holds uint32 value references,
    # values/out float64s. Neither may be kept after the call returns (the library releases the
    # views and refuses the instance if an export survives). Hosts pass the same reference arrays
    # step after step, so the checked index of the last array per direction is kept (a copy) and
    # reused when the next array is equal; a contiguous run of references becomes a slice.
    def real_buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(every Real by value reference (float64), settable before/while stepping (bool, each),
        input ranges (k, 4) float64 rows [first vr, stop vr, lo, hi]).

        For the native library's direct path (docs/native_fmi.md): it copies values between the
        host's arrays and the first array itself when a call needs nothing else (a set of
        settable, finite values within their ranges, after which it sets ``outputs_stale =
        True``; a get while ``outputs_stale is False``) and calls the buffer methods below
        otherwise. The four arrays are this instance's own, never replaced (only written in
        place), for its whole life."""
        return self._r, self._settable_init, self._settable_step, self._input_ranges

    def _set_input_ranges(self, cfg: PlantConfig | None):
        """The drive's allowed range for the direct path (any value before the parameters are
        known); the inputs are re-checked at the next step."""
        self._input_ranges[0, 2:] = (cfg.drive_min, cfg.drive_max) if cfg is not None else (-math.inf, math.inf)
        self._inputs_checked = False

    def _update_observation(self):
        s, r = self._slices, self._r
        core.observe(self.q, self.p, r[s["omega"]], out=(self._out["Q"], self._out["Qdot"]), detect=r[s["detect"]])
        self._write_signal(r, self._out)

    def _write_signal(self, r, out):
        """y from out["Q"] and the imprecision normals in use (input xi_y, or the internal draw)."""
        s = self._slices
        xi_y = r[s["xi_y"]] if self.noise_source == "input" else self._xi_y_int
        dt = float(r[s["dt"]][0])
        imp = float(r[s["imprecision"]][0])
        core.signal(out["Q"], xi_y, imp if self.noise_source != "off" else 0.0, dt, out=out["y"])

    def _buffer_plan(self, kind: str, v: np.ndarray):
        """(index or slice, only Q/Qdot?) for the reference array v, cached per direction."""
        key = v.tobytes()  # a few hundred bytes: comparing them is cheaper than array_equal
        plan = self.__dict__.get("_plans", {}).get(kind)
        if plan is not None and plan[0] == key:
            return plan
        idx = self._real_index(v)
        at = idx[0] if idx.size else 0
        where = (
            slice(at, at + idx.size)
            if idx.size and idx[-1] - at + 1 == idx.size and np.array_equal(idx, np.arange(at, at + idx.size))
            else idx
        )
        s = self._slices
        obs_only = bool(idx.size) and bool(
            np.all(
                ((idx >= s["Q"].start) & (idx < s["Q"].stop))
                | ((idx >= s["Qdot"].start) & (idx < s["Qdot"].stop))
                | ((idx >= s["y"].start) & (idx < s["y"].stop))
            )
        )
        plan = (key, where, obs_only, {})  # {} : mode -> settable (filled by set_real_buffer)
        self.__dict__.setdefault("_plans", {})[kind] = plan
        return plan

    def set_real_buffer(self, vrs, values):
        """fmi2SetReal from buffers: same checks and effect as :meth:`set_real`, no per-value objects."""
        v = np.frombuffer(vrs, dtype=np.uint32)
        vals = np.frombuffer(values, dtype=np.float64)
        plan = self._buffer_plan("set", v)
        settable = plan[3]
        # a finite sum means finite values (an overflowing sum of finite ones takes the full path)
        if settable.get(self._mode) and math.isfinite(np.add.reduce(vals)):
            self._r[plan[1]] = vals
            self.outputs_stale = True
            self._inputs_checked = False  # finite, but the drive range is do_step's to check
            return
        self.set_real(v, vals)  # first use in this mode, or non-finite values: the full checks
        settable[self._mode] = True

    def get_real_buffer(self, vrs, out):
        """fmi2GetReal into a writable buffer: one gather (or slice copy) from the flat Real buffer.
        Only Q/Qdot asked for after a step: only those are computed (``outputs_stale`` then holds the
        truthy marker "observation", so any other read still updates every output)."""
        plan = self._buffer_plan("get", np.frombuffer(vrs, dtype=np.uint32))
        if self.outputs_stale:
            if not plan[2]:
                self._update_outputs()
            elif self.outputs_stale is True:
                self._update_observation()
                self.outputs_stale = "observation"
        dest = np.frombuffer(out, dtype=np.float64)
        if isinstance(plan[1], slice):
            dest[:] = self._r[plan[1]]
        else:
            np.take(self._r, plan[1], out=dest)

    # ------------------------------------------------------------------ FMU state (RNG included)
    def _get_fmu_state(self):
        rng = None if self._rng is None else self._rng.bit_generator.state
        meta = {
            "core_hash": self.core_hash,
            "n_modes": self.n,
            "batch_size": self.b,
            "n_real": self._n_real,
            "mode": self._mode,
            "time": self._time,
            "attrs": {k: getattr(self, k) for k in _ATTR_TYPES},
            "rng": None
            if rng is None
            else {
                "bit_generator": rng["bit_generator"],
                "state": dict(rng["state"]),
                "has_uint32": int(rng["has_uint32"]),
                "uinteger": int(rng["uinteger"]),
            },
        }
        return {"meta": meta, "r": self._r.copy()}

    def _set_fmu_state(self, state):
        try:
            meta, r = state["meta"], state["r"]
            check_state_meta(meta, self.n, self.b, self.core_hash)
            if not (isinstance(r, np.ndarray) and r.dtype == np.float64 and r.shape == (self._n_real,)):
                raise ValueError(f"the state holds {getattr(r, 'shape', '?')} Reals, this FMU has {self._n_real}")
            if meta["n_real"] != self._n_real:
                raise ValueError(f"n_real = {meta['n_real']!r}, this FMU has {self._n_real} Reals")
            cfg = None
            if meta["mode"] in ("step", "terminated"):
                problems, cfg = self._parameter_problems(r, meta["attrs"])
                if not problems:
                    s = self._slices
                    bad = self._nonfinite_outputs(
                        self._outputs(
                            r[s["q"]].reshape(self.b, self.n),
                            r[s["p"]].reshape(self.b, self.n),
                            r[s["alpha"]],
                            r,
                            cfg.cavity,
                        ),
                        cfg.cavity,
                    )
                    problems = [f"the state gives {bad}"] if bad else []
                if problems:
                    raise ValueError("; ".join(problems))
                if meta["rng"] is None:
                    raise ValueError("a stepping state needs the PCG64 state (rng)")
        except (KeyError, TypeError, ValueError) as e:
            self._refuse(f"FMU state rejected: {e}")
        self._r[...] = r
        for k, v in meta["attrs"].items():
            setattr(self, k, v)
        self._mode = meta["mode"]
        self._time = float(meta["time"])
        self._plant_cfg = cfg
        self._set_input_ranges(cfg)
        self.step_refused = None
        self._solver = None if cfg is None else core.make_solver(cfg)
        if meta["rng"] is None:
            self._rng = None
        else:
            self._rng = np.random.Generator(np.random.PCG64())
            self._rng.bit_generator.state = {
                "bit_generator": "PCG64",
                "state": dict(meta["rng"]["state"]),
                "has_uint32": meta["rng"]["has_uint32"],
                "uinteger": meta["rng"]["uinteger"],
            }
        self.outputs_stale = True

    @classmethod
    def _fmu_state_to_bytes(cls, state) -> bytes:
        head = json.dumps(state["meta"], allow_nan=False, sort_keys=True).encode("utf-8")
        data = (
            STATE_MAGIC
            + _STATE_HEAD.pack(STATE_VERSION, len(head))
            + head
            + np.ascontiguousarray(state["r"], dtype="<f8").tobytes()
        )
        return data + hashlib.blake2b(data, digest_size=_STATE_DIGEST).digest()

    @classmethod
    def _fmu_state_from_bytes(cls, data: bytes):
        """Parse serialised FMU state bytes (data only); ValueError naming what is wrong."""
        return parse_state_bytes(data, int(cls.N_MODES), int(cls.BATCH_SIZE), cls.BUILD_CORE_HASH or RUNNING_CORE_HASH)

    # ------------------------------------------------------------------ model description extras
    def to_xml(self, model_options=dict()):  # noqa: B006 (pythonfmu's signature; never mutated here)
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
            if real is not None and vr < self._n_real:
                real.set("unit", self._table.unit(vr))
            if sv.get("causality") == "output" and sv.get("initial") == "calculated":
                calculated.append(i + 1)
        ms = root.find("ModelStructure")
        ini = SubElement(ms, "InitialUnknowns")
        for i in calculated:
            SubElement(ini, "Unknown", {"index": str(i)})
        return root


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_state_meta(meta, n_modes: int, batch: int, core_hash: str) -> None:
    """Check the header of an FMU state (types, ranges, and that it belongs to this build).

    Raises ValueError (or KeyError/TypeError for a wrong structure) naming the first problem."""
    if not isinstance(meta, dict) or set(meta) != _META_KEYS:
        raise ValueError(
            f"header keys {sorted(meta) if isinstance(meta, dict) else type(meta).__name__}, "
            f"expected {sorted(_META_KEYS)}"
        )
    if meta["core_hash"] != core_hash:
        raise ValueError(
            f"it was saved by an FMU built from optocool_plant {meta['core_hash']!r}, "
            f"this FMU is built from {core_hash!r}"
        )
    for k, want in (("n_modes", n_modes), ("batch_size", batch)):
        if meta[k] != want or not _is_int(meta[k]):
            raise ValueError(f"{k} = {meta[k]!r}, this FMU has {want}")
    if not _is_int(meta["n_real"]) or meta["n_real"] < 0:
        raise ValueError(f"n_real = {meta['n_real']!r}: must be an integer >= 0")
    if meta["mode"] not in _MODES:
        raise ValueError(f"mode = {meta['mode']!r}: must be one of {_MODES}")
    t = meta["time"]
    if not (isinstance(t, (int, float)) and not isinstance(t, bool) and np.isfinite(t)):
        raise ValueError(f"time = {t!r}: must be a finite number")
    attrs = meta["attrs"]
    if not isinstance(attrs, dict) or set(attrs) != set(_ATTR_TYPES):
        raise ValueError(f"attrs must have exactly the keys {sorted(_ATTR_TYPES)}")
    for k, typ in _ATTR_TYPES.items():
        v = attrs[k]
        if type(v) is not typ:
            raise ValueError(f"attrs.{k} = {v!r}: must be of type {typ.__name__}")
    rng = meta["rng"]
    if rng is not None:
        if not isinstance(rng, dict) or set(rng) != _RNG_KEYS or rng["bit_generator"] != "PCG64":
            raise ValueError("rng: must be a PCG64 state {bit_generator, state, has_uint32, uinteger}")
        st = rng["state"]
        if not isinstance(st, dict) or set(st) != {"state", "inc"}:
            raise ValueError("rng.state: must have exactly the keys 'state' and 'inc'")
        for k, v, top in (
            ("state.state", st["state"], 2**128),
            ("state.inc", st["inc"], 2**128),
            ("has_uint32", rng["has_uint32"], 2),
            ("uinteger", rng["uinteger"], 2**32),
        ):
            if not (_is_int(v) and 0 <= v < top):
                raise ValueError(f"rng.{k} = {v!r}: must be an integer in [0, {top})")


def parse_state_bytes(data: bytes, n_modes: int, batch: int, core_hash: str) -> dict:
    """Decode serialised FMU state bytes (see the module docstring) into the in-memory state.

    Data only: JSON and float64, nothing is executed. Raises ValueError naming the first problem."""

    def bad(why):
        return ValueError(f"FMU state rejected: {why}")

    if not isinstance(data, (bytes, bytearray)):
        raise bad(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    n0 = len(STATE_MAGIC) + _STATE_HEAD.size
    if len(data) < n0 or not data.startswith(STATE_MAGIC):
        raise bad(f"not an optocool FMU state ({len(data)} bytes, no {STATE_MAGIC!r} header)")
    version, n_head = _STATE_HEAD.unpack_from(data, len(STATE_MAGIC))
    if version != STATE_VERSION:
        raise bad(f"format version {version}, this FMU reads version {STATE_VERSION}")
    body_end = len(data) - _STATE_DIGEST
    if n0 + n_head > body_end:
        raise bad(f"header length {n_head} exceeds the {len(data)} bytes given (truncated?)")
    if hashlib.blake2b(data[:body_end], digest_size=_STATE_DIGEST).digest() != data[body_end:]:
        raise bad("checksum mismatch: the bytes were changed or truncated after fmi2SerializeFMUstate")

    def no_constants(c):
        raise ValueError(f"non-finite number {c} in the header")

    try:
        meta = json.loads(data[n0 : n0 + n_head].decode("utf-8"), parse_constant=no_constants)
        check_state_meta(meta, n_modes, batch, core_hash)
    except (UnicodeDecodeError, ValueError, KeyError, TypeError, RecursionError) as e:
        raise bad(f"bad header: {e}") from None
    body = data[n0 + n_head : body_end]
    if len(body) != 8 * meta["n_real"]:
        raise bad(
            f"{len(body)} bytes of Real values, the header announces {8 * meta['n_real']} "
            f"({meta['n_real']} Reals x 8 bytes; truncated?)"
        )
    return {"meta": meta, "r": np.frombuffer(body, dtype="<f8").astype(np.float64)}


def _NOGET():  # Real getters are never called: get_real reads the flat buffer
    raise RuntimeError("Real variables are read through get_real")
