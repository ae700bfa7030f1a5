"""Seed and parameter sweeps: one training + greedy evaluation per (grid point, seed), on Ray.

    optocool sweep CONFIG --seeds 0 1 2 3 4 [--grid section.key=v1,v2,...] [--set section.key=value]
                   --out DIR [--address ADDR]

Trials. The grid is the product of every ``--grid`` key's values (none: one point); each grid point
runs once per seed with ``train.seed = seed`` (the evaluation's test set, ``eval.seed``, is the same
for every trial). A trial's config is CONFIG with the ``--set`` overrides, then the grid values,
then the seed, all parsed and validated like the TOML (:func:`optocool.loading.load_config`) before
anything runs. Trial ``key1=v1__key2=v2__seed=S`` lives in the run folder ``DIR/<that name>``
(the usual run folder: checkpoint.pt, config.json, learning_curve.csv, metrics.json, report.md,
figures/) plus ``trial.json`` (status, attempts, the record below).

Ray. Each trial is one Ray *task* (Ray Core), not a Ray Tune trial: the trials are independent
full trainings with no scheduler, search algorithm or early stopping to drive, and the state that
matters (checkpoints, bit-identical resume, results) already lives in optocool's run folder. Tune
would keep a second copy of that state (its own checkpoints and experiment folder, restored with
``Tuner.restore``) that could disagree with the run folder. A task is retried by Ray when its
worker process dies (``--max-retries``); the retry calls ``train(resume=True)`` on the trial's own
checkpoint, so it reaches the same weights, bit for bit, as an uninterrupted trial. An exception
inside a trial (bad FMU, mismatched checkpoint) is not retried: the trial is marked ``failed`` with
the one-line error, and the other trials go on. With no ``--address`` a local Ray is started in
this process on this machine's cores (``--num-cpus``); with ``--address`` the trials go to an
existing cluster (``ray start --head`` on one machine, ``ray start --address=HEAD:6379`` on the
others). On a cluster DIR must be a shared folder (same absolute path on every node), so that a
retry on another node finds the checkpoint. Each trial reserves ``train.workers`` CPUs
(``--cpus-per-trial``). FMUs are built on first need by the trial itself; several trials building
the same FMU at once serialise on a lock of the FMU folder (:func:`optocool.fmus.ensure_fmu`).

Re-running the same command resumes: trials whose ``trial.json`` says ``done`` for the same
config are not run again (nothing is recomputed), unfinished ones resume from their checkpoints,
failed ones are tried again. A run folder holding a different config (other than
``train.epochs``/``checkpoint_every``/``threads``/``workers``, which a resume may change) is an
error naming the keys.

Results. ``DIR/sweep.json``: ``trials`` (one record per trial: ``grid`` values, ``seed``,
``run_dir``, ``status`` (done, failed, queued = not finished yet, interrupted), ``attempts``,
``E_final`` and ``E_final_se`` = mean total energy [quanta] at the evaluation's last time
``final_time`` [1/omega_1] with its standard error,
``E_initial``, ``cooling_factor`` +- ``cooling_factor_se``, ``train_wall_time_s`` (training wall
time summed over resumes, from learning_curve.csv), ``eval_wall_time_s``, ``epochs``, ``error``)
and ``summary`` (per grid point: median, min and max over the finished seeds of E_final,
cooling_factor and train_wall_time_s). ``DIR/sweep.md``: both tables and the figures
``DIR/figures/sweep_metric.png`` (E_final and cooling factor against the first grid key, every
seed a dot, the median a line) and ``DIR/figures/sweep_curves.png`` (learning curves: final
energy of the training batch per epoch, every trial). sweep.json is rewritten as trials finish,
so an interrupted sweep still leaves the finished trials' records.
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np

from optocool.config import ConfigError, ExperimentConfig, config_from_full_dict
from optocool.loading import load_config, parse_override, toml_value
from optocool.training.runfolder import write_file

TRIAL_FILE = "trial.json"
SWEEP_JSON = "sweep.json"
SWEEP_MD = "sweep.md"
#: the metrics of a trial record that the per-grid-point summary reduces over seeds
SUMMARY_METRICS = ("E_final", "cooling_factor", "train_wall_time_s")


# ----------------------------------------------------------------------------- planning
def _split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` at the commas outside brackets and quotes (``[60,60],[100,100]``)."""
    out, depth, quote, cur = [], 0, None, ""
    for c in text:
        if quote:
            quote = None if c == quote else quote
        elif c in "\"'":
            quote = c
        elif c == "[":
            depth += 1
        elif c == "]":
            depth -= 1
        elif c == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
            continue
        cur += c
    out.append(cur.strip())
    return out


def parse_grid(items) -> list[tuple[str, list]]:
    """``["section.key=v1,v2", ...]`` -> [("section.key", [v1, v2]), ...] (values read as TOML values)."""
    grid: list[tuple[str, list]] = []
    for item in items:
        key, sep, text = str(item).partition("=")
        key = key.strip()
        values = _split_values(text) if sep else []
        if not sep or "." not in key or not text.strip() or not all(values):
            raise ConfigError(f"--grid {item!r}: must be section.key=v1,v2,... (e.g. train.lr=3e-4,6e-4)")
        if key in (k for k, _ in grid):
            raise ConfigError(f"--grid {key}: given twice (list all its values in one --grid)")
        if key == "train.seed":
            raise ConfigError("--grid train.seed: give the seeds with --seeds")
        grid.append((key, [parse_override(f"{key}={v}")[1] for v in values]))
    return grid


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def trial_name(point: dict, seed: int) -> str:
    """Run folder name of a trial: ``key1=v1__key2=v2__seed=S`` (filesystem-safe characters)."""
    parts = [f"{k}={_fmt(v)}" for k, v in point.items()] + [f"seed={seed}"]
    name = "__".join(parts)
    return "".join(c if c.isalnum() or c in "._-=,+" else "-" for c in name)


def plan(config: str | Path, seeds, grid=(), overrides=()) -> list[dict]:
    """Every trial of a sweep: {name, seed, grid, overrides, config (full dict)}, validated."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("--seeds: give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {' '.join(map(str, seeds))}: a seed is repeated")
    g = parse_grid(grid)
    for k, _ in g:
        if any(str(o).partition("=")[0].strip() == k for o in overrides):
            raise ConfigError(f"--grid {k} and --set {k}: give the key once")
    trials = []
    for values in itertools.product(*(v for _, v in g)):
        point = {k: v for (k, _), v in zip(g, values)}
        extra = [f"{k}={toml_value(v)}" for k, v in point.items()]
        for seed in seeds:
            cfg = load_config(config, [*overrides, *extra, f"train.seed={seed}"])
            trials.append(
                {
                    "name": trial_name(point, seed),
                    "seed": seed,
                    "grid": point,
                    "overrides": [*overrides, *extra, f"train.seed={seed}"],
                    "config": cfg.to_dict(),
                }
            )
    names = [t["name"] for t in trials]
    if len(set(names)) != len(names):
        raise ConfigError("--grid: two grid points give the same run folder name (repeated values?)")
    return trials


# ----------------------------------------------------------------------------- one trial
def _write_json(path: Path, data: dict) -> None:
    write_file(path, json.dumps(data, indent=1) + "\n")


def read_trial(run_dir: Path) -> dict | None:
    """The trial.json of a run folder, or None (missing or unreadable)."""
    try:
        return json.loads((Path(run_dir) / TRIAL_FILE).read_text())
    except (OSError, ValueError, RecursionError):
        return None


def _base_record(spec: dict, status: str, attempts: int = 0, error: str | None = None) -> dict:
    return {
        "name": spec["name"],
        "grid": spec["grid"],
        "seed": spec["seed"],
        "run_dir": spec["name"],
        "status": status,
        "attempts": attempts,
        "error": error,
    }


def trial_record(spec: dict, run_dir: Path, attempts: int) -> dict:
    """The sweep.json record of a finished trial, from its metrics.json and learning_curve.csv."""
    from optocool.studies.plots import read_learning_curve

    m = json.loads((run_dir / "metrics.json").read_text())
    curve = read_learning_curve(run_dir / "learning_curve.csv")
    wall = curve.get("wall_time")
    rec = _base_record(spec, "done", attempts)
    rec.update(
        {
            "final_time": m["final_time"],
            "E_final": m["final"]["total"],
            "E_final_se": m["final"]["total_se"],
            "E_initial": m["initial"]["total"],
            "E_initial_se": m["initial"]["total_se"],
            "cooling_factor": m["cooling_factor"],
            "cooling_factor_se": m["cooling_factor_se"],
            "train_wall_time_s": float(wall[-1]) if wall is not None and len(wall) else None,
            "eval_wall_time_s": m["settings"].get("wall_time_s"),  # the evaluation rollout (no figures)
            "epochs": int(curve["epoch"][-1]) if "epoch" in curve and len(curve["epoch"]) else 0,
            "readout": m["settings"].get("readout", "argmax"),
        }
    )
    if (run_dir / "metrics_argmax.json").is_file():
        a = json.loads((run_dir / "metrics_argmax.json").read_text())
        rec.update({"E_final_argmax": a["final"]["total"], "E_final_argmax_se": a["final"]["total_se"]})
    return rec


def _ray_address() -> str | None:
    """The address (GCS host:port) of the Ray cluster this process works for, None outside Ray."""
    ray = sys.modules.get("ray")
    try:
        return ray.get_runtime_context().gcs_address if ray is not None and ray.is_initialized() else None
    except Exception:  # an older Ray without the field: the record just lacks it
        return None


def cpu_seconds() -> float:
    """CPU seconds of this process and its finished (waited-for) children."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run_trial(spec: dict, out: str, fmu_dir: str | None = None, run_figures: bool = True) -> dict:
    """Train (resuming from the trial's checkpoint if there is one), evaluate greedy, return the record.

    Runs inside a Ray worker (or directly). ``fmu_dir``: where the FMUs are found or built (default
    build/fmus). ``run_figures``: the run folder's figures and report.md (evaluate's).
    """
    from optocool.fmi import FMUError
    from optocool.fmus import ensure_fmu
    from optocool.studies.evaluate import evaluate
    from optocool.training.checkpoint import CheckpointError
    from optocool.training.engine import train

    run_dir = Path(out) / spec["name"]
    run_dir.mkdir(parents=True, exist_ok=True)
    old = read_trial(run_dir) or {}
    attempts = int(old.get("attempts", 0)) + 1
    state = {
        "status": "running",
        "attempts": attempts,
        "config": spec["config"],
        "grid": spec["grid"],
        "seed": spec["seed"],
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "ray_address": _ray_address(),
        "started": time.time(),
    }
    _write_json(run_dir / TRIAL_FILE, state)
    cpu0 = cpu_seconds()
    try:
        from optocool.plugins import load_inherited

        load_inherited()  # a Ray worker: the driver's plugins (their names may be in the config)
        cfg: ExperimentConfig = config_from_full_dict(spec["config"])
        fmus = {}
        for b in (cfg.train.worker_batch, cfg.eval.batch):
            fmus[b] = ensure_fmu(cfg, b, out=fmu_dir, quiet=True)
        train_fmu = fmus[cfg.train.worker_batch] if fmu_dir else None
        eval_fmu = fmus[cfg.eval.batch] if fmu_dir else None
        ck = run_dir / "checkpoint.pt"
        train(cfg, run_dir, resume=ck.is_file(), progress=False, fmu_path=train_fmu)
        evaluate(run_dir, greedy=True, progress=False, fmu_path=eval_fmu, figures=run_figures)
        if cfg.eval.readout != "argmax":  # the paper's greedy (argmax) test beside the readout
            evaluate(
                run_dir,
                greedy=True,
                progress=False,
                fmu_path=eval_fmu,
                figures=False,
                readout="argmax",
                out_name="argmax",
            )
        rec = trial_record(spec, run_dir, attempts)
        rec["cpu_s"] = round(cpu_seconds() - cpu0, 1)  # this attempt's: training, tests and their worker processes
        state.update(status="done", finished=time.time(), record=rec)
    except (ConfigError, FMUError, CheckpointError) as e:
        rec = _base_record(spec, "failed", attempts, error=str(e))
        state.update(status="failed", finished=time.time(), record=rec)
    except Exception as e:  # a crash in one trial must not stop the others
        rec = _base_record(spec, "failed", attempts, error=f"{type(e).__name__}: {e}".splitlines()[0])
        state.update(status="failed", finished=time.time(), record=rec)
    _write_json(run_dir / TRIAL_FILE, state)
    return rec


# ----------------------------------------------------------------------------- summary and report
def summarize(records: list[dict], grid_keys: list[str]) -> list[dict]:
    """Per grid point: the seeds, how many finished, and median/min/max over them of SUMMARY_METRICS."""
    points: dict[str, dict] = {}
    for r in records:
        key = json.dumps([r["grid"].get(k) for k in grid_keys])
        p = points.setdefault(key, {"grid": r["grid"], "seeds": [], "done": 0, "_recs": []})
        p["seeds"].append(r["seed"])
        if r["status"] == "done":
            p["done"] += 1
            p["_recs"].append(r)
    out = []
    for p in points.values():
        recs = p.pop("_recs")
        for m in SUMMARY_METRICS:
            v = np.array([r[m] for r in recs if r.get(m) is not None], float)
            p[m] = {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())} if v.size else None
        out.append(p)
    return out


def _mmm(d) -> str:
    return "n/a" if d is None else f"{d['median']:.4g} [{d['min']:.4g}, {d['max']:.4g}]"


def _xy(records: list[dict], key: str | None):
    """x positions for the first grid key: the values if numeric, else category indices."""
    vals = [r["grid"].get(key) if key else None for r in records]
    uniq = list(dict.fromkeys(json.dumps(v) for v in vals))
    numeric = key is not None and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
    if numeric:
        return np.array(vals, float), None
    return np.array([uniq.index(json.dumps(v)) for v in vals], float), [_fmt(json.loads(u)) for u in uniq]


def plot_sweep(records: list[dict], grid_keys: list[str], out: Path) -> list[Path]:
    """figures/sweep_metric.png and figures/sweep_curves.png (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    from optocool.studies.plots import read_learning_curve, save_figure

    done = [r for r in records if r["status"] == "done"]
    figdir = out / "figures"
    figdir.mkdir(exist_ok=True)
    paths = []
    if done:
        key = grid_keys[0] if grid_keys else None
        rest = grid_keys[1:]
        series: dict[str, list[dict]] = {}
        for r in done:
            series.setdefault(", ".join(f"{k}={_fmt(r['grid'][k])}" for k in rest), []).append(r)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        for ax, (m, label, log) in zip(
            axes,
            (("E_final", "E at t_final [quanta]", True), ("cooling_factor", "cooling factor E(0)/E(t_final)", True)),
        ):
            for i, (lab, rs) in enumerate(series.items()):
                x, ticks = _xy(rs, key)
                y = np.array([r[m] for r in rs], float)
                se = np.array([r.get(m + "_se") or 0.0 for r in rs], float)
                col = f"C{i}"
                ax.errorbar(x, y, yerr=se, fmt="o", ms=4, alpha=0.6, color=col, label=lab or "trials (seeds)")
                xs = np.unique(x)
                ax.plot(xs, [np.median(y[x == v]) for v in xs], "-", color=col, lw=2, label=f"median {lab}".strip())
                if ticks:
                    ax.set_xticks(range(len(ticks)), ticks)
            ax.set_xlabel(key or "all trials")
            ax.set_ylabel(label)
            if log:
                ax.set_yscale("log")
            if key and not ticks:
                vals = np.unique(np.array([r["grid"][key] for r in done], float))
                if vals.size > 1 and vals.min() > 0 and vals.max() / vals.min() > 20:
                    ax.set_xscale("log")
                if vals.size <= 8:
                    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
                    ax.set_xticks(vals, [f"{v:g}" for v in vals])
        axes[0].legend(fontsize=7)
        fig.suptitle(f"sweep over {', '.join(grid_keys) or 'seeds'}: every seed, median line")
        paths.append(figdir / "sweep_metric.png")
        save_figure(fig, paths[-1], dpi=110)

        fig, ax = plt.subplots(figsize=(6.5, 4), constrained_layout=True)
        point = [", ".join(f"{k}={_fmt(r['grid'][k])}" for k in grid_keys) for r in done]
        colours = {lab: f"C{i % 10}" for i, lab in enumerate(dict.fromkeys(point))}
        for r, lab in zip(done, point):
            c = read_learning_curve(out / r["run_dir"] / "learning_curve.csv")
            if "epoch" in c:
                ax.plot(c["epoch"], c["mean_final_energy"], color=colours[lab], lw=1, alpha=0.7)
        for lab, col in colours.items():
            ax.plot([], [], color=col, label=lab or "every seed")
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel("training batch: mean E(T) [quanta]")
        ax.legend(fontsize=7)
        ax.set_title("learning curves over seeds")
        paths.append(figdir / "sweep_curves.png")
        save_figure(fig, paths[-1], dpi=110)
    return paths


def write_report(result: dict, out: Path, figures: bool = True) -> Path:
    """DIR/sweep.md: per-trial table, per-grid-point summary, figures."""
    from optocool.studies.report import pm

    keys = list(result["grid"])
    recs = result["trials"]
    paths = plot_sweep(recs, keys, out) if figures else []
    c = result["counts"]
    lines = [
        f"# Sweep: {result['config']}",
        "",
        f"{c['total']} trials ({len(result['seeds'])} seeds x {len(result['summary'])} grid points): "
        f"{c['done']} done, {c['failed']} failed, {c['unfinished']} unfinished.",
        f"Overrides: {', '.join(result['overrides']) or 'none'}. Grid: "
        + (", ".join(f"{k} = {', '.join(_fmt(v) for v in vs)}" for k, vs in result["grid"].items()) or "none")
        + ".",
        "",
        "E = mean total energy [quanta] at the evaluation's last time (± standard error), "
        "cooling factor C = E(0)/E(t_final); train wall time summed over resumes.",
        "",
        "## Per grid point (median [min, max] over the finished seeds)",
        "",
        "| " + " | ".join(keys + ["seeds done", "E(t_final)", "cooling factor", "train wall [s]"]) + " |",
        "|" + "---|" * (len(keys) + 4),
    ]
    for p in result["summary"]:
        lines.append(
            "| "
            + " | ".join(
                [_fmt(p["grid"][k]) for k in keys]
                + [
                    f"{p['done']}/{len(p['seeds'])}",
                    _mmm(p["E_final"]),
                    _mmm(p["cooling_factor"]),
                    _mmm(p["train_wall_time_s"]),
                ]
            )
            + " |"
        )
    lines += [
        "",
        "## Trials",
        "",
        "| "
        + " | ".join(keys + ["seed", "status", "E(t_final)", "cooling factor", "train wall [s]", "run folder"])
        + " |",
        "|" + "---|" * (len(keys) + 6),
    ]
    for r in recs:
        wall = r.get("train_wall_time_s")
        status = r["status"] + (f" ({r['error']})" if r.get("error") else "")
        lines.append(
            "| "
            + " | ".join(
                [_fmt(r["grid"][k]) for k in keys]
                + [
                    str(r["seed"]),
                    status.replace("|", "/"),
                    pm(r.get("E_final"), r.get("E_final_se")),
                    pm(r.get("cooling_factor"), r.get("cooling_factor_se")),
                    "n/a" if wall is None else f"{wall:.1f}",
                    f"[{r['run_dir']}]({r['run_dir']}/)",
                ]
            )
            + " |"
        )
    for p in paths:
        lines += ["", f"![{p.stem}](figures/{p.name})"]
    return write_file(out / SWEEP_MD, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- the sweep
def _result(config, trials, records, overrides, grid) -> dict:
    recs = [records[t["name"]] for t in trials]
    counts = {
        "total": len(recs),
        "done": sum(r["status"] == "done" for r in recs),
        "failed": sum(r["status"] == "failed" for r in recs),
    }
    counts["unfinished"] = counts["total"] - counts["done"] - counts["failed"]
    return {
        "config": str(config),
        "seeds": sorted({t["seed"] for t in trials}),
        "grid": {k: v for k, v in grid},
        "overrides": list(overrides),
        "counts": counts,
        "trials": recs,
        "summary": summarize(recs, [k for k, _ in grid]),
    }


def _previous(trials: list[dict], out: Path) -> dict[str, dict]:
    """Records of the trials already done with the same config; error for a foreign run folder."""
    from optocool.training.engine import RESUMABLE_CHANGES, config_differences

    done = {}
    for t in trials:
        run_dir = out / t["name"]
        st = read_trial(run_dir)
        stored = st.get("config") if st else None
        if stored is None and (run_dir / "config.json").is_file():
            stored = json.loads((run_dir / "config.json").read_text())
        if stored is None:
            continue
        planned = config_from_full_dict(t["config"])
        diff = config_differences(config_from_full_dict(stored), planned, ignore=RESUMABLE_CHANGES)
        if diff:
            raise ConfigError(
                f"{run_dir} holds a trial with another config (differs in {', '.join(diff)}): "
                "re-run the sweep's own command or use another --out"
            )
        # done = the same config, keys added since with their defaults and eval.workers aside (it
        # does not change the results)
        same = not config_differences(config_from_full_dict(stored), planned, ignore=("eval.workers",))
        if st and st.get("status") == "done" and same and st.get("record") and (run_dir / "metrics.json").is_file():
            done[t["name"]] = st["record"]
    return done


def _ray_token_available() -> bool:
    """Whether a Ray authentication token is available where Ray looks for one."""
    if os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH"):
        return True
    return (Path.home() / ".ray" / "auth_token").is_file()


#: how long :func:`gcs_problem` waits for a Ray cluster's GCS to answer [s]
GCS_PROBE_S = 5.0


def gcs_problem(address: str, timeout: float = GCS_PROBE_S) -> str | None:
    """Why no Ray GCS answers at ``address`` (``host:port``) within ``timeout`` seconds, or None.

    One gRPC call of the GCS's GetClusterId: a GCS answers it (or refuses it unauthenticated), a
    closed port or an unknown host fails at once, a silent host at the deadline, and an HTTP server
    (a proxy) answers with an HTTP status. ``auto``, ``local`` and ``ray://`` (Ray Client) addresses
    are left to Ray (None) but for a TCP connection to a ``ray://`` host."""
    import socket

    if address in ("auto", "local"):
        return None
    if address.startswith("ray://"):
        host, _, port = address[len("ray://") :].rpartition(":")
        try:
            socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
        except (OSError, ValueError) as e:
            return f"no connection to the Ray Client server within {timeout:g} s ({e})"
        return None
    import grpc

    channel = grpc.insecure_channel(address)
    try:
        call = channel.unary_unary(
            "/ray.rpc.NodeInfoGcsService/GetClusterId", request_serializer=bytes, response_deserializer=bytes
        )
        call(b"", timeout=timeout)
    except grpc.RpcError as e:
        code, why = e.code(), " ".join(str(e.details() or "").split())[:160]
        if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
            return f"no Ray GCS answered within {timeout:g} s ({why or code.name}); start one with `ray start --head`"
        if "http2 header with status" in why:
            return f"the server there is not a Ray GCS ({why})"
    except ValueError as e:  # an address grpc cannot parse
        return f"not a host:port address ({e})"
    finally:
        channel.close()
    return None


def start_ray(address: str | None = None, num_cpus: int | None = None, attempts: int = 1, **kw):
    """(ray, started): connect to Ray (the running one, ``address``, or a new local one of ``num_cpus``).

    ``started`` tells whether this call started it (the caller then shuts it down). A local Ray
    that does not come up within Ray's fixed 30 s (an overloaded machine) is tried ``attempts``
    times (default once: a failed start can leave Ray processes behind). No dashboard, no usage reporting, worker output not copied to this terminal.
    """
    if address and "RAY_AUTH_MODE" not in os.environ and _ray_token_available():
        # `ray start` turns token authentication on when a token is available (Ray >= 2.52); a
        # driver that connects must then send it, so follow the same rule (RAY_AUTH_MODE overrides;
        # set before Ray is imported: Ray reads it into its config at import)
        os.environ["RAY_AUTH_MODE"] = "token"
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "optocool sweep needs Ray: pip install 'optocool[sweep]' (in a checkout: pip install -e '.[sweep]')"
        ) from None
    if ray.is_initialized():
        return ray, False
    if num_cpus is not None and num_cpus < 1:
        raise ConfigError(f"--num-cpus = {num_cpus}: must be >= 1")
    problem = gcs_problem(address) if address else None
    if problem:  # ray.init would retry for minutes, printing only its GCS warnings
        raise ConfigError(f"cannot reach Ray at {address}: {problem}")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no reporting to the internet
    opts = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR", **kw)
    for attempt in range(1, attempts + 1):
        try:
            if address:
                ray.init(address=address, **opts)
            else:  # "local": a new Ray of this process, never a cluster someone else started here
                ray.init(address="local", num_cpus=num_cpus, **opts)
            return ray, True
        except Exception as e:  # Ray raises a plain Exception for a node that does not start
            ray.shutdown()
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            if address or attempt == attempts or "timed out" not in msg:
                where = f"at {address}" if address else "locally"
                raise ConfigError(f"cannot start or reach Ray {where}: {msg}") from None
    raise AssertionError("unreachable")


def _check_cpus(ray, todo: list[dict], cpus_per_trial: float | None) -> None:
    """A trial that reserves more CPUs than the Ray cluster has would stay queued forever: ConfigError."""
    total = float(ray.cluster_resources().get("CPU", 0.0))
    for t in todo:
        workers = t["config"]["train"]["workers"]
        need = cpus_per_trial or float(workers)
        if need > total:
            head = (
                f"--cpus-per-trial = {cpus_per_trial:g}:"
                if cpus_per_trial
                else f"train.workers = {workers}: a trial reserves {workers} CPUs, which is"
            )
            raise ConfigError(
                f"{head} more than the {total:g} CPUs of the Ray cluster (a trial would wait forever); "
                + ("lower it" if cpus_per_trial else "lower train.workers or give --cpus-per-trial")
            )


def sweep(
    config: str | Path,
    seeds,
    grid=(),
    overrides=(),
    out: str | Path = "sweeps/sweep",
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_trial: float | None = None,
    max_retries: int = 3,
    progress: bool = True,
    fmu_dir: str | Path | None = None,
    figures: bool = True,
    run_figures: bool = True,
    trial=run_trial,
) -> dict:
    """Run (or resume) a sweep; returns the sweep.json dict (plus ``launched``: trials run now).

    Uses the Ray this process is already connected to, if any (it is then left running); otherwise
    starts a local Ray (``num_cpus``) or connects to ``address``, and shuts it down at the end.
    ``figures``: DIR/figures; ``run_figures``: each run folder's figures and report.md. ``trial``: the
    function each Ray task runs, with the arguments of :func:`run_trial` (default; a wrapper of it
    must be picklable by Ray).
    """
    from optocool.studies.report import pm

    overrides = list(overrides)
    out = Path(out).resolve()
    trials = plan(config, seeds, grid, overrides)
    g = parse_grid(grid)
    if max_retries < 0:
        raise ConfigError(f"--max-retries = {max_retries}: must be >= 0")
    if cpus_per_trial is not None and cpus_per_trial <= 0:
        raise ConfigError(f"--cpus-per-trial = {cpus_per_trial}: must be > 0")
    out.mkdir(parents=True, exist_ok=True)
    records = {t["name"]: _base_record(t, "queued") for t in trials}
    records.update(_previous(trials, out))
    todo = [t for t in trials if records[t["name"]]["status"] != "done"]
    result = _result(config, trials, records, overrides, g)
    _write_json(out / SWEEP_JSON, result)
    launched = 0
    if todo:
        from optocool.progress import tqdm

        ray, started = start_ray(address, num_cpus)
        try:
            _check_cpus(ray, todo, cpus_per_trial)
            refs = {}
            remote_trial = ray.remote(trial)
            for t in todo:
                cpus = cpus_per_trial or float(t["config"]["train"]["workers"])
                task = remote_trial.options(
                    num_cpus=cpus, max_retries=max_retries, retry_exceptions=False, name=f"trial {t['name']}"
                )
                refs[
                    task.remote(
                        t,
                        str(out),
                        None if fmu_dir is None else str(Path(fmu_dir).resolve()),
                        run_figures,
                    )
                ] = t
            launched = len(refs)
            n_done = len(trials) - len(todo)
            tty = sys.stderr.isatty()
            bar = tqdm(
                total=len(trials),
                initial=n_done,
                desc="sweep",
                unit="trial",
                disable=not progress,
                mininterval=1 if tty else 60,
            )
            t_start = last_shown = time.time()
            try:
                while refs:
                    ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=2.0)
                    for ref in ready:
                        t = refs.pop(ref)
                        try:
                            rec = ray.get(ref)
                        except ray.exceptions.RayError as e:  # the worker died more than max_retries times
                            st = read_trial(out / t["name"]) or {}
                            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                            rec = _base_record(
                                t, "failed", int(st.get("attempts", 0)), error=f"{type(e).__name__}: {msg}"
                            )
                        records[t["name"]] = rec
                        if progress:
                            what = (
                                f"E(t_final) = {pm(rec['E_final'], rec['E_final_se'])}, cooling factor "
                                f"{pm(rec['cooling_factor'], rec['cooling_factor_se'])}"
                                if rec["status"] == "done"
                                else f"error: {rec['error']}"
                            )
                            bar.write(f"trial {t['name']}: {rec['status']} ({what})")
                        bar.update(1)
                        result = _result(config, trials, records, overrides, g)
                        _write_json(out / SWEEP_JSON, result)
                    running = sum((read_trial(out / t["name"]) or {}).get("status") == "running" for t in refs.values())
                    c = result["counts"]
                    bar.set_postfix_str(
                        f"done {c['done']}, running {running}, failed {c['failed']}, "
                        f"queued {len(refs) - running}, {time.time() - t_start:.0f} s",
                        refresh=False,
                    )
                    if tty or time.time() - last_shown >= 60:  # a log file gets a line a minute
                        bar.refresh()
                        last_shown = time.time()
            except KeyboardInterrupt:
                for ref, t in refs.items():
                    ray.cancel(ref, force=True)
                    st = read_trial(out / t["name"]) or {}
                    records[t["name"]] = _base_record(t, "interrupted", int(st.get("attempts", 0)))
                raise
            finally:
                bar.close()
        finally:
            result = _result(config, trials, records, overrides, g)
            _write_json(out / SWEEP_JSON, result)
            if started:
                ray.shutdown()
    write_report(result, out, figures=figures)
    if progress:
        c = result["counts"]
        print(
            f"sweep: {c['done']}/{c['total']} trials done ({launched} run now), {c['failed']} failed; {out / SWEEP_MD}"
        )
    return {**result, "launched": launched}
