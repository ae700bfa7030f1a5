"""Split one batch over several FMU worker processes (same API as :class:`optocool.fmi.FMUPlant`).

Each worker process owns one FMU instance of batch B/W and steps its slice of the batch; inputs
(drive, noise normals, initial state) and outputs (Q, Qdot, energies, state) travel through shared
memory, and a pipe per worker carries the one-word commands. The caller draws all normals from one
generator for the whole batch, and every trajectory's arithmetic is independent of the others, so
the results are bit-identical whatever the worker count (tested).

Workers are started with the 'spawn' method (no fork of a process that holds torch threads or a
loaded FMU). Start-up costs about a second per worker; use it for long runs.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from optocool_plant.core import BACKACTION_NORMALS
from optocool_plant.params import PlantConfig

from optocool.files import exit_with_parent
from optocool.fmi import FMUError, FMUPlant


def _sizes(B: int, N: int) -> list[tuple[str, tuple[int, ...]]]:
    """The shared arrays: inputs (drive, noise and detector normals, the first signal's xi_y0),
    the state, and the outputs (Q, Qdot, the signal y, energies)."""
    return [
        ("drive", (B,)),
        ("normals", (B, N, 2)),
        ("xi_y", (B,)),
        ("xi_F", (B, BACKACTION_NORMALS)),
        ("xi_y0", (B,)),
        ("q", (B, N)),
        ("p", (B, N)),
        ("Q", (B,)),
        ("Qd", (B,)),
        ("y", (B,)),
        ("etot", (B,)),
        ("energy", (B, N)),
    ]


def _arrays(buf, B: int, N: int):
    """Views into one shared buffer, by name (:func:`_sizes`), and its length in float64s."""
    sizes = _sizes(B, N)
    out, off = {}, 0
    for name, shape in sizes:
        n = int(np.prod(shape))
        out[name] = np.ndarray(shape, dtype=np.float64, buffer=buf, offset=off * 8)
        off += n
    return out, off


def _worker(
    conn,
    shm_name: str,
    B: int,
    N: int,
    lo: int,
    hi: int,
    fmu_path: str,
    cfg: PlantConfig,
    noise_source: str,
    seed: int,
    parent: int,
):
    # Ctrl-C and a closed terminal reach the whole process group: the parent unwinds and closes
    # the workers (or, if it dies, their pipe ends: EOF below), so a worker itself ignores them
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    exit_with_parent(parent)  # a parent killed while this worker steps (no EOF read then) leaves none behind
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        a, _ = _arrays(shm.buf, B, N)
        try:
            plant = FMUPlant(fmu_path, cfg, noise_source=noise_source, seed=seed, instance_name=f"worker-{lo}")
        except Exception as e:  # the reason goes to the parent (FMUError there), not a traceback here
            conn.send(("failed", " ".join(str(e).split()) or type(e).__name__))
            return
        conn.send(("ready", plant.batch))
        sl = slice(lo, hi)
        det = plant.detector_inputs  # (xi_y, xi_F) views of the worker's input buffer, or None
        while True:
            try:
                cmd, arg = conn.recv()
            except (EOFError, OSError):  # the parent is gone: nothing to report to
                plant.close()
                return
            try:
                if cmd == "step":
                    h, with_energy = arg
                    if det is not None:
                        det[0][...], det[1][...] = a["xi_y"][sl], a["xi_F"][sl]
                    r = plant.step(
                        a["drive"][sl],
                        a["normals"][sl] if noise_source == "input" else None,
                        h=h,
                        with_energy=with_energy,
                    )
                    a["Q"][sl], a["Qd"][sl], a["y"][sl] = r[0], r[1], plant.y
                    if with_energy:
                        a["etot"][sl] = r[2]
                elif cmd == "reset":
                    Q, Qd = plant.reset(a["q"][sl], a["p"][sl], None, a["xi_y0"][sl] if arg else None)
                    a["Q"][sl], a["Qd"][sl], a["y"][sl] = Q, Qd, plant.y
                elif cmd == "energy":
                    a["energy"][sl] = plant.energy()
                elif cmd == "state":
                    a["q"][sl], a["p"][sl] = plant.state()
                elif cmd == "close":
                    plant.close()
                    conn.send(("ok", None))
                    return
                conn.send(("ok", None))
            except Exception as e:  # report, keep serving
                conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        del a
        shm.close()


class ParallelFMUPlant:
    """B trajectories over W worker processes, each with an FMU instance of batch B/W.

    ``fmu_path`` is the FMU built for batch B/W. API as FMUPlant: reset(q0, p0), step(drive,
    normals, h, with_energy), inputs and step_inputs(h, with_energy), energy(), state(), close().
    """

    def __init__(
        self, fmu_path, cfg: PlantConfig, batch: int, workers: int = 2, noise_source: str = "input", seed: int = 0
    ):
        if batch % workers:
            raise ValueError(f"workers = {workers}: must divide batch = {batch}")
        self.cfg, self.batch, self.workers = cfg, batch, workers
        self.n_modes = N = cfg.n_modes
        self.noise_source = noise_source
        n = self._size(batch, N)
        self._shm = shared_memory.SharedMemory(create=True, size=8 * n)
        self._a, _ = _arrays(self._shm.buf, batch, N)
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        per = batch // workers
        for w in range(workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(
                target=_worker,
                daemon=True,
                args=(
                    child,
                    self._shm.name,
                    batch,
                    N,
                    w * per,
                    (w + 1) * per,
                    str(Path(fmu_path)),
                    cfg,
                    noise_source,
                    seed + w,
                    os.getpid(),
                ),
            )
            p.start()
            self._conns.append(parent)
            self._procs.append(p)
        for c in self._conns:
            try:
                msg, arg = c.recv()
            except (EOFError, OSError):
                msg, arg = "failed", "it exited before it was ready"
            if msg != "ready":
                self.close()
                raise FMUError(f"FMU worker failed to start: {arg}")
            if arg != per:
                self.close()
                raise FMUError(
                    f"{fmu_path}: built for batch {arg}, workers need batch {per} "
                    f"(build it with `optocool build-fmu --batch {per}`)"
                )
        self.time = 0.0

    @staticmethod
    def _size(B, N):
        return sum(int(np.prod(shape)) for _, shape in _sizes(B, N))

    def _all(self, cmd, arg=None):
        try:
            for c in self._conns:
                c.send((cmd, arg))
            replies = [c.recv() for c in self._conns]
        except (EOFError, OSError) as e:  # a worker died (killed, out of memory)
            raise FMUError(f"an FMU worker process exited during {cmd!r} ({type(e).__name__})") from None
        errs = [m for m in replies if m[0] != "ok"]
        if errs:
            raise FMUError(errs[0][1])

    def reset(self, q0=None, p0=None, alpha0=None, xi_y0=None):
        if alpha0 is not None:
            raise ValueError("alpha0: not supported with workers")
        B, N = self.batch, self.n_modes
        self._a["q"][...] = np.broadcast_to(0.0 if q0 is None else q0, (B, N))
        self._a["p"][...] = np.broadcast_to(0.0 if p0 is None else p0, (B, N))
        if xi_y0 is not None:
            self._a["xi_y0"][...] = xi_y0
        self._all("reset", xi_y0 is not None)
        self.time = 0.0
        return self._a["Q"].copy(), self._a["Qd"].copy()

    @property
    def inputs(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Views (drive (B,), normals (B, N, 2) or None) of the shared inputs (as FMUPlant.inputs)."""
        return self._a["drive"], self._a["normals"] if self.noise_source == "input" else None

    @property
    def detector_inputs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Views (xi_y (B,), xi_F (B, K)) of the shared detector normals (noise_source 'input' with
        detector noise, as FMUPlant.detector_inputs), else None."""
        if not (self.noise_source == "input" and self.cfg.detector_noise):
            return None
        return self._a["xi_y"], self._a["xi_F"]

    @property
    def y(self) -> np.ndarray:
        """The detector signal of the last step or reset (B,) (Q without detector noise)."""
        return self._a["y"]

    def step(self, drive, normals=None, h: float | None = None, with_energy: bool = False):
        self._a["drive"][...] = drive
        if self.noise_source == "input":
            self._a["normals"][...] = normals
        return self.step_inputs(h, with_energy)

    def step_inputs(self, h: float | None = None, with_energy: bool = False):
        h = self.cfg.dt if h is None else h
        self._all("step", (h, with_energy))
        self.time += h
        if with_energy:
            return self._a["Q"], self._a["Qd"], self._a["etot"]
        return self._a["Q"], self._a["Qd"]

    def energy(self):
        self._all("energy")
        return self._a["energy"].copy()

    def state(self):
        self._all("state")
        return self._a["q"].copy(), self._a["p"].copy()

    def close(self):
        for c, p in zip(self._conns, self._procs):
            try:
                if p.is_alive():
                    c.send(("close", None))
                    c.recv()
            except (EOFError, OSError, BrokenPipeError):
                pass
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
        self._conns, self._procs = [], []
        if getattr(self, "_shm", None) is not None:
            del self._a
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
