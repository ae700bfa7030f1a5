"""optocool's native FMI library (fmu_src/optocool_plant/native/optocool_fmi2.c) and the builder around it:

* native and stock FMUs give bit-identical outputs for the same inputs;
* illegal call sequences and bad arguments give the documented status (docs/native_fmi.md) and a
  logged message, never a dead process: each case runs in a subprocess that must exit cleanly;
* a Python exception in the slave reaches the logger with loggingOn = false, and fmi2Reset
  recovers the instance; unloading the library (dlclose) and loading it again is safe;
* a C host compiled here with gcc runs the FMU with libpython preloaded (docs/using_the_fmu.md)
  and gets fmpy's trajectory bit for bit, FMU state serialisation included, and exits with 0;
* the builder: the fallback to the stock binary, the FMU folder rules, concurrent builds.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

from optocool_plant import build

from conftest import B_BATCH, four_mode, host_env
from optocool.fmi import FMUError

FMI = {"OK": 0, "Warning": 1, "Discard": 2, "Error": 3, "Fatal": 4}


def _is_native(path: Path) -> bool:
    with zipfile.ZipFile(path) as z:
        return "resources/fmu_guid.txt" in z.namelist()


@pytest.fixture(scope="module")
def fmu_stock64(build_fmu):
    return build_fmu("four_mode_linear", B_BATCH, "stock")


# ---------------------------------------------------------------------------- the direct path
def test_steady_stepping_takes_the_direct_path(fmu_b64, open_fmu, monkeypatch):
    """After the first step, set (drive + noise), step and get (Q, Qdot, E) call none of the
    slave's buffer methods and do_step re-checks no inputs (docs/native_fmi.md, the direct path);
    an out-of-range drive goes back to the slave's checks and is refused. The FMU's slave runs in
    this interpreter on these modules, so counting calls on the class counts the FMU's calls."""
    from optocool_plant import slave as slave_mod

    calls = {"set_real_buffer": 0, "get_real_buffer": 0, "_input_problem": 0}
    for name in calls:
        orig = getattr(slave_mod.MembraneCavityBase, name)

        def counted(self, *a, _orig=orig, _name=name):
            calls[_name] += 1
            return _orig(self, *a)

        monkeypatch.setattr(slave_mod.MembraneCavityBase, name, counted)
    cfg = four_mode()
    plant = open_fmu(fmu_b64, cfg)
    plant.reset(np.ones((B_BATCH, 4)), np.zeros((B_BATCH, 4)))
    rng = np.random.default_rng(3)
    plant.step(np.full(B_BATCH, 2.0), rng.standard_normal((B_BATCH, 4, 2)), with_energy=True)
    first = dict(calls)
    assert first["_input_problem"] == 1
    for _ in range(5):
        plant.step(rng.uniform(0, cfg.drive_max, B_BATCH), rng.standard_normal((B_BATCH, 4, 2)), with_energy=True)
    assert calls == first, (first, calls)
    with pytest.raises(FMUError, match=r"drive\[3\] = 10.5: must be finite and in \[0.0, 10.0\]"):
        plant.step(np.where(np.arange(B_BATCH) == 2, 10.5, 1.0), rng.standard_normal((B_BATCH, 4, 2)))
    assert calls["set_real_buffer"] == first["set_real_buffer"] + 1
    assert calls["_input_problem"] == first["_input_problem"] + 1


# ---------------------------------------------------------------------------- same numbers
@pytest.mark.parametrize("noise_source", ["input", "internal"])
def test_native_and_stock_are_bit_identical(fmu_b64, fmu_stock64, open_fmu, noise_source):
    """Same parameters, start state, drives and normals: every Real output after every step is
    bit-identical between the native and the stock binary (and the run is not trivial)."""
    assert _is_native(fmu_b64) and not _is_native(fmu_stock64)
    cfg = four_mode(cavity=True, kappa=2.0)
    rng = np.random.default_rng(7)
    drives = rng.uniform(0, cfg.drive_max, (40, B_BATCH))
    normals = rng.standard_normal((40, B_BATCH, 4, 2))
    q0 = rng.normal(0, 10, (B_BATCH, 4))
    runs = []
    for path in (fmu_b64, fmu_stock64):
        plant = open_fmu(path, cfg, noise_source=noise_source, seed=5)
        plant.reset(q0, -q0)
        f = plant.fmu
        out_vr = np.ascontiguousarray(
            np.concatenate([f.vrs(n) for n in ("q", "p", "alpha", "Q", "Qdot", "energy", "energy_total", "intensity")])
        )
        rows = []
        for k in range(40):
            Q, Qd = plant.step(drives[k], normals[k] if noise_source == "input" else None)
            rows.append(np.concatenate([Q, Qd, f.get_real(out_vr, np.empty(out_vr.size))]))
        runs.append(np.array(rows))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0][-1] - runs[0][0]).max() > 1.0


# ---------------------------------------------------------------------------- misuse, in a subprocess
MISUSE = textwrap.dedent(r"""
    import ctypes, json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, \
        fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
    from fmpy import calloc, free

    path, unzip = sys.argv[1], sys.argv[2]
    md = read_model_description(path)
    extract(path, unzipdir=unzip)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    log = []

    def logger(env, inst, status, category, message):
        log.append([status, category.decode(), message.decode()])

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    out = {}

    def new(name="i", guid=md.guid, logging=False, kind=1, where=unzip):
        f = FMU2Slave(guid=md.guid, unzipDirectory=where, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName=name)
        fn = f._functions
        res = ("file://" + where + "/resources").encode()
        c = fn["fmi2Instantiate"](name.encode(), kind, guid.encode(), res, ctypes.byref(cb), 0, int(logging))
        return f, fn, c

    def record(case, status):
        out[case] = [status, [m for m in log]]
        log.clear()

    U = ctypes.c_uint32
    D = ctypes.c_double

    def arr(t, xs):
        return (t * len(xs))(*xs)

    f, fn, c = new()
    record("instantiate", 0 if c else -1)
    record("doStep before initialisation", fn["fmi2DoStep"](c, 0.0, 0.05, 1))
    record("exitInitializationMode before enter", fn["fmi2ExitInitializationMode"](c))
    record("getReal when instantiated", fn["fmi2GetReal"](c, arr(U, [vr["q[1,1]"]]), 1, arr(D, [0.0])))
    fn["fmi2SetupExperiment"](c, 0, 0.0, 0.0, 0, 0.0)
    fn["fmi2EnterInitializationMode"](c)
    fn["fmi2SetString"](c, arr(U, [vr["noise_source"]]), 1, (ctypes.c_char_p * 1)(b"input"))
    fn["fmi2ExitInitializationMode"](c)
    log.clear()
    record("setReal NULL array", fn["fmi2SetReal"](c, None, 1, arr(D, [1.0])))
    record("setString NULL value", fn["fmi2SetString"](c, arr(U, [vr["coupling"]]), 1, (ctypes.c_char_p * 1)(None)))
    record("setReal NaN drive", fn["fmi2SetReal"](c, arr(U, [vr["drive[1]"]]), 1, arr(D, [float("nan")])))
    record("doStep after NaN drive", fn["fmi2DoStep"](c, 0.0, 0.05, 1))
    fn["fmi2SetReal"](c, arr(U, [vr["drive[1]"]]), 1, arr(D, [1.0]))
    record("doStep step size 0", fn["fmi2DoStep"](c, 0.0, 0.0, 1))
    record("doStep step size -1", fn["fmi2DoStep"](c, 0.0, -1.0, 1))
    record("doStep valid", fn["fmi2DoStep"](c, 0.0, 0.05, 1))
    s = ctypes.c_void_p()
    fn["fmi2GetFMUstate"](c, ctypes.byref(s))
    n = ctypes.c_size_t()
    fn["fmi2SerializedFMUstateSize"](c, s, ctypes.byref(n))
    record("serialize into a short buffer", fn["fmi2SerializeFMUstate"](c, s, (ctypes.c_char * 4)(), 4))
    record("deserialize garbage", fn["fmi2DeSerializeFMUstate"](c, b"garbage", 7, ctypes.byref(ctypes.c_void_p())))
    record("freeFMUstate", fn["fmi2FreeFMUstate"](c, ctypes.byref(s)))
    record("setFMUstate of a freed state", fn["fmi2SetFMUstate"](c, ctypes.c_void_p(0xdead0)))
    record("bad value reference (Python exception, loggingOn false)",
           fn["fmi2GetReal"](c, arr(U, [999999]), 1, arr(D, [0.0])))
    record("doStep in error state", fn["fmi2DoStep"](c, 0.05, 0.05, 1))
    record("reset after error", fn["fmi2Reset"](c))
    fn["fmi2SetupExperiment"](c, 0, 0.0, 0.0, 0, 0.0)
    fn["fmi2EnterInitializationMode"](c)
    fn["fmi2ExitInitializationMode"](c)
    record("doStep after reset", fn["fmi2DoStep"](c, 0.0, 0.05, 1))
    record("terminate", fn["fmi2Terminate"](c))
    record("setReal after terminate", fn["fmi2SetReal"](c, arr(U, [vr["drive[1]"]]), 1, arr(D, [1.0])))
    record("getReal after terminate", fn["fmi2GetReal"](c, arr(U, [vr["q[1,1]"]]), 1, arr(D, [0.0])))
    fn["fmi2FreeInstance"](c)
    fn["fmi2FreeInstance"](c)                       # twice: refused, not a double free
    record("freeInstance twice", 0)
    record("doStep on a freed instance", fn["fmi2DoStep"](c, 0.0, 0.05, 1))
    _, _, c2 = new("wrong-guid", guid="{not-the-guid}")
    record("instantiate with a wrong GUID", 0 if c2 else -1)
    _, _, c3 = new("model-exchange", kind=0)
    record("instantiate as model exchange", 0 if c3 else -1)
    # unload the library (its own copy, so no other handle keeps it loaded) and load it again
    other = unzip + "-copy"
    extract(path, unzipdir=other)
    f4, fn4, c4 = new("before-unload", where=other)
    fn4["fmi2SetupExperiment"](c4, 0, 0.0, 0.0, 0, 0.0)
    fn4["fmi2FreeInstance"](c4)
    f4.freeLibrary()
    f5, fn5, c5 = new("after-unload", where=other)
    fn5["fmi2SetupExperiment"](c5, 0, 0.0, 0.0, 0, 0.0)
    fn5["fmi2EnterInitializationMode"](c5)
    fn5["fmi2ExitInitializationMode"](c5)
    record("doStep after dlclose and reload", fn5["fmi2DoStep"](c5, 0.0, 0.05, 1))
    fn5["fmi2FreeInstance"](c5)
    f5.freeLibrary()
    print(json.dumps(out))
""")

#: case -> (status, regex the logged messages must match, or None: nothing logged at all)
EXPECTED = {
    "instantiate": (0, None),
    "doStep before initialisation": (FMI["Error"], r"fmi2DoStep is not allowed in state 'instantiated'"),
    "exitInitializationMode before enter": (FMI["Error"], r"not allowed in state 'instantiated'"),
    "getReal when instantiated": (FMI["Error"], r"fmi2GetReal is not allowed in state 'instantiated'"),
    "setReal NULL array": (FMI["Error"], r"fmi2SetReal: vr is NULL"),
    "setString NULL value": (FMI["Error"], r"value\[0\] \(value reference \d+\) is NULL"),
    "setReal NaN drive": (FMI["OK"], r"drive\[1\] = nan: must be finite"),
    "doStep after NaN drive": (FMI["Discard"], r"drive\[1\] = nan: must be finite and in"),
    "doStep step size 0": (FMI["Discard"], r"communication step size = 0\.0: must be finite and > 0"),
    "doStep step size -1": (FMI["Discard"], r"communication step size = -1\.0"),
    "doStep valid": (0, None),
    "serialize into a short buffer": (FMI["Error"], r"size = 4, the state needs \d+ bytes"),
    "deserialize garbage": (FMI["Error"], r"fmi2DeSerializeFMUstate: .*Error"),
    "freeFMUstate": (0, None),
    "setFMUstate of a freed state": (FMI["Error"], r"not a state of this instance"),
    "bad value reference (Python exception, loggingOn false)": (
        FMI["Error"],
        r"fmi2GetReal: TypeError: valueReference 999999 is not a Real variable",
    ),
    "doStep in error state": (FMI["Error"], r"not allowed in state 'error'.*after an error call fmi2Reset"),
    "reset after error": (0, None),
    "doStep after reset": (0, None),
    "terminate": (0, None),
    "setReal after terminate": (FMI["Error"], r"fmi2SetReal is not allowed in state 'terminated'"),
    "getReal after terminate": (0, None),
    "freeInstance twice": (0, None),
    "doStep on a freed instance": (FMI["Error"], None),
    "instantiate with a wrong GUID": (-1, r"fmuGUID = '\{not-the-guid\}' is not this FMU's GUID"),
    "instantiate as model exchange": (-1, r"supports co-simulation .* only"),
    "doStep after dlclose and reload": (0, None),
}


def test_misuse_gives_documented_status_and_never_kills_the_process(fmu_b1, tmp_path):
    """Every case of EXPECTED in one subprocess (loggingOn = false throughout: only messages of
    status fmi2Error reach the logger, and every refusal says why); the process exits with 0."""
    script = tmp_path / "misuse.py"
    script.write_text(MISUSE)
    r = subprocess.run(
        [sys.executable, str(script), str(fmu_b1), str(tmp_path / "unzip")], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(out) == set(EXPECTED)
    for case, (status, pattern) in EXPECTED.items():
        got, msgs = out[case]
        assert got == status, (case, got, msgs)
        text = " | ".join(m[2] for m in msgs)
        if pattern is None:
            assert msgs == [], (case, msgs)
        else:
            assert re.search(pattern, text), (case, text)
            assert all(m[0] >= FMI["Error"] for m in msgs), (case, msgs)  # loggingOn is false
    # a freed or foreign handle has no logger: the library says so on stderr
    assert "fmi2FreeInstance called with an unknown or already freed instance" in r.stderr
    assert "fmi2DoStep called with an unknown or already freed instance" in r.stderr


# ---------------------------------------------------------------------------- a C host
HOST = r"""
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment e, fmi2String name, fmi2Status s, fmi2String cat,
                   fmi2String msg, ...) {
    (void)e;
    fprintf(stderr, "[%s %d %s] %s\n", name, (int)s, cat, msg);
}
#define GET(T, name) T *name = (T *)dlsym(lib, #name); if (!name) { printf("missing %s\n", #name); return 3; }
#define OK(call) if ((call) != fmi2OK) { printf("failed: %s\n", #call); return 4; }

int main(int argc, char **argv) {
    /* argv: library, resources URI, GUID, vr of the first q, steps */
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) { printf("dlopen failed: %s\n", dlerror()); return 2; }
    GET(fmi2InstantiateTYPE, fmi2Instantiate) GET(fmi2SetupExperimentTYPE, fmi2SetupExperiment)
    GET(fmi2EnterInitializationModeTYPE, fmi2EnterInitializationMode)
    GET(fmi2ExitInitializationModeTYPE, fmi2ExitInitializationMode)
    GET(fmi2DoStepTYPE, fmi2DoStep) GET(fmi2GetRealTYPE, fmi2GetReal) GET(fmi2SetRealTYPE, fmi2SetReal)
    GET(fmi2GetFMUstateTYPE, fmi2GetFMUstate) GET(fmi2SetFMUstateTYPE, fmi2SetFMUstate)
    GET(fmi2SerializedFMUstateSizeTYPE, fmi2SerializedFMUstateSize)
    GET(fmi2SerializeFMUstateTYPE, fmi2SerializeFMUstate) GET(fmi2DeSerializeFMUstateTYPE, fmi2DeSerializeFMUstate)
    GET(fmi2FreeFMUstateTYPE, fmi2FreeFMUstate) GET(fmi2TerminateTYPE, fmi2Terminate)
    GET(fmi2FreeInstanceTYPE, fmi2FreeInstance)
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("host", fmi2CoSimulation, argv[3], argv[2], &cb, fmi2False, fmi2False);
    if (!c) { printf("instantiate failed\n"); return 5; }
    OK(fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0))
    OK(fmi2EnterInitializationMode(c))
    fmi2ValueReference q0 = (fmi2ValueReference)atoi(argv[4]);
    fmi2ValueReference vq[8];
    for (int i = 0; i < 8; i++) vq[i] = q0 + i; /* q[1,1..4], then p[1,1..4] follow (B = 1) */
    double start = 10.0;
    OK(fmi2SetReal(c, vq, 1, &start))
    OK(fmi2ExitInitializationMode(c))
    int steps = atoi(argv[5]);
    double x[8], t = 0.0;
    fmi2FMUstate s = NULL;
    for (int k = 0; k < steps; k++) {
        if (k == steps / 2) OK(fmi2GetFMUstate(c, &s))
        OK(fmi2DoStep(c, t, 0.05, fmi2True))
        t += 0.05;
        OK(fmi2GetReal(c, vq, 8, x))
        for (int i = 0; i < 8; i++) printf("%.17g%c", x[i], i == 7 ? '\n' : ' ');
    }
    /* serialise the mid-run state, restore it from bytes, and run the second half again */
    size_t n = 0;
    OK(fmi2SerializedFMUstateSize(c, s, &n))
    char *buf = malloc(n);
    OK(fmi2SerializeFMUstate(c, s, buf, n))
    OK(fmi2FreeFMUstate(c, &s))
    fmi2FMUstate r = NULL;
    OK(fmi2DeSerializeFMUstate(c, buf, n, &r))
    free(buf);
    OK(fmi2SetFMUstate(c, r))
    OK(fmi2FreeFMUstate(c, &r))
    t = 0.05 * (steps / 2);
    for (int k = steps / 2; k < steps; k++) {
        OK(fmi2DoStep(c, t, 0.05, fmi2True))
        t += 0.05;
        OK(fmi2GetReal(c, vq, 8, x))
        printf("again");
        for (int i = 0; i < 8; i++) printf(" %.17g", x[i]);
        printf("\n");
    }
    OK(fmi2Terminate(c))
    fmi2FreeInstance(c);
    dlclose(lib);
    printf("done\n");
    return 0;
}
"""


def test_c_host_runs_the_native_fmu_with_libpython_preloaded(fmu_b1, tmp_path, open_fmu):
    """gcc-compiled host: dlopen, instantiate, step with internal noise, FMU state serialised and
    restored mid-run, terminate, free, dlclose, exit 0. Its q, p equal fmpy's bit for bit (printed
    with 17 digits), and the replay from the deserialised state equals the first pass. Without
    the preload dlopen fails cleanly (undefined Python symbol), not with a crash."""
    from fmpy import extract, read_model_description

    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler")
    src = tmp_path / "host.c"
    src.write_text(HOST)
    exe = tmp_path / "host"
    subprocess.run([cc, "-O1", "-o", str(exe), str(src), f"-I{build.fmi_headers()}", "-ldl"], check=True)
    md = read_model_description(str(fmu_b1))
    unzip = Path(extract(str(fmu_b1), unzipdir=str(tmp_path / "unzip")))
    lib = unzip / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"
    vr = {v.name: v.valueReference for v in md.modelVariables}
    assert [vr[f"q[1,{j}]"] for j in range(1, 5)] + [vr[f"p[1,{j}]"] for j in range(1, 5)] == list(
        range(vr["q[1,1]"], vr["q[1,1]"] + 8)
    )
    steps = 40
    args = [str(exe), str(lib), (unzip / "resources").as_uri(), md.guid, str(vr["q[1,1]"]), str(steps)]
    r = subprocess.run(args, env=host_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert lines[-1] == "done"
    first = np.array([[float(x) for x in ln.split()] for ln in lines[:steps]])
    again = np.array([[float(x) for x in ln.split()[1:]] for ln in lines[steps:-1]])
    np.testing.assert_array_equal(again, first[steps // 2 :])
    # fmpy in this process, the same start values and internal noise (seed 0)
    plant = open_fmu(fmu_b1, four_mode(), noise_source="internal", seed=0)
    q0 = np.zeros((1, 4))
    q0[0, 0] = 10.0
    plant.reset(q0, None)
    ref = []
    for _ in range(steps):
        plant.step(np.zeros(1), h=0.05)
        q, p = plant.state()
        ref.append(np.concatenate([q.ravel(), p.ravel()]))
    np.testing.assert_array_equal(first, np.array(ref))
    bare = subprocess.run(args, env=host_env(preload=False), capture_output=True, text=True, timeout=120)
    assert bare.returncode == 2 and re.search(r"undefined symbol: _?Py", bare.stdout), bare.stdout + bare.stderr


# ---------------------------------------------------------------------------- the builder
def test_fallback_to_stock_binary_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(build, "native_toolchain", lambda: "no C compiler found (install gcc or set CC)")
    path = build.build_fmu("thermalization", 1, out=tmp_path)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "native FMI library unavailable: no C compiler found (install gcc or set CC); using pythonfmu's stock binary"
    ]
    assert path == build.fmu_path("thermalization", 1, out=tmp_path) and not _is_native(path)


def test_fmu_folder_rules(tmp_path, monkeypatch):
    """Source checkout -> its build/fmus; else $OPTOCOOL_HOME/fmus, $XDG_CACHE_HOME/optocool/fmus,
    ~/.cache/optocool/fmus. File names per binary."""
    assert build.fmu_dir() == Path(__file__).resolve().parents[1] / "build" / "fmus"
    monkeypatch.setattr(build, "_source_checkout", lambda: None)
    monkeypatch.setenv("OPTOCOOL_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert build.fmu_dir() == tmp_path / "home" / "fmus"
    monkeypatch.delenv("OPTOCOOL_HOME")
    assert build.fmu_dir() == tmp_path / "xdg" / "optocool" / "fmus"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "user"))
    assert build.fmu_dir() == tmp_path / "user" / ".cache" / "optocool" / "fmus"
    assert build.fmu_path("thermalization", 3).name == "MembraneCavity_thermalization_b3.fmu"
    assert build.fmu_path("thermalization", 3, "stock").name == "MembraneCavity_thermalization_b3_stock.fmu"
    with pytest.raises(build.BuildError, match="binary = 'cpp': must be one of native, stock"):
        build.fmu_path("thermalization", 3, "cpp")


def test_concurrent_builds_of_one_fmu(tmp_path):
    """Two processes building the same FMU (and the native library) into one folder at once: both
    succeed, the file is a valid native FMU, and no temporary file is left behind."""
    code = (
        "import sys; from optocool_plant.build import build_fmu; "
        "build_fmu('thermalization', 2, out=sys.argv[1], quiet=True)"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    errs = [p.communicate(timeout=300)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    path = build.fmu_path("thermalization", 2, out=tmp_path)
    from fmpy.validation import validate_fmu

    assert _is_native(path) and validate_fmu(str(path)) == []
    leftovers = [p.name for p in tmp_path.rglob("*") if p.is_file() and p.name.endswith((".tmp", ".native"))]
    assert leftovers == []


def test_cli_build_fmu_prints_the_folder_and_rejects_a_bad_batch(tmp_path, capsys):
    from optocool.cli import main

    assert main(["build-fmu", "--preset", "thermalization", "--batch", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: batch = 0: must be an integer in [1, 100000]"
    assert main(["build-fmu", "--preset", "thermalization", "--binary", "stock", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "MembraneCavity_thermalization_b1_stock.fmu" in out and "stock binary" in out


def test_built_files_respect_the_umask(tmp_path):
    """issue 22.12: FMUs were written with mkstemp's mode 0600 whatever the umask."""
    import os
    import stat

    old = os.umask(0o027)
    try:
        path = build.build_fmu("thermalization", 1, out=tmp_path, quiet=True)
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    (lib,) = (tmp_path / ".native").glob("*.so")
    assert stat.S_IMODE(lib.stat().st_mode) == 0o750
