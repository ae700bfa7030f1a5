"""optocool as an installed package: build the wheel, install it into a fresh venv and use it from an
empty folder, the way a user who ran ``pip install optocool`` would (no source checkout in sight).

Offline: the wheel is built with ``pip wheel --no-build-isolation --no-deps --no-index`` from a copy
of the sources (so the checkout gets no build/lib or egg-info), and the venv is created without pip;
it sees the test venv's dependencies (numpy, torch, fmpy, ...) through a ``.pth`` file. A ``.pth``
line only adds a folder to sys.path (the ``.pth`` files inside it are not run), so the test venv's
editable install of optocool is not visible there: ``optocool`` can only come from the wheel.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what the build reads (pyproject's readme and package-dir)
SOURCES = ("pyproject.toml", "README.md", "agent", "fmu_src")
TINY = [
    "--set",
    "train.epochs=2",
    "--set",
    "train.steps=50",
    "--set",
    "train.batch=4",
    "--set",
    "eval.trajectories=8",
    "--set",
    "eval.batch=4",
    "--set",
    "eval.steps=100",
]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(p, src / name)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-v",
            "-w",
            str(tmp / "dist"),
            str(src),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    # a data folder missing from [tool.setuptools] packages: "Package 'x' is absent from the `packages`
    # configuration ... would be ignored" (by future setuptools: the files would silently go missing)
    assert "absent from the `packages` configuration" not in r.stdout + r.stderr, r.stdout + r.stderr
    (whl,) = (tmp / "dist").glob("optocool-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh venv with the wheel installed (--no-deps) and the test venv's site-packages on its path."""
    env_dir = tmp_path_factory.mktemp("venv") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    py = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    ours = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (site / "_optocool_test_deps.pth").write_text("".join(p + "\n" for p in ours))
    r = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q", str(wheel)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return env_dir


def _environ(home: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env.update(OPTOCOOL_HOME=str(home), PYTHONNOUSERSITE="1", MPLBACKEND="Agg")
    return env


def _run(cmd, cwd: Path, env: dict) -> str:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{cmd}: exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    assert "Traceback" not in r.stderr, r.stderr
    return r.stdout + r.stderr


def test_the_wheel_holds_every_module_config_and_the_native_source(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    agent, plant = ROOT / "agent" / "optocool", ROOT / "fmu_src" / "optocool_plant"  # the folders are the packages
    want = {f"optocool/{p.relative_to(agent)}" for p in agent.rglob("*.py")}
    want |= {f"optocool_plant/{p.relative_to(plant)}" for p in plant.rglob("*.py")}
    want |= {f"optocool/configs/{p.name}" for p in (agent / "configs").glob("*.toml")}
    want |= {f"optocool_plant/native/{p.name}" for p in (plant / "native").glob("*.c")}
    assert len(want) > 40 and "optocool/configs/four_mode_linear.toml" in want
    assert not want - names, f"missing from the wheel: {sorted(want - names)}"
    entry = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    assert entry and "optocool = optocool.cli:main" in zipfile.ZipFile(wheel).read(entry[0]).decode()


def test_installed_wheel_builds_trains_evaluates_and_makes_gym_envs_from_an_empty_folder(venv, tmp_path):
    py, exe = venv / "bin" / "python", venv / "bin" / "optocool"
    cwd, home = tmp_path / "empty", tmp_path / "home"
    cwd.mkdir()
    env = _environ(home)

    # the package is the wheel's copy in the venv, not the checkout (editable install) the tests run from
    where = json.loads(
        _run(
            [
                py,
                "-c",
                "import json, optocool, optocool_plant, optocool.loading as c; "
                "print(json.dumps([optocool.__file__, optocool_plant.__file__, "
                "str(c.CONFIG_DIR)]))",
            ],
            cwd,
            env,
        ).splitlines()[-1]
    )
    for f in where:
        assert Path(f).resolve().is_relative_to(venv.resolve()), where
        assert not Path(f).resolve().is_relative_to(ROOT), where

    # build-fmu: says where, and puts it in the per-user cache ($OPTOCOOL_HOME), not in a checkout
    out = _run([exe, "build-fmu", "--preset", "four_mode_linear", "--batch", "4"], cwd, env)
    fmu = home / "fmus" / "MembraneCavity_four_mode_linear_b4.fmu"
    assert f"FMU folder: {home / 'fmus'} (per-user cache, $OPTOCOOL_HOME)" in out, out
    assert f"built {fmu} " in out and "native binary" in out, out
    assert fmu.is_file() and zipfile.is_zipfile(fmu)
    # what the docs cite is installed: the FMU folder (--where), the docs' table and plot helper
    assert _run([exe, "build-fmu", "--where"], cwd, env).strip() == str(home / "fmus")
    assert "| `q[b,j]` | 16 |" in _run([py, "-m", "optocool.studies.fmu_docs", "table", fmu], cwd, env)
    assert list(cwd.iterdir()) == []

    # train a tiny run by config name (package data), into runs/<name> under the cwd
    out = _run([exe, "train", "four_mode_linear", *TINY], cwd, env)
    run = cwd / "runs" / "four_mode_linear"
    assert f"run written to {run}" in out, out
    for name in ("checkpoint.pt", "config.json", "learning_curve.csv"):
        assert (run / name).is_file(), name
    curve = (run / "learning_curve.csv").read_text().splitlines()
    assert len(curve) == 3 and curve[0].startswith("epoch,")  # header + 2 epochs
    assert json.loads((run / "config.json").read_text())["train"]["epochs"] == 2

    # evaluate the run: metrics with finite numbers, the report and figures
    out = _run([exe, "evaluate", "runs/four_mode_linear"], cwd, env)
    assert "cooling factor" in out and "8 x 100 steps" in out, out
    m = json.loads((run / "metrics.json").read_text())
    assert m["settings"]["trajectories"] == 8 and m["settings"]["steps"] == 100
    assert Path(m["settings"]["fmu"]) == fmu
    for x in (
        m["cooling_factor"],
        m["cooling_factor_se"],
        m["initial"]["total"],
        m["final"]["total"],
        *m["final"]["per_mode"],
        *m["curve"]["mean_total"],
    ):
        assert isinstance(x, float) and math.isfinite(x), m
    assert 0 < m["final"]["total"] < 1e4 and m["cooling_factor"] > 0
    assert (run / "report.md").is_file() and list((run / "figures").glob("*.png"))

    # gymnasium.make on the registered id: builds its B = 1 FMU into the cache on first use
    code = (
        "import json, gymnasium, optocool.envs.gym_env as g\n"
        "env = gymnasium.make('optocool/FourModeCooling-v0', max_episode_steps=10)\n"
        "obs, info = env.reset(seed=0)\n"
        "obs2, r, term, trunc, info2 = env.step(env.action_space.sample())\n"
        "print(json.dumps({'file': g.__file__, 'obs': obs.tolist(), 'obs2': obs2.tolist(), 'r': float(r),"
        " 'done': bool(term or trunc), 'E0': float(info['energy_total'])}))\n"
        "env.close()\n"
    )
    res = json.loads(_run([py, "-c", code], cwd, env).splitlines()[-1])
    assert Path(res["file"]).resolve().is_relative_to(venv.resolve())
    assert len(res["obs"]) == len(res["obs2"]) == 2 and res["obs"] != res["obs2"]
    assert all(math.isfinite(v) for v in (*res["obs"], *res["obs2"], res["r"], res["E0"]))
    assert not res["done"] and res["E0"] > 0
    assert (home / "fmus" / "MembraneCavity_four_mode_linear_b1.fmu").is_file()
    assert sorted(p.name for p in cwd.iterdir()) == ["runs"]  # nothing else written to the cwd
