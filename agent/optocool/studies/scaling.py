"""The scaling study (issue 26): cooling N membrane modes from one drive and one detected signal.

    optocool study scaling [--out DIR] [--address ADDR] [--seeds S ...] [--points NAME ...]
                           [--budget smoke|full]

The grid (:func:`grid`, data: one dict per point with ``coupling``, ``N``, ``membrane``
(``rectangular``: aspect :data:`RECT_ASPECT`, degeneracies split; ``square``: aspect 1, dark modes),
``observation``, ``imprecision`` S and ``backaction`` S_F), in three parts (:data:`PARTS`):

- linear coupling, noiseless (``policy.observation = "collective"``: Q, Qdot): N in {1, 2, 4, 8, 16,
  32} rectangular, and the square membrane at N = 8 and 16;
- detector noise (``policy.observation = "signal"``, y = Q + sqrt(S/dt) xi): N = 4 and 16, S in
  :data:`IMPRECISIONS` (negligible to estimation-dominated), plus one quantum-limited point
  (``measurement_strength`` :data:`QUANTUM_STRENGTH`: S S_F = 1/4);
- quadratic coupling (membrane in the middle, cross terms): N in {1, 2, 4, 8}.

A point's config is the fast training recipe (:data:`BASE_CONFIG`) with ``--set``-style overrides
(:func:`point_overrides`: the membrane preset, its modes, aspect and coupling, the observation and
detector) plus the budget's (:data:`BUDGETS`: training epochs, test set, tuning size). Per point:

- bounds: :func:`optocool.controllers.limits.limits` (full state; the task's observation; linear
  only, else null);
- baselines: :func:`optocool.studies.compare.compare` (tuned on the training seed, every controller
  on the same test trajectories; resumes from its partial.json) in ``DIR/points/<point>/compare``;
- learned: :func:`optocool.studies.sweep.sweep` (Ray; one trial per seed, resumable, ``--address``
  for a cluster) in ``DIR/points/<point>/learned``, evaluated on the same test set (the point's
  ``eval.*`` settings are the compare's).

``DIR/points/<point>/point.json`` holds a finished point's rows and its wall times, stamped with its
config, budget and seeds: a re-run with the same stamp reuses it (nothing recomputed).

Outputs: ``DIR/scaling.json``, a list of rows, one per (point, controller), with exactly the keys
of :data:`ROW_KEYS` (``seeds``: the learned row's per-seed E_final, [] for the baselines;
``per_mode``: the final per-mode energies, of the median seed for the learned row) and the
controller names of :data:`CONTROLLERS`: the registry's controllers mapped by :data:`REGISTRY`
(``LQG`` = the best of the quantised observation-limited LQ laws, ``LQR oracle`` = the best of the
quantised full-state LQR laws; the continuous-drive variants are not the real actuator and are not
rows); ``DIR/scaling.md``, a table per part with learned vs the best baseline seeing the same
information (win / tie / loss, tie = within 2 combined SE: :func:`optocool.studies.compare.verdict`);
``DIR/scaling_vs_N.png``, E_total vs N per controller with the bounds (log y).

The points run one after the other (a point's seeds run side by side on Ray).
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from optocool.config import ConfigError, ExperimentConfig
from optocool.loading import load_config, toml_value
from optocool.training.runfolder import write_file

JSON = "scaling.json"
MARKDOWN = "scaling.md"
FIGURE = "scaling_vs_N.png"
POINT_FILE = "point.json"

#: the training recipe every point starts from (issue 25's fast four-mode recipe)
BASE_CONFIG = "four_mode_linear_fast"
#: aspect ratio Lx/Ly of the "rectangular" membrane: no exact or near degeneracy among its 32
#: lowest modes (sqrt(2) has near-coincidences m^2 + 2 n^2 from N = 16 on)
RECT_ASPECT = 1.1
LINEAR_N = (1, 2, 4, 8, 16, 32)
SQUARE_N = (8, 16)
NOISE_N = (4, 16)
#: detector imprecision S [quanta / omega_1]: at N = 4 the LQG bound's estimation share goes from
#: 0.169 of 0.288 (S = 1e-4, as noiseless) to 0.61 of 0.66 (S = 1)
IMPRECISIONS = (1e-4, 1e-2, 1e-1, 1.0)
#: measurement strength k of the quantum-limited point (S = 1/(8k) = 2.5, S_F = 2k = 0.1): near the
#: strength that minimises the LQG bound, at N = 4 (2.47 quanta) and N = 16 (15.6) alike (k on 13
#: log-spaced values in [1e-3, 10]: the minimum at k = 0.046 for both; k = 1.25 gives 40 at N = 16)
QUANTUM_STRENGTH = 0.05
QUADRATIC_N = (1, 2, 4, 8)
PARTS = ("linear, noiseless", "detector noise", "quadratic coupling")

CONTROLLERS = ("no feedback", "bang-bang", "cold damping", "LQG", "LQR oracle", "learned")
#: study name -> the registry keys it takes the best of (optocool.controllers.registry)
REGISTRY = {
    "no feedback": ("no_feedback",),
    "bang-bang": ("bang_bang",),
    "cold damping": ("cold_damping",),
    "LQG": ("lqg", "lqg_switching", "kalman_lookahead"),
    "LQR oracle": ("lqr", "lqr_switching"),
}
#: the controllers that see the full state (the others see the observation)
FULL_STATE = ("LQR oracle",)
ROW_KEYS = (
    "coupling",
    "N",
    "membrane",
    "observation",
    "imprecision",
    "backaction",
    "controller",
    "E_final",
    "E_final_se",
    "seeds",
    "per_mode",
    "bound_full",
    "bound_observed",
)
POINT_KEYS = ROW_KEYS[:6]

#: per budget: config overrides of every point, the compare's sizes and registry keys, default seeds
BUDGETS: dict[str, dict] = {
    "full": {
        "overrides": (),
        "compare": {},
        "only": (
            "no_feedback",
            "bang_bang",
            "cold_damping",
            "kalman_lookahead",
            "lqg",
            "lqg_switching",
            "lqr",
            "lqr_switching",
        ),
        "seeds": (0, 1, 2),
    },
    "smoke": {
        "overrides": (
            "train.epochs=4",
            "train.validate_every=0",
            "eval.trajectories=200",
            "eval.steps=4000",
            "eval.batch=200",
        ),
        "compare": {"tune_trajectories": 200, "tune_time": 150.0},
        "only": ("no_feedback", "bang_bang", "cold_damping", "lqg", "lqr"),
        "seeds": (0,),
    },
    "tiny": {  # the test suite's end-to-end point
        "overrides": (
            "train.epochs=1",
            "train.batch=20",
            "train.steps=200",
            "train.validate_every=0",
            "ppo.minibatch=256",
            "eval.trajectories=20",
            "eval.steps=400",
            "eval.batch=20",
            "eval.workers=1",
        ),
        "compare": {"tune_trajectories": 20, "tune_time": 20.0, "workers": 1},
        "only": ("no_feedback", "bang_bang", "cold_damping", "lqg", "lqr"),
        "seeds": (0,),
    },
}


# ----------------------------------------------------------------------------- the grid
def _point(coupling, n, membrane="rectangular", observation="collective", imprecision=0.0, backaction=0.0) -> dict:
    return {
        "coupling": coupling,
        "N": n,
        "membrane": membrane,
        "observation": observation,
        "imprecision": float(imprecision),
        "backaction": float(backaction),
    }


def grid() -> list[dict]:
    """Every point of the study (the issue's grid), as data."""
    from optocool_plant.params import quantum_limited_detector

    pts = [_point("linear", n) for n in LINEAR_N]
    pts += [_point("linear", n, "square") for n in SQUARE_N]
    for n in NOISE_N:
        pts += [_point("linear", n, observation="signal", imprecision=s) for s in IMPRECISIONS]
        s, s_f = quantum_limited_detector(QUANTUM_STRENGTH)
        pts.append(_point("linear", n, observation="signal", imprecision=s, backaction=s_f))
    pts += [_point("quadratic", n) for n in QUADRATIC_N]
    return pts


def part(point: dict) -> str:
    """The study part of a point (:data:`PARTS`)."""
    if point["coupling"] == "quadratic":
        return PARTS[2]
    return PARTS[1] if point["observation"] == "signal" else PARTS[0]


def point_name(point: dict) -> str:
    """``linear_N4_rectangular``, ``linear_N4_rectangular_signal_S0.01``, ``..._SF0.1``."""
    name = f"{point['coupling']}_N{point['N']}_{point['membrane']}"
    if point["observation"] != "collective":
        name += f"_{point['observation']}_S{point['imprecision']:g}"
    if point["backaction"]:
        name += f"_SF{point['backaction']:g}"
    return name


def select_points(names=None) -> list[dict]:
    """The grid's points named (all of them for None), in grid order; ConfigError for an unknown name."""
    pts = grid()
    if not names:
        return pts
    known = {point_name(p): p for p in pts}
    bad = [n for n in names if n not in known]
    if bad:
        raise ConfigError(f"--points: unknown point(s) {', '.join(bad)}; the grid: {', '.join(known)}")
    want = set(names)
    return [p for p in pts if point_name(p) in want]


def point_overrides(point: dict) -> list[str]:
    """The ``--set`` overrides that turn :data:`BASE_CONFIG` into the point's task."""
    aspect = 1.0 if point["membrane"] == "square" else RECT_ASPECT
    out = [
        'plant.preset="membrane"',
        f"plant.modes={int(point['N'])}",
        f"plant.membrane={{aspect = {toml_value(float(aspect))}, coupling = {toml_value(point['coupling'])}}}",
        f"policy.observation={toml_value(point['observation'])}",
    ]
    if point["imprecision"]:
        out.append(f"plant.imprecision={toml_value(float(point['imprecision']))}")
    if point["backaction"]:
        out.append(f"plant.backaction={toml_value(float(point['backaction']))}")
    return out


def _budget(budget: str) -> dict:
    if budget not in BUDGETS:
        raise ConfigError(f"--budget {budget!r}: must be one of {', '.join(BUDGETS)}")
    return BUDGETS[budget]


def budget_overrides(point: dict, budget: str) -> list[str]:
    """The point's overrides and the budget's (without the training seed)."""
    return [*point_overrides(point), *_budget(budget)["overrides"]]


def point_config(point: dict, budget: str = "full") -> ExperimentConfig:
    """The point's ExperimentConfig (the compare's task; the sweep adds ``train.seed``)."""
    return load_config(BASE_CONFIG, budget_overrides(point, budget))


# ----------------------------------------------------------------------------- the computations
def compute_bounds(cfg: ExperimentConfig) -> dict:
    """The bounds of ``optocool limits`` (or the reason there are none)."""
    from optocool.controllers.limits import limits_or_reason

    return limits_or_reason(cfg)


def compute_baselines(cfg: ExperimentConfig, out_dir: Path, budget: str, progress: bool) -> dict:
    """The registry compare of the point (tuning + the budget's controllers on the test set)."""
    from optocool.studies.compare import compare

    b = _budget(budget)
    only = [k for k in b["only"] if k in row_keys(cfg.plant.coupling)]
    return compare(cfg, out_dir=out_dir, only=only, progress=progress, **b["compare"])


def row_keys(coupling: str) -> set[str]:
    """The registry keys that become rows for this coupling (no LQG row for quadratic coupling:
    its Kalman + energy descent is no LQ law)."""
    return {k for name, keys in REGISTRY.items() if coupling == "linear" or name != "LQG" for k in keys}


_RAY: dict = {}


def compute_learned(point: dict, budget: str, seeds, out_dir: Path, address, num_cpus, progress: bool) -> list[dict]:
    """Train and test the recipe on the point, one Ray trial per seed (optocool sweep; resumes):
    [{seed, E_final, E_final_se, per_mode}] of the finished trials."""
    from optocool.studies.sweep import start_ray, sweep

    if not _RAY:  # one Ray for the whole study (sweep uses the connected one and leaves it running)
        ray, started = start_ray(address, num_cpus)
        _RAY.update(ray=ray, started=started)
    res = sweep(
        BASE_CONFIG,
        seeds,
        overrides=budget_overrides(point, budget),
        out=out_dir,
        progress=progress,
        run_figures=False,
    )
    out = []
    for t in res["trials"]:
        if t["status"] != "done":
            continue
        m = json.loads((Path(out_dir) / t["run_dir"] / "metrics.json").read_text())
        out.append(
            {
                "seed": t["seed"],
                "E_final": t["E_final"],
                "E_final_se": t["E_final_se"],
                "per_mode": m["final"]["per_mode"],
            }
        )
    return out


def _disconnect() -> None:
    if _RAY.pop("started", False):
        _RAY.pop("ray").shutdown()
    _RAY.clear()


# ----------------------------------------------------------------------------- rows and verdicts
def _bounds(lim: dict) -> tuple[float | None, float | None]:
    full = (lim.get("full_state") or {}).get("total")
    obs = (lim.get("observation") or {}).get("total")
    return full, obs


def point_rows(point: dict, lim: dict, comparison: dict, learned: list[dict]) -> list[dict]:
    """The rows of one point (:data:`ROW_KEYS`, :data:`CONTROLLERS` order) from its bounds, its
    comparison dict and its learned trials; a controller the point does not have is no row."""
    full, obs = _bounds(lim)
    by_key = {}
    for m in comparison["tasks"][0]["controllers"].values():
        if m.get("key"):
            by_key[m["key"]] = m
    base = {k: point[k] for k in POINT_KEYS}
    rows = []

    def row(name, e, se, per_mode, seeds=()):
        rows.append(
            {
                **base,
                "controller": name,
                "E_final": float(e),
                "E_final_se": float(se),
                "seeds": [float(x) for x in seeds],
                "per_mode": [float(x) for x in per_mode],
                "bound_full": full,
                "bound_observed": obs,
            }
        )

    for name, keys in REGISTRY.items():
        found = [by_key[k] for k in keys if k in by_key and k in row_keys(point["coupling"])]
        if found:
            m = min(found, key=lambda m: m["final"]["total"])
            row(name, m["final"]["total"], m["final"]["total_se"], m["final"]["per_mode"])
    if learned:
        es = [x["E_final"] for x in learned]
        med = statistics.median(es)
        mid = min(learned, key=lambda x: abs(x["E_final"] - med))
        row("learned", med, mid["E_final_se"], mid["per_mode"], seeds=es)
    return rows


def verdict_of(rows: list[dict]) -> dict | None:
    """Learned (median seed) vs the best baseline seeing the same information (the observation):
    {against, best, best_se, verdict, per_seed} or None without a learned row."""
    from optocool.studies.compare import verdict

    learned = next((r for r in rows if r["controller"] == "learned"), None)
    same = [r for r in rows if r["controller"] not in ("learned", *FULL_STATE)]
    if learned is None or not same:
        return None
    b = min(same, key=lambda r: r["E_final"])
    se = learned["E_final_se"]
    return {
        "against": b["controller"],
        "best": b["E_final"],
        "best_se": b["E_final_se"],
        "verdict": verdict(learned["E_final"], se, b["E_final"], b["E_final_se"]),
        "per_seed": [verdict(e, se, b["E_final"], b["E_final_se"]) for e in learned["seeds"]],
    }


# ----------------------------------------------------------------------------- the study
def _stamp(point: dict, budget: str, seeds) -> dict:
    return {"point": point, "config": point_config(point, budget).to_dict(), "budget": budget, "seeds": list(seeds)}


def run_point(point: dict, out: Path, budget: str, seeds, address=None, num_cpus=None, progress=True) -> dict:
    """One point: bounds, baselines, learned; its point.json (rows, wall times). Reused when done
    with the same stamp and every seed finished; otherwise run again (the compare and the sweep
    then resume: only what is missing is computed)."""
    pdir = out / "points" / point_name(point)
    stamp = _stamp(point, budget, seeds)
    try:
        old = json.loads((pdir / POINT_FILE).read_text())
    except (OSError, ValueError):
        old = {}
    if old.get("stamp") == json.loads(json.dumps(stamp)) and old.get("learned_done") == len(seeds):
        return old  # finished: every seed trained and tested (a failed seed is tried again)
    cfg = point_config(point, budget)
    wall = {}
    t0 = time.perf_counter()
    lim = compute_bounds(cfg)
    wall["bounds"] = round(time.perf_counter() - t0, 2)
    t1 = time.perf_counter()
    comparison = compute_baselines(cfg, pdir / "compare", budget, progress)
    wall["baselines"] = round(time.perf_counter() - t1, 1)
    t2 = time.perf_counter()
    learned = compute_learned(point, budget, list(seeds), pdir / "learned", address, num_cpus, progress)
    wall["learned"] = round(time.perf_counter() - t2, 1)
    wall["total"] = round(time.perf_counter() - t0, 1)
    rec = {
        "stamp": stamp,
        "name": point_name(point),
        "rows": point_rows(point, lim, comparison, learned),
        "learned_done": len(learned),
        "dark_modes": (lim.get("dark_modes") or {}).get("dark"),
        "wall_time_s": wall,
    }
    pdir.mkdir(parents=True, exist_ok=True)
    write_file(pdir / POINT_FILE, json.dumps(rec, indent=1) + "\n")
    return rec


def _finished(out: Path, budget: str) -> dict[str, dict]:
    """The point.json records of this budget in ``out/points`` (any seeds), by name, in grid order."""
    recs = {}
    for p in grid():
        try:
            rec = json.loads((out / "points" / point_name(p) / POINT_FILE).read_text())
        except (OSError, ValueError):
            continue
        if rec.get("stamp", {}).get("budget") == budget:
            recs[point_name(p)] = rec
    return recs


def scaling(
    out=None,
    seeds=None,
    points=None,
    budget: str = "full",
    address: str | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
    figures: bool = True,
) -> dict:
    """Run (or resume) the study on the named points (default all); rewrite scaling.json/.md and
    the figure from every finished point in ``out``. Returns {rows, points}."""
    from optocool.training.runfolder import runs_root

    b = _budget(budget)
    out = Path(out) if out else runs_root() / f"scaling_{budget}"
    seeds = [int(s) for s in (b["seeds"] if seeds is None else seeds)]
    todo = select_points(points)
    out.mkdir(parents=True, exist_ok=True)
    try:
        for k, p in enumerate(todo, 1):
            if progress:
                print(f"scaling: point {k}/{len(todo)} {point_name(p)} ({budget} budget)", flush=True)
            rec = run_point(p, out, budget, seeds, address, num_cpus, progress)
            write_results(out, budget, seeds, figures=figures)
            if progress:
                print(f"scaling: {rec['name']} done in {rec['wall_time_s']['total']:.0f} s", flush=True)
    finally:
        _disconnect()
    return write_results(out, budget, seeds, figures=figures)


def write_results(out: Path, budget: str, seeds, figures: bool = True) -> dict:
    """scaling.json, scaling.md (and the figure) from the points in ``out`` finished with ``budget``
    (another budget's points stay out of the tables)."""
    recs = _finished(out, budget)
    rows = [r for rec in recs.values() for r in rec["rows"]]
    files = {out / JSON: json.dumps(rows, indent=1) + "\n", out / MARKDOWN: markdown(rows, recs, budget, seeds)}
    from optocool.files import write_files

    write_files(files)
    if figures and rows:
        plot(rows, out)
    return {"rows": rows, "points": recs}


# ----------------------------------------------------------------------------- Markdown and figure
def _group(rows: list[dict]) -> dict[str, list[dict]]:
    pts: dict[str, list[dict]] = {}
    for r in rows:
        pts.setdefault(point_name(r), []).append(r)
    return pts


def _cell(r: dict | None) -> str:
    from optocool.studies.report import pm

    if r is None:
        return "-"
    if r["controller"] == "learned" and len(r["seeds"]) > 1:
        return f"{r['E_final']:.4g} [{min(r['seeds']):.4g}, {max(r['seeds']):.4g}]"
    return pm(r["E_final"], r["E_final_se"])


def _num(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def markdown(rows: list[dict], recs: dict, budget: str, seeds) -> str:
    """The tables of scaling.md: one per study part, one line per point."""
    lines = [
        "# Scaling study: N membrane modes, one drive, one detected signal",
        "",
        f"Budget: **{budget}**"
        + (" (a smoke test of the machinery: trainings of a few epochs, a small test set; it says "
           "nothing about the trends)" if budget != "full" else "")
        + f"; training seeds {', '.join(map(str, seeds))}. E = mean total energy [quanta] at the test's "
        "final time ± SE (learned: median [min, max] over seeds); bounds from `optocool limits` "
        "(free drive; linear only). Verdict: learned (median seed) against the best baseline seeing the "
        "same information (the observation; the LQR oracle sees the full state and is not the "
        "yardstick): tie = within 2 combined SE (per seed in brackets).",
        "",
    ]  # fmt: skip
    pts = _group(rows)
    for part_name in PARTS:
        group = {n: rs for n, rs in pts.items() if part(rs[0]) == part_name}
        if not group:
            continue
        cols = ["N", "membrane", "S", "S_F", *CONTROLLERS, "bound full", "bound observed", "verdict", "wall [s]"]
        lines += [f"## {part_name}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for name, rs in group.items():
            by = {r["controller"]: r for r in rs}
            r0 = rs[0]
            v = verdict_of(rs)
            vtxt = "-"
            if v:
                per = ", ".join(f"{v['per_seed'].count(k)} {k}" for k in ("win", "tie", "loss") if k in v["per_seed"])
                vtxt = f"{v['verdict']} vs {v['against']} ({per})"
            wall = (recs.get(name) or {}).get("wall_time_s", {}).get("total")
            cells = [
                str(r0["N"]),
                r0["membrane"],
                f"{r0['imprecision']:g}",
                f"{r0['backaction']:g}",
                *(_cell(by.get(c)) for c in CONTROLLERS),
                _num(r0["bound_full"]),
                _num(r0["bound_observed"]),
                vtxt,
                "-" if wall is None else f"{wall:.0f}",
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    if rows:
        lines += [f"![E_total vs N]({FIGURE})", ""]
    return "\n".join(lines)


def plot(rows: list[dict], out: Path) -> list[Path]:
    """scaling_vs_N.png: E_total vs N per controller (log y) with the bounds; one panel per part
    that varies N (noiseless linear: rectangular lines, square open markers; quadratic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optocool.studies.plots import save_figure

    panels = [
        ("linear, noiseless", [r for r in rows if part(r) == PARTS[0]]),
        ("quadratic coupling", [r for r in rows if part(r) == PARTS[2]]),
    ]
    panels = [p for p in panels if p[1]] or [("all points", rows)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 4.6), squeeze=False)
    for ax, (title, rs) in zip(axes[0], panels):
        for k, c in enumerate(CONTROLLERS):
            for memb, style in (
                ("rectangular", dict(marker="o", ls="-")),
                ("square", dict(marker="s", ls="none", mfc="none")),
            ):
                sel = sorted((r for r in rs if r["controller"] == c and r["membrane"] == memb), key=lambda r: r["N"])
                if not sel:
                    continue
                n = [r["N"] for r in sel]
                e = [r["E_final"] for r in sel]
                lo = [r["E_final"] - min(r["seeds"]) if r["seeds"] else r["E_final_se"] for r in sel]
                hi = [max(r["seeds"]) - r["E_final"] if r["seeds"] else r["E_final_se"] for r in sel]
                label = c if memb == "rectangular" else f"{c} (square)"
                ax.errorbar(n, e, yerr=[lo, hi], color=f"C{k}", capsize=2, lw=1.2, label=label, **style)
        for key, label, ls, colour in (
            ("bound_full", "bound, full state", "--", "k"),
            ("bound_observed", "bound, observation", ":", "0.5"),
        ):
            sel = {r["N"]: r[key] for r in rs if r[key] is not None and r["membrane"] == "rectangular"}
            if sel:
                ns = sorted(sel)
                ax.plot(ns, [sel[n] for n in ns], color=colour, ls=ls, lw=1, marker="_", ms=14, mew=1.5, label=label)
        ax.set_xscale("log", base=2)
        ns = sorted({r["N"] for r in rs})
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_xticks(ns, [str(n) for n in ns])
        if len(ns) == 1:
            ax.set_xlim(ns[0] / 1.5, ns[0] * 1.5)
        ax.set_yscale("log")
        ax.set_xlabel("modes N")
        ax.set_ylabel("E_total(t_final) [quanta]")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(out) / FIGURE
    save_figure(fig, path)
    plt.close(fig)
    return [path]
