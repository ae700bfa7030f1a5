"""The observation registry (optocool.observations): what each observation's environment returns,
and the information class a comparison puts a learned policy in, read from its config."""

from __future__ import annotations

import json

import numpy as np
import pytest

from optocool.config import ConfigError
from optocool.env import CoolingEnv
from optocool.loading import load_config
from optocool.observations import OBSERVATIONS
from optocool.studies.compare import learned_rows


@pytest.mark.parametrize("name", sorted(OBSERVATIONS))
def test_each_observation_has_the_entries_the_registry_declares(fmu_b1, name):
    cfg = load_config("four_mode_linear", overrides=[f"policy.observation={name}"])
    assert cfg.obs_dim == OBSERVATIONS[name].entries(cfg.plant.n_modes)
    with CoolingEnv(cfg, 1, seed=3, fmu_path=fmu_b1) as env:
        obs, _ = env.reset()
        assert obs.shape == (1, cfg.obs_dim)
        q, p = env.state()
        want = {
            "full": np.concatenate([q, np.asarray(cfg.plant.omega) * p], axis=1),
            "collective": np.stack([q.sum(1), (np.asarray(cfg.plant.omega) * p).sum(1)], axis=1),
            "signal": q.sum(1, keepdims=True),
            "filter": np.stack([q.sum(1), (np.asarray(cfg.plant.omega) * p).sum(1)], axis=1),
        }[name]
        got = obs * cfg.obs_scale()
        if name == "filter":  # the estimate of every mode: its collective sums are the measurement
            n = cfg.plant.n_modes
            got = np.stack([got[:, :n].sum(1), got[:, n:].sum(1)], axis=1)
        np.testing.assert_allclose(got, want, rtol=1e-5 if name == "filter" else 1e-6)


def test_an_unknown_observation_is_refused_naming_the_registry():
    with pytest.raises(
        ConfigError, match=r"policy.observation = 'fulll': must be 'collective', 'full', 'signal' or 'filter'"
    ):
        load_config("four_mode_linear", overrides=["policy.observation=fulll"])


def _entry(config: str) -> dict:
    seed = {"seed": 0, "E_final": 0.2, "E_final_se": 0.002, "test_seed": 12345, "test_trajectories": 8}
    return {"config": config, "readout": "argmax", "seeds": [{**seed, "t_final": 1.0}]}


def test_a_learned_entry_is_classed_by_its_config_not_by_its_name(tmp_path):
    results = tmp_path / "docs" / "results" / "learned_seeds.json"
    results.parent.mkdir(parents=True)
    entries = {
        "full_budget_run": _entry("agent/optocool/configs/four_mode_linear_ppo.toml"),  # sees (Q, Qdot)
        "oracle": _entry("agent/optocool/configs/four_mode_linear_full_ppo.toml"),  # sees the full state
    }
    results.write_text(json.dumps(entries))
    cfg = load_config("four_mode_linear")
    rows = learned_rows(list(entries), cfg, 8, int(round(1.0 / cfg.plant.dt)), path=results)
    got = {r["entry"]: r["information"] for r in rows.values()}
    assert got == {"full_budget_run": "observation", "oracle": "full state"}
    results.write_text(json.dumps({"lost": _entry("agent/optocool/configs/no_such.toml")}))
    with pytest.raises(ConfigError, match="learned entry 'lost': its config"):
        learned_rows(["lost"], cfg, 8, 20, path=results)


def test_committed_seed_rows_are_added_to_an_existing_comparison_with_their_verdicts(tmp_path):
    from pathlib import Path

    from optocool.studies.compare import add_learned_entries

    committed = (
        Path(__file__).resolve().parents[1] / "docs" / "results" / "compare_four_mode_linear" / "comparison.json"
    )
    out = json.loads(committed.read_text())
    task = out["tasks"][0]
    want = {k: v for k, v in task["verdicts"].items() if k.startswith("learned: four_mode_linear_ppo ")}
    task["controllers"] = {k: v for k, v in task["controllers"].items() if not task["controllers"][k].get("learned")}
    task["verdicts"] = {}
    (tmp_path / "comparison.json").write_text(json.dumps(out))
    got = add_learned_entries(load_config("four_mode_linear"), ["four_mode_linear_ppo"], tmp_path, progress=False)
    verdicts = got["tasks"][0]["verdicts"]
    assert list(verdicts) == list(want) and verdicts == want  # loss: 2 seeds tie, 3 lose
    assert "learned: four_mode_linear_ppo" in (tmp_path / "comparison.md").read_text()
    with pytest.raises(ConfigError, match="not in"):
        add_learned_entries(load_config("four_mode_linear"), ["no_such_entry"], tmp_path, progress=False)


def test_registering_a_taken_observation_name_is_refused():
    from optocool.observations import register

    with pytest.raises(ValueError, match="^observation 'collective' is already registered$"):
        register(OBSERVATIONS["collective"])
    assert list(OBSERVATIONS) == ["collective", "full", "signal", "filter"]


def test_learned_entries_are_found_from_any_folder_and_a_missing_file_names_the_fix(tmp_path, monkeypatch):
    """issue 31 friction 3: `optocool compare --add-policy --learned four_mode_linear_ppo` from a work
    folder read docs/results/learned_seeds.json relative to that folder ("cannot be read", no fix)."""
    import subprocess
    import sys
    from pathlib import Path

    from optocool.studies import compare as cmp

    repo = Path(__file__).resolve().parents[1]
    out = json.loads((repo / "docs" / "results" / "compare_four_mode_linear" / "comparison.json").read_text())
    task = out["tasks"][0]
    task["controllers"] = {k: v for k, v in task["controllers"].items() if not v.get("learned")}
    task["verdicts"] = {}
    (tmp_path / "cmp").mkdir()
    (tmp_path / "cmp" / "comparison.json").write_text(json.dumps(out))
    argv = ["compare", "four_mode_linear", "--add-policy", "--learned", "four_mode_linear_ppo", "--out", "cmp"]
    r = subprocess.run(
        [sys.executable, "-m", "optocool", *argv], cwd=tmp_path, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-2000:]  # the checkout's file, whatever the current folder
    got = json.loads((tmp_path / "cmp" / "comparison.json").read_text())["tasks"][0]["verdicts"]
    assert any(k.startswith("learned: four_mode_linear_ppo ") for k in got)
    # --learned-from: the file or its folder
    results = tmp_path / "mine" / "learned_seeds.json"
    results.parent.mkdir()
    results.write_text(json.dumps({"clone": _entry("agent/optocool/configs/four_mode_linear_ppo.toml")}))
    assert cmp.learned_seeds_path(results.parent) == results == cmp.learned_seeds_path(results)
    # an install ships no learned_seeds.json: the message says where it was looked for and what to do
    monkeypatch.setattr(cmp, "LEARNED_REL", Path("docs") / "results" / "no_such_learned_seeds.json")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as e:
        cmp.learned_rows(["four_mode_linear_ppo"], load_config("four_mode_linear"), 8, 20)
    msg = str(e.value)
    assert msg.startswith(f"learned results {tmp_path / cmp.LEARNED_REL}: no such file") and "\n" not in msg
    assert "--learned-from PATH" in msg and "optocool.studies.seeds summarise" in msg
