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
import math
import os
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
#: aspect ratio Lx/Ly of the "rectangular" membrane: its 32 lowest modes are split by at least
#: :data:`RECT_MIN_SPLITTING` (the closest pair (5, 4), (1, 6), near omega = 4.49); the best aspect in
#: [1, 2.5] on a 0.001 grid gives 0.0218, 1.1 gave 0.0101 (and carried 3.1 of the 8.6 quanta of the
#: N = 32 full-state bound in that pair); sqrt(2) has near-coincidences m^2 + 2 n^2 from N = 16 on
RECT_ASPECT = 1.105
#: the smallest frequency difference among the lowest 32 modes at RECT_ASPECT [omega_1] (tested)
RECT_MIN_SPLITTING = 0.0211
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

CONTROLLERS = (
    "no feedback",
    "bang-bang",
    "cold damping",
    "phase switching",
    "LQG",
    "Kalman descent",
    "LQR oracle",
    "oracle descent",
    "DP optimum",
    "learned",
    "learned, from the best baseline",
)
#: the row of the fine-tuning from a model-based warm start (``--warm-start``)
WARM_ROW = "learned, from the best baseline"
#: study name -> (the coupling it is a row of, None: both; the registry keys it takes the best of:
#: optocool.controllers.registry). Linear: LQG = the best of the quantised observation-limited LQ laws
#: (around an offset, switching from cold damping, the Kalman + LQR lookahead), LQR oracle the same on
#: the true state; quadratic: the Kalman filter + energy descent, the same on the true state, phase
#: switching, and at N = 1 the optimum of the discretised problem (dynamic programming, full state).
REGISTRY: dict[str, tuple[str | None, tuple[str, ...]]] = {
    "no feedback": (None, ("no_feedback",)),
    "bang-bang": (None, ("bang_bang",)),
    "cold damping": (None, ("cold_damping",)),
    "phase switching": ("quadratic", ("phase_switch",)),
    "LQG": ("linear", ("lqg", "lqg_switching", "kalman_lookahead")),
    "Kalman descent": ("quadratic", ("kalman_lookahead",)),
    "LQR oracle": ("linear", ("lqr", "lqr_switching", "oracle_lookahead")),
    "oracle descent": ("quadratic", ("oracle_lookahead",)),
    "DP optimum": ("quadratic", ("dp_optimal",)),
}
#: the controllers that see the full state (the others see the observation)
FULL_STATE = ("LQR oracle", "oracle descent", "DP optimum")
#: the cool-down times a row reports [1/omega_1]: E at these times, and the times to E(0) / 10, / 100
REPORT_TIMES = (200.0, 500.0)
COOL_FACTORS = (10, 100)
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
    "t_final",
    "E_200",
    "E_200_se",
    "E_500",
    "E_500_se",
    "t_cool_10x",
    "t_cool_100x",
    "settled",
    "seeds",
    "per_mode",
    "bound_full",
    "bound_observed",
)
POINT_KEYS = ROW_KEYS[:6]

#: every registry controller of a point (the continuous-drive variants come along as the specs
#: they copy; they are not the real actuator and are not rows)
ALL_CONTROLLERS = (
    "no_feedback",
    "bang_bang",
    "cold_damping",
    "kalman_lookahead",
    "oracle_lookahead",
    "phase_switch",
    "dp_optimal",
    "lqg",
    "lqg_switching",
    "lqr",
    "lqr_switching",
)

#: per budget: config overrides of every point, the compare's sizes and registry keys, default seeds,
#: and ``cost``: the estimated CPU hours of a point (N, coupling) -> h, printed at start
BUDGETS: dict[str, dict] = {
    "standard": {
        # the default: the whole grid on this 2-core machine in <= 5 h wall (docs/results/scaling/README.md).
        # Test: 600 thermal trajectories to t = 1000 (SE <= 5 % of E for a single exponential
        # energy, 1/sqrt(600) = 4.1 %; less for several modes), the same for every controller.
        # Tuning: 300 trajectories on the training seed (common random numbers), to t = 250
        # (N <= 8) or t = 500 (N >= 16 and quadratic: their cool-down is slower), the score the
        # mean energy over the last 100 / omega_1. Learned: the fast recipe, 3 seeds side by side.
        "overrides": (
            "eval.trajectories=600",
            "eval.steps=20000",
            "eval.batch=300",
        ),
        "compare": {"tune_trajectories": 300},
        "tune_time": lambda n, coupling: 500.0 if coupling == "quadratic" or n >= 16 else 250.0,
        "only": ALL_CONTROLLERS,
        "seeds": (0, 1, 2),
        # measured (docs/results/scaling/README.md): 0.26 CPU h at N = 1 and 2 (0.08-0.09 baselines,
        # 0.16-0.18 the three trainings); larger N scaled by the FMU step's cost (x2.3 at N = 16, x4 at 32)
        "cost": lambda n, coupling: 0.22 + 0.03 * n,
    },
    "full": {  # the paper's sizes (4000 x 20000 test, 1000 x 250 tuning): for a Ray cluster (--address)
        "overrides": (),
        "compare": {},
        "only": ALL_CONTROLLERS,
        "seeds": (0, 1, 2),
        "cost": lambda n, coupling: 1.6 + 0.15 * n,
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
        "cost": lambda n, coupling: 0.05 + 0.005 * n,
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
        "cost": lambda n, coupling: 0.01,
    },
}
#: the budget `optocool study scaling` runs without --budget
DEFAULT_BUDGET = "standard"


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


def compare_settings(cfg: ExperimentConfig, budget: str) -> dict:
    """The compare's keyword arguments at a point (the budget's sizes; its tuning time for the point's N)."""
    b = _budget(budget)
    kw = dict(b["compare"])
    if "tune_time" in b:
        kw["tune_time"] = b["tune_time"](cfg.plant.n_modes, cfg.plant.coupling)
    return kw


def compute_baselines(
    cfg: ExperimentConfig, out_dir: Path, budget: str, progress: bool, label: str | None = None
) -> dict:
    """The registry compare of the point (tuning + the budget's controllers on the test set);
    ``label``: what its progress bar names (the point)."""
    from optocool.studies.compare import compare

    only = [k for k in _budget(budget)["only"] if k in row_keys(cfg.plant.coupling)]
    return compare(cfg, out_dir=out_dir, only=only, progress=progress, label=label, **compare_settings(cfg, budget))


def row_keys(coupling: str) -> set[str]:
    """The registry keys that become rows for this coupling (e.g. no LQG row for quadratic coupling:
    its Kalman + energy descent is no LQ law, it is the row 'Kalman descent')."""
    return {k for c, keys in REGISTRY.values() if c in (None, coupling) for k in keys}


_RAY: dict = {}


def best_teacher(comparison: dict) -> tuple[str, dict] | None:
    """The warm start's teacher: the registry key and tuned parameters of the point's best
    baseline seeing the observation (the lowest E_final among the study's observation-limited
    rows, no feedback aside); None when there is none."""
    entry = comparison["tasks"][0]
    keys = {k for name, (_, reg) in REGISTRY.items() if name not in (*FULL_STATE, "no feedback") for k in reg}
    found = [m for m in entry["controllers"].values() if m.get("key") in keys]
    if not found:
        return None
    m = min(found, key=lambda m: m["final"]["total"])
    return m["key"], ((entry.get("tuning") or {}).get(m["key"]) or {}).get("best") or {}


def warm_overrides(teacher: tuple[str, dict]) -> list[str]:
    """The overrides that warm-start the recipe from ``teacher`` (:func:`best_teacher`)."""
    key, params = teacher
    return [f"train.teacher={toml_value(key)}", f"train.teacher_params={toml_value(json.dumps(params))}"]


def compute_learned(
    point: dict, budget: str, seeds, out_dir: Path, address, num_cpus, progress: bool, extra=()
) -> list[dict]:
    """Train and test the recipe on the point, one Ray trial per seed (optocool sweep; resumes):
    [{seed, E_final, E_final_se, per_mode}] of the finished trials. ``extra``: further overrides
    (the warm start's)."""
    from optocool.studies.sweep import start_ray, sweep

    if not _RAY:  # one Ray for the whole study (sweep uses the connected one and leaves it running)
        ray, started = start_ray(address, num_cpus)
        _RAY.update(ray=ray, started=started)
    res = sweep(
        BASE_CONFIG,
        seeds,
        overrides=[*budget_overrides(point, budget), *extra],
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
                "cooldown": cooldown(m),
                "cpu_s": t.get("cpu_s"),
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


def _at(curve: dict, t: float) -> tuple[float | None, float | None]:
    """(E, SE) of a metrics curve at the recorded time nearest t (None past its end)."""
    times = curve["times"]
    if not times or t > times[-1] + 1e-9:
        return None, None
    k = min(range(len(times)), key=lambda i: abs(times[i] - t))
    return float(curve["mean_total"][k]), float(curve["se_total"][k])


def settled(e_mid, se_mid, e_end, se_end) -> bool | None:
    """Has the energy stopped falling: E(500) and E(t_final) within 2 combined SE (None without E(500))."""
    if e_mid is None:
        return None
    return bool(abs(e_mid - e_end) <= 2 * math.hypot(se_mid, se_end))


def cooldown(m: dict) -> dict:
    """The cool-down fields of a row from a metrics dict (optocool.studies.evaluate.compute_metrics):
    E and SE at :data:`REPORT_TIMES`, the times to E(0)/10 and E(0)/100, ``settled``."""
    out = {"t_final": float(m["final_time"])}
    for t in REPORT_TIMES:
        e, se = _at(m["curve"], t)
        out[f"E_{t:g}"], out[f"E_{t:g}_se"] = e, se
    ttc = m.get("time_to_cool") or {}
    for k in COOL_FACTORS:
        out[f"t_cool_{k}x"] = ttc.get(f"{k}x")
    out["settled"] = settled(out["E_500"], out["E_500_se"], m["final"]["total"], m["final"]["total_se"])
    return out


def point_rows(point: dict, lim: dict, comparison: dict, learned: list[dict], warm=()) -> list[dict]:
    """The rows of one point (:data:`ROW_KEYS`, :data:`CONTROLLERS` order) from its bounds, its
    comparison dict and its learned trials (``warm``: those fine-tuned from the best baseline); a
    controller the point does not have is no row."""
    full, obs = _bounds(lim)
    by_key = {}
    for m in comparison["tasks"][0]["controllers"].values():
        if m.get("key"):
            by_key[m["key"]] = m
    base = {k: point[k] for k in POINT_KEYS}
    rows = []

    def row(name, e, se, per_mode, cool, seeds=()):
        rows.append(
            {
                **base,
                "controller": name,
                "E_final": float(e),
                "E_final_se": float(se),
                **{k: cool.get(k) for k in ROW_KEYS if k.startswith(("t_", "E_2", "E_5")) or k == "settled"},
                "seeds": [float(x) for x in seeds],
                "per_mode": [float(x) for x in per_mode],
                "bound_full": full,
                "bound_observed": obs,
            }
        )

    for name, (coupling, reg) in REGISTRY.items():
        if coupling not in (None, point["coupling"]):
            continue
        found = [by_key[k] for k in reg if k in by_key]
        if found:
            m = min(found, key=lambda m: m["final"]["total"])
            cool = cooldown(m) if "curve" in m else {}
            row(name, m["final"]["total"], m["final"]["total_se"], m["final"]["per_mode"], cool)
    for name, trials in (("learned", learned), (WARM_ROW, warm)):
        if trials:
            es = [x["E_final"] for x in trials]
            med = statistics.median(es)
            mid = min(trials, key=lambda x: abs(x["E_final"] - med))
            row(name, med, mid["E_final_se"], mid["per_mode"], mid.get("cooldown") or {}, seeds=es)
    return rows


def verdict_of(rows: list[dict], name: str = "learned") -> dict | None:
    """Learned (median seed; ``name``: the row, from scratch or :data:`WARM_ROW`) vs the best
    baseline seeing the same information (the observation): {against, best, best_se, verdict,
    per_seed} or None without that row."""
    from optocool.studies.compare import verdict

    learned = next((r for r in rows if r["controller"] == name), None)
    same = [r for r in rows if r["controller"] not in ("learned", WARM_ROW, *FULL_STATE)]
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
#: config keys that do not change a point's results (a stamp ignores them)
STAMP_IGNORES = ("name", "eval.workers", "train.workers", "train.threads")


def same_stamp(old, new: dict, cfg: ExperimentConfig) -> bool:
    """Whether a point.json's stamp is this point's: the same point, budget and seeds, and a config
    with the same settings (keys added to the code since, at their defaults, and :data:`STAMP_IGNORES`
    do not count). So a code change that leaves the results unchanged keeps finished points."""
    from optocool.config import config_from_full_dict
    from optocool.training.engine import config_differences

    if not isinstance(old, dict):
        return False
    keys = ("point", "budget", "seeds")
    if json.loads(json.dumps([old.get(k) for k in keys])) != json.loads(json.dumps([new[k] for k in keys])):
        return False
    try:
        stored = config_from_full_dict(old["config"])
    except (ConfigError, KeyError, TypeError, ValueError, AttributeError):
        return False
    return not config_differences(stored, cfg, ignore=STAMP_IGNORES)


def _stamp(point: dict, budget: str, seeds) -> dict:
    """The point's resolved settings and seeds (the warm start's row is recorded beside, so a
    finished point stays finished when it is asked for later)."""
    return {"point": point, "config": point_config(point, budget).to_dict(), "budget": budget, "seeds": list(seeds)}


def _read_point(path: Path) -> dict:
    """A point.json as a dict ({} when missing or unreadable: the point is then computed again)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    return rec if isinstance(rec, dict) else {}


def _point_ok(rec: dict) -> bool:
    """A point.json whose rows can be tabulated (a hand-edited or foreign one is not, and is ignored)."""
    rows = rec.get("rows")
    need = set(ROW_KEYS)
    return (
        isinstance(rec.get("stamp"), dict)
        and isinstance(rows, list)
        and all(isinstance(r, dict) and need <= set(r) for r in rows)
        and all(isinstance(r["E_final"], (int, float)) and isinstance(r["seeds"], list) for r in rows)
    )


def run_point(
    point: dict, out: Path, budget: str, seeds, address=None, num_cpus=None, progress=True, warm_start: bool = False
) -> dict:
    """One point: bounds, baselines, learned; its point.json (rows, wall times, CPU seconds). Reused
    when done with the same stamp (the point's resolved settings and seeds, not the code) and every
    seed finished; otherwise run again (the compare and the sweep then resume: only what is missing
    is computed)."""
    pdir = out / "points" / point_name(point)
    stamp = _stamp(point, budget, seeds)
    old = _read_point(pdir / POINT_FILE)
    cfg = point_config(point, budget)
    warm_ok = not warm_start or old.get("warm_done") == len(seeds)
    if (
        same_stamp(old.get("stamp"), stamp, cfg)
        and old.get("learned_done") == len(seeds)
        and warm_ok
        and _point_ok(old)
    ):
        return old  # finished: every seed trained and tested (a failed seed is tried again)
    from optocool.studies.sweep import cpu_seconds

    wall, cpu = {}, {}
    t0, c0 = time.perf_counter(), cpu_seconds()
    lim = compute_bounds(cfg)
    wall["bounds"], cpu["bounds"] = round(time.perf_counter() - t0, 2), round(cpu_seconds() - c0, 2)
    t1, c1 = time.perf_counter(), cpu_seconds()
    comparison = compute_baselines(
        cfg, pdir / "compare", budget, progress, label=f"point {point_name(point)} ({cfg.plant_label})"
    )
    wall["baselines"], cpu["baselines"] = round(time.perf_counter() - t1, 1), round(cpu_seconds() - c1, 1)
    t2 = time.perf_counter()
    learned = compute_learned(point, budget, list(seeds), pdir / "learned", address, num_cpus, progress)
    wall["learned"] = round(time.perf_counter() - t2, 1)
    warm, teacher = [], best_teacher(comparison) if warm_start else None
    if teacher is not None:  # the second row: the same recipe, warm-started from the best baseline
        t3 = time.perf_counter()
        warm = compute_learned(
            point, budget, list(seeds), pdir / "learned_warm", address, num_cpus, progress, warm_overrides(teacher)
        )
        wall["learned_warm"] = round(time.perf_counter() - t3, 1)
        cpu["learned_warm"] = round(sum(x.get("cpu_s") or 0 for x in warm), 1)
    trial_cpu = [x.get("cpu_s") for x in learned]
    cpu["learned"] = round(sum(trial_cpu), 1) if trial_cpu and None not in trial_cpu else None  # the trials' own
    wall["total"] = round(time.perf_counter() - t0, 1)
    cpu["total"] = (
        None
        if cpu["learned"] is None
        else round(cpu["bounds"] + cpu["baselines"] + cpu["learned"] + cpu.get("learned_warm", 0), 1)
    )
    rec = {
        "stamp": stamp,
        "name": point_name(point),
        "rows": point_rows(point, lim, comparison, learned, warm),
        "learned_done": len(learned),
        **({"warm_done": len(warm), "teacher": {"key": teacher[0], "params": teacher[1]}} if teacher else {}),
        "dark_modes": (lim.get("dark_modes") or {}).get("dark"),
        "wall_time_s": wall,
        "cpu_s": cpu,
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "finished": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    pdir.mkdir(parents=True, exist_ok=True)
    write_file(pdir / POINT_FILE, json.dumps(rec, indent=1) + "\n")
    return rec


def _finished(out: Path, budget: str) -> dict[str, dict]:
    """The point.json records of this budget in ``out/points`` (any seeds), by name, in grid order."""
    recs = {}
    for p in grid():
        rec = _read_point(out / "points" / point_name(p) / POINT_FILE)
        if rec.get("stamp", {}).get("budget") == budget and _point_ok(rec):
            recs[point_name(p)] = rec
    return recs


def check_preconditions(budget: str, seeds, address, num_cpus) -> None:
    """Everything that can be checked before any work: the budget, the seeds, --num-cpus, Ray
    installed and --address reachable (ConfigError, one line)."""
    _budget(budget)
    if not seeds:
        raise ConfigError("--seeds: give at least one training seed")
    for x in seeds:
        if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= 2**63 - 1:
            raise ConfigError(f"--seeds {x!r}: must be integers in [0, 2**63 - 1]")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {' '.join(map(str, seeds))}: a seed is given twice")
    if num_cpus is not None and not 1 <= num_cpus <= 4096:
        raise ConfigError(f"--num-cpus = {num_cpus}: must be in [1, 4096]")
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ConfigError(
            "optocool study scaling trains on Ray: pip install 'optocool[sweep]' (in a checkout: "
            "pip install -e '.[sweep]'); nothing was computed"
        ) from None
    if address:
        from optocool.studies.sweep import gcs_problem

        problem = gcs_problem(address)
        if problem:
            raise ConfigError(f"--address {address}: cannot reach Ray there: {problem}")


def estimate_cpu_hours(points, budget: str) -> float:
    """The budget's estimated CPU hours for these points (BUDGETS[budget]['cost'], measured per point
    in docs/results/scaling/README.md)."""
    cost = _budget(budget)["cost"]
    return sum(cost(p["N"], p["coupling"]) for p in points)


def scaling(
    out=None,
    seeds=None,
    points=None,
    budget: str = DEFAULT_BUDGET,
    address: str | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
    figures: bool = True,
    warm_start: bool = False,
) -> dict:
    """Run (or resume) the study on the named points (default all) (``warm_start``: also the row
    :data:`WARM_ROW`, the recipe fine-tuned from the point's best observation-limited baseline,
    cloned by ``train.teacher``; it doubles the learned cost); rewrite scaling.json/.md and
    the figure from every finished point in ``out``. Returns {rows, points}. One study at a time
    per ``out`` (a lock); ConfigError before any work for a bad argument."""
    from optocool.training.runfolder import RunFolderError, RunLock, runs_root

    b = _budget(budget)
    seeds = list(b["seeds"] if seeds is None else seeds)
    check_preconditions(budget, seeds, address, num_cpus)
    out = Path(out) if out else runs_root() / f"scaling_{budget}"
    todo = select_points(points)
    lock = RunLock(out)
    try:
        lock.acquire()
    except RunFolderError as e:
        busy = "in use" in str(e)
        raise ConfigError(
            f"--out {out}: another optocool study is running in this folder (lock {lock.path}); wait for it "
            "or give another --out"
            if busy
            else f"--out {out}: {e}"
        ) from None
    try:
        done = _finished(out, budget)
        left = [p for p in todo if point_name(p) not in done]
        if progress:
            print(
                f"scaling: {budget} budget, {len(todo)} point(s) ({len(todo) - len(left)} already finished in {out}), "
                f"training seeds {' '.join(map(str, seeds))}; estimated ~{estimate_cpu_hours(left, budget):.1f} CPU h "
                f"for the rest (~{estimate_cpu_hours(left, budget) / max(1, num_cpus or os.cpu_count() or 1):.1f} h "
                f"wall on {num_cpus or os.cpu_count()} CPUs)",
                flush=True,
            )
        for k, p in enumerate(todo, 1):
            if progress:
                print(f"scaling: point {k}/{len(todo)} {point_name(p)} ({budget} budget)", flush=True)
            rec = run_point(p, out, budget, seeds, address, num_cpus, progress, warm_start)
            write_results(out, budget, seeds, figures=figures)
            if progress:
                print(f"scaling: {rec['name']} done in {rec['wall_time_s']['total']:.0f} s", flush=True)
        return write_results(out, budget, seeds, figures=figures)
    finally:
        _disconnect()
        lock.release()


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


def _present(rows: list[dict]) -> list[str]:
    """The controllers (CONTROLLERS order) that have a row among ``rows``."""
    have = {r["controller"] for r in rows}
    return [c for c in CONTROLLERS if c in have]


def _t(x) -> str:
    return "-" if x is None else f"{x:.0f}"


def markdown(rows: list[dict], recs: dict, budget: str, seeds) -> str:
    """The tables of scaling.md: one per study part, one line per point; then the cool-down table
    (E at t = 200, 500 and t_final, the times to E(0)/10 and /100, settled) per point and controller."""
    lines = [
        "# Scaling study: N membrane modes, one drive, one detected signal",
        "",
        f"Budget: **{budget}**"
        + (" (a smoke test of the machinery: trainings of a few epochs, a small test set; it says "
           "nothing about the trends)" if budget in ("smoke", "tiny") else "")
        + f"; training seeds {', '.join(map(str, seeds))}. E = mean total energy [quanta] at the test's "
        "final time ± SE (learned: median [min, max] over seeds); bounds from `optocool limits` "
        "(free drive; linear only). Verdict: learned (median seed) against the best baseline seeing the "
        "same information (the observation; the full-state oracles are not the yardstick): tie = within "
        "2 combined SE (per seed in brackets).",
        "",
    ]  # fmt: skip
    pts = _group(rows)
    for part_name in PARTS:
        group = {n: rs for n, rs in pts.items() if part(rs[0]) == part_name}
        if not group:
            continue
        ctrls = _present([r for rs in group.values() for r in rs])
        cols = ["N", "membrane", "S", "S_F", *ctrls, "bound full", "bound observed", "verdict", "wall [s]"]
        lines += [f"## {part_name}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for name, rs in group.items():
            by = {r["controller"]: r for r in rs}
            r0 = rs[0]
            v = verdict_of(rs)
            vtxt = "-"
            if v:
                per = ", ".join(f"{v['per_seed'].count(k)} {k}" for k in ("win", "tie", "loss") if k in v["per_seed"])
                vtxt = f"{v['verdict']} vs {v['against']} ({per})"
            w = verdict_of(rs, WARM_ROW)
            if w:
                vtxt += f"; from the best baseline: {w['verdict']}"
            wall = (recs.get(name) or {}).get("wall_time_s", {}).get("total")
            cells = [
                str(r0["N"]),
                r0["membrane"],
                f"{r0['imprecision']:g}",
                f"{r0['backaction']:g}",
                *(_cell(by.get(c)) for c in ctrls),
                _num(r0["bound_full"]),
                _num(r0["bound_observed"]),
                vtxt,
                "-" if wall is None else f"{wall:.0f}",
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    if rows:
        lines += [
            "## Cool-down",
            "",
            "E(t) ± SE [quanta] from thermal starts at t = 200, 500 and the test's final time [1/omega_1]; "
            "t_10x, t_100x: first time the mean energy is below E(0)/10, E(0)/100 (- never); settled: "
            "E(500) and E(t_final) within 2 combined SE (learned: the median seed).",
            "",
            "| point | controller | E(200) | E(500) | E(t_final) | t_10x | t_100x | settled |",
            "|---|---|---|---|---|---|---|---|",
        ]
        from optocool.studies.report import pm

        for name, rs in pts.items():
            for r in rs:
                e2 = "-" if r.get("E_200") is None else pm(r["E_200"], r["E_200_se"])
                e5 = "-" if r.get("E_500") is None else pm(r["E_500"], r["E_500_se"])
                st = {True: "yes", False: "no", None: "-"}[r.get("settled")]
                lines.append(
                    f"| {name} | {r['controller']} | {e2} | {e5} | {pm(r['E_final'], r['E_final_se'])} | "
                    f"{_t(r.get('t_cool_10x'))} | {_t(r.get('t_cool_100x'))} | {st} |"
                )
        lines += ["", f"![E_total vs N]({FIGURE})", ""]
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
