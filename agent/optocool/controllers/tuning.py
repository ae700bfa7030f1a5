r"""Tuning the model-based controllers: a coordinate search that refines and leaves its grid.

:func:`coordinate_search` minimises a noisy objective over a few real parameters, each declared by
a :class:`Param` (a first grid and its physical range). Round 1 sweeps each parameter over its grid
with the others held at their current best; when the best value sits at an end of the grid and the
physical range goes on, the search steps past that end (geometrically for ``log`` parameters, by the
grid's end spacing otherwise) until the optimum is inside or the range ends. Each later round
halves the spacing around the current best value of every parameter (the midpoints between it and
its nearest explored neighbours). Every evaluation is recorded. A parameter whose best value is
the smallest or largest value explored is reported in ``edges``: at a physical end (e.g. rho = 0,
a free end that cannot be improved on) or where the search stopped extending.

:func:`tune` applies it to a controller: the objective is the mean total energy over the last
``window`` of a rollout on the training seed (:data:`TUNE_SEED`), the same trajectories for every
candidate (common random numbers), so differences between candidates are far better resolved than
each value's standard error suggests. Candidates of one pass run side by side in a
:class:`~optocool.rollout.ChunkPool`.

The tuning budget (``TUNE_TRAJECTORIES`` x ``TUNE_TIME``) is chosen by the ranking it preserves:
the energies of the four-mode task reach their floor by t ~ 150 / omega_1 from a thermal start
(the cool-down of the 1000 training trajectories is over by then for every tuned law), so the
window [t - 100, t] of a t = 250 rollout averages the floor the test measures at t = 1000; the
slower parametric cooling is tuned to ``TUNE_TIME_QUADRATIC`` = 500 (floor by t ~ 400). The
check that tuned and test rankings agree is recorded by ``optocool compare`` (the tuned values'
neighbours evaluated on the test set are never better within their SE, see
docs/results/compare_four_mode_linear).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from optocool.config import ConfigError, ExperimentConfig

#: Seed of the tuning rollouts ("training seeds"). The comparison's test set uses ``cfg.eval.seed``
#: (12345 by default); tuning refuses to run on that seed.
TUNE_SEED = 2024

#: Default tuning budget: trajectories (one FMU batch) and the rollout's length [1/omega_1], and
#: the window at its end whose mean total energy is the score [1/omega_1].
TUNE_TRAJECTORIES = 1000
TUNE_TIME = 250.0
TUNE_WINDOW = 100.0
#: parametric (quadratic) cooling is slower (rate ~ D_max omega / pi ~ 0.03 omega_1 for the one-mode
#: task, so the floor is reached by t ~ 400): its tuning rollouts run to this time instead
TUNE_TIME_QUADRATIC = 500.0


@dataclass(frozen=True)
class Param:
    """One tuned parameter: its first grid (ascending) and physical range [lo, hi]."""

    name: str
    grid: tuple[float, ...]
    lo: float = 0.0
    hi: float = math.inf
    log: bool = True
    """Refine and extend geometrically (positive values; 0 may stand as the physical lower end)."""

    def __post_init__(self):
        g = tuple(float(v) for v in self.grid)
        if not g or any(b <= a for a, b in zip(g, g[1:])):
            raise ConfigError(f"tuning grid of {self.name}: must be non-empty and strictly ascending, got {g}")
        if g[0] < self.lo or g[-1] > self.hi:
            raise ConfigError(f"tuning grid of {self.name}: {g} leaves its range [{self.lo:g}, {self.hi:g}]")
        object.__setattr__(self, "grid", g)

    def between(self, a: float, b: float) -> float:
        """The midpoint of a and b: geometric for log parameters (both > 0), else arithmetic."""
        if self.log and a > 0 and b > 0:
            return math.sqrt(a * b)
        return 0.5 * (a + b)

    def beyond(self, values: list[float], upward: bool) -> float | None:
        """The next value past the end of ``values`` (sorted), inside [lo, hi]; None at a physical end."""
        if upward:
            v = values[-1]
            if v >= self.hi:
                return None
            if self.log and v > 0:
                ratio = v / values[-2] if len(values) > 1 and values[-2] > 0 else 3.0
                nxt = v * max(ratio, 1.5)
            else:
                nxt = v + (v - values[-2] if len(values) > 1 else max(abs(v), 1.0))
            return min(nxt, self.hi)
        v = values[0]
        if v <= self.lo:
            return None
        if self.log:
            ratio = values[1] / v if len(values) > 1 and v > 0 else 3.0
            nxt = v / max(ratio, 1.5)
            return self.lo if nxt - self.lo < 1e-3 * (v - self.lo) else max(nxt, self.lo)
        return max(v - (values[1] - v if len(values) > 1 else max(abs(v), 1.0)), self.lo)


@dataclass
class SearchResult:
    best: dict
    score: float
    table: list = field(default_factory=list)
    edges: dict = field(default_factory=dict)
    """name -> why the best value is an end of what was explored ('physical lower end', 'search limit')."""


def coordinate_search(evaluate, params, start: dict | None = None, rounds: int = 3, max_extend: int = 4):
    """Minimise ``evaluate`` over ``params`` (a sequence of :class:`Param`).

    ``evaluate(points)`` takes a list of dicts {name: value} and returns one (score, se) per point
    (it is called once per pass, so it can run the points side by side). ``start`` default: the
    middle of each grid. Returns a :class:`SearchResult`; ``table`` rows hold the point, its score
    and se, and the pass that asked for it. Ties keep the earlier value.
    """
    params = list(params)
    best = dict(start) if start else {}
    for p in params:
        best.setdefault(p.name, p.grid[len(p.grid) // 2])
    cache: dict = {}
    table: list = []
    explored = {p.name: set() for p in params}

    def run(points, tag):
        new = [pt for pt in points if _key(pt) not in cache]
        uniq = list({_key(pt): pt for pt in new}.values())
        if uniq:
            for pt, (score, se) in zip(uniq, evaluate(uniq)):
                cache[_key(pt)] = (float(score), float(se))
                table.append({**pt, "score": float(score), "se": float(se), "pass": tag})
        return [cache[_key(pt)] for pt in points]

    def sweep(p: Param, values, tag):
        values = sorted(set(float(v) for v in values))
        points = [{**best, p.name: v} for v in values]
        scores = run(points, tag)
        explored[p.name].update(values)
        i = min(range(len(values)), key=lambda k: (scores[k][0], k))
        return values[i], scores[i][0]

    score = run([best], "start")[0][0]
    for rnd in range(1, rounds + 1):
        for p in params:
            if rnd == 1:
                v, s = sweep(p, list(p.grid) + [best[p.name]], f"round 1: {p.name}")
                for _ in range(max_extend):  # leave the grid when the optimum is at its end
                    seen = sorted(explored[p.name])
                    if v not in (seen[0], seen[-1]) or len(seen) < 2:
                        break
                    nxt = p.beyond(seen, upward=v == seen[-1])
                    if nxt is None or nxt in explored[p.name]:
                        break
                    v, s = sweep(p, [v, nxt], f"round 1: {p.name} beyond the grid")
            else:
                seen = sorted(explored[p.name])
                i = seen.index(best[p.name]) if best[p.name] in seen else None
                cand = [best[p.name]]
                if i is not None:
                    if i > 0:
                        cand.append(p.between(seen[i - 1], seen[i]))
                    if i < len(seen) - 1:
                        cand.append(p.between(seen[i], seen[i + 1]))
                v, s = sweep(p, cand, f"round {rnd}: {p.name} refined")
            if s < score or (s == score and v == best[p.name]):
                best[p.name], score = v, s
    edges = {}
    for p in params:
        seen = sorted(explored[p.name])
        v = best[p.name]
        if len(seen) > 1 and v in (seen[0], seen[-1]):
            at_lo = v == seen[0]
            physical = (at_lo and v <= p.lo) or (not at_lo and v >= p.hi)
            edges[p.name] = ("physical lower end" if at_lo else "physical upper end") if physical else "search limit"
    return SearchResult(best=best, score=score, table=table, edges=edges)


def _key(pt: dict) -> tuple:
    return tuple(sorted((k, float(v)) for k, v in pt.items()))


def tuning_sizes(cfg: ExperimentConfig, trajectories=None, time=None, batch=None, seed=TUNE_SEED):
    """(trajectories, steps, batch) of a tuning rollout; refuses the test seed."""
    batch = cfg.eval.batch if batch is None else int(batch)
    if trajectories is None:  # the default budget, never more than the test set itself
        trajectories = max(batch, min(TUNE_TRAJECTORIES, cfg.eval.trajectories) // batch * batch)
    trajectories = int(trajectories)
    if time is None:
        time = TUNE_TIME_QUADRATIC if cfg.plant.coupling == "quadratic" else TUNE_TIME
        time = min(time, cfg.eval.steps * cfg.plant.dt)
    time = float(time)
    steps = max(1, int(round(time / cfg.plant.dt)))
    if seed == cfg.eval.seed:
        raise ConfigError(
            f"tuning seed = {seed}: equals eval.seed, the comparison's test set; tune on other (training) seeds"
        )
    if trajectories < 1 or trajectories % batch:
        raise ConfigError(f"tuning: trajectories = {trajectories} must be a positive multiple of batch = {batch}")
    return trajectories, steps, batch


def window_score(result, window: float) -> tuple[float, float]:
    """(mean total energy over the recorded times in the last ``window``, SE of the final energy)."""
    t = result.times
    sel = t >= t[-1] - window - 1e-9
    return float(np.mean(result.mean_total[sel])), float(result.se_total[-1])


def tune(
    cfg: ExperimentConfig,
    make,
    params,
    start: dict | None = None,
    *,
    trajectories: int | None = None,
    time: float | None = None,
    window: float | None = None,
    batch: int | None = None,
    seed: int = TUNE_SEED,
    fmu_path=None,
    pool=None,
    rounds: int = 3,
    progress: bool = False,
) -> SearchResult:
    """Tune ``make(**point) -> Controller`` over ``params`` on the training seed (module docstring).

    Sizes default to :data:`TUNE_TRAJECTORIES` x :data:`TUNE_TIME`, the score to the mean total
    energy over the last :data:`TUNE_WINDOW` (or the whole run if it is shorter). ``pool``: a
    :class:`~optocool.rollout.ChunkPool` (candidates side by side), else serial.
    """
    from optocool.rollout import rollouts

    trajectories, steps, batch = tuning_sizes(cfg, trajectories, time, batch, seed)
    window = min(TUNE_WINDOW if window is None else float(window), steps * cfg.plant.dt)
    record_every = max(1, steps // 100)

    def evaluate(points):
        res = rollouts(
            [(cfg, make(**pt)) for pt in points],
            trajectories,
            steps,
            batch,
            seed,
            record_every=record_every,
            examples=0,
            fmu_path=fmu_path,
            progress=progress,
            pool=pool,
        )
        return [window_score(r, window) for r in res]

    return coordinate_search(evaluate, params, start=start, rounds=rounds)
