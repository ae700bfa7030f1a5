"""The FMI 2.0 co-simulation slave (pythonfmu): registration, validation, calls into the core.

The physics lives in :mod:`optocool_plant.core`; this module only exposes it through FMI.

Layout (:mod:`optocool_plant.variables`). Every Real variable lives in one flat float64 buffer
indexed by its value reference, so ``fmi2GetReal``/``fmi2SetReal`` on thousands of variables are
one NumPy gather/scatter each (no per-variable Python getters). The number of modes N and the
batch size B are fixed when the FMU is built (``optocool build-fmu``); variables are named with FMI structured names, 1-based:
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

FMU states (``fmi2SerializeFMUstate``): :mod:`optocool_plant.state`; the variables and their value
references: :mod:`optocool_plant.variables`.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, String

from . import core
from .params import PARAMETERS, PlantConfig, preset_plant
from .state import check_state_meta, parse_state_bytes, rng_from_meta, rng_meta, state_bytes
from .variables import (
    ATTR_TYPES,
    CONSTANTS,
    FMU_PARAMETERS,
    OTHER_LAYOUT,
    OWN_PARAMETERS,
    OWN_STARTS,
    UNITS,
    Variables,
    real_table,
)

# A step whose state or signal overflows is refused (fmi2Discard) with the reason logged: NumPy's
# RuntimeWarnings of that arithmetic are noise printed by the host process before that reason
# (a per-step np.errstate would cost ~3 us a step); other modules' warnings are untouched.
for _what in ("overflow encountered", "invalid value encountered"):
    warnings.filterwarnings("ignore", _what, RuntimeWarning, r"optocool_plant\.(core|slave)$")

#: the hash of the optocool_plant sources this process runs (read once, when the slave is imported)
RUNNING_CORE_HASH = core.core_source_hash()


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


class MembraneCavityBase(Fmi2Slave):
    """Membrane modes + optional cavity, B independent trajectories per instance."""

    #: set by the generated build script
    N_MODES = 4
    BATCH_SIZE = 1
    PRESET = "four_mode_linear"
    #: the plant whose values are the start values (PlantConfig.to_dict(); set by the build script;
    #: None: preset PRESET's plant with N_MODES modes)
    START: dict | None = None
    #: hash of the sources bundled into the FMU (set by the generated build script; None: not built)
    BUILD_CORE_HASH: str | None = None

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
        cfg = preset_plant(self.PRESET, N) if self.START is None else PlantConfig(**self.START)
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
            table = type(self)._REAL_TABLE = real_table(cfg, N, B)
        if self.vars:
            raise RuntimeError("the Reals must be the first variables registered")
        self.vars = Variables(table)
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
        for key in ATTR_TYPES:
            setattr(self, key, getattr(cfg, key) if key in PARAMETERS else OWN_STARTS[key])
        self.n_modes = N
        self.batch_size = B
        self.core_hash = built or RUNNING_CORE_HASH
        kinds = {"string": String, "boolean": Boolean, "integer": Integer}
        for key in OTHER_LAYOUT:
            par = FMU_PARAMETERS.get(key)
            if par is not None:
                var = kinds[par.fmu](
                    key,
                    causality=Fmi2Causality.parameter,
                    variability=Fmi2Variability.fixed,
                    description=par.description,
                )
            else:
                typ, desc = CONSTANTS[key]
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
        self._signal_input = False  # the signal's imprecision noise xi_y is an input: do_step checks y
        self._solver = None
        self._rng = None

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
        attrs = {k: getattr(self, k) for k in ATTR_TYPES}
        problems, cfg = self._parameter_problems(self._r, attrs)
        if problems:
            for msg in problems:
                self.log(msg, Fmi2Status.error)
            raise ValueError("invalid parameters: " + "; ".join(problems))
        self._plant_cfg = cfg
        self._signal_input = cfg is not None and self.noise_source == "input" and cfg.imprecision > 0
        self._set_input_ranges(cfg)
        self._solver = core.make_solver(cfg)
        self._rng = noise_generator(int(self.seed), float(self._r[self._slices["noise_seed"]][0]))
        if self.initial_state == "thermal":
            qq, pp = core.thermal_state(self._rng.standard_normal((self.b, self.n, 2)), core.stationary_energy(cfg))
            self.q[...] = qq
            self.p[...] = pp
        if self.noise_source == "internal" and cfg.imprecision > 0:
            self._xi_y_int[...] = self._rng.standard_normal(self.b)  # the signal's noise at the start
        outs = self._outputs(self.q, self.p, self.alpha, self._r, cfg.cavity)
        bad = self._nonfinite_outputs(outs, cfg.cavity, with_signal=True)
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
        # fast path: every output finite (y too when its noise is an input: Q + sqrt(S/dt) xi_y
        # overflows with a finite Q for a huge xi_y; an internal normal times the scale that
        # PlantConfig bounds cannot, and without noise y = Q)
        ysum = np.add.reduce(self._out["y"]) if self._signal_input else 0.0
        if not math.isfinite(np.add.reduce(b1) + np.add.reduce(b2) + ysum):
            bad = self._nonfinite_outputs(self._out, cavity, with_signal=True)
            if bad:
                if self.noise_source == "internal" and cfg.imprecision > 0:
                    self._xi_y_int[...] = xi_y_before  # the refused step draws nothing
                return self._refuse_step(
                    f"the plant's output became non-finite: the step from t = {current_time!r} by {step_size!r} "
                    f"gave {bad} ({self._overflow_cause(bad)}); state left unchanged"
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

    def _nonfinite_outputs(self, outs, cavity: bool, with_signal: bool = False) -> str | None:
        """'name = value' of the first non-finite state-derived output (and, ``with_signal``, of the
        signal y after them), None when all are finite.

        energy_total finite implies every q, p and energy finite; intensity = alpha^2 with a
        cavity covers alpha (without a cavity the intensity is the drive, an input checked before)."""
        keys = ("energy_total", "Q", "Qdot") + (("intensity",) if cavity else ()) + (("y",) if with_signal else ())
        if math.isfinite(sum([np.add.reduce(outs[k]) for k in keys])):  # fast path: all finite
            return None
        for k in keys:
            v = outs[k]
            fin = np.isfinite(v)
            if not fin.all():
                i = int(np.flatnonzero(~fin)[0])
                return f"{self.vars[self._slices[k].start + i].name} = {float(v[i])!r}"
        return None

    def _overflow_cause(self, bad: str) -> str:
        """What made the output ``bad`` ('name[i] = value', from :meth:`_nonfinite_outputs`) non-finite,
        naming the plant values it depends on."""
        s, r, cfg = self._slices, self._r, self._plant_cfg
        name = bad.split(" = ", 1)[0]
        if name.startswith("y["):  # the state is finite: the imprecision noise overflows
            i = int(name[2:-1]) - 1
            xi_y = r[s["xi_y"]] if self.noise_source == "input" else self._xi_y_int
            return (
                f"y = Q + sqrt(imprecision/dt) xi_y overflows with imprecision = {cfg.imprecision!r}, "
                f"dt = {cfg.dt!r}, xi_y[{i + 1}] = {float(xi_y[i])!r}"
            )
        gain = "g2" if cfg.coupling == "quadratic" else "g"
        g = np.abs(np.asarray(getattr(cfg, gain), float))
        j = int(np.argmax(g))
        return (
            f"the state overflows: a drive or coupling too large or an unstable rk4 step, with "
            f"{gain}[{j + 1}] = {getattr(cfg, gain)[j]!r}, drive_max = {cfg.drive_max!r}, dt = {cfg.dt!r}, "
            f"integrator = {cfg.integrator!r}"
        )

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
        meta = {
            "core_hash": self.core_hash,
            "n_modes": self.n,
            "batch_size": self.b,
            "n_real": self._n_real,
            "mode": self._mode,
            "time": self._time,
            "attrs": {k: getattr(self, k) for k in ATTR_TYPES},
            "rng": rng_meta(self._rng),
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
        self._signal_input = cfg is not None and self.noise_source == "input" and cfg.imprecision > 0
        self._set_input_ranges(cfg)
        self.step_refused = None
        self._solver = None if cfg is None else core.make_solver(cfg)
        self._rng = rng_from_meta(meta["rng"])
        self.outputs_stale = True

    @classmethod
    def _fmu_state_to_bytes(cls, state) -> bytes:
        return state_bytes(state["meta"], state["r"])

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
