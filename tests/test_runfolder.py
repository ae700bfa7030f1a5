"""optocool.training.runfolder: run folders under the current directory, names that cannot escape,
the run-folder lock (a second run refused, no trace, a killed holder's stale lock), unwritable
folders and OS errors as one line (issue 11, issue 12)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys

import pytest

from conftest import one_line_error, run_cli, tiny_training_config
from optocool.training.checkpoint import (
    load_checkpoint,
)
from optocool.training.guard import NonFiniteError
from optocool.training.runfolder import LOCK_NAME, RunFolderError, RunLock, run_dir_for, runs_root


# ----------------------------------------------------------------------------- run folders
def test_run_folders_go_under_the_current_directory(tmp_path, monkeypatch, capsys):
    import optocool.training.engine as engine

    seen = {}
    monkeypatch.setattr(engine, "train", lambda cfg, run_dir, resume=False: seen.setdefault("dir", run_dir) and {})
    monkeypatch.chdir(tmp_path)
    assert run_cli(capsys, "train", "four_mode_linear")[0] == 0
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
            *run_cli(capsys, "train", "four_mode_linear", "--run-dir", d)
        )

    def full_disk(cfg, run_dir, resume=False):
        raise OSError(errno.ENOSPC, "No space left on device", str(run_dir / "learning_curve.csv"))

    monkeypatch.setattr(engine, "train", full_disk)
    line = one_line_error(*run_cli(capsys, "train", "four_mode_linear", "--run-dir", d))
    assert "learning_curve.csv: No space left on device (ENOSPC)" in line

    def diverged(cfg, run_dir, resume=False):
        raise NonFiniteError("epoch 3: the loss became non-finite")

    monkeypatch.setattr(engine, "train", diverged)
    assert "the loss became non-finite" in one_line_error(*run_cli(capsys, "train", "four_mode_linear", "--run-dir", d))


# ----------------------------------------------------------------------------- the trainer, once wired
def test_a_second_training_in_a_locked_run_folder_is_refused(fmu8, tmp_path):
    import optocool.training.engine as engine

    d = tmp_path / "run"
    with RunLock(d):
        with pytest.raises(RunFolderError, match="in use by another optocool run"):
            engine.train(tiny_training_config(), d, progress=False, fmu_path=fmu8)
    assert not (d / "checkpoint.pt").exists()
    engine.train(tiny_training_config(epochs=1), d, progress=False, fmu_path=fmu8)  # free again
    assert load_checkpoint(d / "checkpoint.pt")["epoch"] == 1 and not (d / LOCK_NAME).exists()
