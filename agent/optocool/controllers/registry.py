"""The baseline controllers as one registry: what compare, tuning and the studies iterate.

Each :class:`Spec` says how to build a controller from a config and a parameter dict, which
parameters are tuned (:class:`~optocool.controllers.tuning.Param` grids, scaled to the task's kick
scale) and from where the search starts, which tasks it applies to, and what it sees
("observation": the collective signal; "full state": the oracle). A spec may instead take its
parameters from another spec's tuned values (``copy_from``: the same law with a continuous drive,
the lookahead rule on the true state). Specs are listed in the order they are tuned, so a spec can
start from the values tuned before it (the switching laws start from the tuned LQ laws and the
tuned cold-damping gain).

To add a controller: write its class (a :class:`~optocool.rollout.Controller`), add a
``Spec`` to :data:`SPECS` or :func:`register` it (docs/extending.md). ``optocool compare`` then tunes it on the training
seed and evaluates it on the test set beside the others.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from optocool.config import ExperimentConfig
from optocool.controllers.baselines import (
    BangBang,
    ColdDamping,
    LinearFeedback,
    ModelBased,
    NoFeedback,
    Oracle,
    PhaseSwitch,
    SwitchingFeedback,
)
from optocool.controllers.dp import DPController
from optocool.controllers.tuning import Param


def _linear(cfg: ExperimentConfig) -> bool:
    return cfg.plant.coupling == "linear" and not cfg.plant.cavity


def _quadratic(cfg: ExperimentConfig) -> bool:
    return cfg.plant.coupling == "quadratic" and not cfg.plant.cavity


def _any(cfg: ExperimentConfig) -> bool:
    return True


@dataclass(frozen=True)
class Spec:
    key: str
    make: Callable[..., object]
    """make(cfg, **params) -> Controller"""
    applies: Callable[[ExperimentConfig], bool] = _any
    params: Callable[[ExperimentConfig], tuple[Param, ...]] | None = None
    """the tuned parameters' grids for a task (None: nothing to tune)"""
    start: Callable[[ExperimentConfig, dict], dict] | None = None
    """start(cfg, tuned) -> the search's starting point from the specs tuned before"""
    copy_from: str | None = None
    """take the parameters tuned for that spec (no tuning of its own)"""
    fixed: Callable[[ExperimentConfig, dict], dict] | None = None
    """fixed(cfg, tuned) -> parameters set from other specs' tuned values, not searched"""
    information: str = "observation"
    short: bool = False
    """in the main job's short list (optocool run)"""


# --------------------------------------------------------------------------- grids
def _bang_bang_params(cfg):
    grid = (0.0, 0.03, 0.1, 0.3) if cfg.plant.coupling == "quadratic" else (0.0, 0.1, 0.3, 1.0)
    return (Param("threshold", grid, lo=0.0),)


def _cold_params(cfg):
    if cfg.plant.coupling == "quadratic":
        ref = cfg.plant.drive_max / (cfg.plant.omega[0] * (cfg.plant.nbar[0] + 0.5))
        return (Param("gain", tuple(x * ref for x in (1.0, 10.0, 100.0, 1e3, 1e4))),)
    return (Param("gain", (0.1, 0.3, 1.0, 3.0)),)


def _lookahead_params(cfg):
    if cfg.plant.coupling == "quadratic":
        return None  # energy descent, rho = 0
    return (Param("rho", tuple(x / cfg.action.scale**2 for x in (0.03, 0.1, 0.3, 1.0, 3.0)), lo=1e-9),)


def _lq_params(cfg):
    s, top = cfg.action.scale, cfg.plant.drive_max
    offsets = (0.0,) if cfg.plant.two_sided else tuple(x * top for x in (0.0, 0.01, 0.02, 0.05, 0.1))
    return (
        Param("rho", tuple(x / s**2 for x in (0.0, 0.01, 0.03, 0.1, 1.0)), lo=0.0),
        Param("offset", offsets, lo=cfg.plant.drive_min, hi=top, log=False),
        Param("gain", (0.5, 1.0, 1.5), lo=0.0, hi=10.0),
    )


def _switch_params(cfg):
    return _lq_params(cfg) + (Param("e_switch", (1.0, 3.0, 10.0, 30.0), lo=1e-3, hi=1e4),)


def _switch_start(lq_key):
    def start(cfg, tuned):
        pt = dict(tuned.get(lq_key, {}))
        pt.setdefault("e_switch", 3.0)
        return pt

    return start


def _cool_gain(cfg, tuned):
    return {"cool_gain": tuned.get("cold_damping", {}).get("gain", 1.0)}


def _lookahead(oracle):
    def make(cfg, rho=0.0):
        rule = "lqr" if cfg.plant.coupling == "linear" else "energy"
        return (Oracle if oracle else ModelBased)(cfg, rho=rho, rule=rule)

    return make


SPECS: list[Spec] = [
    Spec("no_feedback", lambda cfg: NoFeedback(cfg), short=True),
    Spec("bang_bang", lambda cfg, threshold=0.0: BangBang(cfg, threshold), params=_bang_bang_params),
    Spec("cold_damping", lambda cfg, gain=1.0: ColdDamping(cfg, gain), params=_cold_params, short=True),
    Spec("kalman_lookahead", _lookahead(False), params=_lookahead_params),
    Spec("oracle_lookahead", _lookahead(True), copy_from="kalman_lookahead", information="full state"),
    Spec("phase_switch", lambda cfg, lead=0.0, threshold=0.0: PhaseSwitch(cfg, lead, threshold), _quadratic,
         params=lambda cfg: (Param("lead", (-0.05, 0.0, 0.05, 0.1), lo=-1.5, hi=1.5, log=False),
                             Param("threshold", (-0.2, 0.0, 0.2), lo=-1.0, hi=1.0, log=False))),
    Spec("dp_optimal", lambda cfg: DPController(cfg),
         lambda cfg: _quadratic(cfg) and cfg.plant.n_modes == 1, information="full state"),
    Spec("lqr", lambda cfg, **kw: LinearFeedback(cfg, oracle=True, **kw), _linear, params=_lq_params,
         information="full state"),
    Spec("lqr_continuous", lambda cfg, **kw: LinearFeedback(cfg, oracle=True, quantised=False, **kw), _linear,
         copy_from="lqr", information="full state"),
    Spec("lqg", lambda cfg, **kw: LinearFeedback(cfg, **kw), _linear, params=_lq_params),
    Spec("lqg_continuous", lambda cfg, **kw: LinearFeedback(cfg, quantised=False, **kw), _linear, copy_from="lqg"),
    Spec("lqr_switching", lambda cfg, **kw: SwitchingFeedback(cfg, oracle=True, **kw), _linear,
         params=_switch_params, start=_switch_start("lqr"), fixed=_cool_gain, information="full state"),
    Spec("lqg_switching", lambda cfg, **kw: SwitchingFeedback(cfg, **kw), _linear, params=_switch_params,
         start=_switch_start("lqg"), fixed=_cool_gain, short=True),
]  # fmt: skip

CONTROLLERS: dict[str, Spec] = {s.key: s for s in SPECS}


def register(spec: Spec) -> Spec:
    """Add a controller to the registry (after the ones it may start from); its key must be new."""
    from optocool.config import ConfigError

    if spec.key in CONTROLLERS:
        raise ConfigError(f"controller {spec.key!r}: already registered")
    for dep in (spec.copy_from,):
        if dep is not None and dep not in CONTROLLERS:
            raise ConfigError(f"controller {spec.key!r}: copies {dep!r}, which is not registered")
    SPECS.append(spec)
    CONTROLLERS[spec.key] = spec
    return spec


def specs_for(cfg: ExperimentConfig, short: bool = False, only=None) -> list[Spec]:
    """The specs that apply to a task, in tuning order (``short``: the main job's list; ``only``:
    these keys, plus the specs they take their parameters from)."""
    out = [s for s in SPECS if s.applies(cfg) and (not short or s.short)]
    if only:
        want = set(only)
        unknown = want - set(CONTROLLERS)
        if unknown:
            from optocool.config import ConfigError

            raise ConfigError(f"controllers {sorted(unknown)}: unknown; choose from {', '.join(CONTROLLERS)}")
        for s in list(out):
            if s.key in want and s.copy_from:
                want.add(s.copy_from)
        out = [s for s in out if s.key in want]
    return out
