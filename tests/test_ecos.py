"""Cross-tool check: the plant FMU in Ecos (``ecospy``, and its ``ecos`` command line) gives the same
trajectory as in fmpy, with the internal noise source and a fixed seed.

Two hosts:

* ``ecospy`` in this process (libecosc loaded with ctypes). Nothing to preload: the FMU's (native) FMI
  binary does not link libpython, and resolves the Python C API from the running interpreter
  (a shared-libpython build loads libpython3.x.so globally; a static one exports the symbols from
  the executable). Ecos steps with the fixed double step 0.05 and applies ``set_real`` inputs at
  the next step, so the trajectory is bit-identical to fmpy's (the exact integrator depends only on
  the step size h, not on the accumulated time).
* the ``ecos simulate`` CLI (a C++ program) in a subprocess: a non-Python host, so libpython must be
  preloaded (without it the process dies on loading the FMU), and the interpreter that starts
  inside it must find numpy. The CLI runs the FMU's start values (noise_source = 'internal',
  seed 0, the mode at rest, drive 0) and writes a CSV with 6 decimals: compared within 1e-6.

Needs ``ecospy`` (pip) and Debian's ``libtbb12`` (``.ci/install_system_deps.sh``).
"""

from __future__ import annotations

import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import host_env
from test_cosim import run_fmpy  # fmpy's run of the same schedule (FMUPlant, h = 0.05)

try:
    import ecospy
    from ecospy import EcosSimulation, EcosSimulationStructure
except OSError as e:  # the package is there but its native library cannot load (libtbb12 missing)
    raise RuntimeError(
        f"ecospy cannot load its library ({e}): run `bash .ci/install_system_deps.sh` (installs Debian's libtbb12)"
    ) from None

H = 0.05


def run_ecospy(path, drives, seed, q0):
    """Step the FMU in ecospy with the drive schedule (steps, B); returns (steps, 2 B N) states."""
    B, N = q0.shape
    structure = EcosSimulationStructure()
    structure.add_model("plant", str(path))
    params: dict = {"plant::noise_source": "internal", "plant::seed": int(seed)}
    params.update({f"plant::q[{b + 1},{j + 1}]": float(q0[b, j]) for b in range(B) for j in range(N)})
    structure.add_parameter_set("start", params)
    names = [f"plant::{v}[{b + 1},{j + 1}]" for v in ("q", "p") for b in range(B) for j in range(N)]
    out = []
    with EcosSimulation(structure=structure, step_size=H) as sim:
        assert sim.init(parameter_set="start")
        for d in drives:
            for b in range(B):
                sim.set_real(f"plant::drive[{b + 1}]", float(d[b]))
            sim.step()
            out.append([sim.get_real(n) for n in names])
        assert sim.get_time() == pytest.approx(len(drives) * H, rel=1e-12)
        sim.terminate()
    return np.array(out)


@pytest.mark.parametrize("fixture", ["fmu_b1", "fmu_b64"])
def test_ecospy_matches_fmpy(request, fixture, open_fmu):
    path = request.getfixturevalue(fixture)
    B = 1 if fixture == "fmu_b1" else 64
    steps = 300 if B == 1 else 40
    rng = np.random.default_rng(5)
    drives = rng.uniform(0, 10, (steps, B))
    q0 = rng.normal(0, 10, (B, 4))
    seed = 2718
    ec = run_ecospy(path, drives, seed, q0)
    fm = run_fmpy(path, drives, seed, q0, open_fmu)
    assert ec.shape == fm.shape == (steps, 2 * B * 4) and np.all(np.isfinite(ec))
    np.testing.assert_array_equal(ec, fm)  # tolerance: none, bit for bit
    # the comparison has teeth: another seed, or the drive one step late, give other trajectories
    other = run_fmpy(path, drives, seed + 1, q0, open_fmu)
    assert np.abs(other - fm).max() > 1e-6 * np.abs(fm).max()
    late = run_fmpy(path, np.roll(drives, 1, axis=0), seed, q0, open_fmu)
    assert np.abs(late - fm).max() > 1e-6 * np.abs(fm).max()


def _ecos_cli(tmp_path: Path) -> Path:
    """The wheel ships the CLI without the executable bit: use an executable copy."""
    src = Path(ecospy.__file__).parent / "binaries" / "ecos"
    exe = tmp_path / "ecos"
    shutil.copyfile(src, exe)
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return exe


def read_ecos_csv(path: Path) -> dict[str, np.ndarray]:
    """Ecos' CSV 'iterations, time, <instance>::<name>[REAL|INTEGER|BOOL|STRING], ...' ->
    {'time': ..., name: column} for the time and the Real variables. Fields are separated by
    ', ' and the header is not quoted, so a structured name like q[1,3] keeps its bare comma."""
    lines = path.read_text().splitlines()
    head = lines[0].split(", ")
    body = [ln.split(", ") for ln in lines[1:] if ln.strip()]
    assert all(len(r) == len(head) for r in body), "unexpected Ecos CSV layout"
    out = {}
    for k, h in enumerate(head):
        if h == "time" or h.endswith("[REAL]"):
            out[h.split("::", 1)[-1].removesuffix("[REAL]")] = np.array([float(r[k]) for r in body])
    return out


def test_ecos_cli_needs_preloaded_libpython_and_matches_fmpy(fmu_b1, tmp_path, open_fmu):
    steps = 200
    exe = _ecos_cli(tmp_path)
    cmd = [
        str(exe),
        "simulate",
        "--path",
        str(fmu_b1),
        "--stepSize",
        str(H),
        "--stopTime",
        str(steps * H),
        "--logLevel",
        "warn",
    ]
    tmp_env = {"TMPDIR": str(tmp_path)}  # where ecos unpacks the FMU
    # without libpython the C++ host cannot load the FMU binary (native: dlopen fails; stock: crash)
    bare = subprocess.run(
        cmd, cwd=tmp_path, env={**host_env(preload=False), **tmp_env}, capture_output=True, text=True, timeout=120
    )
    assert bare.returncode != 0, "the FMU loaded without libpython: update the docs"
    run = subprocess.run(cmd, cwd=tmp_path, env={**host_env(), **tmp_env}, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    out = tmp_path / f"{Path(fmu_b1).stem}.csv"
    assert out.is_file(), sorted(p.name for p in tmp_path.iterdir())
    cols = read_ecos_csv(out)
    # one row per communication point from t = 0 (the CLI may leave out the one at stopTime)
    n = len(cols["time"]) - 1
    assert n >= steps - 1
    np.testing.assert_allclose(cols["time"], np.arange(n + 1) * H, atol=1e-9)
    ec = np.stack([cols[f"{v}[1,{j}]"] for v in ("q", "p") for j in range(1, 5)], axis=1)[1:]
    # fmpy with the FMU's own start values: internal noise, seed 0, at rest, no drive
    fm = run_fmpy(fmu_b1, np.zeros((n, 1)), 0, np.zeros((1, 4)), open_fmu)
    assert np.abs(fm).max() > 0.05  # the noise moved the modes well above 1e-6
    np.testing.assert_allclose(ec, fm, rtol=0, atol=1e-6)  # the CSV has 6 decimals
    e_total = cols["energy_total[1]"][1:]
    np.testing.assert_allclose(e_total, 0.5 * (fm**2).sum(axis=1), rtol=0, atol=1e-5)
