"""The worked examples of docs/extending.md run as written: the blocks that start with ``# my_ext.py``
pasted together into that plugin file, the others, in order, as one script in its folder (they
define everything they use); and its command-line lines through ``--plugin`` in a subprocess."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from optocool_plant import params

from optocool.algorithms import ALGORITHMS
from optocool.config import PRESET_DEFAULTS
from optocool.controllers import registry
from optocool.observations import OBSERVATIONS

DOC = Path(__file__).resolve().parents[1] / "docs" / "extending.md"
PLUGIN = "my_ext"
#: the installed command (its sys.path has no current folder, unlike ``python -m``), else the module
SCRIPT = Path(sys.executable).with_name("optocool")
OPTOCOOL = [str(SCRIPT)] if SCRIPT.is_file() else [sys.executable, "-m", "optocool"]


def doc_blocks() -> tuple[str, list[str]]:
    """(the plugin file's text, the script blocks in order)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    plugin = [b for b in blocks if b.startswith(f"# {PLUGIN}.py")]
    return "\n\n".join(plugin), [b for b in blocks if not b.startswith(f"# {PLUGIN}.py")]


def write_plugin(folder: Path) -> Path:
    path = folder / f"{PLUGIN}.py"
    path.write_text(doc_blocks()[0])
    return path


@pytest.fixture
def registries(monkeypatch):
    """The examples register things: every table is put back after the test, the plugin forgotten."""
    specs, controllers, algorithms = list(registry.SPECS), dict(registry.CONTROLLERS), dict(ALGORITHMS)
    observations = dict(OBSERVATIONS)
    presets = (dict(params.PRESETS), dict(params.PRESET_MODES), dict(PRESET_DEFAULTS))
    monkeypatch.delitem(sys.modules, PLUGIN, raising=False)
    yield
    sys.modules.pop(PLUGIN, None)
    registry.SPECS[:] = specs
    registry.CONTROLLERS.clear()
    registry.CONTROLLERS.update(controllers)
    ALGORITHMS.clear()
    ALGORITHMS.update(algorithms)
    OBSERVATIONS.clear()
    OBSERVATIONS.update(observations)
    for table, saved in zip((params.PRESETS, params.PRESET_MODES, PRESET_DEFAULTS), presets):
        table.clear()
        table.update(saved)


def test_extending_examples_run(tmp_path, monkeypatch, registries):
    plugin, script = doc_blocks()
    assert plugin.count(f"# {PLUGIN}.py") == 4 and len(script) >= 5
    write_plugin(tmp_path)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    ns = {"__name__": "extending_doc"}  # nothing given: the blocks define what they use
    for code in script:
        exec(compile(code, str(DOC), "exec"), ns)
    OUT = tmp_path / "extending_out"
    assert Path(ns["FMU"]).resolve().parent == (OUT / "fmus").resolve()
    out = ns["out"]["tasks"][0]
    # the new controller was tuned on the training seed and evaluated on the test set beside no feedback
    assert set(out["tuning"]["dead_band"]["best"]) == {"gain", "width"}
    assert any(name.startswith("dead-band cold damping") for name in out["controllers"])
    assert out["best"]["observation"]["name"].startswith("dead-band")  # it cools; no feedback does not
    # the new algorithm trained through the engine and logged its extra statistic
    assert ns["result"]["final"]["lr"] == ns["cfg"].train.lr > 0
    # the new observation: its bound lies above the full state's, visibly, and a policy trained on it
    assert ns["every_mode"] < 0.9 * ns["q_only"] and ns["q_only"] < 1.0  # it cools (thermal: 402 quanta)
    assert f"{ns['q_only']:.4f}" == "0.1818" and f"{ns['every_mode']:.4f}" == "0.1362"  # as the doc says
    run = OUT / "run_position"
    assert (run / "checkpoint.pt").is_file()
    assert '"observation": "position"' in (run / "config.json").read_text()
    # the new preset: its FMU starts from its values, the config from its defaults, and cold damping cools it
    with zipfile.ZipFile(ns["pair_fmu"]) as z:
        md = z.read("modelDescription.xml").decode()
    assert re.search(r'name="omega\[2\]".*?start="1.02"', md, flags=re.S)
    assert ns["default_config"]("four_mode_linear").train.lr != 1e-3  # the row is the preset's own
    assert ns["pair"]["tasks"][0]["best"]["observation"]["name"].startswith("cold damping")


def _optocool(args: list[str], cwd: Path, plugins: str | None = None, timeout: float = 600) -> str:
    """``python -m optocool ARGS`` in ``cwd`` (``plugins``: $OPTOCOOL_PLUGINS, else unset)."""
    env = {k: v for k, v in os.environ.items() if k != "OPTOCOOL_PLUGINS"}
    if plugins is not None:
        env["OPTOCOOL_PLUGINS"] = plugins
    r = subprocess.run([*OPTOCOOL, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
    return r.stdout


def test_extending_command_lines_through_plugins(tmp_path):
    """docs/extending.md's command lines from an install: the plugin file by --plugin (before the
    command, in a compare whose tuning runs in two spawned workers: they unpickle its controller, so
    they load it too), the module by name from the current folder (after the command), and
    $OPTOCOOL_PLUGINS."""
    (tmp_path / "ext").mkdir()
    write_plugin(tmp_path / "ext")
    sizes = ["--trajectories", "64", "--steps", "200", "--batch", "64", "--tune-trajectories", "64"]
    _optocool(
        ["--plugin", f"ext/{PLUGIN}.py", "compare", "four_mode_linear", "--only", "no_feedback", "dead_band"]
        + [*sizes, "--tune-time", "5", "--workers", "2", "--out", "cmp"],
        tmp_path,
    )
    task = json.loads((tmp_path / "cmp" / "comparison.json").read_text())["tasks"][0]
    assert set(task["tuning"]["dead_band"]["best"]) == {"gain", "width"}
    assert task["best"]["observation"]["name"].startswith("dead-band")
    _optocool(["build-fmu", "--plugin", PLUGIN, "--preset", "close_pair", "--out", "../fmus"], tmp_path / "ext")
    with zipfile.ZipFile(tmp_path / "fmus" / "MembraneCavity_close_pair_b1.fmu") as z:
        assert re.search(r'name="omega\[2\]".*?start="1.02"', z.read("modelDescription.xml").decode(), flags=re.S)
    lim = ["limits", "four_mode_linear", "--set", "policy.observation=position", "--plugin", f"ext/{PLUGIN}.py"]
    row = next(line for line in _optocool(lim, tmp_path).splitlines() if "position obs. (LQG)" in line)
    assert row.split()[3] == "0.18177", row  # the bound seeing Q, as the doc's Python block prints
    train = ["train", "four_mode_linear", "--run-dir", "run"]
    for kv in ("policy.observation=position", "train.algorithm=reinforce_lr", "train.epochs=1", "train.batch=64"):
        train += ["--set", kv]
    _optocool(train + ["--set", "train.steps=20", "--set", "train.validate_every=0"], tmp_path, f"ext/{PLUGIN}.py")
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert (cfg["policy"]["observation"], cfg["train"]["algorithm"]) == ("position", "reinforce_lr")
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


def test_entry_point_plugins_load_at_start_and_a_broken_one_is_one_line(tmp_path, monkeypatch, capsys):
    import importlib.metadata

    from optocool import cli, plugins

    (tmp_path / "ep_plugin.py").write_text("CALLS = []\n\ndef setup():\n    CALLS.append(1)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "ep_plugin", raising=False)
    monkeypatch.setenv(plugins.ENV, "")  # put back after the test (a plugin loaded here records itself)
    monkeypatch.setattr(plugins, "LOADED", {})
    eps = [importlib.metadata.EntryPoint("mine", "ep_plugin:setup", plugins.GROUP)]
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group=None: eps if group == plugins.GROUP else [])
    assert cli.main(["configs"]) == 0
    assert sys.modules["ep_plugin"].CALLS == [1]  # the function named by the entry point was called
    capsys.readouterr()
    eps[:] = [importlib.metadata.EntryPoint("broken", "no_such_optocool_ep", plugins.GROUP)]
    assert cli.main(["configs"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "error: plugin 'broken' (entry point 'optocool.plugins': no_such_optocool_ep) failed to load: "
        "ModuleNotFoundError"
    ), lines
    # --plugin between 'study' and its command is accepted too (every parser declares it)
    capsys.readouterr()
    eps.clear()
    (tmp_path / "study_plugin.py").write_text("LOADED = True\n")
    monkeypatch.delitem(sys.modules, "study_plugin", raising=False)
    assert cli.main(["study", "--plugin", str(tmp_path / "study_plugin.py"), "scaling", "--list"]) == 0
    assert sys.modules.pop("study_plugin").LOADED and "linear_N1_rectangular" in capsys.readouterr().out
