"""optocool.loading: a config file's bad values, encodings and folders give one-line errors (issue 11,
issue 12); a run's config.json loads as a config; the shipped configs are package data."""

from __future__ import annotations

import importlib.resources
import json
import tomllib
from pathlib import Path

import pytest

from conftest import ROOT, one_line_error, run_cli
from optocool.config import ConfigError
from optocool.loading import CONFIG_DIR, config_from_dict, load_config


# ----------------------------------------------------------------------------- config values
@pytest.mark.parametrize(
    "text, expect",
    [
        ("[train]\nlr = inf", "[train].lr = inf: must be a finite number"),
        ("[train]\nlr = 1e30", "train.lr = 1e+30: must be a finite number in (0, 1]"),
        ("[train]\nreward_scale = nan", "[train].reward_scale = nan: must be a finite number"),
        ("[train]\nreward_scale = 0.0", "train.reward_scale = 0.0: must be a finite nonzero number"),
        ("[plant]\nnbar = [1e300, 100.0, 100.0, 100.0]", "plant.nbar[1] = 1e+300: must be in [0, 1e+12]"),
        ("[plant]\nkappa = inf", "[plant].kappa = inf: must be a finite number"),
        ("[plant]\ng = [0.3, nan, 0.4, 0.3]", "[plant].g = [0.3, nan, 0.4, 0.3]: every entry must be finite"),
        ("[policy]\nobs_scale = inf", "[policy].obs_scale = inf: must be a finite number"),
        ("[train]\nthreads = 100000", "train.threads = 100000: must be in [0, "),
        ("[train]\nseed = -1", "train.seed = -1: must be an integer in [0, 2**63 - 1]"),
        ("[eval]\nseed = -3", "eval.seed = -3: must be an integer in [0, 2**63 - 1]"),
        ("[action]\nn_actions = 0", "action.n_actions = 0: must be an integer >= 2"),
        ("[action]\nn_actions = 1", "action.n_actions = 1: must be an integer >= 2"),
        ("[action]\nscale = inf", "[action].scale = inf: must be a finite number"),
        ("[action]\nscale = 0.0", "action.scale = 0.0: must be a finite number > 0"),
        (
            "[train]\nsteps = 1000000000000",
            "train.steps = 1000000000000 x train.batch = 80: the training buffers: needs",
        ),
        (
            "[eval]\nsteps = 100000000000\ntrajectories = 1000",
            "eval.steps = 100000000000, eval.trajectories = 1000: the evaluation's arrays: needs",
        ),
        ("plant = 5", "plant = 5: must be a table"),
        ("train = 'fast'", "train = 'fast': must be a table"),
        ("name = 5", "name = 5: must be a string"),
        ("name = '../../escaped'", "name = '../../escaped': must be one plain folder name"),
        ("[plant]\npreset = 5", "plant.preset = 5: must be a string"),
        ("[policy]\nhidden = [100, 10000000]", "policy.hidden = [100, 10000000]: must be a list of 1 to 64 widths"),
    ],
)
def test_bad_values_give_one_line_errors(tmp_path, capsys, text, expect):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    line = one_line_error(*run_cli(capsys, "train", f, "--run-dir", tmp_path / "run"))
    assert expect in line
    assert "drive_max" not in line  # n_actions / scale problems used to blame plant.drive_max
    assert not (tmp_path / "run").exists() and not (tmp_path / "escaped").exists()


def test_non_utf8_file_and_directory_as_config(tmp_path, capsys):
    f = tmp_path / "latin1.toml"
    f.write_bytes("# r\xe9glage\n[train]\nepochs = 2\n".encode("latin-1"))
    assert "not a UTF-8 text file" in one_line_error(*run_cli(capsys, "train", f, "--run-dir", tmp_path / "r"))
    line = one_line_error(*run_cli(capsys, "train", tmp_path, "--run-dir", tmp_path / "r"))
    assert "is a directory" in line
    assert not (tmp_path / "r").exists()


def test_a_runs_config_json_loads_as_a_config(tmp_path):
    # the resume-mismatch message points at RUN/config.json: it must load, and give the same config
    cfg = config_from_dict(
        {
            "name": "mine",
            "train": {"lr": 1e-3, "batch": 16, "seed": 3},
            "plant": {"nbar": [50.0, 60.0, 70.0, 80.0]},
            "policy": {"hidden": [30]},
        }
    )
    f = tmp_path / "config.json"
    f.write_text(json.dumps(cfg.to_dict(), indent=2))
    assert load_config(f) == cfg
    f.write_text("{not json")
    with pytest.raises(ConfigError, match="malformed JSON"):
        load_config(f)
    f.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="not a run's config.json"):
        load_config(f)


def test_shipped_configs_are_package_data(tmp_path, monkeypatch):
    pkg = importlib.resources.files("optocool") / "configs"
    folder = ROOT / "agent" / "optocool" / "configs"  # the package's own folder (no symlink, no second copy)
    shipped = sorted(p.name for p in folder.glob("*.toml"))
    assert shipped and sorted(p.name for p in pkg.iterdir() if p.name.endswith(".toml")) == shipped
    assert CONFIG_DIR == Path(str(pkg)) == folder and not folder.is_symlink()
    assert not (ROOT / "configs").exists()
    monkeypatch.chdir(tmp_path)  # by name from anywhere; a path is the user's own file
    assert load_config("four_mode_linear").train.lr == 6e-4
    (tmp_path / "four_mode_linear").mkdir()  # a folder of that name in the cwd does not shadow it
    own = tmp_path / "own.toml"
    own.write_text("[train]\nlr = 1e-3\n")
    assert load_config("own.toml").train.lr == 1e-3
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "configs/*.toml" in meta["tool"]["setuptools"]["package-data"]["optocool"]


def test_requires_python_matches_tomllib():
    from packaging.specifiers import SpecifierSet

    spec = SpecifierSet(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"])
    assert "3.10" not in spec and "3.11" in spec  # tomllib is 3.11+
    assert "sys.version" in (ROOT / ".ci" / "run").read_text()
