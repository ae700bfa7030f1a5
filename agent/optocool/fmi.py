"""The one module of optocool that makes raw FMI calls (through fmpy's ``FMU2Slave``).

Two layers, like FMPy's own:

* :class:`FMUInstance` — thin and fast: value references read from the model description by
  variable name, batched ``fmi2SetReal``/``fmi2GetReal`` straight from/into preallocated NumPy
  buffers (no Python lists), ``fmi2DoStep``, ``fmi2Reset``, FMU state get/set/serialise.
* :class:`FMUPlant` — the small pythonic API everything else uses: ``reset(q0, p0)``,
  ``step(drive, normals) -> (Q, Qdot)``, ``energy()``, ``state()``; B trajectories in one instance.

Errors are :class:`FMUError` with one-line messages (a missing FMU, a stale FMU built from another
core than the installed one, an FMI call that returned a non-OK status with the FMU's own log line).
"""

from __future__ import annotations

import ctypes
import functools
import json
import math
import re
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

# Import the installed pythonfmu before any FMU is loaded: a pythonfmu FMU runs in this process's
# interpreter and puts its extracted resources/ (which hold a copy of pythonfmu without the build
# binaries) on sys.path, so a first `import pythonfmu` after that would load the copy and a later
# FMU build in this process would silently produce FMUs without binaries.
import pythonfmu.builder  # noqa: F401  (imported for its side effect on sys.modules)

from optocool_plant.core import core_source_hash
from optocool_plant.params import PARAMETERS, PlantConfig


class FMUError(RuntimeError):
    """A problem with the FMU itself or with an FMI call (message is one line, with the fix)."""


class PlantOutputError(FMUError):
    """A step refused (fmi2Discard) because the plant's output would be non-finite: the message
    names the output and the plant values it depends on (an overflowing state or signal)."""


#: how the slave begins the reason of a step refused for a non-finite output
_NONFINITE = "the plant's output became non-finite: "

_STATUS = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]


def _group(names: list[str]) -> dict[str, list[tuple[tuple[int, ...], int]]]:
    """{'q': [((b, j), vr), ...], 'kappa': [((), vr)], ...} from structured names."""
    pat = re.compile(r"^([A-Za-z_]\w*)(?:\[([\d,]+)\])?$")
    out: dict[str, list] = {}
    for nm, vr in names:
        m = pat.match(nm)
        if not m:
            continue
        idx = tuple(int(i) - 1 for i in m.group(2).split(",")) if m.group(2) else ()
        out.setdefault(m.group(1), []).append((idx, vr))
    return out


def _read_index(path: Path) -> dict | None:
    """The FMU's variable index (``optocool_plant.build.INDEX_NAME``), None if it has none."""
    from optocool_plant.build import INDEX_NAME

    with zipfile.ZipFile(path) as z:
        if INDEX_NAME not in z.namelist():
            return None
        return json.loads(z.read(INDEX_NAME))


def _reraise_interrupt(why: str) -> None:
    """Ctrl-C while the slave's Python code ran inside an FMU call: the slave turned the
    KeyboardInterrupt into an error status with the exception's name logged; raise it again here,
    so the caller sees the interrupt, not an FMU failure."""
    if re.search(r"\bKeyboardInterrupt\b", why):
        raise KeyboardInterrupt


def _unreadable(e: Exception) -> str:
    """The reason an FMU file cannot be read, in one line (see :func:`optocool.fmus.ensure_fmu`)."""
    why = " ".join(str(e).split())[:200]
    return f"not a readable FMU ({type(e).__name__}: {why}); delete it, or rebuild it with `optocool build-fmu`"


class FMUInstance:
    """One instance of the optocool plant FMU, with vectorised access by variable name."""

    def __init__(self, fmu_path: str | Path, instance_name: str = "plant", log_fmi: bool = True):
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave

        self.path = Path(fmu_path)
        if not self.path.is_file():
            raise FMUError(f"FMU not found: {self.path} (build it with `optocool build-fmu`)")
        try:
            index = _read_index(self.path)
            if index is None:  # an FMU without optocool's index: the model description (slow for large B N)
                md = read_model_description(str(self.path))
        except Exception as e:  # BadZipFile (truncated, a bad CRC), no or invalid modelDescription.xml
            raise FMUError(f"{self.path}: {_unreadable(e)}") from None
        if index is None:
            self.__dict__["model_description"] = md
            consts = {v.name: v.start for v in md.modelVariables if v.name in ("core_hash", "n_modes", "batch_size")}
            if len(consts) < 3:
                raise FMUError(f"{self.path} is not an optocool plant FMU (no core_hash/batch_size)")
            groups = _group([(v.name, v.valueReference) for v in md.modelVariables])
            self._vr = {k: np.array([vr for _, vr in sorted(g)], dtype=np.uint32) for k, g in groups.items()}
            guid, ident = md.guid, md.coSimulation.modelIdentifier
        else:
            consts = index
            self._vr = {
                k: np.arange(first, first + math.prod(shape), dtype=np.uint32)
                for k, (first, shape) in index["families"].items()
            }
            guid, ident = index["guid"], index["model_identifier"]
        fmu_hash = consts["core_hash"]
        if fmu_hash != core_source_hash():
            raise FMUError(
                f"stale FMU {self.path}: built from core {fmu_hash}, installed core is "
                f"{core_source_hash()} (rebuild with `optocool build-fmu`)"
            )
        self.n_modes = int(consts["n_modes"])
        self.batch = int(consts["batch_size"])
        self._tmp = tempfile.mkdtemp(prefix="optocool_fmu_")
        # the binaries and resources only: the binary never reads the model description
        try:
            with zipfile.ZipFile(self.path) as z:
                z.extractall(self._tmp, [n for n in z.namelist() if index is None or n != "modelDescription.xml"])
        except Exception as e:  # a damaged member (BadZipFile: bad CRC), a full temporary disk
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise FMUError(f"{self.path}: {_unreadable(e)}") from None
        self._fmu = FMU2Slave(
            guid=guid,
            unzipDirectory=self._tmp,
            modelIdentifier=ident,
            instanceName=instance_name,
        )
        self._messages: list[str] = []
        self._n_log = 0  # messages received in total (the list above is bounded)

        from fmpy import calloc, free
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )

        def logger(env, inst, status, category, message):
            msg = message.decode(errors="replace") if message else ""
            self._messages.append(f"[{_STATUS[status] if 0 <= status < 6 else status}] {msg}")
            self._n_log += 1
            if len(self._messages) > 200:
                del self._messages[:100]

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._callbacks = cb
        # loggingOn must be true for the FMU to report why a call failed (FMI 2.0: with
        # loggingOn = false the logger is never called, so FMUError would carry no message).
        try:
            self._fmu.instantiate(callbacks=cb, loggingOn=log_fmi)
        except Exception as e:  # fmpy: "Failed to instantiate model" (fmi2Instantiate gave NULL)
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise FMUError(f"fmi2Instantiate failed for {self.path}: {self._log_since(0, str(e))}") from None
        self._c = self._fmu.component
        f = self._fmu._functions
        self._setReal = f["fmi2SetReal"]
        self._getReal = f["fmi2GetReal"]
        self._doStep = f["fmi2DoStep"]
        self._initialised = False
        self._closed = False
        # After fmi2Fatal no FMI call is allowed (FMI 2.0, 2.1.3), and with pythonfmu 0.7.0 any
        # would be unsafe: its handle_py_exception has already released the slave's Python
        # objects, so fmi2Terminate/fmi2Reset/fmi2FreeInstance would use or release them again
        # (memory corruption, a segfault at a later garbage collection). Such an instance is
        # abandoned, not freed.
        self._fatal = False

    @functools.cached_property
    def model_description(self):
        """fmpy's model description of the FMU (parsed on first use: slow for large B N)."""
        from fmpy import read_model_description

        return read_model_description(str(self.path))

    # ------------------------------------------------------------------ names -> value refs
    def vrs(self, name: str) -> np.ndarray:
        """Value references of a (structured) variable in C order of its indices."""
        if name not in self._vr:
            raise FMUError(f"the FMU has no variable {name!r}")
        return self._vr[name].copy()

    def _log_since(self, n0: int, default: str = "no log message") -> str:
        """The FMU's messages logged since message count n0, without pythonfmu's generic
        'Fatal py exception encountered' line when the slave logged the actual reason."""
        k = min(self._n_log - n0, len(self._messages))
        new = self._messages[len(self._messages) - k :] if k > 0 else []
        useful = [m for m in new if "Fatal py exception encountered" not in m] or new
        return " | ".join(m.replace("\n", " ") for m in useful) or default

    def _check(self, fname: str, status: int, n0: int):
        if status > 1:
            if status == 4:
                self._fatal = True
            why = self._log_since(n0)
            _reraise_interrupt(why)
            if status == 2 and _NONFINITE in why:
                why = why[why.index(_NONFINITE) + len(_NONFINITE) :]
                raise PlantOutputError(f"the plant's output became non-finite ({fname} returned Discard): {why}")
            raise FMUError(f"{fname} returned {_STATUS[status] if status < 6 else status}: {why}")

    def _call(self, fname: str, *args):
        if self._fatal:
            raise FMUError(
                f"{fname}: this FMU instance returned fmi2Fatal earlier and cannot be "
                "used any more (create a new instance)"
            )
        n0 = self._n_log
        try:
            return getattr(self._fmu, fname)(*args)
        except Exception as e:  # fmpy raises FMICallException on status > warning
            st = getattr(e, "status", None)
            if st == 4:
                self._fatal = True
            how = f"returned {_STATUS[st]}" if isinstance(st, int) and 0 <= st < 6 else "failed"
            why = self._log_since(n0, str(e))
            _reraise_interrupt(why)
            raise FMUError(f"{fname} {how}: {why}") from None

    # ------------------------------------------------------------------ fast numeric access
    def set_real(self, vr: np.ndarray, values: np.ndarray):
        """fmi2SetReal for uint32 ``vr`` and float64 ``values`` (contiguous arrays, no copies)."""
        if self._fatal:
            self._call("setReal")
        n0 = self._n_log
        st = self._setReal(
            self._c,
            vr.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32)),
            vr.size,
            values.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
        )
        if st > 1:
            self._check("fmi2SetReal", st, n0)

    def get_real(self, vr: np.ndarray, out: np.ndarray) -> np.ndarray:
        if self._fatal:
            self._call("getReal")
        n0 = self._n_log
        st = self._getReal(
            self._c,
            vr.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32)),
            vr.size,
            out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
        )
        if st > 1:
            self._check("fmi2GetReal", st, n0)
        return out

    def bind_set_real(self, vr: np.ndarray, values: np.ndarray):
        """A zero-argument fmi2SetReal(vr, values) with the ctypes pointers made once.

        ``vr`` and ``values`` must stay alive and keep their memory (fill ``values`` in place).
        """
        pv = vr.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32))
        px = values.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        n, f, c = vr.size, self._setReal, self._c

        def call():
            if self._fatal:
                self._call("setReal")
            n0 = self._n_log
            st = f(c, pv, n, px)
            if st > 1:
                self._check("fmi2SetReal", st, n0)

        call._keep = (vr, values)  # keep the buffers alive as long as the closure
        return call

    def bind_get_real(self, vr: np.ndarray, out: np.ndarray):
        """A zero-argument fmi2GetReal(vr) -> ``out`` (filled in place) with pointers made once."""
        pv = vr.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32))
        px = out.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        n, f, c = vr.size, self._getReal, self._c

        def call():
            if self._fatal:
                self._call("getReal")
            n0 = self._n_log
            st = f(c, pv, n, px)
            if st > 1:
                self._check("fmi2GetReal", st, n0)
            return out

        call._keep = (vr, out)
        return call

    def do_step(self, t: float, h: float):
        if self._fatal:
            self._call("doStep")
        n0 = self._n_log
        st = self._doStep(self._c, t, h, 1)
        if st > 1:
            self._check("fmi2DoStep", st, n0)

    # ------------------------------------------------------------------ parameters
    def set_parameters(self, cfg: PlantConfig, **options):
        """Set every plant parameter from ``cfg`` plus string/int options (noise_source, seed...)."""
        if cfg.n_modes != self.n_modes:
            raise FMUError(
                f"the FMU has {self.n_modes} mode(s), the config {cfg.n_modes} "
                f"(build one with `optocool build-fmu --preset ...`)"
            )
        reals = [
            (self.vrs(k), np.atleast_1d(np.asarray(getattr(cfg, k), float))) for k, p in PARAMETERS.items() if p.real
        ]
        self.set_real(np.concatenate([v for v, _ in reals]), np.concatenate([x for _, x in reals]))
        kinds = {"string": {}, "boolean": {}, "integer": {}}
        for k, p in PARAMETERS.items():
            if not p.real:
                kinds[p.fmu][k] = getattr(cfg, k)
        strings, bools, ints = kinds["string"], kinds["boolean"], kinds["integer"]
        for k, v in options.items():
            (strings if isinstance(v, str) else bools if isinstance(v, bool) else ints)[k] = v
        for k, v in strings.items():
            self._call("setString", [int(self.vrs(k)[0])], [v])
        for k, v in bools.items():
            self._call("setBoolean", [int(self.vrs(k)[0])], [bool(v)])
        for k, v in ints.items():
            self._call("setInteger", [int(self.vrs(k)[0])], [int(v)])

    # ------------------------------------------------------------------ life cycle
    def initialise(self, start_time: float = 0.0):
        self._call("setupExperiment", None, start_time)
        self._call("enterInitializationMode")

    def exit_initialisation(self):
        self._call("exitInitializationMode")
        self._initialised = True

    def reset(self):
        """fmi2Reset: back to the instantiated state with start values (no re-extraction)."""
        self._call("reset")
        self._initialised = False

    def get_state(self):
        return self._call("getFMUstate")

    def set_state(self, state):
        self._call("setFMUstate", state)

    def free_state(self, state):
        self._call("freeFMUstate", state)

    def serialize_state(self, state) -> bytes:
        return bytes(self._call("serializeFMUstate", state))

    def deserialize_state(self, data: bytes):
        return self._call("deSerializeFMUstate", data)

    def close(self):
        if self._closed:
            return
        self._closed = True
        if self._fatal:  # abandoned, see __init__
            shutil.rmtree(self._tmp, ignore_errors=True)
            return
        try:
            if self._initialised:
                self._fmu.terminate()
        except Exception:
            pass
        try:
            # fmi2FreeInstance only: unloading pythonfmu's library (dlclose) while the interpreter
            # runs tears down its Python state and crashes the process, so the library stays loaded.
            self._fmu.fmi2FreeInstance(self._c)
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def messages(self) -> list[str]:
        return list(self._messages)


class FMUPlant:
    """B plant trajectories in one FMU instance, stepped with the drive and noise as inputs.

    >>> plant = FMUPlant("build/fmus/MembraneCavity_four_mode_linear_b80.fmu", cfg)
    >>> Q, Qdot = plant.reset(q0, p0)            # (B,), (B,)
    >>> Q, Qdot = plant.step(drive, normals)      # drive (B,), normals (B, N, 2) standard normals
    >>> E = plant.energy()                        # (B, N) quanta

    ``noise_source='input'`` (default) feeds the caller's normals, so runs are reproducible from the
    caller's seed; ``'internal'`` uses the FMU's PCG64(seed); ``'off'`` runs noise-free. With
    detector noise (``cfg.imprecision`` or ``cfg.backaction`` > 0) and ``'input'`` the detector's
    normals are inputs too (:attr:`detector_inputs`); the signal y of the last step is :attr:`y`.
    """

    def __init__(
        self,
        fmu_path,
        cfg: PlantConfig,
        noise_source: str = "input",
        seed: int = 0,
        instance_name: str = "plant",
    ):
        self.cfg = cfg
        self.fmu = FMUInstance(fmu_path, instance_name=instance_name)
        self.batch, self.n_modes = self.fmu.batch, self.fmu.n_modes
        self.noise_source = noise_source
        self.seed = seed
        B, N = self.batch, self.n_modes
        v = self.fmu.vrs
        # inputs: drive then noise, one setReal per step
        self._detector = noise_source == "input" and cfg.detector_noise
        ins = [v("drive"), v("xi")] if noise_source == "input" else [v("drive")]
        if self._detector:  # xi_y (B,) then xi_F (B, K)
            ins += [v("xi_y"), v("xi_F")]
        self._in_vr = np.ascontiguousarray(np.concatenate(ins))
        self._in = np.zeros(self._in_vr.size)
        # (Q, Qdot) and, with a detector that adds noise, its signal y
        obs = [v("Q"), v("Qdot")] + ([v("y")] if cfg.detector_noise else [])
        self._obs_vr = np.ascontiguousarray(np.concatenate(obs))
        self._obs = np.zeros(self._obs_vr.size)
        self._etot_vr = v("energy_total")
        self._state_vr = np.ascontiguousarray(np.concatenate([v("q"), v("p")]))
        self._state = np.zeros(2 * B * N)
        self._energy_vr = v("energy")
        self._energy = np.zeros(B * N)
        self._obs_e_vr = np.ascontiguousarray(np.concatenate([self._obs_vr, self._etot_vr]))
        self._obs_e = np.zeros(self._obs_e_vr.size)
        self._y_vr = v("y")
        self._yb = np.zeros(B)
        self._set_inputs = self.fmu.bind_set_real(self._in_vr, self._in)
        self._get_obs = self.fmu.bind_get_real(self._obs_vr, self._obs)
        self._get_obs_e = self.fmu.bind_get_real(self._obs_e_vr, self._obs_e)
        self.time = 0.0
        self._fresh = True

    def reset(self, q0=None, p0=None, alpha0=None, xi_y0=None):
        """Start a new episode at t = 0 from (q0, p0) (B, N) (default: the FMU's start values);
        ``xi_y0`` (B,): the imprecision normals of the first signal y(0) (noise_source 'input')."""
        f = self.fmu
        if not self._fresh:
            f.reset()
        self._fresh = False
        f.set_parameters(self.cfg, noise_source=self.noise_source, seed=int(self.seed))
        f.initialise(0.0)
        if q0 is not None or p0 is not None:
            B, N = self.batch, self.n_modes
            x = np.concatenate(
                [
                    np.broadcast_to(np.asarray(q0 if q0 is not None else 0.0, float), (B, N)).ravel(),
                    np.broadcast_to(np.asarray(p0 if p0 is not None else 0.0, float), (B, N)).ravel(),
                ]
            )
            f.set_real(self._state_vr, np.ascontiguousarray(x))
        if alpha0 is not None:
            f.set_real(f.vrs("alpha"), np.ascontiguousarray(np.broadcast_to(alpha0, (self.batch,)), float))
        if xi_y0 is not None:
            f.set_real(f.vrs("xi_y"), np.ascontiguousarray(np.broadcast_to(xi_y0, (self.batch,)), float))
        f.exit_initialisation()
        self.time = 0.0
        return self.observe()

    @property
    def inputs(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Views (drive (B,), normals (B, N, 2) or None) of the input buffer that
        :meth:`step_inputs` sends: fill them in place (e.g. ``rng.standard_normal(out=normals)``)
        to save a copy per step."""
        B = self.batch
        xi = (
            self._in[B : B + 2 * B * self.n_modes].reshape(B, self.n_modes, 2) if self.noise_source == "input" else None
        )
        return self._in[:B], xi

    @property
    def detector_inputs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Views (xi_y (B,), xi_F (B, K)) of the detector's normals in the input buffer (noise_source
        'input' with detector noise), else None."""
        if not self._detector:
            return None
        B, a = self.batch, self.batch * (1 + 2 * self.n_modes)
        return self._in[a : a + B], self._in[a + B :].reshape(B, -1)

    def step(self, drive, normals=None, h: float | None = None, with_energy: bool = False):
        """Advance all trajectories by h (default cfg.dt). Returns (Q, Qdot) [and E_total]."""
        B = self.batch
        buf = self._in
        buf[:B] = drive
        if self.noise_source == "input":
            if normals is None:
                raise ValueError("normals: required with noise_source='input' (shape (B, N, 2))")
            buf[B : B + normals.size] = normals.reshape(-1)
        return self.step_inputs(h, with_energy)

    def step_inputs(self, h: float | None = None, with_energy: bool = False):
        """:meth:`step` with the inputs already in :attr:`inputs`. Returns views of the output
        buffer, valid until the next step."""
        h = self.cfg.dt if h is None else h
        B = self.batch
        self._set_inputs()
        self.fmu.do_step(self.time, h)
        self.time += h
        if with_energy:
            o = self._get_obs_e()
            n = self._obs.size
            self.y = o[2 * B : 3 * B] if n > 2 * B else o[:B]
            return o[:B], o[B : 2 * B], o[n:]
        return self.observe()

    def observe(self):
        """(Q, Qdot) now (views, valid until the next step); :attr:`y` the signal (Q without detector noise)."""
        o = self._get_obs()
        B = self.batch
        self.y = o[2 * B : 3 * B] if o.size > 2 * B else o[:B]
        return o[:B], o[B : 2 * B]

    def energy(self) -> np.ndarray:
        """Per-mode energies (B, N) in quanta (a copy)."""
        return self.fmu.get_real(self._energy_vr, self._energy).reshape(self.batch, self.n_modes).copy()

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, p), each (B, N) (copies)."""
        x = self.fmu.get_real(self._state_vr, self._state)
        n = self.batch * self.n_modes
        return (x[:n].reshape(self.batch, self.n_modes).copy(), x[n:].reshape(self.batch, self.n_modes).copy())

    def close(self):
        self.fmu.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
