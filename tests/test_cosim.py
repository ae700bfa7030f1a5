"""Cross-tool check: the plant FMU in OSP libcosim (through libcosimpy) gives the same trajectory as
in fmpy, with the internal noise source and a fixed seed.

libcosim runs in this process: libcosimpy loads libcosimc with ctypes, and the FMU's (native) FMI
binary, which does not link libpython itself, resolves the Python C API from the running
interpreter (nothing to preload). libcosim steps the FMU from its own worker threads; the library
takes the GIL for every call. libcosim counts time in integer nanoseconds and passes the
FMU the step h_k = t_{k+1} - t_k of the time points converted to double seconds, which differs
from 0.05 by a few ulps from step to step; the exact integrator's coefficients follow h, so:

* fmpy stepped with exactly libcosim's h_k: bit-identical trajectories (np.array_equal);
* fmpy stepped with h = 0.05: equal within 1e-12 relative to the state's magnitude (measured
  ~5e-15).
"""

from __future__ import annotations

import numpy as np
import pytest
from libcosimpy.CosimEnums import CosimExecutionState
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimManipulator import CosimManipulator
from libcosimpy.CosimObserver import CosimObserver
from libcosimpy.CosimSlave import CosimLocalSlave

from conftest import four_mode

H_NS = 50_000_000  # 0.05 in libcosim's nanoseconds
RTOL = 1e-12


def run_libcosim(path, drives, seed, q0):
    """Step the FMU in libcosim with the given drive (steps, B) schedule; (steps, 2 B N) states."""
    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_step_size(H_NS)
    slave = CosimLocalSlave(fmu_path=str(path), instance_name="plant")
    idx = ex.add_local_slave(slave)
    assert idx >= 0
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
    B = drives.shape[1]
    N = q0.shape[1]
    assert ex.string_initial_value(idx, refs["noise_source"], "internal")
    assert ex.integer_initial_value(idx, refs["seed"], seed)
    for b in range(B):
        for j in range(N):
            assert ex.real_initial_value(idx, refs[f"q[{b + 1},{j + 1}]"], float(q0[b, j]))
    state = [refs[f"{v}[{b + 1},{j + 1}]"] for v in ("q", "p") for b in range(B) for j in range(N)]
    drive = [refs[f"drive[{b + 1}]"] for b in range(B)]
    obs = CosimObserver.create_last_value()
    assert ex.add_observer(obs)
    manip = CosimManipulator.create_override()
    assert ex.add_manipulator(manip)
    out = []
    for d in drives:
        assert manip.slave_real_values(idx, drive, [float(x) for x in d])  # applied at step start
        assert ex.step(1)
        out.append(obs.last_real_values(idx, state))
    status = ex.status()
    assert status.current_time == len(drives) * H_NS
    assert status.state == CosimExecutionState.STOPPED.value
    return np.array(out)


def run_fmpy(path, drives, seed, q0, open_fmu, libcosim_steps=False):
    """The same run through FMUPlant (fmpy); with libcosim_steps, at libcosim's time points."""
    plant = open_fmu(path, four_mode(), noise_source="internal", seed=seed)
    plant.reset(q0, None)
    out = []
    for k, d in enumerate(drives):
        if libcosim_steps:
            t0, t1 = k * H_NS / 1e9, (k + 1) * H_NS / 1e9
            plant.time = t0
            plant.step(d, h=t1 - t0)
        else:
            plant.step(d, h=H_NS / 1e9)
        q, p = plant.state()
        out.append(np.concatenate([q.ravel(), p.ravel()]))
    return np.array(out)


@pytest.mark.parametrize("fixture", ["fmu_b1", "fmu_b64"])
def test_libcosim_matches_fmpy(request, fixture, open_fmu):
    path = request.getfixturevalue(fixture)
    B = 1 if fixture == "fmu_b1" else 64
    steps = 300 if B == 1 else 60
    rng = np.random.default_rng(21)
    drives = rng.uniform(0, 10, (steps, B))
    q0 = rng.normal(0, 10, (B, 4))
    seed = 4321
    lc = run_libcosim(path, drives, seed, q0)
    fm = run_fmpy(path, drives, seed, q0, open_fmu)
    assert lc.shape == fm.shape == (steps, 2 * B * 4)
    assert np.all(np.isfinite(lc))
    np.testing.assert_allclose(lc, fm, rtol=0, atol=RTOL * np.abs(fm).max())
    assert np.array_equal(lc, run_fmpy(path, drives, seed, q0, open_fmu, libcosim_steps=True))
    # the comparison has teeth: a different seed or a drive schedule shifted by one step differ
    fm_other_seed = run_fmpy(path, drives, seed + 1, q0, open_fmu)
    assert np.abs(fm_other_seed - fm).max() > 1e3 * RTOL * np.abs(fm).max()
    fm_shifted = run_fmpy(path, np.roll(drives, 1, axis=0), seed, q0, open_fmu)
    assert np.abs(fm_shifted - fm).max() > 1e3 * RTOL * np.abs(fm).max()


MODULE_LEVEL_HOST = """
import sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimSlave import CosimLocalSlave

log_output_level(CosimLogLevel.FATAL)
ex = CosimExecution.from_step_size(50_000_000)
slave = CosimLocalSlave(fmu_path=sys.argv[1], instance_name="plant")
assert ex.add_local_slave(slave) >= 0
assert ex.step(3)
print("stepped", flush=True)
"""


def test_libcosim_execution_at_module_level_exits_cleanly(fmu_b1, tmp_path):
    """issue 22.4: with the execution a module global, libcosim frees the FMU from __del__ during
    interpreter shutdown; the native library then started a second interpreter and aborted (rc 134,
    "drop_gil: GIL is not locked"). It must skip Python then, and the process exit 0."""
    import subprocess
    import sys

    script = tmp_path / "host.py"
    script.write_text(MODULE_LEVEL_HOST)
    r = subprocess.run([sys.executable, str(script), str(fmu_b1)], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "stepped", r.stderr
    assert r.returncode == 0 and "Fatal Python error" not in r.stderr, (r.returncode, r.stderr)
