"""FMI 2.0 conformance of the plant FMU: fmpy's validator, the default experiment, life cycles,
independent instances, fmi2Reset, FMU state (with the internal RNG), step splitting, and the
status of bad input (the table in ``optocool_plant.slave``'s docstring).

Every test runs against both FMI libraries (``binary`` = native, stock: the module's FMU fixtures
are rebuilt per binary). Where they differ by design the expected status is per binary: a Python
exception in the slave is fmi2Error from the native library and fmi2Fatal from pythonfmu's, and a
call out of the FMI state machine is refused by the native library itself (fmi2Error).
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu

from conftest import B_BATCH, B_PARAM, BINARIES, four_mode, get, one_mode, put, run_plant
from optocool.fmi import FMUError

FMI_DISCARD = 2
#: status name of a Python exception raised by the slave, per binary
EXC_STATUS = {"native": "Error", "stock": "Fatal"}


@pytest.fixture(scope="module", params=BINARIES)
def binary(request) -> str:
    return request.param


pytestmark = pytest.mark.usefixtures("binary")  # also for FMU fixtures taken by getfixturevalue


@pytest.fixture(scope="module")
def fmu_b1(build_fmu, binary):
    return build_fmu("four_mode_linear", 1, binary)


@pytest.fixture(scope="module")
def fmu_b64(build_fmu, binary):
    return build_fmu("four_mode_linear", B_BATCH, binary)


@pytest.fixture(scope="module")
def fmu_param(build_fmu, binary):
    return build_fmu("single_mode_parametric", B_PARAM, binary)


def raw_status(inst, fname, *args) -> int:
    """Call an FMI function directly and return its status (no exception)."""
    return inst._fmu._functions[fname](inst._c, *args)


def start_instance(inst, cfg=None, **options):
    if cfg is not None:
        inst.set_parameters(cfg, **options)
    inst.initialise(0.0)
    inst.exit_initialisation()
    return inst


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize("fixture", ["fmu_b1", "fmu_b64"])
def test_fmpy_validation_passes(request, fixture):
    path = request.getfixturevalue(fixture)
    assert validate_fmu(str(path)) == []


@pytest.mark.parametrize("fixture", ["fmu_b1", "fmu_b64"])
def test_default_experiment(request, fixture):
    """fmpy.simulate_fmu runs the DefaultExperiment (internal noise from rest) with finite outputs,
    the expected columns, and outputs consistent with the state."""
    path = str(request.getfixturevalue(fixture))
    md = read_model_description(path)
    ex = md.defaultExperiment
    res = simulate_fmu(path)
    B = int(next(v.start for v in md.modelVariables if v.name == "batch_size"))
    N = int(next(v.start for v in md.modelVariables if v.name == "n_modes"))
    bj = [f"[{b},{j}]" for b in range(1, B + 1) for j in range(1, N + 1)]
    b_ = [f"[{b}]" for b in range(1, B + 1)]
    expected = (
        {"time"}
        | {f"{v}{i}" for v in ("q", "p", "energy") for i in bj}
        | {f"{v}{i}" for v in ("alpha", "Q", "Qdot", "energy_total", "intensity", "y") for i in b_}
    )
    assert set(res.dtype.names) == expected
    assert res["time"][0] == float(ex.startTime) and res["time"][-1] == pytest.approx(float(ex.stopTime))
    assert len(res) > 10
    for name in res.dtype.names:
        assert np.all(np.isfinite(res[name])), name
    q = np.stack([res[f"q{i}"] for i in bj], axis=1).reshape(len(res), B, N)
    p = np.stack([res[f"p{i}"] for i in bj], axis=1).reshape(len(res), B, N)
    E = np.stack([res[f"energy{i}"] for i in bj], axis=1).reshape(len(res), B, N)
    np.testing.assert_allclose(E, 0.5 * (q**2 + p**2), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(
        np.stack([res[f"Q{i}"] for i in b_], axis=1), q.sum(-1), rtol=1e-12, atol=1e-12 * np.abs(q).max()
    )
    assert np.abs(q[-1]).max() > 0  # the internal noise did act
    if B >= 64:
        # from rest, <E_j(t)> = (nbar + 1/2)(1 - e^{-gamma t}) (preset start values), 5 SE
        cfg = four_mode()
        t = res["time"][-1]
        ref = (np.array(cfg.nbar) + 0.5) * -np.expm1(-np.array(cfg.gamma) * t)
        mean, se = E[-1].mean(0), E[-1].std(0, ddof=1) / np.sqrt(B)
        assert np.all(np.abs(mean - ref) < 5 * se), (mean, ref, se)


# ---------------------------------------------------------------------------- life cycle
def test_instantiate_terminate_free_cycles(fmu_b1, tmp_path, open_fmu):
    """Several instantiate / initialise / step / terminate / free cycles in a row, through fmpy's
    FMU2Slave directly, give identical results (default seed) and leave the process healthy."""
    md = read_model_description(str(fmu_b1))
    unzip = extract(str(fmu_b1), unzipdir=str(tmp_path / "unzip"))
    vq = [v.valueReference for v in md.modelVariables if v.name.startswith("q[")]
    results = []
    for cycle in range(4):
        fmu = FMU2Slave(
            guid=md.guid,
            unzipDirectory=unzip,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=f"c{cycle}",
        )
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        t = 0.0
        for _ in range(5):
            fmu.doStep(t, 0.5)
            t += 0.5
        results.append(fmu.getReal(vq))
        fmu.terminate()
        # fmi2FreeInstance only: fmpy's freeInstance() would also dlclose pythonfmu's library
        fmu.fmi2FreeInstance(fmu.component)
    assert all(r == results[0] for r in results)
    assert any(x != 0 for x in results[0])
    # the same through FMUInstance, after the raw cycles
    inst = start_instance(open_fmu(fmu_b1))
    t = 0.0
    for _ in range(5):
        inst.do_step(t, 0.5)
        t += 0.5
    assert get(inst, "q").tolist() == results[0]


def test_instances_are_independent(fmu_b64, open_fmu):
    """Instances in one process share nothing: interleaved stepping of two instances with
    different seeds and start states gives different trajectories, and each equals the run of a
    third instance with the same seed and start state stepped on its own."""
    cfg = four_mode()
    B = B_BATCH
    rng = np.random.default_rng(1)
    drives = rng.uniform(0, cfg.drive_max, (30, B))
    q0 = rng.normal(0, 10, (B, 4))
    a = open_fmu(fmu_b64, cfg, noise_source="internal", seed=1, instance_name="a")
    b = open_fmu(fmu_b64, cfg, noise_source="internal", seed=2, instance_name="b")
    a.reset(q0, -q0)
    b.reset(2 * q0, q0)
    qa, qb = [], []
    for d in drives:
        a.step(d)
        b.step(d)
        qa.append(a.state())
        qb.append(b.state())
    qa, qb = np.array(qa), np.array(qb)
    c = open_fmu(fmu_b64, cfg, noise_source="internal", seed=1, instance_name="c")
    qc, _ = run_plant(c, drives, q0=q0, p0=-q0)
    _, pc = run_plant(c, drives, q0=q0, p0=-q0)  # a reset of c reproduces it as well
    np.testing.assert_array_equal(qa[:, 0], qc[1:])
    np.testing.assert_array_equal(qa[:, 1], pc[1:])
    assert np.all(qa != qb)
    # same start state, different seed: only the noise differs, by about its size
    d = open_fmu(fmu_b64, cfg, noise_source="internal", seed=2, instance_name="d")
    qd, _ = run_plant(d, drives, q0=q0, p0=-q0)
    assert np.all(qd[1:] != qc[1:])


def test_reset_restores_start_values(fmu_b1, open_fmu):
    """fmi2Reset: set parameters, options and start state, step, reset -> every Real, String,
    Integer and Boolean start value of the model description reads back, and a re-initialised run
    equals a fresh instance's."""
    inst = open_fmu(fmu_b1)
    md = inst.model_description
    starts = {v.name: v for v in md.modelVariables if v.start is not None}
    cfg = four_mode(
        gamma=(0.1, 0.2, 0.3, 0.4), nbar=(1.0, 2.0, 3.0, 4.0), integrator="rk4", cavity=True, kappa=2.0, rk4_substeps=3
    )
    inst.set_parameters(cfg, noise_source="off", seed=17)
    inst.initialise(0.0)
    put(inst, "q", [1.0, 2.0, 3.0, 4.0])
    put(inst, "p", [-1.0, 0.5, 0.0, 2.0])
    put(inst, "alpha", 0.7)
    inst.exit_initialisation()
    put(inst, "drive", 3.0)
    for k in range(3):
        inst.do_step(0.05 * k, 0.05)
    assert np.all(get(inst, "q") != [1.0, 2.0, 3.0, 4.0])
    inst.reset()
    inst.initialise(0.0)  # FMI 2.0: fmi2GetXXX is allowed from initialisation mode on
    f = inst._fmu
    for name, v in starts.items():
        vr = [v.valueReference]
        if v.type == "Real":
            assert f.getReal(vr)[0] == float(v.start), name
        elif v.type == "Integer":
            assert f.getInteger(vr)[0] == int(v.start), name
        elif v.type == "Boolean":
            assert bool(f.getBoolean(vr)[0]) == (str(v.start).lower() in ("true", "1")), name
        elif v.type == "String":
            assert f.getString(vr)[0].decode() == v.start, name
    # re-initialise with start values: same trajectory as a fresh instance (internal noise, seed 0)
    fresh = start_instance(open_fmu(fmu_b1, instance_name="fresh"))
    inst.exit_initialisation()
    for k in range(4):
        inst.do_step(0.5 * k, 0.5)
        fresh.do_step(0.5 * k, 0.5)
    np.testing.assert_array_equal(get(inst, "q"), get(fresh, "q"))
    np.testing.assert_array_equal(get(inst, "p"), get(fresh, "p"))


# ---------------------------------------------------------------------------- FMU state
def test_fmu_state_round_trip_includes_rng(fmu_b64, open_fmu):
    """get/set FMU state and serialise/deserialise are bit-exact, internal PCG64 state included:
    save, step k times, restore, step k times again -> identical; also in another instance."""
    cfg = four_mode()
    rng = np.random.default_rng(2)
    drives = rng.uniform(0, cfg.drive_max, (12, B_BATCH))
    plant = open_fmu(fmu_b64, cfg, noise_source="internal", seed=3)
    plant.reset()
    for d in drives[:5]:
        plant.step(d)
    f = plant.fmu
    saved, t_saved = f.get_state(), plant.time
    q_saved = plant.state()

    def run_on(pl):
        out = []
        for d in drives[5:]:
            pl.step(d)
            out.append(np.concatenate(pl.state()))
        return np.array(out)

    first = run_on(plant)
    f.set_state(saved)
    plant.time = t_saved
    np.testing.assert_array_equal(np.concatenate(plant.state()), np.concatenate(q_saved))
    again = run_on(plant)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], first[1])  # the noise moved the state

    data = f.serialize_state(saved)
    assert isinstance(data, bytes) and len(data) > 0
    f.free_state(saved)
    restored = f.deserialize_state(data)
    f.set_state(restored)
    plant.time = t_saved
    np.testing.assert_array_equal(run_on(plant), first)
    f.free_state(restored)

    other = open_fmu(fmu_b64, cfg, noise_source="internal", seed=99, instance_name="other")
    other.reset()
    s = other.fmu.deserialize_state(data)
    other.fmu.set_state(s)
    other.time = t_saved
    np.testing.assert_array_equal(run_on(other), first)
    other.fmu.free_state(s)


# ---------------------------------------------------------------------------- step splitting
SPLIT_CASES = {
    "linear": dict(cfg=four_mode(), fixture="fmu_b64", atol=1e-12),
    "cavity": dict(cfg=four_mode(cavity=True, kappa=2.0), fixture="fmu_b64", atol=1e-12),
    "quadratic": dict(cfg=one_mode(coupling="quadratic", g2=(0.02,), gamma=(0.01,)), fixture="fmu_param", atol=1e-12),
    # rk4 takes rk4_substeps per dt, so 1 step of 20 dt is the same arithmetic as 20 steps of dt
    "rk4": dict(cfg=four_mode(integrator="rk4", rk4_substeps=2), fixture="fmu_b64", atol=1e-12),
}


@pytest.mark.parametrize("case", list(SPLIT_CASES))
def test_results_do_not_depend_on_step_splitting(case, request, open_fmu):
    """noise_source='off': 20 steps of 0.05 and 1 step of 1.0 agree to ~1e-12 relative."""
    c = SPLIT_CASES[case]
    cfg, path = c["cfg"], request.getfixturevalue(c["fixture"])
    a = open_fmu(path, cfg, noise_source="off", instance_name="a")
    b = open_fmu(path, cfg, noise_source="off", instance_name="b")
    B, N = a.batch, a.n_modes
    rng = np.random.default_rng(3)
    q0, p0 = rng.normal(0, 10, (B, N)), rng.normal(0, 10, (B, N))
    drive = rng.uniform(0, cfg.drive_max, B)
    if cfg.coupling == "quadratic":  # a few levels (one coefficient set per level and step size)
        drive = rng.choice(np.linspace(0, cfg.drive_max, 5), B)
    alpha0 = rng.uniform(0, 2, B) if cfg.cavity else None
    a.reset(q0, p0, alpha0)
    b.reset(q0, p0, alpha0)
    for _ in range(20):
        a.step(drive, h=0.05)
    b.step(drive, h=1.0)
    xa, xb = np.concatenate(a.state()), np.concatenate(b.state())
    scale = np.abs(xa).max()
    np.testing.assert_allclose(xa, xb, rtol=0, atol=c["atol"] * scale)
    assert np.abs(xa - np.concatenate([q0, p0])).max() > 1e-3 * scale  # the state did move
    if cfg.cavity:
        np.testing.assert_allclose(get(a.fmu, "alpha"), get(b.fmu, "alpha"), rtol=1e-12)


# ---------------------------------------------------------------------------- bad input
def _snapshot(inst):
    return np.concatenate([get(inst, "q"), get(inst, "p"), get(inst, "alpha")])


@pytest.fixture
def stepping(fmu_b64, open_fmu):
    """An initialised B = 64 instance (noise from inputs) that has taken two steps."""
    inst = open_fmu(fmu_b64)
    inst.set_parameters(four_mode(), noise_source="input")
    inst.initialise(0.0)
    put(inst, "q", np.linspace(-5, 5, B_BATCH * 4))
    inst.exit_initialisation()
    rng = np.random.default_rng(4)
    inst.rng = rng
    for k in range(2):
        put(inst, "drive", rng.uniform(0, 10, B_BATCH))
        put(inst, "xi", rng.standard_normal(B_BATCH * 8))
        inst.do_step(0.05 * k, 0.05)
    inst.t = 0.1
    return inst


def _expect_discard(inst, t, h, pattern):
    before = _snapshot(inst)
    with pytest.raises(FMUError, match="returned Discard") as e:
        inst.do_step(t, h)
    assert re.search(pattern, str(e.value)), str(e.value)
    np.testing.assert_array_equal(_snapshot(inst), before)  # state unchanged
    assert raw_status(inst, "fmi2DoStep", t, h, 1) == FMI_DISCARD  # and it stays refused


@pytest.mark.parametrize(
    "name,index,value",
    [
        ("drive", 17, np.nan),
        ("drive", 0, np.inf),
        ("xi", 5 * 8 + 3, np.nan),
        ("xi", 0, -np.inf),
        ("drive", 2, -0.5),
        ("drive", 63, 10.5),
    ],
)
def test_bad_input_discards_step(stepping, name, index, value):
    """Non-finite drive or xi, or a drive out of [0, drive_max]: doStep -> Discard, the variable
    named in the log, state unchanged; valid input then steps on from the same time."""
    inst = stepping
    vr = inst.vrs(name)
    good = get(inst, name)
    inst.set_real(vr[index : index + 1], np.array([value]))
    var = inst.model_description.modelVariables[int(vr[index])].name
    assert var.startswith(name + "[")
    _expect_discard(inst, inst.t, 0.05, re.escape(var) + r" = ")
    inst.set_real(vr, good)
    inst.do_step(inst.t, 0.05)


def test_negative_drive_allowed_when_two_sided(fmu_b1, open_fmu):
    inst = start_instance(open_fmu(fmu_b1), four_mode(two_sided=True), noise_source="off")
    put(inst, "drive", -5.0)
    inst.do_step(0.0, 1.0)
    assert np.all(get(inst, "p") != 0)
    put(inst, "drive", -10.5)
    with pytest.raises(FMUError, match=r"drive\[1\] = -10.5: must be finite and in \[-10.0, 10.0\]"):
        inst.do_step(1.0, 1.0)


@pytest.mark.parametrize("h", [0.0, -0.05, np.nan, np.inf])
def test_bad_step_size_discards(stepping, h):
    _expect_discard(stepping, stepping.t, h, "communication step size")
    stepping.do_step(stepping.t, 0.05)


@pytest.mark.parametrize("dt_off", [0.5, -0.05, 1e-6])
def test_mismatched_communication_point_discards(stepping, dt_off):
    _expect_discard(stepping, stepping.t + dt_off, 0.05, "mismatched communication point")
    stepping.do_step(stepping.t, 0.05)


def test_step_before_initialisation_is_refused(fmu_b1, open_fmu, binary):
    """native: the state machine refuses (fmi2Error); stock: the slave's own check (fmi2Discard)."""
    inst = open_fmu(fmu_b1)
    pattern = {
        "native": "returned Error.*fmi2DoStep is not allowed in state 'instantiated'",
        "stock": "returned Discard.*before fmi2ExitInitializationMode",
    }[binary]
    with pytest.raises(FMUError, match=pattern):
        inst.do_step(0.0, 0.05)


@pytest.mark.parametrize(
    "setup,pattern",
    [
        (lambda i: put(i, "gamma", [4e-5, -1e-3, 5e-5, 2e-5]), r"gamma\[2\] = -0\.001: must be"),
        (lambda i: put(i, "nbar", [-3.0, 100, 100, 100]), r"nbar\[1\] = -3\.0: must be"),
        (lambda i: put(i, "omega", [1.0, 0.8, 0.0, 0.6]), r"omega\[3\] = 0\.0: must be"),
        (
            lambda i: put(i, "kappa", -1.0) or i._call("setBoolean", [int(i.vrs("cavity")[0])], [True]),
            r"kappa = -1\.0: must be",
        ),
        (
            lambda i: i._call("setString", [int(i.vrs("integrator")[0])], ["euler"]),
            r"integrator = 'euler': must be one of",
        ),
        (
            lambda i: i._call("setString", [int(i.vrs("noise_source")[0])], ["thermal"]),
            r"noise_source = 'thermal': must be one of",
        ),
        (lambda i: i._call("setInteger", [int(i.vrs("rk4_substeps")[0])], [0]), r"rk4_substeps = 0"),
        (lambda i: i._call("setInteger", [int(i.vrs("seed")[0])], [-1]), r"seed = -1: must be"),
        (lambda i: put(i, "q", [0.0, 0.0, np.nan, 0.0]), r"q\[1,3\] = nan: start state must be finite"),
    ],
)
def test_bad_parameters_fail_initialisation(fmu_b1, open_fmu, setup, pattern, binary):
    """Out-of-range parameters, unknown options and non-finite start states: the reason is logged
    naming the variable and fmi2ExitInitializationMode fails: native fmi2Error (the instance is in
    the error state: doStep refused, fmi2Reset recovers it), stock fmi2Fatal (after which
    FMUInstance refuses further calls: FMI allows none, and pythonfmu's would corrupt memory)."""
    inst = open_fmu(fmu_b1)
    inst.initialise(0.0)
    setup(inst)
    with pytest.raises(FMUError, match=f"exitInitializationMode returned {EXC_STATUS[binary]}: .*" + pattern):
        inst.exit_initialisation()
    if binary == "stock":
        with pytest.raises(FMUError, match="returned fmi2Fatal earlier"):
            inst.do_step(0.0, 0.05)
        return
    with pytest.raises(FMUError, match="returned Error: .*not allowed in state 'error'"):
        inst.do_step(0.0, 0.05)
    inst.reset()
    start_instance(inst)
    inst.do_step(0.0, 0.05)


@pytest.mark.parametrize(
    "name,pattern",
    [
        ("gamma", r"gamma\[1\] cannot be set after initialisation"),
        ("Q", r"Q\[1\] cannot be set"),
    ],
)
def test_setting_a_non_input_after_initialisation_fails(stepping, name, pattern, binary):
    vr = stepping.vrs(name)[:1]
    with pytest.raises(FMUError, match=f"returned {EXC_STATUS[binary]}: .*" + pattern):
        stepping.set_real(vr, np.array([1.0]))


def test_calculated_output_cannot_be_set_before_initialisation(fmu_b1, open_fmu):
    inst = open_fmu(fmu_b1)
    inst.initialise(0.0)
    with pytest.raises(FMUError, match=r"energy_total\[1\] cannot be set \(it is calculated\)"):
        put(inst, "energy_total", 1.0)


def test_outputs_follow_a_set_before_the_next_step(stepping):
    """A get after a set sees calculated outputs of the new inputs (intensity = drive without a
    cavity), and a get after a step those of the new state: the native library copies values
    directly only while the slave's outputs are current (docs/native_fmi.md, the direct path)."""
    inst = stepping
    d = np.linspace(0.5, 9.5, B_BATCH)
    put(inst, "drive", d)
    np.testing.assert_array_equal(get(inst, "intensity"), d)
    q, p = get(inst, "q").reshape(B_BATCH, 4), get(inst, "p").reshape(B_BATCH, 4)
    np.testing.assert_array_equal(get(inst, "energy"), (0.5 * (q * q + p * p)).ravel())
    put(inst, "xi", inst.rng.standard_normal(B_BATCH * 8))
    inst.do_step(inst.t, 0.05)
    q, p = get(inst, "q").reshape(B_BATCH, 4), get(inst, "p").reshape(B_BATCH, 4)
    np.testing.assert_array_equal(get(inst, "Q"), np.add.reduce(q, axis=1))
    np.testing.assert_array_equal(get(inst, "energy_total"), np.add.reduce(0.5 * (q * q + p * p), axis=1))


def test_a_refused_set_changes_nothing(stepping, binary):
    """One non-settable reference among settable ones: the whole fmi2SetReal is refused and no value
    of it is stored (the direct path checks every reference before it writes)."""
    inst = stepping
    vr = np.concatenate([inst.vrs("drive")[:3], inst.vrs("gamma")[:1]])
    before = get(inst, "drive")
    with pytest.raises(
        FMUError, match=f"returned {EXC_STATUS[binary]}: .*gamma\\[1\\] cannot be set after initialisation"
    ):
        inst.set_real(vr, np.array([7.0, 7.0, 7.0, 1.0]))
    if binary == "native":  # values stay readable in the error state (the stock binary's fmi2Fatal ends it)
        np.testing.assert_array_equal(get(inst, "drive"), before)
