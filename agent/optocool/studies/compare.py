"""Side-by-side comparison: every baseline (and trained policies) on the same test set.

``compare(cfg)`` tunes and runs, for the task of ``cfg`` (and, for linear coupling, each further kick
scale s in ``scales``: F_j = -g_j s a, ``action.scale = s``, ``plant.drive_max = 10 s``), every
controller of the registry (:mod:`optocool.controllers.registry`) that applies to the task:

    linear:    no feedback, bang-bang (threshold), cold damping (gain), Kalman + LQR lookahead (rho)
               and the same rule on the true state, LQR (full state) and LQG (Kalman) around a drive
               offset (rho, u0, gain factor; quantised, and the same law with a continuous drive),
               and the switching laws: cold damping until the estimated energy is below a tuned
               e_switch, then the LQR / LQG law (rho, u0, gain factor, e_switch);
    quadratic: no feedback, bang-bang, cold damping (I = G Q Qdot), Kalman + energy descent and the
               same on the true state, phase switching (lead, threshold), and for one mode the
               optimal policy of the discretised problem (dynamic programming, optocool.controllers.dp);

plus trained policies (``policy_run``: run folders, evaluated here) and the committed seed
results of ``learned`` entries (docs/results/learned_seeds.json: each seed's E(t_final) on the same
test set, measured by ``optocool evaluate``). Common random numbers: every controller uses
``cfg.eval.seed`` and the same batch, hence the same thermal initial states and noise. Tuning
(:func:`optocool.controllers.tuning.tune`) runs first, on the training seed
:data:`~optocool.controllers.tuning.TUNE_SEED`, never on the test set, with a budget of
``tune_trajectories`` x ``tune_time`` (default 1000 x 250 / omega_1, the score the mean energy over
the last 100 / omega_1; the budget's reasoning is in optocool.controllers.tuning).

The verdicts: every learned row is set against the best baseline that sees the same information
(observation or full state), on the same test trajectories: win / tie / loss, a tie being a
difference within 2 combined standard errors (sqrt(SE_1^2 + SE_2^2)).

Outputs in ``out_dir`` (default ``runs/compare_<cfg.name>``):

``comparison.json``   settings, the physical limits (:func:`optocool.controllers.limits.limits`),
                      per task the tuning (search tables, chosen values, parameters at an edge),
                      per controller the metrics of :func:`optocool.studies.evaluate.compute_metrics`,
                      the best baselines and the verdicts;
``comparison.md``     the Markdown tables;
``energy_vs_time_<tag>.png``, ``final_modes_<tag>.png``   per scale: mean total energy vs time for all
                      controllers (log y, band +-1 SE) and final per-mode occupancies (bars +- SE);
``partial.json``      what is finished so far (tuned values, each controller's metrics), written as
                      each finishes: a stopped comparison resumes from it with the same settings.

While it runs, ``comparison.partial.json`` holds each tuning and each controller's result as it
finishes; the same comparison rerun (same config and settings) resumes from it and reruns only
what is missing; it is removed when comparison.json is written.

``optocool replot OUT_DIR`` (:func:`replot`) redraws the figures and the Markdown from
``comparison.json`` alone.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from optocool.config import ConfigError, ExperimentConfig, plant_label
from optocool.controllers.baselines import scaled_config
from optocool.controllers.limits import above, bound_lines, limits_or_reason, reference_bound
from optocool.controllers.model_error import ModelError, applies, model_task
from optocool.controllers.registry import specs_for
from optocool.controllers.tuning import TUNE_SEED, tune, tuning_sizes
from optocool.env import fmu_for
from optocool.files import RunFolderError, os_reason, read_bounded
from optocool.loading import load_config
from optocool.observations import OBSERVATIONS
from optocool.progress import tqdm
from optocool.rollout import ChunkPool, rollout, rollouts
from optocool.studies.evaluate import REPORT_TIMES, compute_metrics, resolve_settings
from optocool.studies.report import pm
from optocool.training.checkpoint import CheckpointError, learned_controller
from optocool.training.runfolder import runs_root, write_file, write_files

JSON = "comparison.json"
MARKDOWN = "comparison.md"
PARTIAL = "partial.json"
#: the largest partial.json read back (a comparison's finished work is well below)
PARTIAL_MAX_BYTES = 1 << 28


#: where the committed learned results live in a checkout
LEARNED_REL = Path("docs") / "results" / "learned_seeds.json"


def _learned_seeds_file() -> Path:
    """docs/results/learned_seeds.json of the checkout this module runs from (whatever the current
    folder), else the current folder's docs/results/learned_seeds.json (an installed wheel ships none)."""
    for parent in Path(__file__).resolve().parents:
        if (parent / LEARNED_REL).is_file():
            return parent / LEARNED_REL
    return Path.cwd() / LEARNED_REL


#: The committed learned results (per seed, on the test set) that ``learned=`` entries name.
LEARNED_SEEDS = _learned_seeds_file()


def learned_seeds_path(path=None) -> Path:
    """The learned_seeds.json that ``learned=`` entries are read from: ``path`` (the file, or a folder
    holding one: ``optocool compare --learned-from PATH``) or :data:`LEARNED_SEEDS`. Missing: a
    ConfigError saying which command writes it and how to name another one."""
    if path is None:
        p = _learned_seeds_file()
    else:
        p = Path(path).expanduser()
        if p.is_dir():
            p = p / LEARNED_REL.name
    if not p.is_file():
        where = "--learned-from" if path is not None else "looked for in the checkout optocool runs from, then here"
        raise ConfigError(
            f"learned results {p}: no such file ({where}; an installed package ships none): write it with "
            "`python -m optocool.studies.seeds summarise NAME CONFIG RUN ... --out FOLDER` from the seeds' "
            "run folders (`optocool sweep CONFIG --seeds 0 1 2 3 4 --out ...`), or name one with "
            "--learned-from PATH (a learned_seeds.json or its folder, e.g. a checkout's docs/results)"
        )
    return p


def _tasks(cfg: ExperimentConfig, scales) -> list[tuple[str, ExperimentConfig]]:
    """(tag, config) per task: cfg itself plus, for linear coupling, each other kick scale."""
    if cfg.plant.coupling != "linear" or not scales:
        return [("task", cfg)]
    out = {cfg.action.scale: cfg}
    for s in scales:
        if not any(math.isclose(s, k, rel_tol=1e-12) for k in out):
            out[float(s)] = scaled_config(cfg, s)
    return [(f"s{s:g}", out[s]) for s in sorted(out)]


def _information(cfg: ExperimentConfig) -> str:
    """What a policy of this config sees, as the comparison classes it: 'full state' or 'observation'."""
    return OBSERVATIONS[cfg.policy.observation].information


def verdict(e: float, se: float, best: float, best_se: float) -> str:
    """'win' / 'tie' / 'loss' of energy e against best: a tie is within 2 combined SE."""
    d = e - best
    c = 2 * math.hypot(se, best_se)
    return "win" if d < -c else "loss" if d > c else "tie"


def best_baselines(controllers: dict) -> dict:
    """Per information class, the baseline with the lowest final total energy: {info: (name, E, SE)}."""
    best = {}
    for name, m in controllers.items():
        if m.get("learned"):
            continue
        info = m.get("information", "observation")
        e = m["final"]["total"]
        if info not in best or e < best[info][1]:
            best[info] = (name, e, m["final"]["total_se"])
    return best


def _verdicts(task: dict) -> dict:
    best = best_baselines(task["controllers"])
    out = {}
    for name, m in task["controllers"].items():
        if not m.get("learned"):
            continue
        b = best.get(m.get("information", "observation"))
        if b is None:
            continue
        e, se = m["final"]["total"], m["final"]["total_se"]
        v = {"against": b[0], "best": b[1], "best_se": b[2], "verdict": verdict(e, se, b[1], b[2])}
        if m.get("seeds"):
            v["per_seed"] = [verdict(x["E_final"], x["E_final_se"], b[1], b[2]) for x in m["seeds"]]
        out[name] = v
    return out


def _entry_information(key: str, entry: dict, path: Path) -> str:
    """The information class of a learned_seeds.json entry, from the config it was trained with
    (``entry['config']``: relative to the checkout that holds ``path``, or a shipped config's name)."""
    rel = Path(entry.get("config", ""))
    here = next((p / rel for p in path.resolve().parents if (p / rel).is_file()), None) if rel.parts else None
    try:
        return _information(load_config(here if here is not None else rel.stem))
    except ConfigError as e:
        raise ConfigError(f"learned entry {key!r}: its config {str(rel)!r} cannot be read ({e})") from None


def learned_rows(entries, cfg: ExperimentConfig, trajectories: int, steps: int, path=None) -> dict:
    """Rows of committed learned results: {row name: metrics-like dict} from learned_seeds.json
    (``path``: see :func:`learned_seeds_path`).

    Each entry's seeds were evaluated by ``optocool evaluate`` on this task's test set (its
    test_seed and trajectories must be the comparison's, checked here); the row's energy is the
    median seed, with min and max and every seed kept."""
    if not entries:
        return {}
    path = learned_seeds_path(path)
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise ConfigError(f"learned results {path}: cannot be read ({e})") from None
    out = {}
    for key in entries:
        if key not in data:
            raise ConfigError(f"learned entry {key!r}: not in {path} (entries: {', '.join(data)})")
        d = data[key]
        seeds = d["seeds"]
        for x in seeds:
            got = (x.get("test_seed"), x.get("test_trajectories"), x.get("t_final"))
            want = (cfg.eval.seed, trajectories, steps * cfg.plant.dt)
            if got[:2] != want[:2] or not math.isclose(got[2] or 0.0, want[2]):
                raise ConfigError(
                    f"learned entry {key!r}: seed {x['seed']} was tested on (test seed, trajectories, t_final) = "
                    f"{got}, this comparison's test set is {want}"
                )
        es = sorted(x["E_final"] for x in seeds)
        med = statistics.median(es)
        mid = min(seeds, key=lambda x: abs(x["E_final"] - med))
        out[f"learned: {key} ({len(seeds)} seeds, {d.get('readout', 'argmax')} readout)"] = {
            "learned": True,
            "entry": key,
            "information": _entry_information(key, d, Path(path)),
            "final": {"total": med, "total_se": mid["E_final_se"], "min": es[0], "max": es[-1]},
            "final_time": seeds[0].get("t_final", 1000.0),
            "seeds": [{k: x[k] for k in ("seed", "E_final", "E_final_se")} for x in seeds],
            "source": str(path.name),
        }
    return out


def compare(
    cfg: ExperimentConfig,
    policy_run=None,
    out_dir=None,
    trajectories: int | None = None,
    steps: int | None = None,
    scales=None,
    progress: bool = True,
    fmu_path=None,
    *,
    batch: int | None = None,
    tune_trajectories: int | None = None,
    tune_time: float | None = None,
    figures: bool = True,
    extended: bool = True,
    only=None,
    fixed: dict | None = None,
    learned=None,
    learned_from=None,
    workers: int | None = None,
    resume: bool = True,
    policy_metrics: dict | None = None,
    label: str | None = None,
    model: ModelError | None = None,
) -> dict:
    """Tune and run every applicable controller on the same test set; write comparison.json/.md, figures.

    ``trajectories``, ``steps``, ``batch`` default to ``cfg.eval`` (4000 x 20000, batch 1000).
    ``scales``: further kick scales (linear coupling; default: only the config's own). ``extended =
    False``: the main job's short list (no feedback, tuned cold damping, the tuned switching LQG);
    ``only``: these registry keys. ``fixed``: {key: {param: value}} sets a controller's parameters
    (no tuning; a key not run here still hands its values to the laws that start from it). ``policy_run``: one run folder or several, evaluated here (the config's own scale);
    ``learned``: entry names of docs/results/learned_seeds.json (``learned_from``: another
    learned_seeds.json or its folder, :func:`learned_seeds_path`); ``policy_metrics``: {run: its
    metrics.json dict} for runs just evaluated on this test set (``optocool run``: not rolled out
    again; their settings are checked). ``workers`` (default
    ``cfg.eval.workers``, at least 2 on a machine with 2 cores) processes run tuning candidates and test chunks side by side. ``resume``:
    reuse ``out_dir/partial.json`` when its settings are these. ``label``: what the progress bar
    names (default: the config's name and its plant, "four_mode_linear_fast: membrane, 16 modes"). ``model``: the
    :class:`~optocool.controllers.model_error.ModelError` of the model every controller is built on
    (tuned and tested on the true plant, the FMU; full-state laws are left out when the model lacks
    modes); None: the exact model. Returns the comparison dict. Raises
    CheckpointError if a policy was trained on another task, FMUError if the FMU is missing.
    """
    trajectories, steps, _, batch = resolve_settings(cfg, trajectories, steps, True, batch)
    fmu = fmu_for(cfg, batch, fmu_path)
    out_dir = Path(out_dir) if out_dir else runs_root() / f"compare_{cfg.name}"
    runs = [] if policy_run is None else [policy_run] if isinstance(policy_run, (str, Path)) else list(policy_run)
    learned_policies = [learned_controller(r, cfg) for r in runs]  # fail early
    for (c, _), r in zip(learned_policies, runs):
        if len(runs) > 1:
            c.name = f"learned policy ({Path(r).name})"
    seed_rows = learned_rows(learned, cfg, trajectories, steps, path=learned_from)
    tasks = _tasks(cfg, scales)
    if workers is None:  # the config's eval.workers, and at least 2 processes where the machine has 2 cores
        workers = max(cfg.eval.workers, min(2, os.cpu_count() or 1))
    workers = int(workers)
    tune_n, tune_steps, _ = tuning_sizes(cfg, tune_trajectories, tune_time, batch)
    fixed = dict(fixed or {})
    settings = {
        "trajectories": trajectories,
        "steps": steps,
        "dt": cfg.plant.dt,
        "batch": batch,
        "test_seed": cfg.eval.seed,
        "tune_seed": TUNE_SEED,
        "tune_trajectories": tune_n,
        "tune_steps": tune_steps,
        "record_every": cfg.eval.record_every,
        "fmu": str(fmu),
        "policy_run": [str(r) for r in runs] or None,
        "report_times": list(REPORT_TIMES),
        "workers": workers,
    }
    key = json.dumps(
        {k: v for k, v in settings.items() if k not in ("fmu", "policy_run", "workers")}
        | {"config": cfg.to_dict(), "fixed": fixed, "scales": [t for t, _ in tasks]}
        | ({"model": model.to_dict()} if model is not None and not model.exact else {}),
        sort_keys=True,
        default=str,
    )
    partial = _load_partial(out_dir, key) if resume else {}
    out = {
        "config": cfg.name,
        "preset": cfg.preset,
        "coupling": cfg.plant.coupling,
        "omega": list(cfg.plant.omega),
        "settings": settings,
        "limits": limits_or_reason(cfg),
        "model": None if model is None else model.to_dict(cfg.plant),
        "tasks": [],
    }
    t_start = time.perf_counter()
    pool = ChunkPool(workers) if workers > 1 else None
    try:
        for tag, task in tasks:
            done = partial.setdefault(tag, {"tuning": {}, "controllers": {}})
            specs = [s for s in specs_for(task, short=not extended, only=only) if applies(s.information, model)]
            mtask = model_task(task, model)  # what the laws are built from; the FMU runs ``task``
            t0 = time.perf_counter()
            # fixed values of specs not run here still hand over (the switching laws' cold-damping gain)
            tuned: dict = {k: dict(v) for k, v in fixed.items() if k not in {s.key for s in specs}}
            for spec in specs:
                if spec.key in done["tuning"]:
                    tuned[spec.key] = done["tuning"][spec.key]["best"]
                    continue
                info = _tune_spec(spec, task, mtask, tuned, fixed, tune_n, tune_steps, batch, fmu, pool, progress)
                if info is not None:
                    tuned[spec.key] = info["best"]
                    done["tuning"][spec.key] = info
                    _save_partial(out_dir, key, partial)
            tuning_wall = time.perf_counter() - t0 + done.get("tuning_wall_time_s", 0.0)
            done["tuning_wall_time_s"] = round(tuning_wall, 1)
            jobs = []
            for spec in specs:
                params = tuned.get(spec.key, tuned.get(spec.copy_from, {}) if spec.copy_from else {})
                params = {**params, **(spec.fixed(task, tuned) if spec.fixed else {})}
                ctrl = spec.make(mtask, **params)
                jobs.append((spec.key, task, ctrl, params, spec.information))
            if task is cfg:
                for (ctrl, pcfg), r in zip(learned_policies, runs):
                    jobs.append(
                        (
                            f"policy:{r}",
                            pcfg,
                            ctrl,
                            {},
                            _information(pcfg),
                        )
                    )
            for run, m in (policy_metrics or {}).items():  # evaluated already on this test set
                st = m.get("settings", {})
                same = (st.get("trajectories"), st.get("steps"), st.get("seed"), st.get("batch")) == (
                    trajectories,
                    steps,
                    cfg.eval.seed,
                    batch,
                )
                if same and task is cfg:
                    pcfg = next(pc for (_, pc), r in zip(learned_policies, runs) if str(r) == str(run))
                    info = _information(pcfg)
                    done["controllers"][f"policy:{run}"] = {
                        **m,
                        "information": info,
                        "key": f"policy:{run}",
                        "params": {},
                        "learned": True,
                    }
            todo = [j for j in jobs if j[0] not in done["controllers"]]
            t1 = time.perf_counter()
            if todo:
                what = label or f"{cfg.name}: {cfg.plant_label}"
                desc = f"compare {what}" + ("" if tag == "task" else f" {tag}")
                bar = tqdm(total=len(todo), desc=desc, unit="controller", disable=not progress)
                # one controller at a time through the pool (its chunks side by side), saved as it finishes
                for jkey, jcfg, ctrl, params, info in todo:
                    t2 = time.perf_counter()
                    (r,) = rollouts(
                        [(jcfg, ctrl)],
                        trajectories,
                        steps,
                        batch,
                        seed=cfg.eval.seed,
                        record_every=cfg.eval.record_every,
                        fmu_path=fmu,
                        progress=progress,
                        pool=pool,
                    )
                    wall = time.perf_counter() - t2
                    m = compute_metrics(r, task, {"wall_time_s": round(wall, 1), "seed": cfg.eval.seed})
                    m["information"] = info
                    m["key"] = jkey
                    m["params"] = params
                    if jkey.startswith("policy:"):
                        m["learned"] = True
                    done["controllers"][jkey] = m
                    _save_partial(out_dir, key, partial)
                    bar.update(1)
                    if progress:
                        tqdm.write(
                            f"  {tag} {ctrl.name}: E(T) = {pm(m['final']['total'], m['final']['total_se'])} quanta "
                            f"({wall:.0f} s)"
                        )
                bar.close()
            controllers = {done["controllers"][j[0]]["controller"]: done["controllers"][j[0]] for j in jobs}
            if task is cfg:
                controllers.update(seed_rows)
            entry = {
                "tag": tag,
                "scale": task.action.scale,
                "drive_max": task.plant.drive_max,
                "tuning": done["tuning"],
                "tuning_wall_time_s": done["tuning_wall_time_s"],
                "evaluation_wall_time_s": round(time.perf_counter() - t1, 1),
                "controllers": controllers,
            }
            entry["best"] = {k: {"name": v[0], "E": v[1], "se": v[2]} for k, v in best_baselines(controllers).items()}
            entry["verdicts"] = _verdicts(entry)
            if figures:
                entry["figures"] = [
                    p.name
                    for p in _figures(
                        entry, task.plant.n_modes, task.plant.omega, _title(out, entry), out_dir, out["limits"]
                    )
                ]
            out["tasks"].append(entry)
    finally:
        if pool is not None:
            pool.close()
    out["settings"]["wall_time_s"] = round(time.perf_counter() - t_start, 1)
    _write(out_dir, out)
    if progress:
        print(f"comparison written to {out_dir}/{MARKDOWN}")
    return out


def _tune_spec(spec, task, mtask, tuned, fixed, n, steps, batch, fmu, pool, progress) -> dict | None:
    """Tune one registry entry on the training seed (rollouts of ``task``, the law built from
    ``mtask``: the model); None when it has nothing to tune."""
    if spec.key in fixed:
        return {"best": dict(fixed[spec.key]), "fixed": True, "table": [], "edges": {}}
    if spec.params is None or spec.copy_from:
        return None
    params = spec.params(task)
    if not params:
        return None
    extra = spec.fixed(task, tuned) if spec.fixed else {}
    start = spec.start(task, tuned) if spec.start else None
    t0 = time.perf_counter()
    res = tune(
        task,
        lambda **pt: spec.make(mtask, **pt, **extra),
        params,
        start=start,
        trajectories=n,
        time=steps * task.plant.dt,
        batch=batch,
        fmu_path=fmu,
        pool=pool,
    )
    if progress:
        tqdm.write(
            f"  tuned {spec.key}: {', '.join(f'{k} = {v:.4g}' for k, v in res.best.items())} "
            f"(score {res.score:.4g}, {len(res.table)} rollouts, {time.perf_counter() - t0:.0f} s"
            + (f"; at an edge: {res.edges}" if res.edges else "")
            + ")"
        )
    return {
        "best": res.best,
        "score": res.score,
        "table": res.table,
        "edges": res.edges,
        "grids": {p.name: list(p.grid) for p in params},
        "fixed_params": extra,
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }


def _digest(tasks) -> str:
    """SHA-256 of the finished work as JSON reads it back (sorted keys): what partial.json vouches for."""
    return hashlib.sha256(json.dumps(tasks, sort_keys=True).encode()).hexdigest()


def _load_partial(out_dir: Path, key: str) -> dict:
    """The finished work of a stopped comparison with these settings (``key``), {} when there is none
    or it is of other settings. A file optocool did not write so (hand-edited, damaged: its digest
    does not match) is set aside as partial.json.rejected with one line, and the comparison starts
    over: its values are never used."""
    path = out_dir / PARTIAL
    try:
        d = json.loads(read_bounded(path, PARTIAL_MAX_BYTES, "partial comparison"))
    except FileNotFoundError:
        return {}
    except (OSError, ValueError, RecursionError, RunFolderError) as e:
        return _reject_partial(path, f"unreadable ({' '.join(str(e).split())[:120]})")
    if not isinstance(d, dict):
        return _reject_partial(path, f"holds a {type(d).__name__}, not the object optocool writes")
    if d.get("key") != key:
        return {}  # another comparison's work (other settings): this one starts over and replaces it
    tasks = d.get("tasks")
    if not isinstance(tasks, dict) or not all(
        isinstance(t, dict) and isinstance(t.get("tuning"), dict) and isinstance(t.get("controllers"), dict)
        for t in tasks.values()
    ):
        return _reject_partial(path, "'tasks' is not the tasks -> {tuning, controllers} objects optocool writes")
    if d.get("digest") != _digest(tasks):
        return _reject_partial(path, "changed since optocool wrote it (its digest does not match)")
    return tasks


def _reject_partial(path: Path, why: str) -> dict:
    aside = path.with_name(PARTIAL + ".rejected")
    try:
        os.replace(path, aside)
        where = f"set aside as {aside.name}"
    except OSError as e:
        where = f"left in place ({os_reason(e)}), overwritten as the comparison goes on"
    print(f"compare: {path}: {why}; {where}, the comparison runs from the start", file=sys.stderr)
    return {}


def _save_partial(out_dir: Path, key: str, tasks: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    digest = _digest(json.loads(json.dumps(tasks)))  # as read back: int keys become strings
    write_file(out_dir / PARTIAL, json.dumps({"key": key, "digest": digest, "tasks": tasks}))


def _write(out_dir: Path, out: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    write_files({out_dir / JSON: json.dumps(out, indent=1), out_dir / MARKDOWN: markdown(out)})


# ----------------------------------------------------------------------------- Markdown
def _at(m: dict, t: float):
    d = (m.get("energy_at") or {}).get(f"{t:g}")
    return (d["total"], d["total_se"], d["per_mode"], d["per_mode_se"]) if d else None


def _time(x) -> str:
    return "never" if x is None else f"{x:g}"


def _final_cell(m: dict) -> str:
    f = m["final"]
    if "min" in f:  # a seeds row: median [min, max], the median seed's SE
        return f"{f['total']:.4g} [{f['min']:.4g}, {f['max']:.4g}] (median seed ± {f['total_se']:.2g})"
    return pm(f["total"], f["total_se"])


def markdown(out: dict) -> str:
    """The comparison tables (Markdown) from the dict :func:`compare` returns."""
    s = out["settings"]
    lines = [
        f"# Controller comparison: {_what(out)}",
        "",
        f"{s['trajectories']} thermal trajectories x {s['steps']} steps of dt = {s['dt']:g} "
        f"(t_final = {s['steps'] * s['dt']:g} / omega_1), test seed {s['test_seed']} (the same "
        f"initial states and noise for every controller); tuning on seed {s['tune_seed']}"
        + (f" with {s['tune_trajectories']} trajectories x {s['tune_steps']} steps" if "tune_trajectories" in s else "")
        + ". Energies in quanta, mean ± standard error; cooling factor = E(0)/E(t_final) with its "
        "paired standard error; times in 1/omega_1 (first recorded time with mean total energy "
        "below E(0)/10 or E(0)/100). Learned rows from several seeds: median [min, max] over the seeds.",
        "",
    ]
    if "wall_time_s" in s:
        lines += [f"Wall time: {s['wall_time_s']:.0f} s ({s.get('workers', 1)} worker processes).", ""]
    T = list(s["report_times"])
    lim = out.get("limits") or {}
    ref = reference_bound(lim)
    lines += _limits_markdown(lim)
    for task in out["tasks"]:
        tu = task["tuning"]
        head = (
            f"## kick scale s = {task['scale']:g} (F_j = -g_j s a, drive_max = {task['drive_max']:g})"
            if out["coupling"] == "linear"
            else f"## parametric task (D = 2 g2 I, levels I = {task['scale']:g} a)"
        )
        lines += [head, ""]
        lines += _verdict_markdown(task)
        tf = s["steps"] * s["dt"]
        extra = not any(math.isclose(t, tf) for t in T)  # final time not among the report times
        cols = (
            ["controller", "sees"]
            + [f"E(t={t:g})" for t in T if not (math.isclose(t, tf))]
            + [f"E(t_final={tf:g})"]
            + ["cooling factor", "t 10x", "t 100x"]
            + ([f"E(t_final) vs {ref[0]}"] if ref else [])
        )
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for name, m in task["controllers"].items():
            info = m.get("information") or (
                "full state" if name.startswith(("oracle", "LQR (full state)")) else "observation"
            )  # (comparisons written before it was stored)
            cells = [name, info]
            for t in T:
                if math.isclose(t, tf):
                    continue
                a = _at(m, t)
                cells.append(pm(a[0], a[1]) if a else ("beyond T" if "energy_at" in m else "-"))
            cells.append(_final_cell(m))
            cells += (
                [
                    pm(m["cooling_factor"], m["cooling_factor_se"]),
                    _time(m["time_to_cool"]["10x"]),
                    _time(m["time_to_cool"]["100x"]),
                ]
                if "cooling_factor" in m
                else ["-", "-", "-"]
            )
            if ref:
                full = info == "full state" and "full_state" in lim
                b = lim["full_state"]["total"] if full else ref[1]
                cells.append(above(m["final"]["total"], b) + (" (full-state bound)" if full else ""))
            lines.append("| " + " | ".join(cells) + " |")
        n = len(next(iter(task["controllers"].values()))["final"].get("per_mode", []))
        if n > 1:
            lines += ["", "Per-mode mean energies:", ""]
            cols = ["controller", "t"] + [f"mode {j + 1}" for j in range(n)]
            lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            for name, m in task["controllers"].items():
                if "per_mode" not in m["final"]:
                    continue
                rows = [(f"{t:g}", _at(m, t)) for t in T if t < tf - 1e-9 or not extra]
                if extra:
                    rows.append((f"{tf:g}", (None, None, m["final"]["per_mode"], m["final"]["per_mode_se"])))
                for t, a in rows:
                    if a:
                        lines.append("| " + " | ".join([name, t] + [pm(v, e, 3) for v, e in zip(a[2], a[3])]) + " |")
        lines += _constraint_markdown(task, lim)
        lines += _tuning_markdown(tu, task.get("tuning_wall_time_s"))
        if task.get("figures"):
            lines += [""] + [f"![{f}]({f})" for f in task["figures"]]
        lines.append("")
    return "\n".join(lines)


def _verdict_markdown(task: dict) -> list[str]:
    best = task.get("best") or {}
    L = []
    for info, b in best.items():
        L.append(f"Best baseline seeing the {info}: **{b['name']}**, {pm(b['E'], b['se'])} quanta.")
    for name, v in (task.get("verdicts") or {}).items():
        per = ""
        if v.get("per_seed"):
            counts = {k: v["per_seed"].count(k) for k in ("win", "tie", "loss") if k in v["per_seed"]}
            per = " (per seed: " + ", ".join(f"{n} {k}" for k, n in counts.items()) + ")"
        L.append(f"**{name}** against {v['against']}: **{v['verdict']}**{per} (tie = within 2 combined SE).")
    return L + [""] if L else []


def _tuning_markdown(tu: dict, wall) -> list[str]:
    if not tu:
        return []
    L = [
        "",
        "Tuning on the training seed (coordinate search: each parameter over its grid, past a grid end "
        "when the optimum is there, then finer passes around the best; score = mean total energy over "
        "the last 100 / omega_1 of the tuning rollouts)" + (f", {wall:.0f} s in all" if wall is not None else "") + ":",
        "",
        "| controller | chosen | score | rollouts | at an edge |",
        "|---|---|---|---|---|",
    ]
    for key, t in tu.items():
        best = ", ".join(f"{k} = {v:.4g}" for k, v in t["best"].items())
        fixed = t.get("fixed_params") or {}
        if fixed:
            best += " (" + ", ".join(f"{k} = {v:.4g} from its tuning" for k, v in fixed.items()) + ")"
        edges = ", ".join(f"{k} ({why})" for k, why in (t.get("edges") or {}).items()) or "none"
        score = f"{t['score']:.4g}" if "score" in t else "given"
        L.append(f"| {key} | {best} | {score} | {len(t.get('table', []))} | {edges} |")
    return L


def _limits_markdown(lim: dict) -> list[str]:
    """The physical-limits paragraph (optocool limits) of comparison.md."""
    if not lim:
        return []
    if "not_applicable" in lim:
        return [f"Physical limits: none computed ({lim['not_applicable']}).", ""]
    L = ["## Physical limits (`optocool limits`, docs/theory.md section 6)", ""]
    if "full_state" in lim:
        n = len(lim["thermal_per_mode"])
        L += [
            "Lowest mean steady-state energy any controller can reach with a free (unbounded, two-sided, "
            "continuous) drive held over each step, from the Riccati and Lyapunov equations of the "
            "exact discretisation [quanta]. The observation-limited bound splits into the Kalman "
            "filter's error (estimation) and the control of the estimate.",
            "",
            "| bound | total | " + " | ".join(f"mode {j + 1}" for j in range(n)) + " |",
            "|---|---|" + "---|" * n,
        ]
        rows = [("full state (LQR, rho -> 0)", lim["full_state"]["total"], lim["full_state"]["per_mode"])]
        for key in ("observation", "collective"):
            if key in lim:
                o = lim[key]
                rows += [
                    (f"{o['observation']} observation (LQG)", o["total"], o["per_mode"]),
                    ("  of which estimation", o["estimation"], o["per_mode_estimation"]),
                    ("  of which control", o["control"], o["per_mode_control"]),
                ]
        L += [f"| {a} | {b:.4g} | " + " | ".join(f"{x:.4g}" for x in c) + " |" for a, b, c in rows]
    if "parametric" in lim:
        L += [
            "Quadratic coupling: the LQ bounds do not apply (the drive multiplies the state). Energy-balance "
            f"bound for any policy, <E_j> >= gamma_j (nbar_j + 1/2) / (D_max,j + 2 gamma_j): "
            f"{lim['parametric']['total']:.4g} quanta (loose: it assumes |q p| = E at all times)."
        ]
    L.append("")
    return L


def _constraint_markdown(task: dict, lim: dict) -> list[str]:
    """The cost of the actuator's constraints: the bound (free drive) -> the same LQ law with the
    one-sided, saturating real drive -> with the quantised levels (the tuned rho, u0)."""
    if "full_state" not in lim:
        return []
    rows = []
    by_key = {m.get("key"): m for m in task["controllers"].values()}
    for key, bkey, title in (("lqr", "full_state", "LQR, full state"), ("lqg", "observation", "LQG, observation")):
        if key not in by_key or f"{key}_continuous" not in by_key or bkey not in lim:
            continue
        b = lim[bkey]["total"]
        fin = [by_key[key]["final"], by_key[f"{key}_continuous"]["final"]]
        rows.append(
            f"| {title} | {b:.4g} | {pm(fin[1]['total'], fin[1]['total_se'])} ({above(fin[1]['total'], b)}) "
            f"| {pm(fin[0]['total'], fin[0]['total_se'])} ({above(fin[0]['total'], b)}) |"
        )
    if not rows:
        return []
    return [
        "",
        "Cost of the actuator's constraints (E(t_final), the tuned law of each row; the bound is its "
        "free-drive limit, attained by the same law with rho = 0, two-sided and unbounded):",
        "",
        "| law | bound (free drive) | one-sided, saturating, continuous | + quantised levels |",
        "|---|---|---|---|",
        *rows,
    ]


# ----------------------------------------------------------------------------- figures
def energy_figure(task: dict, title: str, lim: dict | None = None):
    """Mean total energy vs time of every controller of one task (a matplotlib Figure), with the
    thermal energy and the physical bounds as horizontal lines. The legend sits below the axes, so
    it covers neither the curves nor the bound lines near the floor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optocool.studies.plots import E_LABEL, T_LABEL

    ctrls = task["controllers"]
    n_entries = len(ctrls) + 3  # + the thermal line and the bounds
    fig, ax = plt.subplots(figsize=(8.0, 4.5 + 0.17 * n_entries))
    thermal = None
    for name, m in ctrls.items():
        if "curve" not in m:  # a committed seeds row: its median (and range) at t_final only
            f = m["final"]
            line = ax.axhline(f["total"], lw=1.3, ls=(0, (4, 2)), label=f"{name}: median {f['total']:.4g}")
            if "min" in f:
                ax.axhspan(f["min"], f["max"], color=line.get_color(), alpha=0.15, lw=0)
            continue
        t = np.asarray(m["curve"]["times"])
        e, se = np.asarray(m["curve"]["mean_total"]), np.asarray(m["curve"]["se_total"])
        (line,) = ax.plot(t, e, lw=1.3, label=name)
        ax.fill_between(t, np.maximum(e - se, e * 1e-3), e + se, color=line.get_color(), alpha=0.2, lw=0)
        thermal = sum(m["thermal_energy"])
    if thermal is not None:
        ax.axhline(thermal, color="0.4", ls=":", lw=1, label=r"thermal $\sum_j (\bar n_j + 1/2)$")
    styles = ("--", "-.", (0, (1, 1)), (0, (5, 1)))
    for (label, value), ls in zip(bound_lines(lim or {}), styles):
        ax.axhline(value, color="k", ls=ls, lw=1, label=f"{label}: {value:.3g}")
    ax.set_yscale("log")
    ax.set_xlabel(T_LABEL)
    ax.set_ylabel("mean total " + E_LABEL)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    # one column: the registry's names are long; below the axes, so no curve or bound is covered
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1, frameon=False)
    fig.tight_layout()
    return fig


def _figures(task: dict, n_modes: int, omega, title: str, out_dir: Path, lim: dict | None = None) -> list[Path]:
    """The two PNGs of one task from its metrics dicts (so they can be redrawn from the JSON)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optocool.studies.plots import save_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    tag, ctrls = task["tag"], task["controllers"]
    paths = []
    fig = energy_figure(task, title, lim)
    paths.append(out_dir / f"energy_vs_time_{tag}.png")
    save_figure(fig, paths[-1])

    names = [n for n in ctrls if "per_mode" in ctrls[n]["final"]]
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    width = 0.8 / len(names)
    x = np.arange(n_modes)
    for k, name in enumerate(names):
        f = ctrls[name]["final"]
        ax.bar(
            x + (k - (len(names) - 1) / 2) * width, f["per_mode"], width, yerr=f["per_mode_se"], capsize=2, label=name
        )
    ax.set_yscale("log")
    ref = (lim or {}).get("observation")
    if ref:  # per-mode observation-limited bound: a short black bar over each group
        for j, v in enumerate(ref["per_mode"]):
            ax.hlines(v, j - 0.45, j + 0.45, color="k", lw=1.5, label="observation-limited bound" if j == 0 else None)
    ax.set_xticks(x, [rf"mode {j + 1} ($\omega$ = {omega[j]:g})" for j in range(n_modes)])
    tf = ctrls[names[0]]["final_time"]
    ax.set_ylabel(f"mean energy at t = {tf:g} [quanta]")
    ax.set_title(title + " (final occupancies, ± SE)", fontsize=10)
    ax.grid(alpha=0.3, axis="y", which="both")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, frameon=False)
    fig.tight_layout()
    paths.append(out_dir / f"final_modes_{tag}.png")
    save_figure(fig, paths[-1])
    return paths


def _what(out: dict) -> str:
    """What a comparison ran: "membrane, 16 modes (config four_mode_linear_fast)"."""
    omega = out.get("omega")
    label = plant_label(out.get("preset", "?"), len(omega) if isinstance(omega, list) else None)
    return f"{label} (config {out['config']})"


def _title(out: dict, task: dict) -> str:
    if out["coupling"] == "linear":
        return f"{_what(out)}, kick scale s = {task['scale']:g}"
    return _what(out)


def add_learned(cfg: ExperimentConfig, policy_run, out_dir=None, progress: bool = True, fmu_path=None) -> dict:
    """Add the learned-policy column to an existing comparison without rerunning the baselines.

    Runs the policy of ``policy_run`` on the comparison's own test set (same trajectories, steps,
    batch and test seed as stored in ``out_dir/comparison.json``, hence the same initial states and
    noise as every baseline there) for the task entry with the policy's kick scale, then rewrites
    comparison.json/.md and the figures.
    """
    out_dir = Path(out_dir) if out_dir else runs_root() / f"compare_{cfg.name}"
    out = _existing(cfg, out_dir)
    st = out["settings"]
    learned, pcfg = learned_controller(policy_run, cfg)
    learned.name = f"learned policy ({Path(policy_run).name})"  # several runs can stand side by side
    entry = _task_at(out, pcfg.action.scale, out_dir, " (the policy's)")
    fmu = fmu_for(cfg, st["batch"], fmu_path)
    t1 = time.perf_counter()
    r = rollout(
        pcfg,
        learned,
        st["trajectories"],
        st["steps"],
        st["batch"],
        seed=st["test_seed"],
        record_every=st["record_every"],
        fmu_path=fmu,
        progress=progress,
    )
    wall = time.perf_counter() - t1
    m = compute_metrics(r, pcfg, {"wall_time_s": round(wall, 1), "seed": st["test_seed"]})
    m.update(learned=True, key=f"policy:{policy_run}")
    m["information"] = _information(pcfg)
    runs = st.get("policy_run") or []
    st["policy_run"] = (runs if isinstance(runs, list) else [runs]) + [str(policy_run)]
    return _add_rows(out, entry, {learned.name: m}, out_dir, progress)


def add_learned_entries(cfg: ExperimentConfig, entries, out_dir=None, progress: bool = True, learned_from=None) -> dict:
    """Add rows of committed seed results (``entries`` of docs/results/learned_seeds.json, see
    :func:`learned_rows`; checked to be on the comparison's test set) to an existing comparison's
    task at the config's kick scale, without rerunning anything; rewrites the verdicts, JSON,
    Markdown and figures."""
    out_dir = Path(out_dir) if out_dir else runs_root() / f"compare_{cfg.name}"
    out = _existing(cfg, out_dir)
    st = out["settings"]
    entry = _task_at(out, cfg.action.scale, out_dir)
    rows = learned_rows(entries, cfg, st["trajectories"], st["steps"], path=learned_from)
    return _add_rows(out, entry, rows, out_dir, progress)


def _existing(cfg: ExperimentConfig, out_dir: Path) -> dict:
    path = out_dir / JSON
    if not path.is_file():
        raise CheckpointError(f"no comparison in {out_dir} (run `optocool compare {cfg.name}` first)")
    out = json.loads(path.read_text())
    if out.get("config") != cfg.name:
        raise CheckpointError(f"{path} compares {out.get('config')!r}, not {cfg.name!r}")
    return out


def _task_at(out: dict, scale: float, out_dir: Path, whose: str = "") -> dict:
    """The task of a loaded comparison with kick scale ``scale``."""
    entry = next((t for t in out["tasks"] if math.isclose(t["scale"], scale)), None)
    if entry is None:
        raise CheckpointError(f"{out_dir / JSON} has no task with kick scale {scale}{whose}")
    return entry


def _add_rows(out: dict, entry: dict, rows: dict, out_dir: Path, progress: bool) -> dict:
    """Put ``rows`` into a task of a loaded comparison, recompute its best baselines and verdicts,
    rewrite comparison.json, comparison.md and the figures."""
    entry["controllers"].update(rows)
    entry["best"] = {k: {"name": v[0], "E": v[1], "se": v[2]} for k, v in best_baselines(entry["controllers"]).items()}
    entry["verdicts"] = _verdicts(entry)
    write_file(out_dir / JSON, json.dumps(out, indent=1))
    replot(out_dir)
    if progress:
        print(f"{', '.join(rows)} added to {out_dir / MARKDOWN}")
    return out


def replot(out_dir) -> list[Path]:
    """Redraw the figures and comparison.md from ``out_dir/comparison.json``."""
    out_dir = Path(out_dir)
    out = json.loads((out_dir / JSON).read_text())
    if "limits" not in out:  # written before the limits existed: compute them from the named config
        try:
            out["limits"] = limits_or_reason(load_config(out["config"]))
        except ConfigError:
            out["limits"] = None
    paths = []
    for task in out["tasks"]:
        first = next(iter(task["controllers"].values()))
        n = first["n_modes"]
        task["figures"] = [
            p.name
            for p in _figures(task, n, out.get("omega", [1.0] * n), _title(out, task), out_dir, out.get("limits"))
        ]
        paths += [out_dir / f for f in task["figures"]]
    write_file(out_dir / MARKDOWN, markdown(out))
    return paths
