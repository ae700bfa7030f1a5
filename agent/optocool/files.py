"""Safe file access for everything optocool writes or reads: atomic grouped writes, bounded reads.

A leaf module (it imports nothing from optocool), so the config, the noise files and the run folder
share it. :func:`write_files` writes each file to a fresh temporary file beside it, flushes it and
renames it into place only when the whole group is written (never through an existing name or a
symbolic link); :func:`read_bounded` refuses files above a size limit with one line.
"""

from __future__ import annotations

import errno
import io
import os
import stat
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

#: the exit status of a command whose output pipe was closed (``optocool configs X | head``): 128 + SIGPIPE
CLOSED_PIPE_STATUS = 141


def run_main(main, argv=None) -> int:
    """``main(argv)``'s status, a closed output pipe (``| head``) a quiet exit with
    :data:`CLOSED_PIPE_STATUS` (no ``error: Broken pipe``, no traceback at the interpreter's exit)."""
    try:
        rc = main(argv)
        sys.stdout.flush()  # a pipe's buffered output fails here, not at exit
        return int(rc or 0)
    except BrokenPipeError:
        return closed_pipe()


def closed_pipe() -> int:
    """Point stdout at /dev/null (the interpreter's last flush must not fail again) and return
    :data:`CLOSED_PIPE_STATUS`."""
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a file (a test's capture): nothing to redirect
        pass
    finally:
        os.close(null)
    return CLOSED_PIPE_STATUS


#: how often a worker process looks whether its parent is still there [s]
PARENT_POLL_S = 0.5


def exit_with_parent(parent: int, poll: float = PARENT_POLL_S) -> threading.Thread:
    """Make this worker process exit when ``parent`` (the pid of the process that started it, sent
    by it) dies: after ``kill -9`` of ``optocool`` its spawned workers, adopted by PID 1 or a
    subreaper, held ~250 MB each and the multiprocessing resource tracker alive for good. A daemon
    thread polls ``os.getppid()`` and ends the process with ``os._exit(1)`` once it is not ``parent``
    (also at once: the parent died before the worker looked). Unlike PR_SET_PDEATHSIG it does not
    fire when only the thread that started the worker ends, and it works on any POSIX system."""

    def watch():
        while os.getppid() == parent:
            time.sleep(poll)
        os._exit(1)  # the parent is gone: nobody reads our results; no atexit, no FMU teardown

    t = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    t.start()
    return t


class RunFolderError(RuntimeError):
    """A run folder that is in use, not writable, or a run name that is not a plain folder name;
    a file that cannot be written or read safely."""


#: what :func:`write_files` writes into a file: bytes, text (UTF-8), or a function given the open
#: binary file (``np.savez_compressed``, ``torch.save``, ``fig.savefig(f, format=...)``)
Content = bytes | str | Callable


def os_reason(e: OSError) -> str:
    name = errno.errorcode.get(e.errno, "") if e.errno else ""
    return f"{e.strerror or e}" + (f" ({name})" if name else "")


def write_files(files: dict[str | Path, Content], what: str = "") -> list[Path]:
    """Write every file of ``files`` (path -> content) atomically and as one group.

    Each goes to a fresh temporary file beside it (never through an existing name or link), is
    flushed to disk, and only when all are written are they renamed into place, in dict order (so
    put the file that describes the others last). On any error the temporary files are removed, the
    previous files are untouched, and :class:`RunFolderError` names the file (``what``: e.g.
    "checkpoint", put before the file name). A destination that is a symbolic link is refused."""
    staged: list[tuple[str, Path]] = []
    label = f"{what} " if what else ""
    try:
        for path, content in files.items():
            path = Path(path)
            if path.is_symlink():
                raise RunFolderError(
                    f"{label}{path} is a symbolic link (to {os.readlink(path)}): optocool does not write "
                    "through links; remove it"
                )
            if path.is_dir():
                raise RunFolderError(f"cannot write {label}{path}: it is a directory (name a file)")
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            except OSError as e:
                raise RunFolderError(f"cannot write {label}{path}: {os_reason(e)}") from None
            staged.append((tmp, path))
            try:
                with os.fdopen(fd, "wb") as f:
                    if isinstance(content, str):
                        f.write(content.encode("utf-8"))
                    elif isinstance(content, (bytes, bytearray, memoryview)):
                        f.write(content)
                    else:
                        # rendered in memory first: a writer that does not raise OSError on a full
                        # disk (torch.save: RuntimeError 'unexpected pos ...') fails here as one
                        f.write(_rendered(content))
                    f.flush()
                    os.fsync(f.fileno())
                os.chmod(tmp, 0o644 & ~_umask())
            except OSError as e:
                kept = f" (the previous {what or 'file'} is kept)" if path.is_file() else ""
                raise RunFolderError(f"cannot write {label}{path}: {os_reason(e)}{kept}") from None
        for tmp, path in staged:
            try:
                os.replace(tmp, path)
            except OSError as e:  # a directory made there meanwhile, another file system, ...
                raise RunFolderError(f"cannot write {label}{path}: {os_reason(e)}") from None
    except BaseException:
        for tmp, _ in staged:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        raise
    return [path for _, path in staged]


def _rendered(content: Callable) -> memoryview:
    """The bytes a writer function ``content(f)`` writes into a binary file ``f``."""
    buf = io.BytesIO()
    content(buf)
    return buf.getbuffer()


def write_file(path: str | Path, content: Content, what: str = "") -> Path:
    """:func:`write_files` for one file."""
    return write_files({path: content}, what)[0]


def append_line(f, path: str | Path, text: str) -> None:
    """Append ``text`` to the unbuffered binary file ``f`` (opened ``"ab", buffering=0`` on ``path``)
    whole or not at all: on an error (a full disk) the part that was written is cut off again and
    :class:`RunFolderError` names the file (the lines before are kept)."""
    data = memoryview(text.encode("utf-8"))
    pos = f.seek(0, os.SEEK_END)
    try:
        while data:
            n = f.write(data)
            data = data[n:]
    except OSError as e:
        try:
            f.truncate(pos)
        except OSError:
            pass
        raise RunFolderError(f"cannot write {path}: {os_reason(e)} (the lines before are kept)") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the largest config file (TOML, a run's config.json) optocool reads
CONFIG_MAX_BYTES = 1 << 20
#: the largest noise/input CSV file
NOISE_MAX_BYTES = 1 << 28
#: the largest checkpoint
CHECKPOINT_MAX_BYTES = 1 << 30


class FileTooLargeError(RunFolderError):
    """A file larger than optocool reads for its kind (``/dev/zero`` given as a config, ...)."""


def read_bounded(path: str | Path, limit: int, what: str) -> bytes:
    """The bytes of ``path``, at most ``limit`` of them: a longer file (or an endless one such as
    ``/dev/zero``) raises :class:`FileTooLargeError` naming the file and the limit, and so does a
    named pipe or socket (opening a FIFO would wait for a writer forever). OSError passes."""
    mode = os.stat(path).st_mode
    if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
        raise FileTooLargeError(f"{path}: a named pipe or socket, not a file: give a {what}")
    with open(path, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise FileTooLargeError(f"{path}: larger than {limit} bytes, the limit for a {what}")
    return data


def check_size(path: str | Path, limit: int, what: str) -> None:
    """:class:`FileTooLargeError` if the regular file ``path`` holds more than ``limit`` bytes."""
    size = os.stat(path).st_size
    if size > limit:
        raise FileTooLargeError(f"{path}: {size} bytes, larger than {limit} bytes, the limit for a {what}")
