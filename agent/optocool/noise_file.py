"""Recorded noise (and drive) from files into the plant FMU, through fmpy.

fmpy's CSV reader (``fmpy.util.read_csv``, used by ``fmpy simulate --input-file``) splits the header
line at every comma, quotes or not, so it cannot read columns named like the FMU's noise inputs
``xi[b,j,k]`` (``ValueError: field 'xi[1' occurs more than once``; see
docs/upstream/fmpy_read_csv_commas.md). This module is the working path around it:

* :func:`input_signals` turns standard normals ``xi`` (K, B, N, 2) and drives (K, B) for K
  communication steps of length h into fmpy's input format (a structured array): each step's values
  are held over the step, written as two rows (t_k, v_k), (t_{k+1}, v_k), so fmpy sees a time
  event at every t_k and applies exactly v_k (bit for bit) to the step [t_k, t_k + h);
* :func:`write_input_csv` / :func:`read_input_csv` store it as CSV with RFC 4180 quoted headers
  (the format fmpy itself writes; values as shortest round-trip decimals, so reading is exact);
* :func:`simulate` and the command line run fmpy on such a file (an input of the FMU the file has
  no column for is held at its start value, in one ``note:`` line instead of fmpy's warning per
  variable; ``make`` writes every input: drives, ``xi`` and the detector's ``xi_y``, ``xi_F``)::

      optocool noise-file make NOISE.csv --fmu FMU --steps 1000 --step-size 0.05 --seed 1
      optocool noise-file simulate FMU NOISE.csv --output-file out.csv \\
          --start-values noise_source input 'q[1,1]' 10

The FMU must have ``noise_source = 'input'`` (a start value) for ``xi`` to act; the communication
step is the file's time step (uniform), so every normal is used for exactly one step, as the
FMU's noise model requires (fresh N(0, 1) per step, scaled by the step's covariance inside the FMU).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from pathlib import Path

import numpy as np

from optocool.files import NOISE_MAX_BYTES, FileTooLargeError, RunFolderError, read_bounded, write_file

#: the most characters one value takes in a noise file: a float64's shortest round-trip repr
#: (at most 24, e.g. -1.2345678901234567e-100) and its comma
BYTES_PER_VALUE = 25


class NoiseFileError(ValueError):
    """A bad noise/input file or argument (one-line message naming the file, row and column)."""


def xi_names(batch: int, n_modes: int) -> list[str]:
    """The FMU's noise input names ``xi[b,j,k]`` in C order of (b, j, k), 1-based."""
    return [f"xi[{b},{j},{k}]" for b in range(1, batch + 1) for j in range(1, n_modes + 1) for k in (1, 2)]


def detector_names(batch: int, normals: int) -> list[str]:
    """The FMU's detector noise input names: ``xi_y[b]``, then ``xi_F[b,k]`` (k = 1..normals), 1-based."""
    return [f"xi_y[{b}]" for b in range(1, batch + 1)] + [
        f"xi_F[{b},{k}]" for b in range(1, batch + 1) for k in range(1, normals + 1)
    ]


def input_signals(xi, h: float, drive=None, start_time: float = 0.0, xi_y=None, xi_F=None) -> np.ndarray:
    """fmpy input (structured array: ``time``, ``drive[b]``, ``xi[b,j,k]``) holding step k's values
    over [t_k, t_{k+1}], t_k = start_time + k h.

    ``xi``: standard normals shaped (K, B, N, 2); ``drive``: (K, B) (default 0); ``xi_y`` (K, B) and
    ``xi_F`` (K, B, n) (both or neither): the detector's imprecision and backaction normals, as
    columns ``xi_y[b]``, ``xi_F[b,k]`` after the others (None: no such columns)."""
    xi = np.asarray(xi, dtype=float)
    if xi.ndim != 4 or xi.shape[-1] != 2 or xi.shape[0] < 1:
        raise NoiseFileError(f"xi: shape {xi.shape}, expected (steps >= 1, B, N, 2)")
    if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
        raise NoiseFileError(f"step size h = {h!r}: must be finite and > 0")
    K, B, N, _ = xi.shape
    d = np.zeros((K, B)) if drive is None else np.asarray(drive, dtype=float)
    if d.shape != (K, B):
        raise NoiseFileError(f"drive: shape {d.shape}, expected (steps, B) = {(K, B)}")
    names = ["time"] + [f"drive[{b}]" for b in range(1, B + 1)] + xi_names(B, N)
    cols = [d, xi.reshape(K, -1)]
    if (xi_y is None) != (xi_F is None):
        raise NoiseFileError("xi_y, xi_F: give both detector normals or neither")
    if xi_y is not None:
        y, F = np.asarray(xi_y, dtype=float), np.asarray(xi_F, dtype=float)
        if y.shape != (K, B) or F.ndim != 3 or F.shape[:2] != (K, B):
            raise NoiseFileError(f"xi_y, xi_F: shapes {y.shape}, {F.shape}, expected {(K, B)} and (steps, B, n)")
        names += detector_names(B, F.shape[2])
        cols += [y, F.reshape(K, -1)]
    sig = np.zeros(2 * K, dtype=[(n, np.float64) for n in names])
    t = start_time + np.arange(K + 1) * float(h)  # the same products fmpy forms for its time grid
    sig["time"][0::2], sig["time"][1::2] = t[:-1], t[1:]
    vals = np.concatenate(cols, axis=1)
    for i, n in enumerate(names[1:]):
        sig[n][0::2] = sig[n][1::2] = vals[:, i]
    return sig


def write_input_csv(path, signals: np.ndarray) -> Path:
    """Write a structured array as CSV: quoted header, shortest round-trip values (exact)."""
    f = io.StringIO(newline="")
    csv.writer(f, quoting=csv.QUOTE_ALL, lineterminator="\n").writerow(signals.dtype.names)
    w = csv.writer(f, quoting=csv.QUOTE_MINIMAL, lineterminator="\n")
    cols = [signals[n].tolist() for n in signals.dtype.names]
    for row in zip(*cols):
        w.writerow([repr(v) for v in row])
    try:
        return write_file(path, f.getvalue())
    except RunFolderError as e:
        raise NoiseFileError(str(e)) from None


def read_input_csv(path) -> np.ndarray:
    """Read a CSV with quoted column names (fmpy's own output, or :func:`write_input_csv`'s) into
    fmpy's input format. The first column must be ``time`` (non-decreasing), every value finite."""
    path = Path(path)
    try:
        text = read_bounded(path, NOISE_MAX_BYTES, "noise file").decode("utf-8")
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except FileNotFoundError:
        raise NoiseFileError(f"{path}: no such file") from None
    except FileTooLargeError as e:
        raise NoiseFileError(str(e)) from None
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise NoiseFileError(f"{path}: cannot be read as CSV ({e})") from None
    rows = [r for r in rows if r]  # blank lines
    if len(rows) < 2:
        raise NoiseFileError(f"{path}: needs a header row and at least one row of values")
    names = [n.strip() for n in rows[0]]
    if names[0] != "time":
        raise NoiseFileError(f"{path}: the first column is {names[0]!r}, expected 'time'")
    seen = set()
    for n in names:
        if not n or n in seen:
            raise NoiseFileError(f"{path}: column name {n!r} is {'empty' if not n else 'repeated'}")
        seen.add(n)
    data = np.empty((len(rows) - 1, len(names)))
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(names):
            raise NoiseFileError(f"{path}, row {i}: {len(r)} values, the header has {len(names)} columns")
        for j, lit in enumerate(r):
            try:
                v = float(lit)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                raise NoiseFileError(f"{path}, row {i}, column {names[j]!r}: {lit!r} is not a finite number")
            data[i - 2, j] = v
    if np.any(np.diff(data[:, 0]) < 0):
        i = int(np.flatnonzero(np.diff(data[:, 0]) < 0)[0]) + 3
        raise NoiseFileError(f"{path}, row {i}: time decreases")
    sig = np.zeros(len(data), dtype=[(n, np.float64) for n in names])
    for j, n in enumerate(names):
        sig[n] = data[:, j]
    return sig


def step_size(signals: np.ndarray) -> float:
    """The uniform time step of an input (its distinct times), NoiseFileError if not uniform."""
    t = np.unique(signals["time"])
    if t.size < 2:
        raise NoiseFileError("the input has fewer than two distinct times: no step size")
    dt = np.diff(t)
    h = float(t[-1] - t[0]) / (t.size - 1)
    if np.abs(dt - h).max() > 1e-9 * max(h, abs(t[-1])):
        raise NoiseFileError(f"the input's time steps are not uniform ({dt.min()!r} to {dt.max()!r})")
    return h


def simulate(fmu, signals: np.ndarray, start_values: dict | None = None, output=None):
    """Run ``fmpy.simulate_fmu`` on ``fmu`` with ``signals`` as input, one communication step per
    distinct input time step, from the first to the last time. Returns fmpy's result array.

    The FMU's log goes through fmpy's logger (debug logging on), so a refused step reports its
    reason; an fmpy failure is re-raised as NoiseFileError with the FMU's last messages."""
    from fmpy import simulate_fmu

    h = step_size(signals)
    log: list[str] = []
    errors: list[str] = []  # the messages of status fmi2Error or worse (the slave's reasons)

    def logger(component, instance_name, status, category, message):
        log.append(message.decode(errors="replace") if isinstance(message, bytes) else str(message))
        if status >= 3:
            errors.append(log[-1])

    signals = with_every_input(fmu, signals)[0]
    t = signals["time"]
    stop = float(t[-1])
    # the slave refuses (and logs) a step that overflows: NumPy's overflow warnings add nothing
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            res = simulate_fmu(
                str(fmu),
                start_time=float(t[0]),
                stop_time=stop,
                output_interval=h,
                input=signals,
                start_values=dict(start_values or {}),
                output=output,
                debug_logging=True,
                logger=logger,
            )
    except Exception as e:
        why = " | ".join(m.replace("\n", " ") for m in log[-3:]) or "no log message"
        raise NoiseFileError(f"fmpy simulation of {fmu} failed: {e} ({why})") from None
    # a refused step (fmi2Discard) with fmi2Terminated = true ends fmpy's run early, without error
    end = float(res["time"][-1]) if len(res) else float(t[0])
    if end < stop - 0.5 * h:
        why = (errors or log or ["no log message"])[-1].replace("\n", " ")
        raise NoiseFileError(f"{fmu} refused the step at t = {end!r} (stop time {stop!r}): {why}")
    return res


# ---------------------------------------------------------------------------- command line
def _model_variables(fmu) -> dict:
    from fmpy import read_model_description

    if not Path(fmu).is_file():
        raise NoiseFileError(f"FMU not found: {fmu}")
    try:
        md = read_model_description(str(fmu))
    except Exception as e:  # not a zip, no modelDescription.xml, invalid XML
        raise NoiseFileError(f"{fmu}: not a readable FMU ({e})") from None
    return {x.name: x for x in md.modelVariables}


def _fmu_shape(fmu) -> tuple[int, int]:
    v = _model_variables(fmu)
    if "batch_size" not in v or "n_modes" not in v:
        raise NoiseFileError(f"{fmu} is not an optocool plant FMU (no batch_size/n_modes)")
    return int(v["batch_size"].start), int(v["n_modes"].start)


def _ranges(names) -> str:
    """``drive[1..8], xi[1..8,1..4,1..2]``: indexed names summarised by their index ranges (one
    index where the range has one: ``xi_y[1]``)."""
    out: dict[str, list] = {}
    for n in names:
        base, sep, idx = n.partition("[")
        if not sep:
            out.setdefault(base, [])
            continue
        ix = [int(i) for i in idx.rstrip("]").split(",")]
        cur = out.setdefault(base, [[i, i] for i in ix])
        for r, i in zip(cur, ix):
            r[0], r[1] = min(r[0], i), max(r[1], i)
    span = lambda lo, hi: f"{lo}" if lo == hi else f"{lo}..{hi}"  # noqa: E731
    return ", ".join(b + ("[" + ",".join(span(lo, hi) for lo, hi in r) + "]" if r else "") for b, r in out.items())


def with_every_input(fmu, signals: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(``signals`` with a column for every input of ``fmu`` it lacks, held at the input's start
    value, as fmpy would hold it, but without fmpy's "missing input" line per variable; the names
    added)."""
    inputs = {n: x for n, x in _model_variables(fmu).items() if x.causality == "input"}
    missing = [n for n in inputs if n not in signals.dtype.names]
    if not missing:
        return signals, []
    out = np.zeros(len(signals), dtype=signals.dtype.descr + [(n, np.float64) for n in missing])
    for n in signals.dtype.names:
        out[n] = signals[n]
    for n in missing:
        out[n] = float(inputs[n].start or 0.0)
    return out, missing


def check_columns(fmu, signals: np.ndarray, where) -> None:
    """Every column of an input file is ``time`` or an input of ``fmu`` (fmpy drops the others
    silently, so a misspelt drive[1] would run at drive 0): NoiseFileError naming the column and the
    FMU's inputs otherwise."""
    inputs = [n for n, x in _model_variables(fmu).items() if x.causality == "input"]
    known = {"time", *inputs}
    for n in signals.dtype.names:
        if n not in known:
            raise NoiseFileError(f"{where}: column {n!r} is not an input of {fmu} (allowed: time, {_ranges(inputs)})")


#: the command's one-line description (``optocool noise-file``)
DESCRIPTION = "Feed recorded noise from CSV files to the plant FMU (fmpy)."


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The arguments of ``optocool noise-file`` (make, simulate) on ``ap``."""
    sub = ap.add_subparsers(dest="noise_cmd", required=True, metavar="ACTION", help="make or simulate")
    mk = sub.add_parser("make", help="write a noise file of seeded standard normals for an FMU")
    mk.add_argument("output", help="the noise file to write (CSV)")
    mk.add_argument("--fmu", required=True, help="the FMU (its batch size B and modes N)")
    mk.add_argument("--steps", type=int, required=True, help="communication steps (rows: two a step)")
    mk.add_argument("--step-size", type=float, required=True, help="communication step h [1/omega_1]")
    mk.add_argument("--seed", type=int, default=0, help="numpy.random.default_rng seed (>= 0)")
    mk.add_argument("--drive", type=float, default=0.0, help="constant drive for every step")
    sm = sub.add_parser("simulate", help="simulate an FMU with a noise file as input (fmpy)")
    sm.add_argument("fmu", help="the FMU to simulate")
    sm.add_argument("input_file", help="the noise file (optocool noise-file make)")
    sm.add_argument("--output-file", default=None, help="CSV result (default: <fmu stem>_out.csv)")
    sm.add_argument("--start-values", nargs="+", default=[], help="name-value pairs, as for fmpy")
    sm.add_argument("--output-variables", nargs="+", default=None, help="variables to record (default: fmpy's)")


def run(a: argparse.Namespace) -> int:
    """``optocool noise-file make|simulate``: 0, or 2 with one line ``error: ...``."""
    try:
        if a.noise_cmd == "make":
            if a.seed < 0:
                raise NoiseFileError(f"--seed = {a.seed}: must be >= 0")
            if not math.isfinite(a.drive):
                raise NoiseFileError(f"--drive = {a.drive}: must be a finite number (the reader refuses others)")
            B, N = _fmu_shape(a.fmu)
            # the detector's normals (xi_y[b], xi_F[b,k]) where the FMU has them: every input in the file
            have = _model_variables(a.fmu)
            n_F = sum(1 for n in have if n.startswith("xi_F[1,"))
            detector = "xi_y[1]" in have
            # two rows a step, each of time, B drives and 2 B N (+ B + B n_F) normals, at most BYTES_PER_VALUE each
            per_row = 1 + B + 2 * B * N + (B * (1 + n_F) if detector else 0)
            most = max(1, NOISE_MAX_BYTES // (2 * BYTES_PER_VALUE * per_row))
            if not 1 <= a.steps <= most:
                raise NoiseFileError(
                    f"--steps = {a.steps}: must be in [1, {most}] for B = {B}, N = {N} (a noise file holds at "
                    f"most {NOISE_MAX_BYTES >> 20} MiB)"
                )
            rng = np.random.default_rng(a.seed)
            xi = rng.standard_normal((a.steps, B, N, 2))  # first: xi as before the detector columns
            y, F = (
                (rng.standard_normal((a.steps, B)), rng.standard_normal((a.steps, B, n_F)))
                if detector
                else (None, None)
            )
            sig = input_signals(xi, a.step_size, np.full((a.steps, B), a.drive), xi_y=y, xi_F=F)
            print(f"wrote {write_input_csv(a.output, sig)} ({a.steps} steps of {a.step_size}, B = {B}, N = {N})")
        else:
            if len(a.start_values) % 2:
                raise NoiseFileError("--start-values: needs name-value pairs (an even count)")
            if not Path(a.fmu).is_file():
                raise NoiseFileError(f"FMU not found: {a.fmu}")
            sv = dict(zip(a.start_values[::2], a.start_values[1::2]))
            signals = read_input_csv(a.input_file)
            check_columns(a.fmu, signals, a.input_file)
            signals, missing = with_every_input(a.fmu, signals)
            if missing:  # one line, not fmpy's line per variable
                print(
                    f"note: {a.input_file} has no column for {_ranges(missing)}: held at their start values",
                    file=sys.stderr,
                )
            res = simulate(a.fmu, signals, sv, a.output_variables)
            from fmpy.util import write_csv

            out = a.output_file or f"{Path(a.fmu).stem}_out.csv"
            write_csv(out, res)
            print(f"wrote {out} ({len(res)} rows)")
    except NoiseFileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    """``python -m optocool.noise_file``: the same command as ``optocool noise-file``."""
    ap = argparse.ArgumentParser(prog="python -m optocool.noise_file", description=DESCRIPTION)
    add_arguments(ap)
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    from optocool.files import run_main

    sys.exit(run_main(main))
