"""The worked examples of docs/extending.md run as written (every Python block, in order, in one
namespace), with FMU = a four-mode FMU of batch 64 and OUT = a fresh folder."""

from __future__ import annotations

import re
import sys
import zipfile
from pathlib import Path

from optocool_plant import params

from optocool.algorithms import ALGORITHMS
from optocool.config import PRESET_DEFAULTS
from optocool.controllers import registry
from optocool.observations import OBSERVATIONS

DOC = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


def test_extending_examples_run(fmu_b64, tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 4
    # the examples register things: the registry and the table are put back after the test
    specs, controllers, algorithms = list(registry.SPECS), dict(registry.CONTROLLERS), dict(ALGORITHMS)
    observations = dict(OBSERVATIONS)
    presets = (dict(params.PRESETS), dict(params.PRESET_MODES), dict(PRESET_DEFAULTS))
    ns = {"FMU": fmu_b64, "OUT": tmp_path, "__name__": "extending_doc"}
    try:
        for code in blocks:
            exec(compile(code, str(DOC), "exec"), ns)
    finally:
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
    out = ns["out"]["tasks"][0]
    # the new controller was tuned on the training seed and evaluated on the test set beside no feedback
    assert set(out["tuning"]["dead_band"]["best"]) == {"gain", "width"}
    assert any(name.startswith("dead-band cold damping") for name in out["controllers"])
    assert out["best"]["observation"]["name"].startswith("dead-band")  # it cools; no feedback does not
    assert "my_algorithms" not in sys.modules  # registered as a class: no module faked
    # the new algorithm trained through the engine and logged its extra statistic
    curve = (tmp_path / "run" / "learning_curve.csv").read_text()
    assert "lr" in curve.splitlines()[0].split(",") or (tmp_path / "run" / "checkpoint.pt").is_file()
    # the new observation: its bound lies above the one seeing more (Q and Qdot), and a policy trained on it
    assert ns["both"] <= ns["q_only"] * (1 + 1e-9) and ns["q_only"] < 1.0  # it cools (thermal: 402 quanta)
    run = tmp_path / "run_position"
    assert (run / "checkpoint.pt").is_file()
    assert '"observation": "position"' in (run / "config.json").read_text()
    # the new preset: its FMU starts from its values, the config from its defaults, and cold damping cools it
    with zipfile.ZipFile(ns["pair_fmu"]) as z:
        md = z.read("modelDescription.xml").decode()
    assert re.search(r'name="omega\[2\]".*?start="1.02"', md, flags=re.S)
    assert ns["default_config"]("four_mode_linear").train.lr != 1e-3  # the row is the preset's own
    assert ns["pair"]["tasks"][0]["best"]["observation"]["name"].startswith("cold damping")
