"""Run folders: where they go, what a run may be called, and one run at a time in each.

Placement: ``optocool train CONFIG`` writes to ``runs/<name>`` under the *current directory*
(:func:`runs_root`), not under the source checkout. A run ``name`` is a plain folder name
(:func:`check_run_name`), so ``name = "../x"`` cannot write outside ``runs/`` (:func:`run_dir_for`).

Exclusive use: :class:`RunLock` holds ``fcntl.flock(LOCK_EX | LOCK_NB)`` on ``RUN/.lock`` for the
whole run and writes the holder's pid into it. A second run on the same folder is refused at once
with a one-line :class:`RunFolderError` naming the holder's pid. The kernel drops the lock when its
process dies (``kill -9`` included), so the lock file a dead run leaves behind is *stale*: the next
run takes the lock and reports the dead pid in :attr:`RunLock.stale_pid`. On release the lock file
is removed, and a folder the lock itself created is removed again if nothing else was written
into it (a run that fails before writing anything leaves no trace). Usage::

    with RunLock(run_dir):
        ...  # read the checkpoint, train, write the checkpoint, curve, config.json

Writing files: every file a command writes goes through :func:`write_files` (or :func:`write_file`):
each file is written to a new temporary file in its own folder (``O_EXCL``: a name planted there,
symlink or not, is never opened), flushed to disk, and only when *all* files of the group are
written are they renamed into place, in the order given. A full disk or a read-only folder thus
leaves the previous files whole and consistent with each other, and the error
(:class:`RunFolderError`) names the file. A destination that is a symbolic link is refused: a link
planted in a run folder (say ``config.json -> ~/.bashrc``) must not make optocool write elsewhere.
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

from optocool.config import run_name_problem

# the file-safety helpers live below the run folder (the config and the noise files use them too)

LOCK_NAME = ".lock"
#: the evaluation's files in a run folder (optocool.studies.evaluate writes them, .report and .seeds read them)
METRICS = "metrics.json"
TRAJECTORIES = "eval_trajectories.npz"


from optocool.files import (  # noqa: E402,F401  (re-exported: RunFolderError is this module's error)
    CHECKPOINT_MAX_BYTES,
    CONFIG_MAX_BYTES,
    NOISE_MAX_BYTES,
    FileTooLargeError,
    RunFolderError,
    check_size,
    read_bounded,
    write_file,
    write_files,
)


def runs_root() -> Path:
    """The folder that holds the run folders: ``runs/`` in the current directory."""
    return Path.cwd() / "runs"


def check_run_name(name) -> str:
    """``name`` if it is one plain folder name (:func:`optocool.config.run_name_problem`), else
    :class:`RunFolderError`."""
    problem = run_name_problem(name)
    if problem:
        raise RunFolderError(problem)
    return name


def run_dir_for(name: str, parent: str | Path | None = None) -> Path:
    """``parent/name`` (``parent`` defaults to :func:`runs_root`); never a folder outside ``parent``."""
    parent = Path(parent) if parent is not None else runs_root()
    path = parent / check_run_name(name)
    if not path.resolve().is_relative_to(parent.resolve()):  # e.g. runs/<name> a symlink elsewhere
        raise RunFolderError(f"name = {name!r}: {path} resolves outside {parent}")
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _read_pid(path: Path) -> int | None:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


class RunLock:
    """Exclusive lock on a run folder (``RUN/.lock``), held from :meth:`acquire` to :meth:`release`."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.stale_pid: int | None = None
        """pid written in a lock file left by a process that died without releasing it (else None)."""
        self._fd: int | None = None
        self._created_dir = False

    def _fail(self, e: OSError, what: str) -> RunFolderError:
        return RunFolderError(f"cannot {what} run folder {self.run_dir}: {e.strerror or e} (use a writable --run-dir)")

    def acquire(self) -> RunLock:
        if self._fd is not None:
            raise RunFolderError(f"run folder {self.run_dir} is already locked by this process")
        try:
            self._created_dir = not self.run_dir.exists()
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise self._fail(e, "create") from None
        if not self.run_dir.is_dir():
            raise RunFolderError(f"run folder {self.run_dir} is not a directory")
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as e:
                self._cleanup_dir()
                raise self._fail(e, "lock") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                    pid = _read_pid(self.path)
                    who = f"pid {pid}" if pid is not None else "another process"
                    raise RunFolderError(
                        f"run folder {self.run_dir} is in use by another optocool run "
                        f"({who}, lock {self.path}); wait for it to finish or train "
                        "into another --run-dir"
                    ) from None
                self._cleanup_dir()
                raise self._fail(e, "lock") from None
            # the holder before us may have removed the file between our open and flock: retry
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = _read_pid(self.path)
        if old is not None and old != os.getpid() and not _pid_alive(old):
            self.stale_pid = old
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError as e:
            os.close(fd)
            raise self._fail(e, "write the lock of") from None
        self._fd = fd
        return self

    def _cleanup_dir(self) -> None:
        if self._created_dir:
            try:
                self.run_dir.rmdir()  # only if empty
            except OSError:
                pass

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink()  # while still locked, so no other run locks the old file
        except OSError:
            pass
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None
        self._cleanup_dir()

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
