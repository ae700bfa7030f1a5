"""Config overrides on the command line (--set) and seed/parameter sweeps on Ray (optocool sweep)."""

from __future__ import annotations

import json
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from optocool import cli, fmus
from optocool.config import ConfigError
from optocool.loading import CONFIG_DIR, load_config
from optocool.studies import sweep as sweep_mod

#: the tiny trial of the issue: 2 epochs of 8 x 50 steps, greedy test on 16 x 100 steps
TINY = ["train.epochs=2", "train.steps=50", "train.batch=8", "eval.trajectories=16", "eval.steps=100", "eval.batch=16"]


def run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def one_line_error(rc, err, expect):
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert expect in lines[0], err
    assert "Traceback" not in err


# ----------------------------------------------------------------------------- --set
def test_set_gives_the_same_config_as_the_toml(tmp_path):
    text = (CONFIG_DIR / "four_mode_linear.toml").read_text()
    text = text.replace("epochs = 400", "epochs = 7").replace("lr = 6e-4", "lr = 1e-3")
    text = text.replace('reward = "paper"', 'reward = "energy_drop"')
    text = text.replace("hidden = [100, 100]", "hidden = [60, 30]")
    f = tmp_path / "four_mode_linear.toml"
    f.write_text(text.replace("dt = 0.05", "dt = 0.025"))
    from_file = load_config(f)
    from_set = load_config(
        "four_mode_linear",
        ["train.epochs=7", "train.lr=1e-3", "train.reward=energy_drop", "policy.hidden=[60, 30]", "plant.dt=0.025"],
    )
    assert from_set == from_file
    assert from_set != load_config("four_mode_linear")
    # a quoted string and a bare word are the same string; later overrides win
    assert load_config("four_mode_linear", ['train.reward="energy_drop"']).train.reward == "energy_drop"
    assert load_config("four_mode_linear", ["train.epochs=3", "train.epochs=5"]).train.epochs == 5


@pytest.mark.parametrize("cmd", ["train", "compare", "run", "sweep"])
@pytest.mark.parametrize(
    "item, expect",
    [
        ("train.epoch=2", "unknown key 'epoch'"),
        ("trian.epochs=2", "unknown section or key 'trian'"),
        ("train.epochs=0", "train.epochs = 0: must be in [1, 1000000]"),
        ("train.epochs=2.5", "train].epochs = 2.5: must be an integer"),
        ("train.lr=fast", "train].lr = 'fast': must be a number"),
        ("policy.observation=partial", "policy.observation = 'partial'"),
        ("train.epochs", "must be section.key=value"),
    ],
)
def test_set_errors_are_one_line(tmp_path, capsys, cmd, item, expect):
    extra = {
        "train": ["--run-dir", tmp_path / "out"],
        "compare": ["--out", tmp_path / "out"],
        "run": ["--run-dir", tmp_path / "out"],
        "sweep": ["--seeds", "0", "--out", tmp_path / "out"],
    }[cmd]
    rc, err = run(capsys, cmd, "four_mode_linear", "--set", item, *extra)
    one_line_error(rc, err, expect)
    assert not (tmp_path / "out").exists()


def test_set_is_recorded_in_config_json_and_evaluate_takes_eval_keys(tmp_path, capsys, monkeypatch, build_fmu):
    import optocool_plant.build as plant_build

    fmu = build_fmu("four_mode_linear", 4)
    build_fmu("four_mode_linear", 8)
    monkeypatch.setattr(plant_build, "fmu_dir", lambda: fmu.parent)
    run_dir = tmp_path / "run"
    rc, err = run(
        capsys,
        "train",
        "four_mode_linear",
        "--run-dir",
        run_dir,
        "--set",
        "train.epochs=1",
        "--set",
        "train.steps=5",
        "--set",
        "train.batch=4",
        "--set",
        "train.seed=3",
    )
    assert rc == 0, err
    stored = json.loads((run_dir / "config.json").read_text())
    assert (
        stored
        == load_config(
            "four_mode_linear", ["train.epochs=1", "train.steps=5", "train.batch=4", "train.seed=3"]
        ).to_dict()
    )
    assert (stored["train"]["epochs"], stored["train"]["steps"], stored["train"]["seed"]) == (1, 5, 3)

    rc, err = run(
        capsys, "evaluate", run_dir, "--set", "eval.trajectories=8", "--set", "eval.batch=8", "--set", "eval.steps=20"
    )
    assert rc == 0, err
    settings = json.loads((run_dir / "metrics.json").read_text())["settings"]
    assert (settings["trajectories"], settings["batch"], settings["steps"], settings["greedy"]) == (8, 8, 20, True)
    # the checkpoint fixes everything else; eval values are validated like the TOML's
    one_line_error(*run(capsys, "evaluate", run_dir, "--set", "train.lr=1e-3"), "only eval.trajectories")
    one_line_error(
        *run(capsys, "evaluate", run_dir, "--set", "eval.trajectories=1500"),
        "eval.trajectories = 1500 must be a positive multiple of eval.batch = 1000",
    )


# ----------------------------------------------------------------------------- planning
def test_grid_plan_is_the_product_of_the_values_times_the_seeds():
    trials = sweep_mod.plan(
        "four_mode_linear", [0, 4], ["policy.hidden=[60,60],[100, 100]", "train.lr=3e-4,6e-4"], overrides=TINY
    )
    assert len(trials) == 2 * 2 * 2
    got = {
        (tuple(t["config"]["policy"]["hidden"]), t["config"]["train"]["lr"], t["config"]["train"]["seed"])
        for t in trials
    }
    assert got == {(h, lr, s) for h in ((60, 60), (100, 100)) for lr in (3e-4, 6e-4) for s in (0, 4)}
    assert all(t["config"]["train"]["epochs"] == 2 and t["config"]["eval"]["steps"] == 100 for t in trials)
    names = [t["name"] for t in trials]
    assert len(set(names)) == len(names) and "policy.hidden=60,60__train.lr=0.0003__seed=4" in names
    for item, expect in [
        ("train.lr=", "must be section.key=v1,v2"),
        ("train.lr=1e-3,,2e-3", "must be section.key"),
        ("train.seed=1,2", "give the seeds with --seeds"),
        ("train.epochs=2,0", "train.epochs = 0: must be in"),
    ]:
        with pytest.raises(ConfigError, match=expect):
            sweep_mod.plan("four_mode_linear", [0], [item])
    with pytest.raises(ConfigError, match="a seed is repeated"):
        sweep_mod.plan("four_mode_linear", [1, 1])


def test_sweep_command_line_reaches_the_sweep(monkeypatch, tmp_path, capsys):
    seen = {}

    def fake_sweep(config, **kw):
        seen.update(kw, config=config)
        return {"counts": {"failed": 1 if kw["seeds"] == [7] else 0}}

    monkeypatch.setattr(sweep_mod, "sweep", fake_sweep)
    rc, _ = run(
        capsys,
        "sweep",
        "four_mode_linear",
        "--seeds",
        "0",
        "3",
        "--grid",
        "train.lr=1e-4,2e-4",
        "--grid",
        "action.scale=0.5,1",
        "--set",
        "train.epochs=2",
        "--out",
        tmp_path / "s",
        "--address",
        "auto",
        "--max-retries",
        "5",
    )
    assert rc == 0
    assert seen == {
        "config": "four_mode_linear",
        "seeds": [0, 3],
        "grid": ["train.lr=1e-4,2e-4", "action.scale=0.5,1"],
        "overrides": ["train.epochs=2"],
        "out": tmp_path / "s",
        "address": "auto",
        "num_cpus": None,
        "cpus_per_trial": None,
        "max_retries": 5,
        "run_figures": True,
    }
    # a sweep with a failed trial exits with 1
    assert run(capsys, "sweep", "four_mode_linear", "--seeds", "7", "--out", tmp_path / "s")[0] == 1


def _ensure(args):
    cfg_name, batch, out = args
    p = fmus.ensure_fmu(load_config(cfg_name), batch, out=out, quiet=True)
    return str(p), p.stat().st_ino


def test_concurrent_builds_of_one_fmu_build_it_once(tmp_path):
    out = tmp_path / "fmus"
    with ProcessPoolExecutor(3, mp_context=multiprocessing.get_context("fork")) as ex:
        res = list(ex.map(_ensure, [("four_mode_linear", 3, out)] * 3))
    assert len({p for p, _ in res}) == 1
    assert len({ino for _, ino in res}) == 1  # nobody rebuilt over the first build
    from optocool.fmi import FMUInstance

    FMUInstance(res[0][0]).close()
    # the FMU and the native library's compile cache (.native); no lock file left (issue 22.12: the
    # builds lock the folder itself)
    assert sorted(p.name for p in out.iterdir() if p.name != ".native") == ["MembraneCavity_four_mode_linear_b3.fmu"]


def test_an_fmu_built_after_loading_another_has_its_binaries(tmp_path, fmu_b1):
    """A fresh process (a sweep worker) that loads an FMU, then builds one, gets a complete FMU."""
    import subprocess
    import sys
    import zipfile

    code = (
        "import sys; from optocool import fmus; from optocool.loading import load_config; "
        "from optocool.fmi import FMUInstance; FMUInstance(sys.argv[1]).close(); "
        "print(fmus.ensure_fmu(load_config('four_mode_linear'), 2, out=sys.argv[2], quiet=True))"
    )
    out = (
        subprocess.run(
            [sys.executable, "-c", code, str(fmu_b1), str(tmp_path)], capture_output=True, text=True, check=True
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    names = zipfile.ZipFile(out).namelist()
    assert "binaries/linux64/MembraneCavity.so" in names and "resources/pythonfmu/fmi2slave.py" in names


# ----------------------------------------------------------------------------- sweeps on a local Ray
@pytest.fixture(scope="module")
def local_ray():
    pytest.importorskip("ray")
    try:
        ray, started = sweep_mod.start_ray(num_cpus=2, object_store_memory=100 * 1024**2)
    except ConfigError as e:
        if "timed out during startup" not in str(e):
            raise
        # Ray's fixed 30 s for its raylet to register: not met on a heavily overloaded machine
        pytest.skip(f"local Ray did not come up in time (machine overloaded): {e}")
    assert started
    yield ray
    ray.shutdown()


def _energies(run_dir: Path) -> np.ndarray:
    with np.load(run_dir / "eval_trajectories.npz") as z:
        q, p = z["final"][..., 0], z["final"][..., 1]
    return (0.5 * (q**2 + p**2)).sum(axis=1)


#: the marker a trial's first attempt leaves before its worker dies (the retry then lives)
FAULT_MARKER = ".fault_injected"


def trial_dying_once_after_epoch_1(spec, out, fmu_dir=None, run_figures=True):
    """The sweep's own trial (sweep_mod.run_trial), except that its first attempt trains to epoch 1
    and then its Ray worker process dies, as on a killed node. Runs in the worker: the training it
    replaces is this process's only."""
    import os

    import optocool.training.engine as engine

    marker = Path(out) / spec["name"] / FAULT_MARKER
    real_train = engine.train

    def train_then_die(cfg, run_dir, **kw):
        if marker.exists():
            return real_train(cfg, run_dir, **kw)
        real_train(cfg, run_dir, **{**kw, "epochs": 1})
        marker.touch()
        os._exit(17)  # the worker dies: Ray retries the task

    engine.train = train_then_die
    try:
        return sweep_mod.run_trial(spec, out, fmu_dir, run_figures)
    finally:
        engine.train = real_train


def test_sweep_on_local_ray_retries_a_dead_worker_and_skips_finished_trials(local_ray, build_fmu, tmp_path):
    import torch

    fmu_dir = build_fmu("four_mode_linear", 8).parent
    kw = dict(overrides=TINY, progress=False, fmu_dir=fmu_dir, run_figures=False)
    a = tmp_path / "a"
    res = sweep_mod.sweep("four_mode_linear", [0, 1], out=a, **kw)
    assert [r["error"] for r in res["trials"]] == [None, None]
    assert res["launched"] == 2 and res["counts"] == {"total": 2, "done": 2, "failed": 0, "unfinished": 0}
    on_disk = json.loads((a / "sweep.json").read_text())
    assert on_disk == {k: v for k, v in res.items() if k != "launched"}
    for rec, seed in zip(on_disk["trials"], (0, 1)):
        run_dir = a / rec["run_dir"]
        assert (rec["seed"], rec["status"], rec["attempts"], rec["grid"]) == (seed, "done", 1, {})
        stored = json.loads((run_dir / "config.json").read_text())
        assert (stored["train"]["seed"], stored["train"]["epochs"], stored["train"]["batch"]) == (seed, 2, 8)
        e = _energies(run_dir)  # recomputed from the raw final states
        assert e.size == 16
        assert rec["E_final"] == pytest.approx(e.mean(), rel=1e-12)
        assert rec["E_final_se"] == pytest.approx(e.std(ddof=1) / math.sqrt(e.size), rel=1e-9)
        assert rec["final_time"] == pytest.approx(100 * stored["plant"]["dt"])
        assert rec["epochs"] == 2 and rec["train_wall_time_s"] > 0
    e_f = [r["E_final"] for r in on_disk["trials"]]
    assert e_f[0] != e_f[1]  # the seed reaches the training
    (s,) = on_disk["summary"]
    assert s["seeds"] == [0, 1] and s["done"] == 2
    assert s["E_final"] == {"median": float(np.median(e_f)), "min": min(e_f), "max": max(e_f)}
    md = (a / "sweep.md").read_text()
    assert "2 done, 0 failed" in md and (a / "figures" / "sweep_metric.png").is_file()

    # re-running the finished sweep recomputes nothing
    def stamps_of_runs():  # every file of every run folder (DIR/sweep.md and DIR/figures are redrawn)
        return {p: p.stat().st_mtime_ns for p in a.glob("seed=*/**/*") if p.is_file()}

    stamps = stamps_of_runs()
    assert len(stamps) > 10
    again = sweep_mod.sweep("four_mode_linear", [0, 1], out=a, figures=False, **kw)
    assert again["launched"] == 0 and again["trials"] == res["trials"]
    assert stamps_of_runs() == stamps

    # a trial whose worker dies after epoch 1 is retried, resumes, and ends where the uninterrupted one did
    b = tmp_path / "b"
    import sys

    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    res_b = sweep_mod.sweep("four_mode_linear", [0], out=b, trial=trial_dying_once_after_epoch_1, figures=False, **kw)
    (rec,) = res_b["trials"]
    assert rec["status"] == "done" and rec["attempts"] == 2 and (b / "seed=0" / FAULT_MARKER).exists()
    ref = res["trials"][0]
    for k in ("E_final", "E_final_se", "E_initial", "cooling_factor", "cooling_factor_se", "epochs"):
        assert rec[k] == ref[k], k
    w_a = torch.load(a / "seed=0" / "checkpoint.pt", weights_only=True)["policy"]
    w_b = torch.load(b / "seed=0" / "checkpoint.pt", weights_only=True)["policy"]
    assert all(torch.equal(w_a[k], w_b[k]) for k in w_a)


@pytest.mark.slow
def test_sweep_on_an_existing_cluster_given_by_address(tmp_path):
    """`ray start --head` (a cluster of its own processes), then `optocool sweep --address`: the trial
    runs in the cluster's worker, not in the driver. Slow (a cluster start, ~1 min): `-m slow`."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    pytest.importorskip("ray")
    bin_dir = Path(sys.executable).parent
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # --block keeps `ray start` in the foreground; killing its process group stops this cluster only
    # (`ray stop` would stop every Ray on the machine)
    head = subprocess.Popen(
        [
            str(bin_dir / "ray"),
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--block",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
    )
    try:
        time.sleep(15)
        assert head.poll() is None, head.stdout.read().decode()[-2000:]
        out = tmp_path / "s"
        cmd = [
            str(bin_dir / "optocool"),
            "sweep",
            "four_mode_linear",
            "--seeds",
            "3",
            "--out",
            str(out),
            "--address",
            f"127.0.0.1:{port}",
            "--no-run-figures",
        ]
        for item in TINY:
            cmd += ["--set", item]
        driver = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert driver.returncode == 0, driver.stderr[-2000:]
        (rec,) = json.loads((out / "sweep.json").read_text())["trials"]
        assert rec["status"] == "done" and rec["seed"] == 3 and math.isfinite(rec["E_final"])
        trial = json.loads((out / "seed=3" / "trial.json").read_text())
        # the trial ran in a worker of that cluster (its GCS at our port), not in a local Ray
        assert trial["status"] == "done" and trial["ray_address"].endswith(f":{port}")
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)


def test_ablation_variants_each_change_only_their_own_keys_of_the_recipe():
    import importlib.util

    # a research one-off of the repository (scripts/), not a module of the package
    spec = importlib.util.spec_from_file_location("ablation", Path(__file__).parents[1] / "scripts" / "ablation.py")
    ablation = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ablation)
    RECIPE, VARIANTS, variant_overrides = ablation.RECIPE, ablation.VARIANTS, ablation.variant_overrides

    def flat(d, pre=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{pre}{k}.") if isinstance(v, dict) else {f"{pre}{k}": v})
        return out

    (ref,) = sweep_mod.plan(RECIPE, [0], overrides=variant_overrides(next(iter(VARIANTS)), 25, 400))
    ref = flat(ref["config"])
    assert (ref["train.epochs"], ref["eval.trajectories"], ref["eval.steps"]) == (25, 400, 20000)
    for name, (base, own) in VARIANTS.items():
        (t,) = sweep_mod.plan(base, [0], overrides=variant_overrides(name, 25, 400))
        cfg = flat(t["config"])
        if base != RECIPE:
            assert cfg["train.algorithm"] == "reinforce" and cfg["train.epochs"] == 25
            continue
        changed = {k for k in ref if cfg[k] != ref[k]}
        assert changed == {item.split("=")[0] for item in own}, name


def test_seed_summary_takes_the_chosen_readout_and_reports_the_others(tmp_path):
    from optocool.studies import seeds as seeds_mod

    def metrics(E, readout):
        return {
            "final": {"total": E, "total_se": E / 100},
            "cooling_factor": 400 / E,
            "cooling_factor_se": 1.0,
            "final_time": 1000.0,
            "settings": {"checkpoint_epoch": 80, "trajectories": 4000, "seed": 12345, "readout": readout},
        }

    runs = []
    for seed, (e_mean, e_dither, e_argmax) in enumerate([(0.22, 0.20, 6.6), (0.21, 0.205, 0.23), (0.23, 0.21, 1.4)]):
        run = tmp_path / f"seed={seed}"
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"train": {"seed": seed}}))
        (run / "metrics.json").write_text(json.dumps(metrics(e_mean, "mean")))
        (run / "metrics_dither.json").write_text(json.dumps(metrics(e_dither, "dither")))
        (run / "metrics_argmax.json").write_text(json.dumps(metrics(e_argmax, "argmax")))
        runs.append(run)
    entry = seeds_mod.summarise("x", "agent/optocool/configs/x.toml", runs, main="dither")
    assert entry["readout"] == "dither" and [s["E_final"] for s in entry["seeds"]] == [0.20, 0.205, 0.21]
    assert entry["median_E_final"] == 0.205 and entry["max_E_final"] == 0.21
    assert entry["median_E_final_mean"] == 0.22 and entry["median_E_final_argmax"] == 1.4
    assert "E_final_dither" not in entry["seeds"][0]
    plain = seeds_mod.summarise("x", "agent/optocool/configs/x.toml", runs)  # metrics.json as the result
    assert plain["readout"] == "mean" and plain["median_E_final"] == 0.22 and plain["max_E_final_dither"] == 0.21
    with pytest.raises(FileNotFoundError, match="--readout sample"):
        seeds_mod.summarise("x", "agent/optocool/configs/x.toml", runs, main="sample")
