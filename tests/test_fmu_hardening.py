"""The FMU against hostile or clumsy hosts (issue 11, items 1, 8, 9, 10): crafted FMU state bytes,
calls after fmi2Terminate, steps that overflow, parameters changed after initialisation, two builds
of the plant in one process, and recorded noise fed from files through fmpy."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from optocool_plant.slave import RUNNING_CORE_HASH
from optocool_plant.state import STATE_MAGIC, parse_state_bytes

from conftest import ROOT, four_mode, get, put
from optocool import fmi as fmi_mod
from optocool import noise_file
from optocool.fmi import FMUError, FMUInstance

HEAD = struct.Struct("<II")


def started(inst, cfg=None, **options):
    if cfg is not None:
        inst.set_parameters(cfg, **options)
    inst.initialise(0.0)
    inst.exit_initialisation()
    return inst


def saved_bytes(inst) -> bytes:
    s = inst.get_state()
    data = inst.serialize_state(s)
    inst.free_state(s)
    return data


def split(data: bytes) -> tuple[dict, bytes]:
    """(header, Real buffer) of serialised state bytes (the trailing digest dropped)."""
    n0 = len(STATE_MAGIC) + HEAD.size
    _, n = HEAD.unpack_from(data, len(STATE_MAGIC))
    return json.loads(data[n0 : n0 + n]), data[n0 + n : -32]


def sign(data: bytes) -> bytes:
    """``data`` with the digest a serialised state ends with (so the fields behind it are checked)."""
    return data + hashlib.blake2b(data, digest_size=32).digest()


def join(meta: dict, body: bytes, version: int = 2) -> bytes:
    head = json.dumps(meta).encode()
    return sign(STATE_MAGIC + HEAD.pack(version, len(head)) + head + body)


# ---------------------------------------------------------------------------- item 1: FMU state
class _Payload:
    """Unpickling this creates a file: stands in for arbitrary code in a crafted state."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_crafted_pickle_state_is_rejected_not_executed(fmu_b1, open_fmu, tmp_path):
    marker = tmp_path / "executed"
    inst = started(open_fmu(fmu_b1))
    with pytest.raises(
        FMUError,
        match=r"deSerializeFMUstate returned (?:Fatal|Error): .*FMU state rejected: "
        r"not an optocool FMU state",
    ):
        inst.deserialize_state(pickle.dumps(_Payload(marker)))
    assert not marker.exists()


def test_state_bytes_are_data_only_and_deterministic(fmu_b64, open_fmu):
    """Serialised state: magic, version, JSON header, float64 buffer; saving twice gives the same
    bytes, and the header carries the build, life-cycle mode, time and PCG64 state."""
    plant = open_fmu(fmu_b64, four_mode(), noise_source="internal", seed=5)
    plant.reset()
    for _ in range(3):
        plant.step(np.full(plant.batch, 2.0), h=0.25)
    data = saved_bytes(plant.fmu)
    assert data == saved_bytes(plant.fmu)
    meta, body = split(data)
    assert data.startswith(STATE_MAGIC) and HEAD.unpack_from(data, len(STATE_MAGIC))[0] == 2
    assert meta["core_hash"] == RUNNING_CORE_HASH and meta["batch_size"] == plant.batch
    assert meta["mode"] == "step" and meta["time"] == 0.75 and meta["attrs"]["seed"] == 5
    assert meta["rng"]["bit_generator"] == "PCG64"
    r = np.frombuffer(body, "<f8")
    q_vr = plant.fmu.vrs("q")
    np.testing.assert_array_equal(r[q_vr], get(plant.fmu, "q"))  # the buffer is indexed by value reference
    parsed = parse_state_bytes(data, plant.n_modes, plant.batch, RUNNING_CORE_HASH)
    assert parsed["meta"] == meta and np.array_equal(parsed["r"], r)


def _edit(key, value):
    def f(meta, body):
        m = json.loads(json.dumps(meta))
        node = m
        *path, last = key.split(".")
        for k in path:
            node = node[k]
        node[last] = value
        return join(m, body)

    return f


BAD_BYTES = {
    "truncated": (lambda m, b: join(m, b[:-5]), r"announces .* truncated"),
    "unsigned": (lambda m, b: join(m, b)[:-32], r"checksum mismatch"),
    "garbage": (lambda m, b: os.urandom(64), r"not an optocool FMU state"),
    "version": (lambda m, b: join(m, b, version=7), r"format version 7, this FMU reads version 2"),
    "json": (lambda m, b: sign(STATE_MAGIC + HEAD.pack(2, 5) + b"{'a':" + b), r"bad header"),
    "batch": (_edit("batch_size", 64), r"batch_size = 64, this FMU has 1"),
    "core": (_edit("core_hash", "0123456789abcdef"), r"saved by an FMU built from optocool_plant '0123"),
    "mode": (_edit("mode", "running"), r"mode = 'running': must be one of"),
    "nan_time": (lambda m, b: sign(join(m, b)[:-32].replace(b'"time": 1.0', b'"time": NaN')), r"non-finite number NaN"),
    "rng": (_edit("rng.state.inc", -1), r"rng.state.inc = -1: must be an integer in"),
    "attr_type": (_edit("attrs.rk4_substeps", "1; import os"), r"attrs.rk4_substeps = .*must be of type int"),
    "extra_key": (_edit("code", "print(1)"), r"header keys"),
}


@pytest.mark.parametrize("case", list(BAD_BYTES))
def test_malformed_or_foreign_state_bytes_are_rejected(fmu_b1, open_fmu, case):
    """Each defect is named in the fatal log line of fmi2DeSerializeFMUstate."""
    src = started(open_fmu(fmu_b1, instance_name="src"), four_mode(), noise_source="off")
    src.do_step(0.0, 1.0)
    meta, body = split(saved_bytes(src))
    make, pattern = BAD_BYTES[case]
    inst = started(open_fmu(fmu_b1, instance_name="dst"))
    with pytest.raises(
        FMUError, match=r"deSerializeFMUstate returned (?:Fatal|Error): .*FMU state rejected: .*" + pattern
    ):
        inst.deserialize_state(make(meta, body))


def test_state_of_another_batch_size_is_rejected(fmu_b1, fmu_b64, open_fmu):
    """A real state of the B = 64 build given to the B = 1 build: refused by name, not a crash."""
    big = started(open_fmu(fmu_b64, instance_name="big"))
    data = saved_bytes(big)
    small = started(open_fmu(fmu_b1, instance_name="small"))
    with pytest.raises(FMUError, match=r"FMU state rejected: .*batch_size = 64, this FMU has 1"):
        small.deserialize_state(data)


@pytest.mark.parametrize(
    "name,value,pattern",
    [
        ("gamma", -1.0, r"gamma\[1\] = -1\.0: must be finite and >= 0"),
        ("q", np.inf, r"q\[1,1\] = inf: start state must be finite"),
        ("q", 1e200, r"the state gives energy_total\[1\] = inf"),
    ],
)
def test_well_formed_state_with_bad_values_is_rejected_at_set(fmu_b1, open_fmu, name, value, pattern):
    """A stepping state is re-validated like fmi2ExitInitializationMode: bad parameters or a
    non-finite state are refused (logged) by fmi2SetFMUstate."""
    src = started(open_fmu(fmu_b1, instance_name="src"))
    meta, body = split(saved_bytes(src))
    r = np.frombuffer(body, "<f8").copy()
    r[int(src.vrs(name)[0])] = value
    inst = started(open_fmu(fmu_b1, instance_name="dst"))
    state = inst.deserialize_state(join(meta, r.astype("<f8").tobytes()))
    with pytest.raises(
        FMUError, match=r"setFMUstate returned (?:Fatal|Error): \[Error\] FMU state rejected: " + pattern
    ):
        inst.set_state(state)


# ---------------------------------------------------------------------------- item 8: status honesty
def test_do_step_after_terminate_is_refused(fmu_b1, open_fmu):
    inst = started(open_fmu(fmu_b1))
    inst.do_step(0.0, 0.5)
    q = get(inst, "q")
    inst._call("terminate")
    with pytest.raises(
        FMUError,
        match=r"fmi2DoStep returned (?:Discard|Error): .*(?:doStep called after fmi2Terminate|"
        r"fmi2DoStep is not allowed in state 'terminated')",
    ):
        inst.do_step(0.5, 0.5)
    np.testing.assert_array_equal(get(inst, "q"), q)  # outputs stay readable and unchanged
    inst.reset()  # fmi2Reset is allowed after fmi2Terminate and starts over
    started(inst)
    inst.do_step(0.0, 0.5)
    np.testing.assert_array_equal(get(inst, "q"), q)  # same seed, same first step


def test_initialisation_mode_cannot_be_reentered(fmu_b1, open_fmu):
    """fmi2EnterInitializationMode while stepping would let parameters change and re-seed the
    internal generator mid-run (the old slave did): refused, logged."""
    inst = started(open_fmu(fmu_b1))
    with pytest.raises(
        FMUError,
        match=r"enterInitializationMode returned (?:Fatal|Error): .*(?:called in mode 'step'|"
        r"is not allowed in state 'slave initialized)",
    ):
        inst._call("enterInitializationMode")


@pytest.mark.parametrize("setter", ["setReal", "setString", "setInteger"])
def test_setting_anything_after_terminate_is_fatal(fmu_b1, open_fmu, setter):
    inst = started(open_fmu(fmu_b1))
    inst._call("terminate")
    name, value = {"setReal": ("drive", 1.0), "setString": ("integrator", "rk4"), "setInteger": ("seed", 3)}[setter]
    pattern = (
        rf"returned (?:Fatal|Error): .*(?:{re.escape(name)}\S* cannot be set after fmi2Terminate|"
        r"is not allowed in state 'terminated')"
    )
    with pytest.raises(FMUError, match=pattern):
        inst._call(setter, [int(inst.vrs(name)[0])], [value])


@pytest.mark.parametrize(
    "setter,name,value",
    [
        ("setString", "integrator", "rk4"),
        ("setInteger", "seed", 4),
        ("setBoolean", "cavity", True),
    ],
)
def test_non_real_parameter_cannot_change_after_initialisation(fmu_b1, open_fmu, setter, name, value):
    """The options are read at fmi2ExitInitializationMode; changing one later would only make
    fmi2GetString/Integer/Boolean disagree with the running plant, so it is refused."""
    inst = started(open_fmu(fmu_b1))
    with pytest.raises(FMUError, match=rf"returned (?:Fatal|Error): .*{name} cannot be set after initialisation"):
        inst._call(setter, [int(inst.vrs(name)[0])], [value])


def test_constant_cannot_be_set(fmu_b1, open_fmu):
    inst = open_fmu(fmu_b1)
    with pytest.raises(FMUError, match=r"n_modes cannot be set \(it is a constant local\)"):
        inst._call("setInteger", [int(inst.vrs("n_modes")[0])], [7])


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # numpy says so too; the FMU reports it
def test_step_that_overflows_is_discarded(fmu_b1, open_fmu):
    """A drive of 1e300 (drive_max = 1e300 is a legal parameter) drives q to ~1e299, finite, but
    energy_total = q^2/2 to inf: the step is refused with the output named, state unchanged, and a
    sane drive then steps on."""
    inst = started(open_fmu(fmu_b1), four_mode(drive_max=1e300), noise_source="off")
    put(inst, "drive", 1e300)
    before = np.concatenate([get(inst, "q"), get(inst, "p")])
    with pytest.raises(FMUError, match=r"fmi2DoStep returned (?:Discard|Error)\)?: .*gave energy_total\[1\] = inf"):
        inst.do_step(0.0, 1.0)
    np.testing.assert_array_equal(np.concatenate([get(inst, "q"), get(inst, "p")]), before)
    assert np.isfinite(get(inst, "energy_total")).all()
    put(inst, "drive", 3.0)
    inst.do_step(0.0, 1.0)
    assert np.all(get(inst, "p") != 0) and np.isfinite(get(inst, "energy_total")).all()


@pytest.mark.parametrize(
    "q0,pattern",
    [
        (1e200, r"the start state gives energy_total\[1\] = inf"),
        (1e154, r"the start state gives energy_total\[1\] = inf"),  # each E_j finite, the sum overflows
    ],
)
def test_start_state_with_infinite_outputs_fails_initialisation(fmu_b1, open_fmu, q0, pattern):
    inst = open_fmu(fmu_b1)
    inst.initialise(0.0)
    put(inst, "q", q0)
    with pytest.raises(FMUError, match=r"exitInitializationMode returned (?:Fatal|Error): .*" + pattern):
        inst.exit_initialisation()


# ---------------------------------------------------------------------------- item 9: two builds
@pytest.fixture(scope="module")
def other_build(tmp_path_factory) -> Path:
    """The thermalization FMU built (in a subprocess) from a modified copy of optocool_plant: what
    a user has after editing the sources and rebuilding one FMU but not another."""
    tmp = tmp_path_factory.mktemp("other_build")
    src = tmp / "src" / "optocool_plant"
    shutil.copytree(
        Path(__import__("optocool_plant").__file__).parent, src, ignore=shutil.ignore_patterns("__pycache__")
    )
    with open(src / "core.py", "a") as f:
        f.write("\n# a later edit of the physics sources\n")
    env = {**os.environ, "PYTHONPATH": str(src.parent)}
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "build" / "build_fmu.py"),
            "--preset",
            "thermalization",
            "--batch",
            "1",
            "--out",
            str(tmp / "out"),
        ],
        env=env,
        check=True,
        capture_output=True,
    )
    return tmp / "out" / "MembraneCavity_thermalization_b1.fmu"


def test_fmu_of_another_build_refuses_to_instantiate(other_build, monkeypatch):
    """This process runs the installed optocool_plant; the other build's script would import it
    (Python shares modules by name) and run it under the other build's model description. The slave
    sees that at fmi2Instantiate and fails with the reason logged, for any host (optocool's
    own core_hash check is passed here: it is told the running core is the FMU's)."""
    md = read_model_description(str(other_build))
    built = next(v.start for v in md.modelVariables if v.name == "core_hash")
    assert built != RUNNING_CORE_HASH
    pattern = (
        rf"fmi2Instantiate failed .*this FMU was built from optocool_plant {built}, but the "
        rf"process already runs optocool_plant {RUNNING_CORE_HASH}"
    )
    monkeypatch.setattr(fmi_mod, "core_source_hash", lambda: built)
    with pytest.raises(FMUError, match=pattern):
        FMUInstance(other_build)


def test_fmu_of_another_build_runs_its_own_code_alone(other_build):
    """The same FMU in a fresh fmpy process (nothing imported first) runs the bundled sources:
    it instantiates and its core_hash reads back as built."""
    code = (
        "import sys; from fmpy import simulate_fmu; "
        "r = simulate_fmu(sys.argv[1], stop_time=100.0, output=['energy_total[1]']); "
        "print(len(r), r['energy_total[1]'][-1] > 0)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(other_build)], capture_output=True, text=True, cwd=str(other_build.parent)
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["3", "True"]


# ---------------------------------------------------------------------------- item 10: noise files
def test_recorded_noise_from_a_file_reproduces_the_trajectory_bit_for_bit(fmu_b1, open_fmu, tmp_path, capfd):
    """Normals and drives written to CSV, read back, fed to fmpy.simulate_fmu as input: the same
    trajectory, bit for bit, as optocool's host stepping the FMU with the same normals."""
    cfg = four_mode()
    rng = np.random.default_rng(11)
    K, h = 40, 0.05
    xi = rng.standard_normal((K, 1, 4, 2))
    drive = rng.uniform(0, cfg.drive_max, (K, 1))
    path = noise_file.write_input_csv(tmp_path / "noise.csv", noise_file.input_signals(xi, h, drive))
    sig = noise_file.read_input_csv(path)
    assert sig.dtype.names[:3] == ("time", "drive[1]", "xi[1,1,1]")
    res = noise_file.simulate(fmu_b1, sig, {"noise_source": "input", "q[1,1]": 10.0})
    assert "missing input" not in capfd.readouterr().out  # the detector's inputs: held, without fmpy's lines
    assert len(res) == K + 1 and res["time"][-1] == pytest.approx(K * h)
    # fmpy steps from t_k = k h to t_{k+1}: step sizes t_{k+1} - t_k, which differ from h in the
    # last bits (and the exact integrator's coefficients with them), so the reference takes the same
    plant = open_fmu(fmu_b1, cfg, noise_source="input")
    t = np.arange(K + 1) * h
    plant.reset(np.array([[10.0, 0, 0, 0]]))
    qs, ps = [plant.state()[0]], [plant.state()[1]]
    for k in range(K):
        plant.step(drive[k], xi[k], h=float(t[k + 1] - t[k]))
        qs.append(plant.state()[0]), ps.append(plant.state()[1])
    q, p = np.array(qs), np.array(ps)
    for j in range(4):
        np.testing.assert_array_equal(res[f"q[1,{j + 1}]"], q[:, 0, j])
        np.testing.assert_array_equal(res[f"p[1,{j + 1}]"], p[:, 0, j])
    assert np.abs(np.diff(q[:, 0, 1])).min() > 0  # the noise moved every step


def test_fmpy_output_with_comma_names_reads_back_exactly(fmu_b1, tmp_path):
    """fmpy's own CSV output (quoted names with commas) through read_input_csv: every value exact."""
    from fmpy import simulate_fmu
    from fmpy.util import write_csv

    res = simulate_fmu(str(fmu_b1), stop_time=500.0, output_interval=50.0)
    write_csv(tmp_path / "out.csv", res)
    back = noise_file.read_input_csv(tmp_path / "out.csv")
    assert back.dtype.names == res.dtype.names
    for n in res.dtype.names:
        np.testing.assert_array_equal(back[n], res[n])


@pytest.mark.parametrize(
    "text,pattern",
    [
        ('"drive[1]","xi[1,1,1]"\n0,1\n', r"first column is 'drive\[1\]', expected 'time'"),
        ('"time","xi[1,1,1]","xi[1,1,1]"\n0,1,2\n', r"column name 'xi\[1,1,1\]' is repeated"),
        ('"time","xi[1,1,1]"\n0,1\n0.05\n', r"row 3: 1 values, the header has 2 columns"),
        ('"time","xi[1,1,1]"\n0,1\n0.05,nan\n', r"row 3, column 'xi\[1,1,1\]': 'nan' is not a finite number"),
        ('"time","xi[1,1,1]"\n0.1,1\n0.05,1\n', r"row 3: time decreases"),
    ],
)
def test_bad_noise_file_gives_one_line_error(tmp_path, text, pattern):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(noise_file.NoiseFileError, match=pattern):
        noise_file.read_input_csv(f)


def test_noise_file_command_line(fmu_b1, tmp_path):
    """`python -m optocool.noise_file make` then `simulate`: the result equals the in-process
    simulation of the same file; a bad file exits 2 with one `error:` line."""

    def run(*a):
        return subprocess.run(
            [sys.executable, "-m", "optocool.noise_file", *map(str, a)], capture_output=True, text=True, cwd=tmp_path
        )

    r = run("make", "noise.csv", "--fmu", fmu_b1, "--steps", 10, "--step-size", 0.1, "--seed", 3, "--drive", 2)
    assert r.returncode == 0, r.stderr
    r = run(
        "simulate",
        fmu_b1,
        "noise.csv",
        "--output-file",
        "out.csv",
        "--start-values",
        "noise_source",
        "input",
        "--output-variables",
        "q[1,1]",
        "p[1,1]",
    )
    assert r.returncode == 0, r.stderr
    # issue 31.8: the documented commands printed 'Warning: missing input for variable "xi_y[1]"' and
    # four xi_F lines: make writes every input of the FMU (the detector's normals after xi's draws)
    assert "missing input" not in r.stdout + r.stderr and r.stderr == ""
    out = noise_file.read_input_csv(tmp_path / "out.csv")
    sig = noise_file.read_input_csv(tmp_path / "noise.csv")
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(sig["xi[1,2,1]"][::2], rng.standard_normal((10, 1, 4, 2))[:, 0, 1, 0])
    detector = [n for n in sig.dtype.names if n.startswith("xi_")]
    assert detector == ["xi_y[1]", "xi_F[1,1]", "xi_F[1,2]", "xi_F[1,3]", "xi_F[1,4]"]
    np.testing.assert_array_equal(sig["xi_y[1]"][::2], rng.standard_normal((10, 1))[:, 0])
    # a file without them (written before, or by hand): one note naming them, no line per variable
    old = sig[[n for n in sig.dtype.names if not n.startswith("xi_")]]
    noise_file.write_input_csv(tmp_path / "old.csv", old)
    r = run("simulate", fmu_b1, "old.csv", "--output-file", "old_out.csv", "--start-values", "noise_source", "input")
    assert r.returncode == 0 and "missing input" not in r.stdout + r.stderr, r.stdout + r.stderr
    assert r.stderr.splitlines() == [
        "note: old.csv has no column for xi_y[1], xi_F[1,1..4]: held at their start values"
    ]
    ref = noise_file.simulate(fmu_b1, sig, {"noise_source": "input"}, ["q[1,1]", "p[1,1]"])
    np.testing.assert_array_equal(out["q[1,1]"], ref["q[1,1]"])
    assert np.all(ref["p[1,1]"][1:] != 0)
    r = run("make", "n.csv", "--fmu", "missing.fmu", "--steps", 10, "--step-size", 0.1)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == ["error: FMU not found: missing.fmu"]
    (tmp_path / "bad.csv").write_text('"time","xi[1,1,1]"\n0,x\n')
    r = run("simulate", fmu_b1, "bad.csv")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == ["error: bad.csv, row 2, column 'xi[1,1,1]': 'x' is not a finite number"]
