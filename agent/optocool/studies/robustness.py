"""The robustness study (issue 33): controllers built from a model that is wrong.

    optocool study robustness [--out DIR] [--budget B] [--tasks T ...] [--errors NAME ...]
                              [--policy TASK=RUN ...] [--list]

The FMU is the truth. Every model-based law (Kalman lookahead, LQG, switching LQG: the registry
specs that see the observation and read a model) is built on a perturbed model
(:class:`~optocool.controllers.model_error.ModelError`) and its free parameters are then tuned on
the true plant, as a physicist tunes gains in the lab. The errors (:func:`errors`):

- relative frequency errors delta in :data:`DELTAS`, a random sign per mode, :data:`DRAWS` draws per
  delta (seeded; each draw is reported: the sign pattern matters);
- couplings g_j and detection weights c_j off by :data:`WEIGHT_ERROR` (random signs, the same draws);
- the most weakly coupled mode missing from the model;
- the identified model (:class:`~optocool.controllers.identify.Identification`): fitted to an
  open-loop record of the FMU of T in :data:`~optocool.controllers.identify.RECORD_TIMES`
  [1/omega_1] (the physicist's honest strongest baseline: measure the plant, then build the law).

Tasks (:data:`TASKS`): the paper's four modes and the 8-mode rectangular membrane (the scaling
study's point ``linear_N8_rectangular``), both at a budget of the scaling study (:data:`BUDGETS`:
test set, tuning size). The exact model's point runs every observation-limited controller, the
model-free ones (no feedback, bang-bang, cold damping) included, and any learned policies
(``--policy TASK=RUN``, evaluated on the same test trajectories; a policy trained on the plant
itself never reads the model, so its row is the same at every error); the other points run the
model-based laws only (the cold-damping gain the switching law hands over to is the exact point's).

Per row: E(t = T) with its SE, and the time average over the settled window (the second half of
the test) with its SE (several times smaller; rankings 1 % apart need it), the share of hot
trajectories (their settled mean above 1 quantum per mode: a law that fails on a few
trajectories) and the mean over the others. The verdicts compare, per error, the learned median
against the best law built on that model and against the best baseline of any kind (model-free
included), on the settled mean: win / tie (within 2 combined SE) / loss.

Outputs: ``DIR/<task>/<error>/point.json`` (rows, the error's draw and the model's values, wall and
CPU seconds) and the compare's folder beside it; ``DIR/robustness.json`` (every row),
``DIR/robustness.md`` (a table per task) and ``DIR/robustness_vs_delta.png``. Resumable: a point
whose stamp (task config, budget, error) matches is not recomputed.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import time
from pathlib import Path

from optocool.config import ConfigError, ExperimentConfig
from optocool.controllers.identify import RECORD_TIMES, Identification
from optocool.controllers.model_error import ModelError
from optocool.loading import load_config
from optocool.studies.scaling import BASE_CONFIG, BUDGETS, compare_settings, point_config, select_points
from optocool.training.runfolder import write_file

JSON = "robustness.json"
MARKDOWN = "robustness.md"
FIGURE = "robustness_vs_delta.png"
POINT_FILE = "point.json"

#: relative frequency errors of the model (issue 33)
DELTAS = (0.0, 1e-3, 3e-3, 1e-2, 2e-2, 3e-2, 5e-2, 1e-1)
#: sign patterns per nonzero error
DRAWS = 3
#: relative error of the couplings and detection weights
WEIGHT_ERROR = 0.2
#: the model-based laws: built on the model, tuned on the plant
MODEL_BASED = ("kalman_lookahead", "lqg", "lqg_switching")
#: the model-free laws of the exact point (their rows hold at every error)
MODEL_FREE = ("no_feedback", "bang_bang", "cold_damping")
#: task name -> how to make its config at a budget
TASKS = {
    "four_mode": lambda budget: load_config(BASE_CONFIG, list(BUDGETS[budget]["overrides"])),
    "membrane_N8": lambda budget: point_config(select_points(["linear_N8_rectangular"])[0], budget),
}
ROW_KEYS = (
    "task",
    "error",
    "kind",
    "delta",
    "draw",
    "controller",
    "key",
    "model_based",
    "learned",
    "E_final",
    "E_final_se",
    "E_steady",
    "E_steady_se",
    "hot_share",
    "cold_mean",
    "params",
    "edges",
    "seeds",
)


def errors() -> dict[str, ModelError | Identification]:
    """Every model error of the study by name, the exact model first."""
    out = {"exact": ModelError()}
    for d in DELTAS[1:]:
        for k in range(DRAWS):
            out[f"delta{d:g}_d{k}"] = ModelError(delta=d, draw=k)
    for k in range(DRAWS):
        out[f"weights{WEIGHT_ERROR:g}_d{k}"] = ModelError(coupling=WEIGHT_ERROR, detect=WEIGHT_ERROR, draw=k)
    out["missing1"] = ModelError(missing=1)
    for t in RECORD_TIMES:
        out[f"identified_T{t:g}"] = Identification(time=t)
    return out


def kind(e: ModelError | Identification) -> str:
    if isinstance(e, Identification):
        return "identified"
    return "exact" if e.exact else "missing" if e.missing else "weights" if e.coupling or e.detect else "delta"


def select(names, table: dict, what: str) -> list[str]:
    if not names:
        return list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(f"--{what} {' '.join(unknown)}: unknown; choose from {', '.join(table)}")
    return [n for n in table if n in names]


def _budget_cfg(task: str, budget: str) -> ExperimentConfig:
    if budget not in BUDGETS:
        raise ConfigError(f"--budget {budget!r}: must be one of {', '.join(BUDGETS)}")
    return TASKS[task](budget)


def _row(task, name, err, key, m, learned=False, seeds=()) -> dict:
    st = m.get("steady") or {}
    return {
        "task": task,
        "error": name,
        "kind": kind(err),
        "delta": err.delta,
        "draw": err.draw if not err.exact else None,
        "controller": m["controller"],
        "key": key,
        "model_based": key in MODEL_BASED,
        "learned": learned,
        "E_final": m["final"]["total"],
        "E_final_se": m["final"]["total_se"],
        "E_steady": st.get("mean"),
        "E_steady_se": st.get("se"),
        "hot_share": st.get("hot_share"),
        "cold_mean": st.get("cold_mean"),
        "params": m.get("params", {}),
        "edges": None,
        "seeds": list(seeds),
    }


def point_rows(task: str, name: str, err: ModelError, comparison: dict) -> list[dict]:
    """The rows of one point from its comparison (the learned policies pooled into one row: the
    median seed's numbers, every seed's E_steady in ``seeds``)."""
    entry = comparison["tasks"][0]
    rows, learned = [], []
    for m in entry["controllers"].values():
        key = m.get("key", "")
        if m.get("learned"):
            learned.append(m)
            continue
        r = _row(task, name, err, key, m)
        r["edges"] = (entry["tuning"].get(key) or {}).get("edges") or None
        rows.append(r)
    if learned:
        learned.sort(key=lambda m: (m.get("steady") or {}).get("mean", m["final"]["total"]))
        med = learned[(len(learned) - 1) // 2]
        seeds = [(m.get("steady") or {}).get("mean", m["final"]["total"]) for m in learned]
        r = _row(task, name, err, "learned", med, learned=True, seeds=seeds)
        r["controller"] = f"learned ({len(learned)} run{'s' if len(learned) > 1 else ''}, median)"
        rows.append(r)
    return rows


def _stamp(task: str, name: str, err: ModelError, budget: str, cfg: ExperimentConfig, policies) -> dict:
    return {
        "task": task,
        "error": name,
        "model_error": err.to_dict(),
        "budget": budget,
        "config": cfg.to_dict(),
        "policies": [str(p) for p in policies],
    }


def _read(path: Path) -> dict:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    ok = isinstance(rec, dict) and isinstance(rec.get("rows"), list) and isinstance(rec.get("stamp"), dict)
    return rec if ok and all(isinstance(r, dict) and set(ROW_KEYS) <= set(r) for r in rec["rows"]) else {}


def _same(old: dict, new: dict, cfg: ExperimentConfig) -> bool:
    """The scaling study's rule (:func:`~optocool.studies.scaling.same_stamp`): the same point and
    budget, and a config with the same resolved settings (name and worker counts aside)."""
    from optocool.studies.scaling import same_stamp

    def as_point(s: dict) -> dict:
        keys = ("task", "error", "model_error", "policies")
        return {"point": {k: s.get(k) for k in keys}, "budget": s.get("budget"), "seeds": [], "config": s.get("config")}

    return same_stamp(as_point(old), as_point(new), cfg)


def run_point(task: str, name: str, err: ModelError, out: Path, budget: str, reference: dict | None, policies=(),
              progress: bool = True) -> dict:  # fmt: skip
    """One (task, error) point: the compare of its controllers on the true plant with laws built on the
    model; its point.json. ``reference``: the exact point's record (its tuned cold-damping gain)."""
    from optocool.studies.compare import compare
    from optocool.studies.sweep import cpu_seconds

    cfg = _budget_cfg(task, budget)
    pdir = out / task / name
    stamp = _stamp(task, name, err, budget, cfg, policies if err.exact else ())
    old = _read(pdir / POINT_FILE)
    if old and _same(old["stamp"], stamp, cfg):
        return old
    t0, c0 = time.perf_counter(), cpu_seconds()
    model = err.fitted(cfg) if isinstance(err, Identification) else err  # the lab's measurement first
    if err.exact:
        only = [*MODEL_FREE, *MODEL_BASED]
        fixed = {}
    else:
        only = list(MODEL_BASED)
        gain = (reference or {}).get("tuned", {}).get("cold_damping")
        fixed = {"cold_damping": gain} if gain else {}
    comparison = compare(
        cfg,
        policy_run=list(policies) if err.exact and policies else None,
        out_dir=pdir / "compare",
        only=only,
        fixed=fixed,
        model=model,
        progress=progress,
        label=f"robustness point {task}/{name} ({cfg.plant_label})",  # the bar names the point, not the config
        figures=False,
        **compare_settings(cfg, budget),
    )
    entry = comparison["tasks"][0]
    rec = {
        "stamp": stamp,
        "name": f"{task}/{name}",
        "describe": err.describe(),
        "model_error": comparison["model"],
        "rows": point_rows(task, name, err, comparison),
        "tuned": {k: v.get("best") for k, v in entry["tuning"].items() if isinstance(v, dict)},
        "wall_time_s": round(time.perf_counter() - t0, 1),
        "cpu_s": round(cpu_seconds() - c0, 1),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    pdir.mkdir(parents=True, exist_ok=True)
    write_file(pdir / POINT_FILE, json.dumps(rec, indent=1) + "\n")
    return rec


def parse_policies(items) -> dict[str, list[str]]:
    """``TASK=RUN`` items -> {task: [run, ...]} (ConfigError, one line, for a bad item)."""
    out: dict[str, list[str]] = {}
    for it in items or ():
        task, sep, run = str(it).partition("=")
        if not sep or task not in TASKS or not run:
            raise ConfigError(f"--policy {it!r}: must be TASK=RUN with TASK one of {', '.join(TASKS)}")
        if not Path(run).exists():
            raise ConfigError(f"--policy {it!r}: no run folder or checkpoint {run}")
        out.setdefault(task, []).append(run)
    return out


def robustness(out=None, budget: str = "standard", tasks=None, names=None, policies=None, progress: bool = True,
               figures: bool = True) -> dict:  # fmt: skip
    """Run (or resume) the study; rewrite robustness.json/.md and the figure from every finished
    point. One study per ``out`` (a lock). Returns {rows, points}."""
    from optocool.training.runfolder import RunFolderError, RunLock, runs_root

    if budget not in BUDGETS:
        raise ConfigError(f"--budget {budget!r}: must be one of {', '.join(BUDGETS)}")
    table = errors()
    todo_tasks = select(tasks, TASKS, "tasks")
    todo = select(names, table, "errors")
    if "exact" not in todo:
        todo = ["exact", *todo]  # the reference every other point needs
    pol = parse_policies(policies) if not isinstance(policies, dict) else policies
    out = Path(out) if out else runs_root() / f"robustness_{budget}"
    lock = RunLock(out)
    try:
        lock.acquire()
    except RunFolderError as e:
        raise ConfigError(f"--out {out}: {e}") from None
    try:
        n = len(todo_tasks) * len(todo)
        if progress:
            print(f"robustness: {budget} budget, {len(todo_tasks)} task(s) x {len(todo)} model(s) = {n} point(s)")
        k = 0
        for task in todo_tasks:
            ref = None
            for name in todo:
                k += 1
                if progress:
                    print(f"robustness: point {k}/{n} {task}/{name} ({table[name].describe()})", flush=True)
                rec = run_point(task, name, table[name], out, budget, ref, pol.get(task, ()), progress)
                if name == "exact":
                    ref = rec
                write_results(out, figures=figures)
        return write_results(out, figures=figures)
    finally:
        lock.release()


def finished(out: Path) -> dict[str, dict]:
    """The point records in ``out`` by 'task/error', in the study's order."""
    recs = {}
    for task in TASKS:
        for name in errors():
            rec = _read(out / task / name / POINT_FILE)
            if rec:
                recs[f"{task}/{name}"] = rec
    return recs


def verdicts(rows: list[dict]) -> list[dict]:
    """Per (task, error): the learned median against the best model-built law at that error and
    against the best baseline of any kind (the model-free rows of the exact point count at every
    error), on the settled mean (win / tie / loss, tie = within 2 combined SE)."""
    from optocool.studies.compare import verdict

    out = []
    for task in TASKS:
        mine = [r for r in rows if r["task"] == task]
        learned = next((r for r in mine if r["learned"]), None)
        free = [r for r in mine if r["error"] == "exact" and r["key"] in MODEL_FREE and r["key"] != "no_feedback"]
        for name in dict.fromkeys(r["error"] for r in mine):
            built = [r for r in mine if r["error"] == name and r["model_based"] and r["E_steady"] is not None]
            if not built:
                continue
            best_built = min(built, key=lambda r: r["E_steady"])
            best_any = min([best_built, *free], key=lambda r: r["E_steady"])
            v = {"task": task, "error": name, "best_model_based": best_built["controller"],
                 "best_model_based_E": best_built["E_steady"], "best_any": best_any["controller"],
                 "best_any_E": best_any["E_steady"]}  # fmt: skip
            if learned is not None and learned["E_steady"] is not None:
                e, se = learned["E_steady"], learned["E_steady_se"]
                v["learned_E"] = e
                v["vs_model_based"] = verdict(e, se, best_built["E_steady"], best_built["E_steady_se"])
                v["vs_any"] = verdict(e, se, best_any["E_steady"], best_any["E_steady_se"])
                v["every_seed_below_model_based"] = all(x < best_built["E_steady"] for x in learned["seeds"])
            out.append(v)
    return out


def write_results(out: Path, figures: bool = True) -> dict:
    """robustness.json, robustness.md (and the figure) from the finished points in ``out``."""
    from optocool.files import write_files

    recs = finished(out)
    rows = [r for rec in recs.values() for r in rec["rows"]]
    write_files(
        {
            out / JSON: json.dumps({"rows": rows, "verdicts": verdicts(rows)}, indent=1) + "\n",
            out / MARKDOWN: markdown(rows, recs),
        }
    )
    if figures and rows:
        plot(rows, out)
    return {"rows": rows, "points": recs}


def _pm(x, se) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.4g} ± {se:.2g}" if se is not None and math.isfinite(se) else f"{x:.4g}"


def markdown(rows: list[dict], recs: dict) -> str:
    """A table per task: one row per (error, controller), then the verdicts."""
    lines = [
        "# Robustness: controllers built from a wrong model (optocool study robustness)",
        "",
        "The FMU is the truth; the model-based laws are built on the perturbed model and tuned on the",
        "plant. E_steady: the mean total energy over the settled window (second half of the test) ±",
        "SE; hot: the share of trajectories whose settled mean exceeds 1 quantum per mode.",
        "",
    ]
    for task in TASKS:
        mine = [r for r in rows if r["task"] == task]
        if not mine:
            continue
        lines += [f"## {task}", "", "| model | controller | E(T) | E_steady | hot | mean of the others |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for r in mine:
            rec = recs.get(f"{task}/{r['error']}", {})
            hot = "-" if r["hot_share"] is None else f"{100 * r['hot_share']:.1f} %"
            lines.append(
                f"| {rec.get('describe', r['error'])} | {r['controller']} | {_pm(r['E_final'], r['E_final_se'])} | "
                f"{_pm(r['E_steady'], r['E_steady_se'])} | {hot} | {_pm(r['cold_mean'], None)} |"
            )
        lines.append("")
    vs = verdicts(rows)
    if vs:
        lines += ["## Verdicts (settled mean; learned median vs the best law built on that model / the best of any kind)",
                  "", "| task | model | best model-built | E | best of any kind | E | learned | vs model-built | vs any |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for v in vs:
            lines.append(
                f"| {v['task']} | {v['error']} | {v['best_model_based']} | {v['best_model_based_E']:.4g} | "
                f"{v['best_any']} | {v['best_any_E']:.4g} | {_pm(v.get('learned_E'), None)} | "
                f"{v.get('vs_model_based', '-')} | {v.get('vs_any', '-')} |"
            )
        lines.append("")
    cpu = sum(rec.get("cpu_s") or 0 for rec in recs.values())
    lines.append(f"{len(recs)} point(s), {cpu / 3600:.2f} CPU h (this process's CPU seconds per point, point.json).")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], out: Path) -> list[Path]:
    """E_steady against delta per model-based law (every draw a marker, the draws' median a line),
    the model-free and learned rows and the best law on each identified model as horizontal lines; one panel per task (log-log, delta = 0 at
    the left edge)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(r["task"] == t for r in rows)]
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        mine = [r for r in rows if r["task"] == task and r["E_steady"] is not None]
        deltas = sorted({r["delta"] for r in mine if r["kind"] in ("delta", "exact") and r["delta"] > 0})
        x0 = (deltas[0] / 3) if deltas else 1e-4
        for key in MODEL_BASED:
            pts = [r for r in mine if r["key"] == key and r["kind"] in ("delta", "exact")]
            if not pts:
                continue
            xs = [r["delta"] or x0 for r in pts]
            line = ax.plot(xs, [r["E_steady"] for r in pts], "o", ms=4, alpha=0.6)[0]
            med = []
            for d in sorted({r["delta"] for r in pts}):
                med.append((d or x0, statistics.median(r["E_steady"] for r in pts if r["delta"] == d)))
            ax.plot(*zip(*med), "-", color=line.get_color(), label=pts[0]["controller"].split(" rho")[0])
        for name in dict.fromkeys(r["error"] for r in mine if r["kind"] == "identified"):
            best = min((r for r in mine if r["error"] == name and r["model_based"]), key=lambda r: r["E_steady"])
            ax.axhline(best["E_steady"], ls="-.", lw=1.0, color="tab:purple")
            ax.annotate(f"best law, {name.replace('_', ' ')}", (x0, best["E_steady"]), fontsize=7, va="top")
        for r in mine:
            if r["error"] == "exact" and (r["key"] in MODEL_FREE[1:] or r["learned"]):
                ax.axhline(
                    r["E_steady"], ls="--" if r["learned"] else ":", lw=1.2, color="k" if r["learned"] else "0.5"
                )
                ax.annotate(r["controller"][:28], (x0, r["E_steady"]), fontsize=7, va="bottom")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("relative frequency error of the model δ (leftmost: exact)")
        ax.set_ylabel("settled mean energy [quanta]")
        ax.set_title(task)
        ax.legend(fontsize=7)
    fig.tight_layout()
    from optocool.studies.plots import save_figure

    return [save_figure(fig, out / FIGURE, dpi=120)]  # atomic: a full disk is one line naming it
