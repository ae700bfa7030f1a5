"""Shared fixtures: the FMUs the tests need, built once per session into a pytest tmp dir.

The CI runs on a clean clone with no prebuilt FMUs, so every FMU is built here with
:func:`optocool_plant.build.build_fmu` from the installed ``optocool_plant`` sources (building is
quick: well under a second for small batches, a few seconds for B in the thousands; the native
library is compiled once per session). The shared fixtures use the default native binary;
``build_fmu(preset, batch, "stock")`` gives pythonfmu's stock binary.
"""

from __future__ import annotations

import os
import sysconfig
from pathlib import Path

import numpy as np
import pytest

from optocool_plant.build import build_fmu as _build
from optocool_plant.params import PRESETS, PlantConfig

from optocool.fmi import FMUInstance, FMUPlant

ROOT = Path(__file__).resolve().parents[1]

#: batch sizes of the shared builds
B_BATCH = 64  # four_mode_linear, batched
B_PARAM = 500  # single_mode_parametric (one mode): the ensemble tests
B_ENV = 16  # four_mode_linear, the batched Gymnasium / SB3 environments
THERMAL4 = sum(n + 0.5 for n in PRESETS["four_mode_linear"].nbar)  # 402 quanta: four modes in equilibrium


#: FMI libraries an FMU can carry (optocool_plant.build)
BINARIES = ("native", "stock")

#: set in the child process that runs the tests of pythonfmu's stock binary (tests/test_stock_binary.py)
STOCK_CHILD_ENV = "OPTOCOOL_STOCK_CHILD"


def uses_stock_binary(item) -> bool:
    """The test loads pythonfmu's stock binary (a ``binary`` = stock parametrisation, or a stock fixture)."""
    params = getattr(getattr(item, "callspec", None), "params", {})
    return params.get("binary") == "stock" or any("stock" in name for name in item.fixturenames)


def pytest_collection_modifyitems(config, items):
    """The stock binary corrupts the heap at the exit of a process that loaded it ("corrupted
    double-linked list", pythonfmu 0.7.0), so its tests run in a child process of their own
    (tests/test_stock_binary.py): deselected here, and there the only ones selected. The suite's
    own processes then exit cleanly, and a heap error of anything else would show."""
    child = bool(os.environ.get(STOCK_CHILD_ENV))
    keep = [it for it in items if uses_stock_binary(it) == child]
    if len(keep) != len(items):
        config.hook.pytest_deselected(items=[it for it in items if uses_stock_binary(it) != child])
        items[:] = keep


class FMUBuilder:
    """build(preset, batch, binary='native', modes=None) -> path, each built at most once per session."""

    def __init__(self, out: Path):
        self.out = out
        self._built: dict[tuple, Path] = {}

    def __call__(self, preset: str, batch: int, binary: str = "native", modes: int | None = None) -> Path:
        key = (preset, batch, binary, modes)
        if key not in self._built:
            self._built[key] = _build(preset, batch, out=self.out, quiet=True, binary=binary, modes=modes)
        return self._built[key]


@pytest.fixture(scope="session")
def build_fmu(tmp_path_factory) -> FMUBuilder:
    return FMUBuilder(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="session")
def fmu_b1(build_fmu) -> Path:
    """four_mode_linear, B = 1."""
    return build_fmu("four_mode_linear", 1)


@pytest.fixture(scope="session")
def fmu_b16(build_fmu) -> Path:
    """four_mode_linear, B = B_ENV (the batched environments)."""
    return build_fmu("four_mode_linear", B_ENV)


@pytest.fixture(scope="session")
def fmu_b64(build_fmu) -> Path:
    """four_mode_linear, B = 64."""
    return build_fmu("four_mode_linear", B_BATCH)


@pytest.fixture(scope="session")
def fmu_param(build_fmu) -> Path:
    """single_mode_parametric (one mode; every parameter settable), B = 500."""
    return build_fmu("single_mode_parametric", B_PARAM)


@pytest.fixture
def open_fmu():
    """open_fmu(path, cfg=None, **kw): an FMUPlant (cfg given) or FMUInstance, closed at teardown."""
    opened = []

    def _open(path, cfg: PlantConfig | None = None, **kw):
        obj = FMUPlant(path, cfg, **kw) if cfg is not None else FMUInstance(path, **kw)
        opened.append(obj)
        return obj

    yield _open
    for obj in reversed(opened):
        obj.close()


def get(inst, name) -> np.ndarray:
    """All values of a (structured) Real variable of an FMUInstance, by name."""
    vr = inst.vrs(name)
    return inst.get_real(vr, np.empty(vr.size))


def put(inst, name, values):
    """Set all values of a (structured) Real variable of an FMUInstance (values broadcast)."""
    vr = inst.vrs(name)
    inst.set_real(vr, np.ascontiguousarray(np.broadcast_to(np.asarray(values, float), vr.shape)))


def four_mode(**changes) -> PlantConfig:
    """The paper's four-mode linear preset with some fields replaced."""
    from dataclasses import replace

    return replace(PRESETS["four_mode_linear"], **changes)


def one_mode(**changes) -> PlantConfig:
    """A single linear mode (the thermalisation preset) with some fields replaced."""
    from dataclasses import replace

    return replace(PRESETS["thermalization"], **changes)


def run_plant(plant: FMUPlant, drives, normals=None, h=None, q0=None, p0=None, alpha0=None):
    """Reset, then step through ``drives`` (steps, B); returns q, p of shape (steps + 1, B, N)."""
    plant.reset(q0, p0, alpha0)
    qs, ps = [], []
    q, p = plant.state()
    qs.append(q), ps.append(p)
    for k, d in enumerate(drives):
        plant.step(d, None if normals is None else normals[k], h=h)
        q, p = plant.state()
        qs.append(q), ps.append(p)
    return np.array(qs), np.array(ps)


def libpython_path() -> Path:
    """The shared libpython of this interpreter, to LD_PRELOAD into a non-Python FMU host:
    LIBDIR/INSTSONAME, the command docs/using_the_fmu.md gives."""
    p = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("INSTSONAME")
    if not p.is_file():
        raise FileNotFoundError(
            f"no shared libpython at {p}: this Python is built without "
            "--enable-shared (Debian's own Python: apt-get install libpython3.x)"
        )
    return p


def host_env(preload: bool = True) -> dict[str, str]:
    """Environment for a non-Python host: libpython preloaded; numpy importable by the interpreter
    it embeds (that interpreter is libpython's own installation, not this venv: PYTHONPATH adds
    the site-packages holding this process's numpy)."""
    env = dict(os.environ)
    if preload:  # after anything already preloaded (e.g. ASan's runtime, which must come first)
        env["LD_PRELOAD"] = " ".join(filter(None, [os.environ.get("LD_PRELOAD"), str(libpython_path())]))
    site = str(Path(np.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([site] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


# ----------------------------------------------------------------------------- command line and checkpoints
def run_cli(capsys, *argv):
    """(exit status, stderr) of ``optocool ARGV`` run in this process."""
    from optocool import cli

    rc = cli.main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def one_line_error(rc, err):
    """The one ``error: ...`` line of a failed command (status 2, no traceback)."""
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def policy_and_adam(lr):
    """(the four-mode default config, a seeded policy for it, Adam at ``lr``)."""
    import torch

    from optocool.config import default_config
    from optocool.policy import make_policy

    cfg = default_config("four_mode_linear")
    torch.manual_seed(0)
    pol = make_policy(cfg, 2)
    return cfg, pol, torch.optim.Adam(pol.parameters(), lr=lr)


def policy_loss(pol):
    """A seeded loss of ``pol`` (the log-probability of level 3 on random inputs)."""
    import torch

    x = torch.randn(32, 2, generator=torch.Generator().manual_seed(1))
    return -torch.log_softmax(pol(x), 1)[:, 3].sum()


def checkpoint_payload(cfg, pol, opt=None, epoch=3):
    """A complete training checkpoint's payload for ``pol`` (what save_checkpoint writes)."""
    import torch

    opt = opt or torch.optim.Adam(pol.parameters(), lr=1e-3)
    return {
        "config": cfg.to_dict(),
        "epoch": epoch,
        "policy": {k: v.detach().clone() for k, v in pol.state_dict().items()},
        "optimizer": opt.state_dict(),
        "return_baseline": {"sum": 1.5, "count": 2},
        "rng": {
            "numpy": np.random.default_rng(0).bit_generator.state,
            "torch": torch.Generator().manual_seed(0).get_state(),
        },
        "history": [{"epoch": 1, "mean_return": 0.5}],
    }


@pytest.fixture(scope="session")
def fmu8(build_fmu) -> Path:
    """four_mode_linear, batch 8: the tiny trainings'."""
    return build_fmu("four_mode_linear", 8)


def tiny_training_config(**train):
    """The four-mode default config trained on 8 x 40 steps for 4 epochs, a checkpoint each (``train``: more keys)."""
    from dataclasses import replace

    from optocool.config import default_config

    cfg = default_config("four_mode_linear")
    return replace(cfg, train=replace(cfg.train, **{**dict(batch=8, steps=40, epochs=4, checkpoint_every=1), **train}))
