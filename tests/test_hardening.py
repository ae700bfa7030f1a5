"""Hostile or clumsy input (issue 11 items 2-7, issue 12 items 2-4): one-line errors with exit 2,
finite config ranges, the run-folder lock, the finiteness guard, checkpoint integrity."""

from __future__ import annotations

import errno
import importlib.resources
import json
import os
import signal
import subprocess
import sys
import tomllib
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from optocool import cli
from optocool.algorithms import CHUNK
from optocool.config import ConfigError, default_config
from optocool.loading import CONFIG_DIR, config_from_dict, load_config
from optocool.machine import (
    BYTES_PER_WEIGHT,
    THREADS_PER_CPU,
    check_machine_limits,
    cpu_count,
    evaluation_buffer_bytes,
    training_buffer_bytes,
    training_memory_bytes,
)
from optocool.policy import make_policy
from optocool.training import checkpoint as ck_mod
from optocool.training.checkpoint import (
    FORMAT,
    CheckpointError,
    load_checkpoint,
    load_policy,
    payload_checksum,
    save_checkpoint,
)
from optocool.training.guard import NonFiniteError, check_finite, check_finite_policy
from optocool.training.runfolder import LOCK_NAME, RunFolderError, RunLock, run_dir_for, runs_root

ROOT = Path(__file__).resolve().parents[1]


def run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def one_line_error(rc, err):
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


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
    line = one_line_error(*run(capsys, "train", f, "--run-dir", tmp_path / "run"))
    assert expect in line
    assert "drive_max" not in line  # n_actions / scale problems used to blame plant.drive_max
    assert not (tmp_path / "run").exists() and not (tmp_path / "escaped").exists()


def test_non_utf8_file_and_directory_as_config(tmp_path, capsys):
    f = tmp_path / "latin1.toml"
    f.write_bytes("# r\xe9glage\n[train]\nepochs = 2\n".encode("latin-1"))
    assert "not a UTF-8 text file" in one_line_error(*run(capsys, "train", f, "--run-dir", tmp_path / "r"))
    line = one_line_error(*run(capsys, "train", tmp_path, "--run-dir", tmp_path / "r"))
    assert "is a directory" in line
    assert not (tmp_path / "r").exists()


def test_buffer_memory_estimate_and_limit():
    cfg = default_config("four_mode_linear")
    T, B, D, A = cfg.train.steps, cfg.train.batch, 2, cfg.action.n_actions
    need = training_buffer_bytes(cfg)
    assert need == T * B * (4 * D + 8 + 4 * A + 8 + 3 * 8 + 4)
    full = replace(cfg, policy=replace(cfg.policy, observation="full"))
    assert training_buffer_bytes(full) - need == T * B * 4 * (2 * cfg.plant.n_modes - 2)
    need_eval = evaluation_buffer_bytes(cfg)
    M, S, N, R = cfg.eval.trajectories, cfg.eval.steps, cfg.plant.n_modes, cfg.eval.steps // cfg.eval.record_every + 2
    assert need_eval == 8 * ((S + 1) * 2 * N * 2 + S * 2 + R * (2 * N + 2) + M * N * 4)
    assert need_eval < need  # the training buffers set the limit here
    total = training_memory_bytes(cfg)  # with the policy network: weights, Adam's moments, activations
    w = (2 + 1) * 100 + (100 + 1) * 100 + (100 + 1) * A
    assert total == need + BYTES_PER_WEIGHT * w + 8 * min(CHUNK, T * B) * 200
    check_machine_limits(cfg, memory=2 * total, cpus=1)
    with pytest.raises(ConfigError, match=r"training buffers: needs .* GiB, more than half"):
        check_machine_limits(cfg, memory=2 * total - 2, cpus=1)
    ppo = replace(cfg, train=replace(cfg.train, algorithm="ppo"))  # PPO's buffers: states, critic, GAE
    assert training_buffer_bytes(ppo) - need == T * B * (32 * cfg.plant.n_modes + 4 * A + 72)
    many = replace(cfg, train=replace(cfg.train, threads=THREADS_PER_CPU * 3 + 1))
    check_machine_limits(replace(many, train=replace(many.train, threads=THREADS_PER_CPU * 3)), cpus=3)
    with pytest.raises(ConfigError, match=r"train.threads = 13: must be in \[0, 12\]"):
        check_machine_limits(many, cpus=3)


def test_checkpoint_config_is_not_held_to_this_machines_limits():
    # a run trained elsewhere with more threads must still load here (evaluate, resume checks)
    from optocool.config import config_from_full_dict

    cfg = default_config("four_mode_linear")
    big = replace(cfg, train=replace(cfg.train, threads=THREADS_PER_CPU * cpu_count() + 1))
    assert config_from_full_dict(big.to_dict()) == big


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


# ----------------------------------------------------------------------------- run folders
def test_run_folders_go_under_the_current_directory(tmp_path, monkeypatch, capsys):
    import optocool.training.engine as engine

    seen = {}
    monkeypatch.setattr(engine, "train", lambda cfg, run_dir, resume=False: seen.setdefault("dir", run_dir) and {})
    monkeypatch.chdir(tmp_path)
    assert run(capsys, "train", "four_mode_linear")[0] == 0
    assert seen["dir"] == tmp_path / "runs" / "four_mode_linear" == runs_root() / "four_mode_linear"


def test_a_run_name_cannot_escape_its_parent(tmp_path):
    for bad in ("../x", "..", "a/b", "/abs", ".hidden", "", "x" * 129):
        with pytest.raises(RunFolderError, match="plain folder name"):
            run_dir_for(bad, tmp_path)
    with pytest.raises(RunFolderError, match="must be a string"):
        run_dir_for(5, tmp_path)
    assert run_dir_for("my run.2", tmp_path) == tmp_path / "my run.2"
    (tmp_path / "outside").mkdir()
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "link").symlink_to(tmp_path / "outside")
    with pytest.raises(RunFolderError, match="resolves outside"):
        run_dir_for("link", tmp_path / "runs")


def test_second_lock_on_a_run_folder_is_refused(tmp_path):
    d = tmp_path / "run"
    with RunLock(d) as lock:
        assert lock.held and (d / LOCK_NAME).read_text().strip() == str(os.getpid())
        with pytest.raises(RunFolderError, match=rf"in use by another optocool run \(pid {os.getpid()},"):
            RunLock(d).acquire()
        (d / "checkpoint.pt").write_bytes(b"x")
    assert not (d / LOCK_NAME).exists() and (d / "checkpoint.pt").exists()  # folder kept, lock gone
    with RunLock(d):  # free again
        pass


def test_lock_leaves_no_trace_when_nothing_was_written(tmp_path):
    with RunLock(tmp_path / "a" / "b"):
        assert (tmp_path / "a" / "b" / LOCK_NAME).is_file()
    assert not (tmp_path / "a" / "b").exists()


_HOLDER = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("runfolder", sys.argv[1])
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
m.RunLock(sys.argv[2]).acquire()
print("locked", flush=True)
time.sleep(60)
"""


def test_lock_of_another_process_and_its_stale_lock_after_kill_9(tmp_path):
    from optocool.training import runfolder

    d = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, runfolder.__file__, str(d)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(RunFolderError, match=rf"pid {p.pid},") as e:
            RunLock(d).acquire()
        assert "\n" not in str(e.value) and "--run-dir" in str(e.value)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        p.stdout.close()
    assert (d / LOCK_NAME).read_text().strip() == str(p.pid)  # the dead run's lock file is left
    with RunLock(d) as lock:
        assert lock.stale_pid == p.pid
        assert (d / LOCK_NAME).read_text().strip() == str(os.getpid())


def test_unwritable_run_folder_is_a_one_line_error(tmp_path, monkeypatch):
    from optocool.training import runfolder

    real_open = os.open

    def ro(path, *a, **kw):
        if str(path).endswith(LOCK_NAME):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, *a, **kw)

    monkeypatch.setattr(runfolder.os, "open", ro)
    with pytest.raises(RunFolderError, match=r"cannot lock run folder .*: Read-only file system"):
        RunLock(tmp_path / "ro").acquire()
    assert not (tmp_path / "ro").exists()


def test_cli_maps_run_folder_and_os_errors_to_one_line(tmp_path, monkeypatch, capsys):
    import optocool.training.engine as engine

    d = tmp_path / "busy"

    def locked_train(cfg, run_dir, resume=False):
        with RunLock(run_dir):
            pass

    monkeypatch.setattr(engine, "train", locked_train)
    with RunLock(d):
        assert "in use by another optocool run" in one_line_error(
            *run(capsys, "train", "four_mode_linear", "--run-dir", d)
        )

    def full_disk(cfg, run_dir, resume=False):
        raise OSError(errno.ENOSPC, "No space left on device", str(run_dir / "learning_curve.csv"))

    monkeypatch.setattr(engine, "train", full_disk)
    line = one_line_error(*run(capsys, "train", "four_mode_linear", "--run-dir", d))
    assert "learning_curve.csv: No space left on device (ENOSPC)" in line

    def diverged(cfg, run_dir, resume=False):
        raise NonFiniteError("epoch 3: the loss became non-finite")

    monkeypatch.setattr(engine, "train", diverged)
    assert "the loss became non-finite" in one_line_error(*run(capsys, "train", "four_mode_linear", "--run-dir", d))


# ----------------------------------------------------------------------------- finiteness guard
def _policy_and_adam(lr):
    cfg = default_config("four_mode_linear")
    torch.manual_seed(0)
    pol = make_policy(cfg, 2)
    return cfg, pol, torch.optim.Adam(pol.parameters(), lr=lr)


def _loss(pol):
    x = torch.randn(32, 2, generator=torch.Generator().manual_seed(1))
    return -torch.log_softmax(pol(x), 1)[:, 3].sum()


def test_check_finite_passes_a_sane_update_and_names_what_diverged():
    _, pol, opt = _policy_and_adam(1e-3)
    loss = _loss(pol)
    loss.backward()
    opt.step()
    check_finite(loss, pol, opt, epoch=1)  # nothing raised
    with pytest.raises(NonFiniteError, match=r"epoch 4: the loss became non-finite \(= nan\).*epoch 3\) is kept"):
        check_finite(torch.tensor(float("nan")), pol, opt, epoch=4, last_good=3)
    pol.net[2].weight.grad[0, 0] = float("inf")
    with pytest.raises(NonFiniteError, match=r"the gradient of net.2.weight became non-finite \(0 nan, 1 inf"):
        check_finite(loss, pol, opt)
    pol.net[2].weight.grad[0, 0] = 0.0
    opt.state[pol.net[0].bias]["exp_avg_sq"][5] = float("nan")
    with pytest.raises(NonFiniteError, match="the optimizer state exp_avg_sq of net.0.bias"):
        check_finite(loss, pol, opt)


def test_check_finite_catches_a_huge_learning_rate():
    # lr = 1e30 (now refused by the config, here forced): after one Adam step the weights are ~1e30
    # and the next forward overflows; the guard stops at the first non-finite item
    _, pol, opt = _policy_and_adam(1e30)
    for _ in range(3):
        opt.zero_grad()
        loss = _loss(pol)
        loss.backward()
        opt.step()
        if not all(torch.isfinite(p).all() for p in pol.parameters()) or not torch.isfinite(loss):
            break
    with pytest.raises(NonFiniteError, match="became non-finite"):
        check_finite(loss, pol, opt)
    with pytest.raises(NonFiniteError, match="is not finite"):
        check_finite_policy(pol, "x.pt")


def _payload(cfg, pol, opt=None, epoch=3):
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


def test_evaluate_refuses_a_non_finite_policy(tmp_path, capsys):
    from optocool.studies.evaluate import evaluate

    cfg, pol, opt = _policy_and_adam(1e-3)
    with torch.no_grad():
        pol.net[0].weight[1, 1] = float("nan")
    run_dir = tmp_path / "diverged"
    save_checkpoint(run_dir / "checkpoint.pt", _payload(cfg, pol, opt))
    with pytest.raises(CheckpointError, match=r"the policy weight net.0.weight is not finite \(1 nan"):
        evaluate(run_dir, progress=False, fmu_path=tmp_path / "unused.fmu")
    assert "training diverged" in one_line_error(*run(capsys, "evaluate", run_dir))
    assert not (run_dir / "metrics.json").exists()


# ----------------------------------------------------------------------------- checkpoints
def _largest_record(path: Path) -> tuple[int, int]:
    """(offset, size) of the largest stored tensor data record in a torch zip checkpoint."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
        assert info.compress_type == zipfile.ZIP_STORED
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        head = f.read(30)
    name_len, extra_len = int.from_bytes(head[26:28], "little"), int.from_bytes(head[28:30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def test_flipped_bytes_in_a_tensor_fail_the_checksum(tmp_path):
    cfg, pol, opt = _policy_and_adam(1e-3)
    loss = _loss(pol)
    loss.backward()
    opt.step()
    path = save_checkpoint(tmp_path / "checkpoint.pt", _payload(cfg, pol, opt))
    ck = load_checkpoint(path)
    assert ck["format"] == FORMAT and ck["checksum"] == payload_checksum(_payload(cfg, pol, opt))
    off, size = _largest_record(path)
    raw = bytearray(path.read_bytes())
    rng = np.random.default_rng(5)
    for i in rng.choice(size, 50, replace=False):
        raw[off + i] ^= 0xFF
    path.write_bytes(bytes(raw))
    torch.load(path, weights_only=True)  # torch itself reads the damaged file without complaint
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)


def test_checksum_sees_every_value_and_type():
    base = {"a": [1, 2.0, "x", None, True], "t": torch.arange(4, dtype=torch.float32)}
    ref = payload_checksum(base)
    assert payload_checksum({"t": torch.arange(4, dtype=torch.float32), "a": [1, 2.0, "x", None, True]}) == ref
    for changed in (
        {**base, "a": [1, 2.0, "x", None, 1]},
        {**base, "a": [1, 2.0000000000000004, "x", None, True]},
        {**base, "t": torch.arange(4, dtype=torch.float64)},
        {**base, "t": torch.arange(4.0).reshape(2, 2)},
        {**base, "b": None},
    ):
        assert payload_checksum(changed) != ref


def test_full_disk_during_a_checkpoint_write(tmp_path, monkeypatch):
    cfg, pol, opt = _policy_and_adam(1e-3)
    path = save_checkpoint(tmp_path / "checkpoint.pt", _payload(cfg, pol, opt, epoch=2))
    before = path.read_bytes()

    def full(obj, f):
        f.write(b"\0" * 4096)  # part of the file made it to disk
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ck_mod.torch, "save", full)
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(path, _payload(cfg, pol, opt, epoch=4))
    msg = str(e.value)
    assert "\n" not in msg and "No space left on device" in msg and "previous checkpoint is kept" in msg
    assert not (tmp_path / "checkpoint.pt.tmp").exists()  # the torn file does not keep filling the disk
    assert path.read_bytes() == before


class NotData:
    pass


def test_a_file_with_python_objects_is_not_an_optocool_checkpoint(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "config": NotData()}, path)
    with pytest.raises(CheckpointError, match="not an optocool checkpoint") as e:
        load_checkpoint(path)
    assert "weights_only" not in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "change, expect",
    [
        (lambda p: p.pop("policy"), "key 'policy' is missing"),
        (lambda p: p.update(optimizer=[]), "key 'optimizer' is a list, expected dict"),
        (lambda p: p.update(epoch="3"), "key 'epoch' is a str, expected int"),
        (lambda p: p.update(epoch=True), "key 'epoch' is a bool, expected int"),
        (lambda p: p.update(history={}), "key 'history' is a dict, expected list"),
        (lambda p: p.update(policy={"net.0.weight": [1.0]}), "'policy' must map names to tensors"),
        (lambda p: p.update(epoch=-1), "epoch = -1 must be >= 0"),
        (lambda p: p.update(history=[{"epoch": 1}, 7]), "key 'history' must be a list of per-epoch dicts"),
    ],
)
def test_missing_or_wrong_typed_keys(tmp_path, capsys, change, expect):
    cfg, pol, opt = _policy_and_adam(1e-3)
    payload = _payload(cfg, pol, opt)
    change(payload)
    d = tmp_path / "run"
    save_checkpoint(d / "checkpoint.pt", payload)  # right format tag and checksum, wrong content
    with pytest.raises(CheckpointError, match=expect):
        load_policy(d)
    assert expect in one_line_error(*run(capsys, "evaluate", d))


def test_resume_needs_the_whole_training_state(tmp_path):
    cfg, pol, opt = _policy_and_adam(1e-3)
    payload = _payload(cfg, pol, opt)
    del payload["rng"]
    path = save_checkpoint(tmp_path / "checkpoint.pt", payload)
    assert load_policy(path)[2]["epoch"] == 3  # enough for evaluation
    with pytest.raises(CheckpointError, match="key 'rng' is missing"):
        load_checkpoint(path)  # not for resuming


def test_format_1_checkpoints_still_load(tmp_path):
    cfg, pol, opt = _policy_and_adam(1e-3)
    path = tmp_path / "old.pt"
    torch.save({"format": "optocool-checkpoint-1", **_payload(cfg, pol, opt)}, path)
    cfg2, pol2, _ = load_policy(path)
    assert cfg2 == cfg and all(torch.equal(a, b) for a, b in zip(pol.state_dict().values(), pol2.state_dict().values()))


# ----------------------------------------------------------------------------- the trainer, once wired
@pytest.fixture(scope="module")
def fmu8(build_fmu):
    return build_fmu("four_mode_linear", 8)


def _tiny(**kw):
    cfg = default_config("four_mode_linear")
    return replace(cfg, train=replace(cfg.train, **{**dict(batch=8, steps=40, epochs=4, checkpoint_every=1), **kw}))


def test_training_stops_at_the_first_non_finite_loss_keeping_the_last_checkpoint(fmu8, tmp_path, monkeypatch):
    import optocool.training.engine as engine
    import optocool.training.reinforce as reinforce

    real, calls = reinforce.step_rewards, {"n": 0}

    def nan_at_epoch_3(*a, **kw):
        calls["n"] += 1
        r = real(*a, **kw)
        return r * np.nan if calls["n"] == 3 else r

    monkeypatch.setattr(reinforce, "step_rewards", nan_at_epoch_3)
    with pytest.raises(NonFiniteError, match="epoch 3: the loss became non-finite"):
        engine.train(_tiny(), tmp_path / "run", progress=False, fmu_path=fmu8)
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck["epoch"] == 2
    assert all(torch.isfinite(v).all() for v in ck["policy"].values())


def test_a_second_training_in_a_locked_run_folder_is_refused(fmu8, tmp_path):
    import optocool.training.engine as engine

    d = tmp_path / "run"
    with RunLock(d):
        with pytest.raises(RunFolderError, match="in use by another optocool run"):
            engine.train(_tiny(), d, progress=False, fmu_path=fmu8)
    assert not (d / "checkpoint.pt").exists()
    engine.train(_tiny(epochs=1), d, progress=False, fmu_path=fmu8)  # free again
    assert load_checkpoint(d / "checkpoint.pt")["epoch"] == 1 and not (d / LOCK_NAME).exists()


def test_evaluate_refuses_huge_overrides_before_running(tmp_path, capsys):
    cfg, pol, opt = _policy_and_adam(1e-3)
    save_checkpoint(tmp_path / "run" / "checkpoint.pt", _payload(cfg, pol, opt))
    line = one_line_error(*run(capsys, "evaluate", tmp_path / "run", "--steps", 10**13, "--trajectories", 1000))
    assert "steps = 10000000000000, trajectories = 1000: the evaluation's arrays: needs" in line
