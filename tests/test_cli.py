"""The CLI's one-line errors for bad configs, missing FMUs and checkpoints (no tracebacks)."""

from __future__ import annotations

import pytest

from optocool import cli
from optocool.config import ConfigError
from optocool.loading import config_from_dict, load_config


def run(capsys, *argv):
    rc = cli.main(list(argv))
    err = capsys.readouterr().err
    return rc, err


@pytest.mark.parametrize(
    "text, expect",
    [
        ("[train\nepochs = 3", "malformed TOML"),
        ("[train]\nlrr = 0.1", "unknown key 'lrr'"),
        ("[trian]\nlr = 0.1", "unknown section or key 'trian'"),
        ("[train]\nepochs = 'many'", "train].epochs = 'many': must be an integer"),
        ("[plant]\ngamma = [-1.0, 1e-5, 1e-5, 1e-5]", "gamma[1] = -1.0: must be finite and >= 0"),
        ("[plant]\npreset = 'five_mode'", "plant.preset = 'five_mode'"),
        ("[policy]\nobservation = 'partial'", "policy.observation = 'partial'"),
        ("[plant]\nintegrator = 'euler'", "integrator = 'euler': must be one of"),
    ],
)
def test_bad_config_gives_one_line_error(tmp_path, capsys, text, expect):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    rc, err = run(capsys, "train", str(f), "--run-dir", str(tmp_path / "run"))
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert expect in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # nothing written


def test_missing_config_file_lists_the_available_ones(capsys, tmp_path):
    rc, err = run(capsys, "train", "no_such_config", "--run-dir", str(tmp_path / "r"))
    assert rc == 2 and "config file not found: no_such_config" in err
    assert "four_mode_linear" in err and "single_mode_parametric" in err


def test_missing_checkpoint_for_evaluate(capsys, tmp_path):
    rc, err = run(capsys, "evaluate", str(tmp_path / "nowhere"))
    assert rc == 2 and err.startswith("error: ") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_every_command_builds_the_fmu_it_needs(capsys, tmp_path, monkeypatch):
    # issue 22.2: train, evaluate and compare with fewer trajectories than eval.batch stopped with
    # "FMU not found" where run, thermalization, sweep and the Gym envs build it: one rule for all
    from optocool_plant import build

    fmus = tmp_path / "fmus"
    monkeypatch.setattr(build, "fmu_dir", lambda: fmus)
    f = tmp_path / "small.toml"
    f.write_text("[train]\nepochs = 1\nbatch = 4\nsteps = 5\n")
    rc, err = run(capsys, "train", str(f), "--run-dir", str(tmp_path / "run"))
    assert rc == 0, err
    assert (fmus / "MembraneCavity_four_mode_linear_b4.fmu").is_file()
    rc, err = run(capsys, "evaluate", str(tmp_path / "run"), "--trajectories", "6", "--steps", "5")
    assert rc == 0, err
    assert (fmus / "MembraneCavity_four_mode_linear_b6.fmu").is_file()
    assert not list(fmus.glob("*.lock"))  # issue 22.12: no lock files left in the FMU folder
    rc = cli.main(["build-fmu", "--where"])
    out = capsys.readouterr().out
    assert rc == 0 and out == f"{fmus}\n"


def test_shipped_configs_load_and_match_the_paper():
    c4 = load_config("four_mode_linear")
    assert c4.plant.omega == (1.0, 0.8, 1.2, 0.6) and c4.plant.g == (0.3, 0.2, 0.4, 0.3)
    assert c4.policy.hidden == (100, 100) and c4.train.lr == 6e-4
    assert (c4.train.epochs, c4.train.batch, c4.train.steps) == (400, 80, 4000)
    assert list(c4.drive_levels()) == [float(a) for a in range(11)]
    c1 = load_config("single_mode_parametric")
    assert c1.plant.coupling == "quadratic" and c1.policy.hidden == (60, 60) and c1.train.lr == 8e-5
    assert 2 * c1.plant.g2[0] * c1.drive_levels()[-1] == pytest.approx(0.1)
    assert load_config("four_mode_linear_obs2").obs_scale() == 2.0
    assert c4.obs_scale() == pytest.approx((4 * 100.5) ** 0.5)


def test_preset_defaults_and_derived_values_each_come_from_one_place(monkeypatch):
    """The agent's per-preset defaults are the rows of config.PRESET_DEFAULTS (a row changed there is
    what a TOML file that leaves the keys out gets); the derived values are the config's properties."""
    from optocool import config as config_mod
    from optocool.config import default_config

    one = default_config("single_mode_parametric")
    assert (one.policy.hidden, one.train.lr) == ((60, 60), 8e-5)
    assert one.action.scale == one.plant.drive_max / 10 and one.max_drive == one.plant.drive_max
    assert default_config("thermalization").policy.hidden == (60, 60)
    monkeypatch.setitem(config_mod.PRESET_DEFAULTS, "four_mode_linear", {"train": {"lr": 1e-3, "workers": 4}})
    c = config_from_dict({"train": {"batch": 12}})
    assert (c.train.lr, c.train.workers, c.train.worker_batch, c.obs_dim) == (1e-3, 4, 3, 2)
    full = config_from_dict({"policy": {"observation": "full"}, "train": {"workers": 1}})
    assert full.obs_dim == 2 * full.plant.n_modes == 8
    assert config_from_dict({"action": {"scale": 0.5}}).max_drive == 5.0


def test_drive_max_follows_the_kick_scale_unless_given():
    assert config_from_dict({"action": {"scale": 0.1}}).plant.drive_max == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="exceeds plant.drive_max"):
        config_from_dict({"action": {"scale": 2.0}, "plant": {"drive_max": 10.0}})


def test_the_old_name_of_train_return_baseline_still_loads(tmp_path):
    # train.baseline was renamed train.return_baseline (the REINFORCE return baseline, not a baseline
    # controller): TOML files, --set and stored configs with the old name load; both names is an error
    from optocool.config import config_from_full_dict

    f = tmp_path / "old.toml"
    f.write_text("[train]\nbaseline = 'batch'\n")
    assert load_config(f).train.return_baseline == "batch"
    assert load_config("four_mode_linear", ["train.baseline=none"]).train.return_baseline == "none"
    assert load_config("four_mode_linear", ["train.return_baseline=none"]).train.return_baseline == "none"
    d = load_config("four_mode_linear").to_dict()
    assert d["train"]["return_baseline"] == "paper" and "baseline" not in d["train"]
    d["train"]["baseline"] = d["train"].pop("return_baseline")
    d["train"]["baseline"] = "batch"
    assert config_from_full_dict(d).train.return_baseline == "batch"
    f.write_text("[train]\nbaseline = 'batch'\nreturn_baseline = 'none'\n")
    with pytest.raises(ConfigError, match="both 'baseline' and 'return_baseline'"):
        load_config(f)
    with pytest.raises(ConfigError, match="train.return_baseline = 'mean': must be 'paper', 'batch' or 'none'"):
        config_from_dict({"train": {"baseline": "mean"}})


def test_set_applies_to_a_runs_config_json(tmp_path, capsys):
    # issue 22.1: the resume error points to a run's config.json, and --set on it was silently ignored
    import json

    f = tmp_path / "config.json"
    f.write_text(json.dumps(load_config("four_mode_linear").to_dict()))
    cfg = load_config(f, ["train.epochs=1", "eval.steps=7"])
    assert (cfg.train.epochs, cfg.eval.steps) == (1, 7)
    with pytest.raises(ConfigError, match="unknown key 'epoch'"):
        load_config(f, ["train.epoch=1"])
    rc, err = run(capsys, "train", str(f), "--run-dir", str(tmp_path / "run"), "--set", "train.epoch=1")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "unknown key 'epoch'" in err, err
    assert not (tmp_path / "run").exists()


def test_eval_trajectories_below_the_batch_adapt_it_as_evaluate_does():
    # issue 22.3: `--set eval.trajectories=100` failed while `evaluate --trajectories 100` adapts the batch
    from optocool.studies.evaluate import resolve_settings

    cfg = load_config("four_mode_linear", ["eval.trajectories=100"])
    assert (cfg.eval.trajectories, cfg.eval.batch) == (100, 100)
    assert resolve_settings(load_config("four_mode_linear"), 100, None, None, None)[3] == cfg.eval.batch
    with pytest.raises(ConfigError, match="eval.trajectories = 1500 must be a positive multiple of eval.batch = 1000"):
        load_config("four_mode_linear", ["eval.trajectories=1500"])


@pytest.mark.parametrize(
    "argv, rc",
    [
        (["configs"], 0),
        (["configs", "four_mode_linear"], 0),
        (["build-fmu", "--where"], 0),
        (["configs", "no_such_config"], 2),  # the one-line error without the modules that define the others
    ],
)
def test_light_commands_load_no_torch(argv, rc):
    """issue 31, friction 6: `optocool build-fmu --where` and `optocool configs` took 4.7-4.9 s, all
    of it importing torch for the error classes caught around every command; they now import only
    what they use (timings: benchmarks/cli_startup.py)."""
    import subprocess
    import sys

    code = f"import sys\nfrom optocool import cli\nrc = cli.main({argv!r})\nprint(rc, 'torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip().splitlines()[-1] == f"{rc} False", r.stdout + r.stderr
    if rc:
        assert r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_conventions_version_module_help_and_configs(capsys):
    # issue 22.8: --version, python -m optocool, a help text on every option, the config list
    import subprocess
    import sys
    import tomllib

    from optocool import __version__
    from optocool.loading import CONFIG_DIR, format_config

    r = subprocess.run([sys.executable, "-m", "optocool", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"optocool {__version__}", r.stderr
    # --help loads no torch (it took 4 s): the heavy modules are imported inside the commands
    code = (
        "import sys\nfrom optocool import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('torch' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "False", r.stdout + r.stderr
    ap = cli.parser()
    names = sorted(f.stem for f in CONFIG_DIR.glob("*.toml"))
    assert all(n in ap.epilog for n in names)
    sub = next(a for a in ap._actions if a.dest == "cmd")
    for cmd, p in sub.choices.items():
        for action in p._actions:
            if action.dest != "help":
                assert action.help, f"optocool {cmd} {action.option_strings or action.dest}: no help text"
    assert cli.main(["configs"]) == 0
    out = capsys.readouterr().out
    assert [line.split()[0] for line in out.splitlines()[: len(names)]] == names
    # `optocool configs NAME` prints every key: read back as TOML it is the same config
    assert cli.main(["configs", "four_mode_linear_ppo", "--set", "train.epochs=3"]) == 0
    text = capsys.readouterr().out
    cfg = load_config("four_mode_linear_ppo", ["train.epochs=3"])
    assert text.strip() == format_config(cfg) and config_from_dict(tomllib.loads(text)) == cfg


def test_the_file_tools_are_optocool_subcommands(fmu_b1, tmp_path, capsys):
    """issue 34.5: noise files, an FMU's variable table and the seeds summary are `optocool` subcommands
    (the same commands as their modules' `python -m` lines)."""
    from optocool import noise_file
    from optocool.studies.fmu_docs import variables_table

    assert cli.main(["fmu-docs", "table", str(fmu_b1)]) == 0
    assert capsys.readouterr().out.strip() == variables_table(str(fmu_b1)).strip()
    out = tmp_path / "noise.csv"
    assert cli.main(["noise-file", "make", str(out), "--fmu", str(fmu_b1), "--steps", "3", "--step-size", "0.05"]) == 0
    assert len(noise_file.read_input_csv(out)) == 6  # two rows a step
    assert (
        cli.main(
            [
                "noise-file",
                "make",
                str(out),
                "--fmu",
                str(fmu_b1),
                "--steps",
                "3",
                "--step-size",
                "0.05",
                "--seed",
                "-1",
            ]
        )
        == 2
    )
    assert "error: --seed = -1: must be >= 0" in capsys.readouterr().err
    sub = next(a for a in cli.parser()._actions if a.dest == "cmd")
    assert {"noise-file", "fmu-docs", "seeds", "report", "replot"} <= set(sub.choices)
