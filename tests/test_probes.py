"""Hostile input and faults (issue 23): every probe ends with one line and its exit code, never a
hang or a traceback.

The probes are a table: one row per probe, each the command (run in a subprocess, with a timeout,
in a fresh folder), the exit code it must give and the first words of its one-line message. Rows
that take more than a few seconds carry ``slow`` and run under ``-m slow``.
"""

from __future__ import annotations

import errno
import io
import os
import re
import subprocess
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from optocool.loading import CONFIG_DIR
from optocool.noise_file import input_signals, write_input_csv

PY = sys.executable


@dataclass(frozen=True)
class Probe:
    """``make(folder, fmus) -> argv`` writes the probe's input files into ``folder`` and returns the
    command after ``python``; the run must exit with ``rc`` and print one line starting with
    ``start`` (``{d}``: the folder) on stderr."""

    name: str
    make: Callable
    rc: int
    start: str
    slow: bool = False
    timeout: float = 120.0
    env: dict = field(default_factory=dict)
    #: pythonfmu's stock binary corrupts the heap at interpreter exit (known, upstream): after the
    #: one-line error the process may die with SIGABRT and "corrupted double-linked list"
    stock_exit: bool = False


def _noise(folder: Path, fmu: Path, drive=0.0, xi_scale=1.0, steps=20, h=0.05) -> Path:
    """A noise file for a B = 1, N = 4 FMU: seeded normals (times xi_scale) and a constant drive."""
    xi = np.random.default_rng(1).standard_normal((steps, 1, 4, 2)) * xi_scale
    # every input of the FMU a column (the detector's xi_y, xi_F as zeros: no 'held at start' note)
    det = {"xi_y": np.zeros((steps, 1)), "xi_F": np.zeros((steps, 1, 4))}
    return write_input_csv(folder / "noise.csv", input_signals(xi, h, np.full((steps, 1), drive), **det))


def _make(out: str, *args: str, mkdir: bool = False):
    """``noise_file make OUT --fmu FMU --steps 20 --step-size 0.05 ARGS`` (OUT in the folder unless absolute)."""

    def make(folder, fmus):
        if mkdir:
            (folder / out).mkdir()
        opts = {"--steps": "20", "--step-size": "0.05", **dict(zip(args[::2], args[1::2]))}
        fmu = fmus("four_mode_linear", 1)
        return ["-m", "optocool.noise_file", "make", str(folder / out), "--fmu", str(fmu)] + [
            x for kv in opts.items() for x in kv
        ]

    return make


def _simulate(binary: str, rename: tuple[str, str] | None = None, **noise):
    def make(folder, fmus):
        fmu = fmus("four_mode_linear", 1, binary)
        f = _noise(folder, fmu, **noise)
        if rename:
            head, _, rest = f.read_text().partition("\n")
            f.write_text(head.replace(f'"{rename[0]}"', f'"{rename[1]}"') + "\n" + rest)
        return ["-m", "optocool.noise_file", "simulate", str(fmu), str(f), "--output-file", str(folder / "out.csv")] + [
            "--start-values",
            "noise_source",
            "input",
        ]

    return make


PROBES = [
    # item 1: a refused step (fmi2Discard) must not make fmpy retry it forever
    *(
        Probe(f"drive above drive_max ({b})", _simulate(b, drive=1e9), 2, "error: ", timeout=60)
        for b in ("native", "stock")
    ),
    *(
        Probe(
            f"xi overflowing the state ({b})",
            _simulate(b, xi_scale=1e300),
            2,
            "error: ",
            timeout=60,
            stock_exit=b == "stock",
        )
        for b in ("native", "stock")
    ),
    Probe("a valid noise file", _simulate("native"), 0, "", timeout=60),
    # item 8: a misspelt or unknown column is refused, naming it and the FMU's inputs
    *(
        Probe(f"a noise file with column {bad!r}", _simulate("native", rename=("drive[1]", bad)), 2, start, timeout=60)
        for bad, start in (
            ("Drive[1]", "error: {d}/noise.csv: column 'Drive[1]' is not an input of "),
            ("drive[2]", "error: {d}/noise.csv: column 'drive[2]' is not an input of "),
            ("xi[1,5,1]", "error: {d}/noise.csv: column 'xi[1,5,1]' is not an input of "),
        )
    ),
    # items 4, 8: noise_file make
    Probe("make into a folder", _make("out", mkdir=True), 2, "error: cannot write {d}/out: it is a directory"),
    Probe("make onto a read-only location", _make("/sys/noise.csv"), 2, "error: cannot write /sys/noise.csv: "),
    Probe("make 10**7 steps", _make("n.csv", "--steps", "10000000"), 2, "error: --steps = 10000000: must be in [1, "),
    *(
        Probe(f"make --drive {v}", _make("n.csv", "--drive", v), 2, f"error: --drive = {v}: must be a finite number")
        for v in ("nan", "inf")
    ),
    # item 3: sweeps that cannot run end within ~30 s with one line instead of waiting forever
    Probe(
        "sweep --address 127.0.0.1:1 (nothing listens)",
        lambda d, f: _sweep(d, "--address", "127.0.0.1:1"),
        2,
        "error: cannot reach Ray at 127.0.0.1:1: ",
        timeout=30,
    ),
    Probe(
        "sweep --address to a host that does not answer",
        lambda d, f: _sweep(d, "--address", "10.255.255.1:6379"),
        2,
        "error: cannot reach Ray at 10.255.255.1:6379: ",
        timeout=30,
    ),
    Probe(
        "sweep --cpus-per-trial 100 on a 1-cpu Ray",
        lambda d, f: _sweep(d, "--num-cpus", "1", "--cpus-per-trial", "100"),
        2,
        "error: --cpus-per-trial = 100: more than the 1 CPUs of the Ray cluster",
        timeout=90,
        slow=True,
    ),
    Probe(
        "sweep with train.workers = 4 on a 1-cpu Ray",
        lambda d, f: _sweep(d, "--num-cpus", "1", "--set", "train.workers=4", "--set", "train.batch=8"),
        2,
        "error: train.workers = 4: a trial reserves 4 CPUs, which is more than the 1 CPUs of the Ray cluster",
        timeout=90,
        slow=True,
    ),
    # item 7: bounded reads
    Probe(
        "train /dev/zero", lambda d, f: ["-m", "optocool.cli", "train", "/dev/zero"], 2, "error: /dev/zero: larger than"
    ),
    Probe(
        "a 2 MB config",
        lambda d, f: ["-m", "optocool.cli", "train", str(_big(d / "big.toml", 2 << 20))],
        2,
        "error: {d}/big.toml: larger than 1048576 bytes",
    ),
    Probe(
        "noise file /dev/zero",
        lambda d, f: ["-m", "optocool.noise_file", "simulate", str(f("four_mode_linear", 1)), "/dev/zero"],
        2,
        "error: /dev/zero: larger than",
    ),
    Probe(
        "evaluate a run whose checkpoint is 1.1 GB (sparse)",
        lambda d, f: ["-m", "optocool.cli", "evaluate", str(_big(d / "run" / "checkpoint.pt", 1100 << 20).parent)],
        2,
        "error: {d}/run/checkpoint.pt: 1153433600 bytes, larger than",
    ),
    # issue 31, hostile 6: limits with values beyond double precision: one line, no RuntimeWarnings first
    *(
        Probe(
            f"limits {' '.join(kv)}",
            lambda d, f, kv=kv: [
                "-m",
                "optocool.cli",
                "limits",
                "four_mode_linear",
                *(x for i in kv for x in ("--set", i)),
            ],
            2,
            start,
        )
        for kv, start in (
            (["plant.g=[1e300, 1e300, 1e300, 1e300]"], "error: lqr: the Riccati equation has no stabilising solution"),
            (["plant.dt=1e-300"], "error: lqr: the Riccati equation has no stabilising solution"),
            (  # issue 31, hostile 5: refused with the config, before any work
                ["plant.imprecision=1e308", "policy.observation='signal'"],
                f"error: {CONFIG_DIR / 'four_mode_linear.toml'} with --set [plant]: imprecision = 1e+308 with "
                "dt = 0.05: the signal's noise sqrt(imprecision/dt) xi_y overflows",
            ),
        )
    ),
]


def _sweep(folder: Path, *args: str) -> list[str]:
    return ["-m", "optocool.cli", "sweep", "four_mode_linear_fast", "--seeds", "0", "--out", str(folder / "sw"), *args]


def _big(path: Path, size: int) -> Path:
    """A sparse file of ``size`` zero bytes (no disk used)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.truncate(size)
    return path


def run_probe(p: Probe, folder: Path, fmus) -> tuple[int, str]:
    argv = p.make(folder, fmus)
    r = subprocess.run(
        [PY, *argv], cwd=folder, capture_output=True, text=True, timeout=p.timeout, env={**_env(), **p.env}
    )
    return r.returncode, r.stderr


def _env() -> dict:
    return dict(os.environ)


@pytest.mark.parametrize(
    "probe", [pytest.param(p, id=p.name, marks=[pytest.mark.slow] if p.slow else []) for p in PROBES]
)
def test_probe(probe: Probe, tmp_path, build_fmu):
    rc, err = run_probe(probe, tmp_path, build_fmu)
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    if probe.stock_exit and rc == -6 and lines[-1:] == ["corrupted double-linked list"]:
        rc, lines = probe.rc, lines[:-1]  # the known crash after the error line: the error line still checked
    assert rc == probe.rc, err
    if probe.rc:
        assert len(lines) == 1 and lines[0].startswith(probe.start.format(d=tmp_path)), err


# ----------------------------------------------------------------------------- in-process probes
@dataclass(frozen=True)
class CliProbe:
    """A probe of ``optocool ARGV`` run in this process (``cli.main``: no interpreter start-up, so a
    row takes well under a second): ``argv(folder)`` -> the arguments; exit ``rc`` and one line on
    stderr starting with ``start`` (``{d}``: the folder). ``memory``: this machine's memory as the
    memory checks see it [bytes] (None: the real one)."""

    name: str
    argv: Callable
    rc: int
    start: str
    memory: int | None = None


def _set(*items: str, cmd: str = "configs", config: str = "four_mode_linear_fast") -> Callable:
    return lambda d: [cmd, config, *(x for item in items for x in ("--set", item))]


def _train(*items: str) -> Callable:
    return lambda d: [
        "train",
        "four_mode_linear_fast",
        "--run-dir",
        str(d / "run"),
        *(x for i in items for x in ("--set", i)),
    ]


GiB = 1 << 30
CLI_PROBES = [
    # item 4: seeds beyond what torch and NumPy take are refused when the config is read
    *(
        CliProbe(f"{key} = {v}", _set(f"{key}={v}"), 2, f"error: {key} = {v}: must be an integer in [0, 2**63 - 1]")
        for key in ("train.seed", "eval.seed", "train.validate_seed")
        for v in (2**64, -1)
    ),
    # item 4: devices torch has no use of here
    *(
        CliProbe(f"train.device = {dev}", _train(f"train.device='{dev}'"), 2, f"error: train.device = '{dev}': ")
        for dev in ("meta", "mps", "cuda", "cuda:7", "xla")
    ),
    # item 4: network widths: bounded, integers, and their memory counted (PPO's critic and buffers too)
    CliProbe(
        "policy.hidden = [65536, 65536]",
        _set("policy.hidden=[65536, 65536]"),
        2,
        "error: policy.hidden = [65536, 65536]: the policy network (4.3e+09 weights",
        memory=16 * GiB,
    ),
    CliProbe(
        "ppo.critic_hidden = [30000, 30000]",
        _set("ppo.critic_hidden=[30000, 30000]"),
        2,
        "error: ppo.critic_hidden = [30000, 30000]: the critic network (9e+08 weights",
        memory=16 * GiB,
    ),
    CliProbe(
        "ppo.critic_hidden = [1e6, 1e6]",
        _set("ppo.critic_hidden=[1e6, 1e6]"),
        2,
        "error: {d_config} with --set [ppo].critic_hidden = [1000000.0, 1000000.0]: must be a list of integers",
    ),
    CliProbe(
        "ppo.critic_hidden = [1000000, 1000000]",
        _set("ppo.critic_hidden=[1000000, 1000000]"),
        2,
        "error: ppo.critic_hidden = [1000000, 1000000]: must be a list of 1 to 64 widths in [1, 65536]",
    ),
    CliProbe(
        "policy.hidden = [1] * 65",
        _set("policy.hidden=[" + ", ".join(["1"] * 65) + "]"),
        2,
        "error: policy.hidden = [1, 1, 1",
    ),
    CliProbe(
        "PPO's buffers count (train.steps x batch that fit REINFORCE's)",
        _set("train.steps=20000", "train.batch=2500", config="four_mode_linear_ppo"),
        2,
        "error: train.steps = 20000 x train.batch = 2500: the training buffers (PPO's included): needs",
        memory=16 * GiB,
    ),
    # item 8: silent truncation and missing bounds
    CliProbe(
        "policy.hidden = [16.7]",
        _set("policy.hidden=[16.7]"),
        2,
        "error: {d_config} with --set [policy].hidden = [16.7]: must be a list of integers",
    ),
    CliProbe(
        "train.epochs = 10**9", _set(f"train.epochs={10**9}"), 2, f"error: train.epochs = {10**9}: must be in [1, "
    ),
    CliProbe(
        "an integer beyond int64",
        _set(f"eval.record_every={2**70}"),
        2,
        "error: {d_config} with --set [eval].record_every",
    ),
    # item 4: nesting deeper than the parsers' recursion
    CliProbe(
        "TOML nested 100000 deep",
        lambda d: ["configs", str(_deep(d / "deep.toml", "a = ", "[", "]"))],
        2,
        "error: {d}/deep.toml: nested too deeply",
    ),
    CliProbe(
        "TOML tables nested 5000 deep",
        lambda d: ["configs", str(_deep(d / "deep.toml", "x = ", "{a = ", "}", depth=5000))],
        2,
        "error: {d}/deep.toml: nested too deeply",
    ),
    CliProbe(
        "JSON nested 100000 deep",
        lambda d: ["configs", str(_deep(d / "config.json", '{"plant": ', "[", "]", "}"))],
        2,
        "error: {d}/config.json: nested too deeply",
    ),
    CliProbe(
        "--set nested 100000 deep", _set("train.x=" + "[" * 100000 + "]" * 100000), 2, "error: --set 'train.x=[[[[[["
    ),
    # issue 31 friction 2: a plugin that cannot be loaded is one line naming it
    CliProbe(
        "--plugin of a module that is not there",
        lambda d: ["--plugin", "no_such_optocool_plugin", "configs"],
        2,
        "error: plugin 'no_such_optocool_plugin' (--plugin) failed to load: ModuleNotFoundError: ",
    ),
    CliProbe(
        "--plugin of a file that is not there",
        lambda d: ["configs", "four_mode_linear", "--plugin", str(d / "nope.py")],
        2,
        "error: plugin '{d}/nope.py' (--plugin): no such file",
    ),
    *(
        CliProbe(
            f"--plugin of a file that {what}",
            lambda d, code=code: ["configs", "--plugin", str(_text(d / "bad_plugin.py", code))],
            2,
            "error: plugin '{d}/bad_plugin.py' (--plugin) failed to load: " + start,
        )
        for what, code, start in (
            ("raises", "raise RuntimeError('boom')", "RuntimeError: boom"),
            ("does not parse", "def (:", "SyntaxError: "),
            ("exits", "raise SystemExit(3)", "SystemExit: 3"),
            (
                "registers a taken name",
                "from optocool.controllers.registry import CONTROLLERS, register\nregister(CONTROLLERS['no_feedback'])",
                "ConfigError: controller 'no_feedback': already registered",
            ),
        )
    ),
    CliProbe("--plugin without a name", lambda d: ["configs", "--plugin"], 2, "error: --plugin: give a module name"),
    # issue 31 friction 3: a learned_seeds.json that is not there is named before any work, with the fix
    CliProbe(
        "--learned-from a file that is not there",
        lambda d: ["compare", "four_mode_linear", "--learned", "x", "--learned-from", str(d / "nope.json")],
        2,
        "error: learned results {d}/nope.json: no such file (--learned-from; an installed package ships none): "
        "write it with `python -m optocool.studies.seeds summarise",
    ),
    CliProbe(
        "--learned-from without --learned",
        lambda d: ["compare", "four_mode_linear", "--learned-from", str(d)],
        2,
        "error: --learned-from: give the entries to read from it with --learned ENTRY",
    ),
    # issue 31, hostile 5: a plant whose output overflows is named as such, not as a too large train.lr
    CliProbe(
        "train with plant.imprecision = 1e308",
        _train("plant.imprecision=1e308", "policy.observation='signal'"),
        2,
        "error: {d_config} with --set [plant]: imprecision = 1e+308 with dt = 0.05: the signal's noise "
        "sqrt(imprecision/dt) xi_y overflows; imprecision must be < dt * 1.798e+308 = 8.988e+306",
    ),
    CliProbe(
        "train with plant.g = [1e300] * 4",
        _train("plant.g=[1e300, 1e300, 1e300, 1e300]", "train.epochs=1", "train.batch=8", "train.steps=20"),
        2,
        "error: the plant's output became non-finite (fmi2DoStep returned Discard): the step from t = 0.0 by "
        "0.05 gave energy_total[1] = inf (the state overflows: a drive or coupling too large or an unstable rk4 "
        "step, with g[1] = 1e+300, drive_max = 10.0, dt = 0.05, integrator = 'exact'); state left unchanged",
    ),
    CliProbe(
        "policy.obs_scale = 1e-320",
        _set("policy.obs_scale=1e-320"),
        2,
        "error: policy.obs_scale = 1e-320: must be 0 (the thermal rms",
    ),
]


def _text(path: Path, text: str) -> Path:
    path.write_text(text + "\n")
    return path


def _deep(path: Path, head: str, open_: str, close: str, tail: str = "", depth: int = 100000) -> Path:
    """A file nested ``depth`` deep: head + open_ * depth + "1" + close * depth + tail."""
    path.write_text(head + open_ * depth + "1" + close * depth + tail + "\n")
    return path


@pytest.mark.parametrize("probe", [pytest.param(p, id=p.name) for p in CLI_PROBES])
def test_cli_probe(probe: CliProbe, tmp_path, capsys, monkeypatch):
    import signal

    from optocool import cli, loading, machine

    if probe.memory is not None:
        monkeypatch.setattr(machine, "memory_bytes", lambda: probe.memory)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        rc = cli.main(probe.argv(tmp_path))
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    err = capsys.readouterr().err
    # a training's progress bar (it draws at the start and on closing) is not an error line
    lines = [line for line in err.strip().splitlines() if not line.endswith("epoch/s]")]
    start = probe.start.format(d=tmp_path, d_config=loading.CONFIG_DIR / "four_mode_linear_fast.toml")
    assert rc == probe.rc and len(lines) == 1 and lines[0].startswith(start), err


# ----------------------------------------------------------------------------- item 1, FMI level
_SIMULATE = textwrap.dedent(
    """
    import sys
    import numpy as np
    from fmpy import simulate_fmu
    from optocool.noise_file import input_signals
    fmu, drive, scale = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    xi = np.random.default_rng(1).standard_normal((20, 1, 4, 2)) * scale
    log = []
    res = simulate_fmu(fmu, stop_time=1.0, output_interval=0.05, input=input_signals(xi, 0.05, np.full((20, 1), drive)),
                       start_values={"noise_source": "input"}, debug_logging=True,
                       logger=lambda c, n, st, cat, msg: log.append((st, msg.decode())))
    print(len(res), res["time"][-1])
    print([m for st, m in log if st >= 3][-1] if any(st >= 3 for st, m in log) else "")
    sys.stdout.flush()
    import os
    os._exit(0)  # pythonfmu's stock binary can corrupt the heap at interpreter exit (after the run)
    """
)


@pytest.mark.parametrize("binary", ["native", "stock"])
@pytest.mark.parametrize(
    "drive, scale, reason",
    [
        (1e9, 1.0, "drive[1] = 1000000000.0: must be finite and in"),
        (0.0, 1e300, "the plant's output became non-finite: the step from t = 0.0 by 0.05 gave"),
    ],
)
def test_fmpy_stops_at_a_refused_step(build_fmu, binary, drive, scale, reason):
    """fmpy.simulate_fmu retries a discarded step while fmi2Terminated is false: the FMU reports
    terminated = true and the last successful time (the Reference-FMUs' semantics), so the run
    ends at t = 0 with the FMU's reason logged."""
    fmu = build_fmu("four_mode_linear", 1, binary)
    r = subprocess.run(
        [PY, "-c", _SIMULATE, str(fmu), str(drive), str(scale)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    # fmpy warns (on stdout) about the detector's inputs xi_y, xi_F that the noise file leaves at 0
    out = [line for line in r.stdout.splitlines() if not line.startswith("Warning: missing input")]
    rows, last = out[0].split()
    assert float(last) == 0.0 and int(rows) <= 2, r.stdout
    assert out[1].startswith(reason), r.stdout


def test_terminated_is_false_again_after_an_accepted_step(fmu_b1, open_fmu):
    """The native library's fmi2Terminated follows the last step: a retry with a valid input goes on."""
    from fmpy.fmi2 import fmi2LastSuccessfulTime, fmi2Terminated

    from optocool.fmi import FMUError
    from tests.conftest import four_mode

    plant = open_fmu(fmu_b1, four_mode())
    plant.reset()
    raw = plant.fmu._fmu
    assert not raw.getBooleanStatus(fmi2Terminated)
    with pytest.raises(FMUError, match="Discard"):
        plant.step(np.array([1e9]), np.zeros((1, 4, 2)))
    assert raw.getBooleanStatus(fmi2Terminated) and raw.getRealStatus(fmi2LastSuccessfulTime) == 0.0
    plant.step(np.array([1.0]), np.zeros((1, 4, 2)))
    assert not raw.getBooleanStatus(fmi2Terminated) and raw.getRealStatus(fmi2LastSuccessfulTime) == plant.cfg.dt


def test_a_signal_that_overflows_is_discard_naming_the_plant_values(fmu_b1, open_fmu):
    """Issue 31, hostile 5: y = Q + sqrt(imprecision/dt) xi_y overflowing with a finite state (a huge
    xi_y input) is a refused step (fmi2Discard, state and time unchanged) whose error names y and
    the plant values it depends on as the config spells them; the next valid step goes on."""
    from optocool.fmi import PlantOutputError
    from tests.conftest import four_mode

    plant = open_fmu(fmu_b1, four_mode(imprecision=1e10))
    plant.reset()
    drive, xi = plant.inputs
    xi_y, _ = plant.detector_inputs
    xi[...], xi_y[...] = 0.5, 1e308
    with pytest.raises(PlantOutputError) as e:
        plant.step_inputs()
    assert str(e.value) == (
        "the plant's output became non-finite (fmi2DoStep returned Discard): the step from t = 0.0 by 0.05 gave "
        "y[1] = inf (y = Q + sqrt(imprecision/dt) xi_y overflows with imprecision = 10000000000.0, "
        "dt = 0.05, xi_y[1] = 1e+308); state left unchanged"
    )
    assert plant.time == 0.0 and np.all(plant.state()[1] == 0.0)
    xi_y[...] = 1.0
    Q, _ = plant.step_inputs()
    assert np.isfinite(plant.y).all() and plant.time == plant.cfg.dt and np.all(plant.state()[1] != 0.0)


def test_a_start_signal_that_overflows_is_refused(fmu_b1, open_fmu):
    """Issue 31, hostile 5: the start state's signal y(0) = Q + sqrt(imprecision/dt) xi_y(0) is an
    output too: a non-finite one refuses fmi2ExitInitializationMode, naming it."""
    from optocool.fmi import FMUError
    from tests.conftest import four_mode

    plant = open_fmu(fmu_b1, four_mode(imprecision=1e10))
    with pytest.raises(FMUError, match=re.escape("the start state gives y[1] = inf: the start state's outputs")):
        plant.reset(xi_y0=1e308)


@pytest.mark.parametrize("imprecision, dt", [(1e308, 0.05), (1.0, 1e-310)])
def test_an_imprecision_whose_noise_scale_overflows_is_refused_at_initialisation(imprecision, dt):
    """Issue 31, hostile 5: imprecision/dt must be finite (else y = +-inf at every step)."""
    from optocool_plant.params import PlantConfig

    with pytest.raises(
        ValueError, match="^" + re.escape(f"imprecision = {imprecision!r} with dt = {dt!r}: the signal")
    ):
        PlantConfig(imprecision=imprecision, dt=dt)
    PlantConfig(imprecision=1e300, dt=0.05)  # 2e301: finite, allowed


# ----------------------------------------------------------------------------- items 2 and 6: files
def _tiny(**kw):
    from dataclasses import replace

    from optocool.config import default_config

    cfg = default_config("four_mode_linear")
    return replace(cfg, train=replace(cfg.train, **{**dict(batch=8, steps=40, epochs=1, checkpoint_every=1), **kw}))


@pytest.fixture(scope="module")
def fmu8(build_fmu):
    return build_fmu("four_mode_linear", 8)


def test_re_evaluating_on_a_full_disk_keeps_the_previous_evaluation(fmu8, tmp_path, monkeypatch):
    """The trajectories and the metrics describing them are replaced together or not at all, and
    the error names the file (issue 23 item 2)."""
    import errno

    import optocool.rollout as rollout_mod
    from optocool.studies.evaluate import METRICS, TRAJECTORIES, evaluate
    from optocool.training.engine import train
    from optocool.training.runfolder import RunFolderError

    run = tmp_path / "run"
    train(_tiny(), run, progress=False, fmu_path=fmu8)
    evaluate(run, 8, 20, batch=8, progress=False, fmu_path=fmu8, figures=False)
    before = {n: (run / n).read_bytes() for n in (TRAJECTORIES, METRICS)}
    real = rollout_mod.np.savez_compressed

    def full(f, **arrays):
        real(f, **arrays)  # most of the file made it
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rollout_mod.np, "savez_compressed", full)
    with pytest.raises(RunFolderError) as e:
        evaluate(run, 16, 30, batch=8, progress=False, fmu_path=fmu8, figures=False)
    assert str(e.value).startswith(f"cannot write {run / TRAJECTORIES}: No space left on device"), e.value
    assert {n: (run / n).read_bytes() for n in before} == before
    assert sorted(p.name for p in run.iterdir() if p.name.endswith(".tmp")) == []


@pytest.mark.parametrize("name", ["checkpoint.pt.tmp"])
def test_a_planted_link_at_a_temporary_name_is_never_written_through(fmu8, tmp_path, name):
    """Item 6: the temporary files have fresh names (O_EXCL), so a link planted where an older
    version put its temporary file does not redirect the write."""
    from optocool.training.checkpoint import load_checkpoint
    from optocool.training.engine import train

    target = tmp_path / "shared.txt"
    target.write_text("not yours\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / name).symlink_to(target)
    train(_tiny(), run, progress=False, fmu_path=fmu8)
    assert target.read_text() == "not yours\n" and load_checkpoint(run / "checkpoint.pt")["epoch"] == 1


@pytest.mark.parametrize("name", ["config.json", "learning_curve.csv"])
def test_a_planted_link_at_a_run_file_is_refused_naming_it(fmu8, tmp_path, name):
    from optocool.training.engine import train
    from optocool.training.runfolder import RunFolderError

    target = tmp_path / "shared.txt"
    target.write_text("not yours\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / name).symlink_to(target)
    with pytest.raises(RunFolderError) as e:
        train(_tiny(), run, progress=False, fmu_path=fmu8)
    assert f"{run / name} is a symbolic link" in str(e.value), e.value
    assert target.read_text() == "not yours\n"


# ----------------------------------------------------------------------------- item 8: FMU state
def test_every_single_bit_flip_of_a_serialised_state_is_refused(fmu_b1, open_fmu):
    """A changed bit anywhere (header, Real buffer, digest) fails fmi2DeSerializeFMUstate: 200
    seeded positions over the whole byte string, the first and last byte included."""
    from optocool.fmi import FMUError
    from tests.conftest import four_mode

    plant = open_fmu(fmu_b1, four_mode(), noise_source="internal", seed=3)
    plant.reset()
    plant.step(np.array([1.0]))
    inst = plant.fmu
    s = inst.get_state()
    data = inst.serialize_state(s)
    inst.free_state(s)
    inst.free_state(inst.deserialize_state(data))  # the unchanged bytes load
    rng = np.random.default_rng(23)
    bits = np.concatenate([[0, 8 * len(data) - 1], rng.choice(8 * len(data), 198, replace=False)])
    accepted = []
    for bit in bits:
        b = bytearray(data)
        b[bit // 8] ^= 1 << (bit % 8)
        try:
            inst.free_state(inst.deserialize_state(bytes(b)))
            accepted.append(int(bit))
        except FMUError:
            pass
    assert accepted == [], f"{len(accepted)} of {len(bits)} flips accepted, e.g. bit {accepted[:5]}"


# ----------------------------------------------------------------------------- item 5: signals
_BUSY = (
    "import sys, time\n"
    "from optocool import cli\n"
    "def busy(a):\n"
    "    print('ready', flush=True)\n"
    "    time.sleep(60)\n"
    "cli._cmd_limits = busy\n"
    "sys.exit(cli.main(['limits', 'four_mode_linear']))\n"
)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_stop_signal_gives_one_line_and_128_plus_its_number(sig):
    import signal

    p = subprocess.Popen([PY, "-c", _BUSY], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        p.send_signal(getattr(signal, sig))
        _, err = p.communicate(timeout=30)
    finally:
        p.kill()
        p.wait(timeout=30)
    assert p.returncode == 128 + getattr(signal, sig), (p.returncode, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"stopped by {sig} (checkpoints written so far are kept"), err


# ----------------------------------------------------------------------------- item 4: forged checkpoints
def _forge_history(ck):
    del ck["history"][0]["mean_return"]


def _forge_history_value(ck):
    ck["history"][0]["wall_time"] = "yesterday"


def _forge_numpy_rng(state):
    def forge(ck):
        ck["rng"]["numpy"] = state

    return forge


def _forge_torch_rng(value):
    def forge(ck):
        ck["rng"]["torch"] = value

    return forge


def _forge_optimizer_shape(ck):
    state = ck["optimizer"]["state"]
    k = sorted(state)[0]
    state[k]["exp_avg"] = torch.zeros(3)


def _forge_optimizer_groups(ck):
    ck["optimizer"]["param_groups"][0]["lr"] = "fast"


def _forge_baseline(ck):
    ck["return_baseline"] = {"sum": "much", "count": 1}


def _forge_epoch(ck):
    ck["epoch"] = 2  # more epochs than the history holds


def _forge_deep(ck):
    x = []
    for _ in range(5000):
        x = [x]
    ck["history"][0]["deep"] = x


try:
    import torch
except ImportError:  # pragma: no cover
    torch = None

FORGERIES = {
    "history without a column": (_forge_history, "key 'history'"),
    "history with a text value": (_forge_history_value, "key 'history'"),
    "numpy rng: another generator": (
        _forge_numpy_rng({"bit_generator": "MT19937", "state": {"key": [0] * 624, "pos": 0}}),
        "key 'rng'",
    ),
    "numpy rng: a state beyond 128 bits": (
        _forge_numpy_rng(
            {"bit_generator": "PCG64", "state": {"state": 2**200, "inc": 1}, "has_uint32": 0, "uinteger": 0}
        ),
        "key 'rng'",
    ),
    "numpy rng: not a dict": (_forge_numpy_rng([1, 2]), "key 'rng'"),
    "torch rng: three bytes": (_forge_torch_rng(None), "key 'rng'"),
    "optimizer: a moment of another shape": (_forge_optimizer_shape, "key 'optimizer'"),
    "optimizer: a text learning rate": (_forge_optimizer_groups, "key 'optimizer'"),
    "return baseline: a text sum": (_forge_baseline, "'return_baseline'"),
    "epoch beyond the history": (_forge_epoch, "key 'epoch'"),
    "history nested 5000 deep": (_forge_deep, ""),
}


@pytest.fixture(scope="module")
def trained_run(fmu8, tmp_path_factory):
    from optocool.training.engine import train

    run = tmp_path_factory.mktemp("forged") / "run"
    train(_tiny(epochs=1), run, progress=False, fmu_path=fmu8)
    return run


@pytest.mark.parametrize("forgery", list(FORGERIES))
def test_a_forged_checkpoint_with_a_valid_checksum_is_refused_naming_it(forgery, trained_run, fmu8, tmp_path):
    """Item 4: a checkpoint whose checksum is right (anyone can recompute it) but whose history,
    generator states, optimizer state or counters do not fit the run gives one CheckpointError
    naming the file and the key, before anything is trained or written."""
    import shutil
    import sys

    from optocool.training.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from optocool.training.engine import train

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    ck = load_checkpoint(run / "checkpoint.pt")
    forge, key = FORGERIES[forgery]
    forge(ck)
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(20000)  # a forger may write deeper than optocool reads
    try:
        save_checkpoint(run / "checkpoint.pt", ck)
    finally:
        sys.setrecursionlimit(limit)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(CheckpointError) as e:
        train(_tiny(epochs=2), run, resume=True, progress=False, fmu_path=fmu8)
    msg = str(e.value)
    assert str(run / "checkpoint.pt") in msg and key in msg and "\n" not in msg, msg
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


# ----------------------------------------------------------------------------- item 4: the real error surfaces
_PARALLEL_MISSING = textwrap.dedent(
    """
    from optocool.config import default_config
    from optocool.fmi import FMUError
    from optocool.parallel import ParallelFMUPlant
    try:
        ParallelFMUPlant(%r, default_config("four_mode_linear").plant, 8, 2)
    except FMUError as e:
        print("FMUError:", e)
    """
)


def test_a_worker_that_cannot_open_its_fmu_reports_why(tmp_path):
    """A worker process whose FMU cannot be opened sends the reason to the parent (FMUError naming
    it), instead of dying with a traceback that leaves the parent an EOFError."""
    missing = tmp_path / "missing.fmu"
    r = subprocess.run([PY, "-c", _PARALLEL_MISSING % str(missing)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert r.stdout.startswith(f"FMUError: FMU worker failed to start: FMU not found: {missing}"), r.stdout


@pytest.mark.parametrize("damage", ["truncated", "not a zip", "a member's bytes flipped"])
def test_a_damaged_fmu_is_an_fmu_error_and_the_cache_rebuilds_it_with_a_notice(
    damage, fmu8, tmp_path, monkeypatch, capsys
):
    """Item 4: a damaged .fmu (BadZipFile, a bad CRC) is an FMUError naming it, and the FMU folder's
    copy is rebuilt with a one-line notice on stderr (the build itself is stubbed: a copy)."""
    import shutil
    import zipfile

    import optocool.fmus as fmus_mod
    from optocool.config import default_config
    from optocool.fmi import FMUError, FMUInstance

    cfg = default_config("four_mode_linear")
    path = tmp_path / fmu8.name
    data = bytearray(fmu8.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "not a zip":
        data = bytearray(b"PK\x03\x04" + bytes(4000))
    else:
        from optocool_plant.build import INDEX_NAME

        with zipfile.ZipFile(fmu8) as z:  # the variable index: read on every open (the XML is not)
            info = z.getinfo(INDEX_NAME)
        at = info.header_offset + 30 + len(info.filename) + len(info.extra) + 10
        data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(FMUError) as e:
        FMUInstance(path).close()
    assert str(e.value).startswith(f"{path}: not a readable FMU ("), e.value

    built = []

    def build(preset, batch, out=None, quiet=False, binary="native", modes=None):
        built.append(batch)
        shutil.copy(fmu8, Path(out) / fmu8.name)
        return Path(out) / fmu8.name

    monkeypatch.setattr(fmus_mod, "build_fmu", build)
    capsys.readouterr()
    assert fmus_mod.ensure_fmu(cfg, 8, out=tmp_path, quiet=True) == path and built == [8]
    FMUInstance(path).close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"note: {path} is damaged (not a readable FMU"), err


# ----------------------------------------------------------------------------- item 5: Ctrl-C
_INTERRUPT_IN_FMU = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from optocool import cli
    from optocool_plant.slave import MembraneCavityBase

    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C live, as in a terminal (a job started with & inherits it ignored)

    real = MembraneCavityBase.do_step

    def do_step(self, t, h):
        os.kill(os.getpid(), signal.SIGINT)  # delivered at the next bytecode: inside fmi2DoStep
        return real(self, t, h)

    def busy(a):
        from optocool.config import default_config
        from optocool.env import CoolingEnv

        MembraneCavityBase.do_step = do_step  # before instantiation: the library binds the method then
        env = CoolingEnv(default_config("four_mode_linear"), 1, fmu_path=sys.argv[1])
        env.reset()
        env.step(np.zeros(1, int))
        print("not interrupted")

    cli._cmd_limits = busy
    sys.exit(cli.main(["limits", "four_mode_linear"]))
    """
)

_INTERRUPT_AT_START = textwrap.dedent(
    """
    import os, signal, sys
    from optocool import cli

    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C live, as in a terminal

    real = cli.parser

    def parser():
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the command line is being read
        return real()

    cli.parser = parser
    sys.exit(cli.main(["train", "four_mode_linear"]))
    """
)


@pytest.mark.parametrize(
    "where, script", [("inside fmi2DoStep", _INTERRUPT_IN_FMU), ("during start-up", _INTERRUPT_AT_START)]
)
def test_ctrl_c_anywhere_gives_the_interrupt_line_and_130(where, script, fmu_b1):
    """Item 5: Ctrl-C while the slave runs inside an FMU call (the slave turns the KeyboardInterrupt
    into fmi2Error) or while the command starts is the interrupt, not an FMU error or a traceback."""
    r = subprocess.run([PY, "-c", script, str(fmu_b1)], capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 130 and "not interrupted" not in r.stdout, (r.returncode, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("interrupted (checkpoints written so far are kept"), r.stderr


@pytest.mark.slow
def test_ctrl_c_with_fmu_workers_is_one_line_and_the_run_resumes_bit_for_bit(tmp_path):
    """Item 5: Ctrl-C (SIGINT to the whole process group, as a terminal sends it) of a training with
    train.workers = 2: the interrupt line and 130, no worker traceback (EOFError,
    KeyboardInterrupt) and no 'leaked shared_memory' warning; the resumed run ends with the weights
    of an uninterrupted one, bit for bit."""
    import signal
    import time

    from optocool.training.checkpoint import load_checkpoint

    sets = ["train.workers=2", "train.batch=8", "train.steps=1000", "train.epochs=8", "train.checkpoint_every=1"]

    def train(run, *extra):
        argv = [PY, "-m", "optocool.cli", "train", "four_mode_linear", "--run-dir", str(run), *extra]
        return argv + [x for s in sets for x in ("--set", s)]

    whole = subprocess.run(train(tmp_path / "whole"), capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]
    p = subprocess.Popen(
        train(tmp_path / "cut"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # Ctrl-C live in the child, as from a terminal (a suite started with & passes SIGINT on ignored)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        t0 = time.time()
        while not (tmp_path / "cut" / "checkpoint.pt").exists() and time.time() - t0 < 300:
            time.sleep(0.05)
        time.sleep(0.3)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    text = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not ln.startswith("train ")]
    assert p.returncode == 130, err[-3000:]
    assert text == [text[-1]] and text[-1].startswith("interrupted (checkpoints written so far are kept"), err[-3000:]
    done = load_checkpoint(tmp_path / "cut" / "checkpoint.pt")["epoch"]
    assert 1 <= done < 8, done
    again = subprocess.run(train(tmp_path / "cut", "--resume"), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    a, b = (load_checkpoint(tmp_path / r / "checkpoint.pt") for r in ("whole", "cut"))
    assert all(torch.equal(a["policy"][k], b["policy"][k]) for k in a["policy"])


# ----------------------------------------------------------------------------- issue 31
def _closed_pipe(argv: list[str]) -> tuple[int, str]:
    """Run ``python ARGV`` into a pipe closed before it writes (``| head -0``): (status, stderr)."""
    proc = subprocess.Popen([PY, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    try:
        proc.stdout.close()
        err = proc.stderr.read().decode()
        return proc.wait(timeout=60), err
    finally:
        proc.kill()


@pytest.mark.parametrize("what", ["optocool configs", "fmu_docs table"])
def test_a_closed_pipe_is_a_quiet_exit(what, fmu_b1):
    """issue 31.8: `optocool configs X | head` ended with `error: Broken pipe` and status 2, `fmu_docs
    ... | head` with a traceback: a closed pipe ends quietly, status 141 (128 + SIGPIPE)."""
    argv = {
        "optocool configs": ["-m", "optocool.cli", "configs", "four_mode_linear"],
        "fmu_docs table": ["-m", "optocool.studies.fmu_docs", "table", str(fmu_b1)],
    }[what]
    rc, err = _closed_pipe(argv)
    assert rc in (0, 141) and err == "", err


class _DiskFullAfter(io.FileIO):
    """A file on a disk that takes ``budget`` more bytes: a write past them writes what fits (a
    partial write, as a full tmpfs does), the next one fails with ENOSPC."""

    budget = 0

    def write(self, b):
        if self.budget <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = super().write(bytes(b)[: self.budget])
        self.budget -= n
        return n


def _full_disk_at_staging(monkeypatch, budget: int) -> list[Path]:
    """Every temporary file write_files stages lies on a disk that takes ``budget`` bytes more; the
    staged names are returned (to check they are gone)."""
    import tempfile

    from optocool import files

    made, real = [], tempfile.mkstemp

    def mkstemp(prefix="", suffix="", dir=None):
        fd, name = real(prefix=prefix, suffix=suffix, dir=dir)
        made.append(Path(name))
        return fd, name

    def fdopen(fd, mode="r", *a, **kw):
        raw = _DiskFullAfter(fd, "wb")
        raw.budget = budget
        return io.BufferedWriter(raw)

    monkeypatch.setattr(files.tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(files.os, "fdopen", fdopen)
    return made


@pytest.mark.parametrize("budget", [0, 1000, 40000])
def test_a_full_disk_during_torch_save_is_one_line_and_keeps_the_checkpoint(tmp_path, monkeypatch, budget):
    """Issue 31, hostile 4: torch.save into a file on a full disk raised RuntimeError ('unexpected pos
    40640 vs 40532', a 43-line traceback from train): the checkpoint is rendered in memory, so the
    full disk is the OSError of the write, one line naming the file; the previous checkpoint stays
    and no temporary file is left."""
    import torch

    from optocool.training.checkpoint import CheckpointError, save_checkpoint

    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"previous")
    payload = {"policy": {"w": torch.zeros(20000)}}  # 80 kB: several buffered writes
    made = _full_disk_at_staging(monkeypatch, budget)
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(path, payload)
    assert str(e.value) == (
        f"cannot write checkpoint {path}: No space left on device (ENOSPC) (the previous checkpoint is kept)"
    )
    assert path.read_bytes() == b"previous" and made and not any(p.exists() for p in made)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


def test_rendering_in_memory_writes_the_same_bytes(tmp_path):
    """write_files renders a writer function into memory first: the file holds what writing into
    the file directly gives (torch.save, np.savez_compressed)."""
    import io

    import torch

    from optocool.files import write_file

    obj = {"format": 2, "policy": {"w": torch.arange(3000, dtype=torch.float32)}, "epoch": 4}
    direct = tmp_path / "direct.pt"
    with open(direct, "wb") as f:
        torch.save(obj, f)
    assert write_file(tmp_path / "staged.pt", lambda f: torch.save(obj, f)).read_bytes() == direct.read_bytes()
    buf = io.BytesIO()
    np.savez_compressed(buf, a=np.arange(100.0))
    assert write_file(tmp_path / "a.npz", lambda f: np.savez_compressed(f, a=np.arange(100.0))).read_bytes() == (
        buf.getvalue()
    )


def test_a_curve_row_on_a_full_disk_is_cut_off_whole(tmp_path):
    """Issue 31, hostile 4: a learning-curve row that the disk takes only part of is cut off again
    (the file ends with the previous whole row) and the error is one line naming the file."""

    from optocool.files import RunFolderError, append_line

    class FullAfter(_DiskFullAfter):
        budget = 7  # bytes the disk still takes

    path = tmp_path / "learning_curve.csv"
    path.write_bytes(b"epoch,E\r\n1,0.5\r\n")
    with FullAfter(path, "ab") as f, pytest.raises(RunFolderError) as e:
        append_line(f, path, "2,0.25\r\n")  # 8 bytes, 7 of which the disk takes
    assert str(e.value) == f"cannot write {path}: No space left on device (ENOSPC) (the lines before are kept)"
    assert path.read_bytes() == b"epoch,E\r\n1,0.5\r\n"
    with FullAfter(path, "ab") as f:
        append_line(f, path, "2,0.25\r\n"[:7])  # what fits is written
    assert path.read_bytes() == b"epoch,E\r\n1,0.5\r\n2,0.25\r"


_DONE = {"task": {"tuning": {"lqg": {"best": {"rho": 0.01}}}, "controllers": {"lqg": {"controller": "LQG", "E": 0.2}}}}


@pytest.mark.parametrize(
    "edit, why",
    [
        (lambda d: [1, 2], "holds a list, not the object optocool writes"),
        (lambda d: {**d, "tasks": "abc"}, "'tasks' is not the tasks -> {tuning, controllers} objects"),
        (lambda d: {**d, "tasks": {"task": {"tuning": {}, "controllers": "abc"}}}, "'tasks' is not the tasks"),
        (lambda d: {**d, "tasks": {"task": {**d["tasks"]["task"], "controllers": {"lqg": "abc"}}}}, "digest"),
        (lambda d: {**d, "tasks": {"task": {**d["tasks"]["task"], "controllers": {}}}}, "digest"),  # row dropped
        (lambda d: {k: v for k, v in d.items() if k != "digest"}, "changed since optocool wrote it"),
        (lambda d: '{"key": ', "unreadable"),
    ],
)
def test_a_hand_edited_partial_comparison_is_set_aside_in_one_line(tmp_path, capsys, edit, why):
    """Issue 31, hostile 7: a hand-edited compare/partial.json ([1, 2], rows 'abc', a row without its
    fields) gave tracebacks deep in the comparison; it is now set aside (partial.json.rejected) with
    one line naming it, and the comparison starts over; the file as written resumes unchanged."""
    import json

    from optocool.studies.compare import PARTIAL, _load_partial, _save_partial

    _save_partial(tmp_path, "k", _DONE)
    assert _load_partial(tmp_path, "k") == _DONE and _load_partial(tmp_path, "other settings") == {}
    assert capsys.readouterr().err == ""
    path = tmp_path / PARTIAL
    edited = edit(json.loads(path.read_text()))
    path.write_text(edited if isinstance(edited, str) else json.dumps(edited))
    assert _load_partial(tmp_path, "k") == {}
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"compare: {path}: ") and why in line, line
    assert line.endswith("; set aside as partial.json.rejected, the comparison runs from the start")
    assert not path.exists() and (tmp_path / (PARTIAL + ".rejected")).exists()


_ORPHAN_PARENT = textwrap.dedent(
    """
    import os, sys, time
    from optocool.rollout import ChunkPool

    pool = ChunkPool(2)
    futures = [pool._ex.submit(time.sleep, 0.2) for _ in range(4)]  # both workers start
    [f.result() for f in futures]
    pids = sorted(pool._ex._processes)
    print(" ".join(map(str, pids)), flush=True)
    time.sleep(600)
    """
)


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (an exited child PID 1 has not reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_their_parent_is_killed():
    """Issue 31, hostile 7: after kill -9 of a command the spawned rollout workers lived on, adopted
    by PID 1 (~250 MB each). Each worker watches its parent's pid and exits once it is gone."""
    import signal
    import time

    proc = subprocess.Popen([PY, "-c", _ORPHAN_PARENT], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        pids = [int(x) for x in proc.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids), pids
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30  # a correctness bound, not a timing: the poll is 0.5 s
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids), [p for p in pids if _alive(p)]
    finally:
        proc.kill()


def test_a_worker_watching_its_parent_exits_at_once_when_the_parent_is_already_gone():
    """exit_with_parent(pid) in a process whose parent is not ``pid`` (it died before the worker
    looked) ends the process at once, status 1."""
    code = "import os, time; from optocool.files import exit_with_parent; exit_with_parent(os.getppid() + 10**7); time.sleep(60)"
    r = subprocess.run([PY, "-c", code], capture_output=True, timeout=30)
    assert r.returncode == 1 and r.stderr == b""


def test_the_warm_start_prints_its_agreement_and_validation():
    """Issue 31, friction 6: the warm start's cloning printed nothing (its agreement and validation
    only in warm_start.json): one console line says them."""
    from optocool.training.engine import warm_start_line

    warm = {
        "name": "cold damping",
        "transitions": 1400,
        "teacher_mean_final_energy": 0.19453,
        "held_out_agreement": 0.8251,
    }
    assert warm_start_line(warm, 6.04) == (
        "warm start from cold damping: 1400 transitions (teacher E(T) = 0.1945 quanta), held-out agreement 0.825 (6.0 s)"
    )
    warm |= {"validation_energy": 0.20871, "validation_se": 0.0031}
    assert warm_start_line(warm, 6.04).endswith(
        ", held-out agreement 0.825, validation 0.2087 +- 0.0031 quanta (6.0 s)"
    )


def test_the_training_summary_states_the_bars_seconds_per_epoch(capsys):
    """Issue 31, friction 6: the summary's s/epoch (rollout + update + validation) disagreed with the
    bar's (wall time); both are now the session's wall time per epoch, and the minutes are those."""
    from optocool.cli import _print_training

    history = [{"epoch": e, "rollout_s": 0.3, "update_s": 0.1} for e in range(1, 13)]
    _print_training({"seconds_per_epoch": 5.0, "epochs_this_session": 10, "history": history, "rollout_share": 0.75})
    assert capsys.readouterr().out.startswith(
        "training: 5.00 s/epoch, 0.8 min for 10 epochs this session; rollout (FMU stepping + per-step policy) 75 %"
    )


def test_evaluate_counts_its_figures(monkeypatch, tmp_path, capsys):
    """Issue 31, friction 6: evaluate wrote its figures (17-33 s) silently: a bar counts them, the
    task figure, each panel and the learning curve."""
    from optocool.config import default_config
    from optocool.studies import plots

    monkeypatch.setattr(plots, "task_figure", lambda cfg, r, path, q=True: path)
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, dpi=110: plt_close(fig) or path)
    monkeypatch.setattr(plots, "_panels", lambda cfg, q: [(c, lambda *a, **k: None, {}, (1, 1)) for c in "abc"])
    monkeypatch.setattr(plots, "plot_learning_curve", lambda csv, path, label="": None)
    out = plots.plot_run(default_config("four_mode_linear"), None, tmp_path, progress=True)
    assert [p.name for p in out] == ["fig3.png", "fig3a.png", "fig3b.png", "fig3c.png"]
    err = capsys.readouterr().err.replace("\r", "\n")
    assert "figures four_mode_linear: 100%" in err and "| 5/5 [" in err, err
    plots.plot_run(default_config("four_mode_linear"), None, tmp_path)
    assert capsys.readouterr().err == ""


def plt_close(fig) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)


def _many_mode_result(N: int):
    """A seeded stand-in evaluation of N modes (the arrays the figures read)."""
    from optocool.rollout import RolloutResult

    rng = np.random.default_rng(0)
    R, M, S, K = 11, 64, 100, 2
    me = np.abs(rng.normal(1, 0.1, (R, N)))
    return RolloutResult(
        "x",
        np.linspace(0, 10, R),
        me,
        me * 0.01,
        me.sum(1),
        me.sum(1) * 0.01,
        rng.normal(size=(M, N, 2)),
        rng.normal(size=(M, N, 2)) * 0.3,
        rng.normal(size=(S + 1, K, N)),
        rng.normal(size=(S + 1, K, N)),
        rng.integers(0, 3, (S, K)).astype(float),
        action_counts=np.ones(3),
        steady_action_counts=np.ones(3),
        steady_energy=np.ones(M),
    )


def test_many_mode_figure_labels_have_whole_subscripts_and_do_not_overlap(monkeypatch, tmp_path):
    """Issue 31, friction 5: fig3.png labelled modes 10+ "omega_1 0" (the subscript took one digit)
    and at N = 16 panel titles ran into each other: subscripts are braced, and no two titles or axis
    labels of the 16-mode task figure overlap (their drawn extents)."""
    from dataclasses import replace

    import matplotlib.pyplot as plt
    from matplotlib.text import Text

    from optocool_plant.params import preset_plant

    from optocool.config import default_config
    from optocool.studies import plots

    cfg = replace(default_config("four_mode_linear"), plant=preset_plant("membrane", 16))
    assert plots._mode_label(9, cfg).startswith(r"mode 10 ($\omega_{10}$ = ")
    kept = {}
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, dpi=110: kept.setdefault("fig", fig) and path)
    plots.task_figure(cfg, _many_mode_result(16), tmp_path / "fig3.png")
    fig = kept["fig"]
    fig.canvas.draw()
    texts = []
    for ax in fig.axes:
        for t in (ax.title, ax.xaxis.label, ax.yaxis.label):
            if isinstance(t, Text) and t.get_visible() and t.get_text():
                texts.append((t.get_text(), t.get_window_extent()))
    plt.close(fig)
    assert any("_{10}" in s for s, _ in texts) and not any(re.search(r"_\d\d", s) for s, _ in texts)
    overlaps = [(a, b) for i, (a, ea) in enumerate(texts) for b, eb in texts[i + 1 :] if ea.overlaps(eb)]
    assert not overlaps, overlaps
