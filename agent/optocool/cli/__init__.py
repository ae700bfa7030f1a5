"""The ``optocool`` command line.

    optocool build-fmu [--preset P] [--batch B] [--binary native|stock]
                                                      build the plant FMU (folder: see build-fmu -h)
    optocool run [CONFIG]                             main job: build FMUs, train, evaluate, compare
    optocool train CONFIG [--run-dir D] [--resume]    REINFORCE or PPO through the FMU
    optocool evaluate RUN                             greedy test on fresh thermal trajectories
    optocool compare CONFIG [--policy RUN]            baselines vs learned policy
    optocool thermalization [--out D]                 paper Fig. A1 (a)-(d): no feedback
    optocool limits CONFIG [--json]                   exact lower bounds on the energy (LQR/LQG)
    optocool sweep CONFIG --seeds 0 1 .. --out D      seeds x grid of trainings on Ray (optocool.studies.sweep)
    optocool study scaling [--out D] [--budget B]     the scaling study: N modes, detector noise (issue 26)
    optocool study robustness [--out D] [--budget B]  laws built from a wrong model (issue 33)
    optocool noise-file make|simulate ...             noise files for the FMU's input noise source (fmpy)
    optocool fmu-docs table FMU | plot CSV PNG        an FMU's variable table; energies of an fmpy CSV
    optocool seeds summarise NAME CONFIG RUN..        learned_seeds.json and the seeds figure
    optocool report RUN | replot OUT                  rewrite a run's report.md; redraw a comparison

``--set section.key=value`` (repeatable; train, evaluate, run, compare, sweep, limits, configs) overrides one
key of the config (``section.table.key=value`` one of a sub-table: ``plant.membrane.aspect=1.1``); it is parsed and validated exactly like the TOML file's keys, and the run's config.json
records the result. ``evaluate`` takes only ``eval.*`` keys (the rest is fixed by the checkpoint).

Every expected failure (bad config, missing or stale FMU, mismatched or damaged checkpoint, a run
folder in use, a diverged training, a full disk or read-only folder) prints one line ``error: ...``
naming the problem and the fix, and exits with status 2 — no traceback. Run folders default to
``runs/<name>`` under the current directory.
"""

from __future__ import annotations

import argparse
import errno
import sys
from pathlib import Path


def _cmd_build(a):
    from optocool_plant.build import fmu_dir, fmu_dir_kind

    if a.where:
        print(a.out or fmu_dir())
        return
    if a.out is None:
        print(f"FMU folder: {fmu_dir()} ({fmu_dir_kind()})")
    from optocool.fmus import build_fmu

    build_fmu(a.preset, a.batch, a.out, binary=a.binary, modes=a.modes)


def _cmd_train(a):
    from optocool.loading import load_config
    from optocool.training.engine import train
    from optocool.training.runfolder import run_dir_for

    cfg = load_config(a.config, a.set)
    run_dir = Path(a.run_dir) if a.run_dir else run_dir_for(cfg.name)
    out = train(cfg, run_dir, resume=a.resume)
    _print_training(out)
    print(f"run written to {run_dir}")


def _print_training(out: dict) -> None:
    if out.get("seconds_per_epoch"):
        done = out["history"][len(out["history"]) - out["epochs_this_session"] :]
        total = out["seconds_per_epoch"] * len(done)  # the wall time of the session's epochs, as the bar's
        print(
            f"training: {out['seconds_per_epoch']:.2f} s/epoch, {total / 60:.1f} min for {len(done)} epochs "
            f"this session; rollout (FMU stepping + per-step policy) {100 * out['rollout_share']:.0f} %, "
            f"update {100 * (1 - out['rollout_share']):.0f} %"
        )


EVAL_OVERRIDES = ("eval.trajectories", "eval.steps", "eval.batch", "eval.greedy", "eval.readout", "eval.workers")


def _cmd_evaluate(a):
    from optocool.config import ConfigError
    from optocool.loading import override_config
    from optocool.studies.evaluate import evaluate
    from optocool.training.checkpoint import load_policy

    kw = {
        "trajectories": a.trajectories,
        "steps": a.steps,
        "greedy": False if a.sampled else None,
        "batch": a.batch,
        "readout": a.readout,
        "workers": None,
    }
    if a.set:
        for item in a.set:
            if item.partition("=")[0].strip() not in EVAL_OVERRIDES:
                raise ConfigError(
                    f"evaluate --set {item!r}: only {', '.join(EVAL_OVERRIDES)} can be set "
                    "(the rest is fixed by the run's checkpoint)"
                )
        e = override_config(load_policy(Path(a.run))[0], a.set, where="evaluate --set").eval
        given = {item.partition("=")[0].strip().split(".")[1] for item in a.set}
        for k in given:  # explicit --trajectories/--steps/--batch/--sampled win over --set
            if kw[k] is None:
                kw[k] = getattr(e, k)
    if kw["greedy"] is None:
        kw["greedy"] = True  # `optocool evaluate` is the greedy test unless told otherwise
    evaluate(Path(a.run), **kw)


def _cmd_compare(a):
    from optocool.config import ConfigError
    from optocool.loading import load_config
    from optocool.studies.compare import add_learned, add_learned_entries, compare, learned_seeds_path

    cfg = load_config(a.config, a.set)
    if a.learned_from is not None and not a.learned:
        raise ConfigError("--learned-from: give the entries to read from it with --learned ENTRY ...")
    if a.learned:
        learned_seeds_path(a.learned_from)  # a missing file is named before any work
    if a.add_policy:
        if not a.policy and not a.learned:
            raise ConfigError("--add-policy needs one --policy RUN or --learned ENTRY ...")
        if a.policy and len(a.policy) != 1:
            raise ConfigError("--add-policy needs one --policy RUN")
        out = Path(a.out) if a.out else None
        if a.policy:
            add_learned(cfg, Path(a.policy[0]), out_dir=out)
        if a.learned:
            add_learned_entries(cfg, a.learned, out_dir=out, learned_from=a.learned_from)
        return
    compare(
        cfg,
        policy_run=[Path(p) for p in a.policy] if a.policy else None,
        out_dir=Path(a.out) if a.out else None,
        trajectories=a.trajectories,
        steps=a.steps,
        batch=a.batch,
        scales=a.scales,
        only=a.only,
        learned=a.learned,
        learned_from=a.learned_from,
        workers=a.workers,
        tune_trajectories=a.tune_trajectories,
        tune_time=a.tune_time,
        resume=not a.no_resume,
    )


def _cmd_thermalization(a):
    from optocool.loading import load_config
    from optocool.studies.thermalization import thermalization
    from optocool.training.runfolder import runs_root

    cfg = load_config("thermalization")
    out = Path(a.out) if a.out else runs_root() / "thermalization"
    thermalization(cfg, out, trajectories=a.trajectories)
    print(f"results: {out}/report.md (fig_a1.png, thermalization.json)")


def _cmd_limits(a):
    import json

    from optocool.controllers.limits import format_limits, limits
    from optocool.loading import load_config

    cfg = load_config(a.config, a.set)
    lim = _interruptible(lambda: limits(cfg, dp=True, dp_check=a.dp_check, progress=_progress))
    print(json.dumps(lim, indent=1) if a.json else format_limits(lim))


def _progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _interruptible(work):
    """``work()`` in a helper thread while this one waits, so that Ctrl-C and SIGTERM are heard
    within ~0.1 s even while NumPy/SciPy run a long LAPACK call (a signal handler runs only in the
    main thread, between Python bytecodes); its result or exception is passed on."""
    import threading

    box = {}

    def run():
        try:
            box["out"] = work()
        except BaseException as e:  # re-raised in the caller's thread
            box["err"] = e

    t = threading.Thread(target=run, name="optocool-work", daemon=True)
    t.start()
    while t.is_alive():
        t.join(0.1)
    if "err" in box:
        raise box["err"]
    return box["out"]


def _cmd_run(a):
    """The main job: train, evaluate at t = 1000, and compare with the baseline controllers (no
    feedback, tuned cold damping, the tuned switching LQG: the strongest observation-limited law) on
    the same test set; the compare reuses the evaluation (each policy is evaluated once)."""
    from optocool.loading import load_config
    from optocool.studies.compare import compare
    from optocool.studies.evaluate import evaluate
    from optocool.training.engine import train
    from optocool.training.runfolder import run_dir_for

    cfg = load_config(a.config, a.set)
    run_dir = Path(a.run_dir) if a.run_dir else run_dir_for(cfg.name)
    _print_training(train(cfg, run_dir, resume=(run_dir / "checkpoint.pt").exists()))
    evaluate(run_dir)
    if not a.no_compare:
        import json

        metrics = json.loads((run_dir / "metrics.json").read_text())  # evaluate once: the compare reuses it
        compare(cfg, policy_run=run_dir, out_dir=run_dir / "compare", extended=False, policy_metrics={run_dir: metrics})
    print(
        f"results: {run_dir}/report.md (metrics.json, figures/*.png)"
        + ("" if a.no_compare else f"; learned policy beside the baselines: {run_dir}/compare/comparison.md")
    )


def _cmd_configs(a):
    from optocool.loading import format_config, load_config, shipped_configs

    if a.config is None:
        if a.set:
            from optocool.config import ConfigError

            raise ConfigError("configs --set: give a CONFIG to apply it to")
        for n, summary in shipped_configs().items():
            print(f"{n:32s} {summary}")
        print("keys and values of one: optocool configs CONFIG [--set section.key=value ...]")
        return
    print(format_config(load_config(a.config, a.set)))


def _cmd_sweep(a):
    from optocool.studies.sweep import sweep

    res = sweep(
        a.config,
        seeds=a.seeds,
        grid=a.grid or (),
        overrides=a.set or (),
        out=Path(a.out),
        address=a.address,
        num_cpus=a.num_cpus,
        cpus_per_trial=a.cpus_per_trial,
        max_retries=a.max_retries,
        run_figures=not a.no_run_figures,
    )
    print(f"results: {a.out}/sweep.md (sweep.json, figures)")
    return 0 if not res["counts"]["failed"] else 1


def _cmd_study_scaling(a):
    from optocool.studies.scaling import point_name, scaling, select_points

    if a.list:
        for p in select_points(a.points):
            print(point_name(p))
        return 0
    res = scaling(
        out=Path(a.out) if a.out else None,
        seeds=a.seeds,
        points=a.points,
        budget=a.budget,
        address=a.address,
        num_cpus=a.num_cpus,
        warm_start=a.warm_start,
    )
    n = len(res["points"])
    print(f"scaling: {n} point(s) finished; results: {a.out or 'runs/scaling_' + a.budget}/scaling.md (scaling.json)")
    return 0


def _cmd_study_robustness(a):
    from optocool.studies.robustness import TASKS, errors, robustness, select

    if a.list:
        table = errors()
        for task in select(a.tasks, TASKS, "tasks"):
            for name in select(a.errors, table, "errors"):
                print(f"{task}/{name}: {table[name].describe()}")
        return 0
    out = Path(a.out) if a.out else None
    res = robustness(out=out, budget=a.budget, tasks=a.tasks, names=a.errors, policies=a.policy)
    print(
        f"robustness: {len(res['points'])} point(s) finished; results: {out or 'runs/robustness_' + a.budget}/robustness.md"
    )
    return 0


def _add_plugin(p: argparse.ArgumentParser) -> None:
    # read (and imported) by optocool.plugins.plugin_args before parsing; declared for the help
    p.add_argument(
        "--plugin",
        action="append",
        default=argparse.SUPPRESS,
        metavar="MODULE",
        help="import a module or path/to/file.py that registers controllers, presets, observations or "
        "algorithms (repeatable; also the entry points 'optocool.plugins' and $OPTOCOOL_PLUGINS)",
    )


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one config key (repeatable), e.g. --set train.epochs=2",
    )


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilog's line breaks (the config list)."""


def _epilog() -> str:
    """The shipped config names (a help epilog; ``optocool configs`` lists their keys)."""
    from optocool_plant.params import PRESETS

    from optocool.loading import shipped_configs

    names = "\n".join(f"  {n:32s} {summary}" for n, summary in shipped_configs().items())
    return (
        "CONFIG is a TOML file, a run's config.json, or one of the shipped configs:\n"
        f"{names}\n"
        f"Plant presets: {', '.join(sorted(PRESETS))}. Keys and defaults: optocool configs [CONFIG].\n"
        "Units: time (dt, steps x dt) in 1/omega_1, frequencies in omega_1, energies in quanta."
    )


def parser() -> argparse.ArgumentParser:
    from optocool_plant.build import BINARIES
    from optocool_plant.params import PRESETS

    from optocool import __version__
    from optocool.policy_spec import DETERMINISTIC_READOUTS
    from optocool.studies.scaling import BUDGETS, DEFAULT_BUDGET

    ap = argparse.ArgumentParser(
        prog="optocool", description=__doc__.split("\n")[0], epilog=_epilog(), formatter_class=_Formatter
    )
    ap.add_argument("--version", action="version", version=f"optocool {__version__}")
    _add_plugin(ap)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    b = sub.add_parser(
        "build-fmu",
        help="build the plant FMU (--where: print the FMU folder)",
        description="Build the plant FMU MembraneCavity_<preset>_b<batch>.fmu into the FMU folder. "
        "Every command builds the FMUs it needs there itself; this one is for other FMI hosts.",
    )
    b.add_argument(
        "--preset",
        default="four_mode_linear",
        help=f"plant preset: {', '.join(PRESETS)} (default: four_mode_linear)",
    )
    b.add_argument(
        "--modes", type=int, default=None, help="number of modes N (default: the preset's; membrane: 1..1024)"
    )
    b.add_argument(
        "--batch", type=int, default=1, help="independent trajectories in one FMU instance, 1..100000 (default: 1)"
    )
    b.add_argument(
        "--binary",
        default="native",
        choices=BINARIES,
        help="FMI library: optocool's native one (default; compiled here, falls back to "
        "stock without a C compiler) or pythonfmu's stock one",
    )
    b.add_argument(
        "--out",
        default=None,
        help="output folder (default: the FMU folder: build/fmus/ of a source checkout, else "
        "$OPTOCOOL_HOME/fmus, $XDG_CACHE_HOME/optocool/fmus or ~/.cache/optocool/fmus)",
    )
    b.add_argument("--where", action="store_true", help="print the FMU folder (or --out) and exit; build nothing")
    b.set_defaults(fn=_cmd_build)
    r = sub.add_parser("run", help="main job: build, train, evaluate, report")
    r.add_argument(
        "config",
        nargs="?",
        default="four_mode_linear_filter",
        help="TOML file, run's config.json or shipped config name (default: four_mode_linear_filter, the best "
        "four-mode recipe: ties the switching LQG on all 5 seeds, docs/results/learned_filter)",
    )
    r.add_argument(
        "--run-dir",
        default=None,
        help="run folder (default: runs/<name> under the current directory); resumed if it has a checkpoint",
    )
    r.add_argument("--no-compare", action="store_true", help="skip the baseline comparison")
    _add_set(r)
    r.set_defaults(fn=_cmd_run)
    t = sub.add_parser("train", help="train a policy through the FMU (REINFORCE or PPO: train.algorithm)")
    t.add_argument("config", help="TOML file, run's config.json or shipped config name")
    t.add_argument("--run-dir", default=None, help="output folder (default: runs/<name> under the current directory)")
    t.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    _add_set(t)
    t.set_defaults(fn=_cmd_train)
    e = sub.add_parser("evaluate", help="evaluate a trained run")
    e.add_argument("run", help="run folder written by `optocool train`")
    e.add_argument(
        "--trajectories",
        type=int,
        default=None,
        help="fresh thermal test trajectories (default: the run's eval.trajectories)",
    )
    e.add_argument(
        "--steps",
        type=int,
        default=None,
        help="control steps of dt each per trajectory (default: the run's eval.steps)",
    )
    e.add_argument(
        "--batch",
        type=int,
        default=None,
        help="trajectories per FMU instance, must divide --trajectories (default: eval.batch, or all when fewer)",
    )
    e.add_argument("--sampled", action="store_true", help="sample actions from the policy")
    e.add_argument(
        "--readout",
        choices=DETERMINISTIC_READOUTS,
        default=None,
        help="deterministic readout (default: the run's eval.readout; argmax = the paper's)",
    )
    _add_set(e)
    e.set_defaults(fn=_cmd_evaluate)
    c = sub.add_parser("compare", help="baselines and learned policy side by side")
    c.add_argument("config", help="TOML file, run's config.json or shipped config name (the task)")
    c.add_argument("--policy", nargs="+", default=None, help="run folder(s) of trained policies, evaluated here")
    c.add_argument(
        "--learned",
        nargs="+",
        default=None,
        metavar="ENTRY",
        help="rows from docs/results/learned_seeds.json (each seed's result on the same test set), "
        "e.g. four_mode_linear_ppo",
    )
    c.add_argument(
        "--learned-from",
        default=None,
        metavar="PATH",
        help="the learned_seeds.json of --learned, or its folder (default: docs/results/ of the checkout "
        "optocool runs from, else of the current folder; an installed package ships none)",
    )
    c.add_argument("--scales", type=float, nargs="+", default=None, help="further kick scales s (linear coupling)")
    c.add_argument(
        "--only", nargs="+", default=None, metavar="KEY", help="only these controllers (registry keys; default: all)"
    )
    c.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: eval.workers, at least 2 on 2 cores)"
    )
    c.add_argument(
        "--tune-trajectories", type=int, default=None, help="tuning trajectories on the training seed (default: 1000)"
    )
    c.add_argument("--tune-time", type=float, default=None, help="tuning rollouts' length [1/omega_1] (default: 250)")
    c.add_argument("--no-resume", action="store_true", help="start afresh (ignore OUT/partial.json)")
    c.add_argument(
        "--out", default=None, help="output folder (default: runs/compare_<name>); resumed if it has results"
    )
    c.add_argument(
        "--trajectories", type=int, default=None, help="test trajectories per controller (default: eval.trajectories)"
    )
    c.add_argument("--steps", type=int, default=None, help="control steps of dt each (default: eval.steps)")
    c.add_argument(
        "--batch",
        type=int,
        default=None,
        help="trajectories per FMU instance (default: eval.batch, or all when fewer)",
    )
    c.add_argument(
        "--add-policy",
        action="store_true",
        help="add --policy RUN and/or --learned ENTRY rows to the existing comparison in --out (no baseline rerun)",
    )
    _add_set(c)
    c.set_defaults(fn=_cmd_compare)
    th = sub.add_parser("thermalization", help="paper Fig. A1 (a)-(d)")
    th.add_argument("--out", default=None, help="output folder (default: runs/thermalization)")
    th.add_argument("--trajectories", type=int, default=2000, help="ensemble size (= FMU batch; default: 2000)")
    th.set_defaults(fn=_cmd_thermalization)
    li = sub.add_parser("limits", help="exact lower bounds on the mean energy (full state, observation)")
    li.add_argument("config", help="TOML file, run's config.json or shipped config name")
    li.add_argument("--json", action="store_true", help="print the bounds as JSON")
    li.add_argument(
        "--dp-check",
        action="store_true",
        help="one parametric mode: also solve the DP optimum on the grid of half the spacing (its grid error; minutes)",
    )
    _add_set(li)
    li.set_defaults(fn=_cmd_limits)
    cf = sub.add_parser("configs", help="list the shipped configs, or one config's keys and values")
    cf.add_argument(
        "config",
        nargs="?",
        default=None,
        help="TOML file, run's config.json or shipped config name (default: list them)",
    )
    _add_set(cf)
    cf.set_defaults(fn=_cmd_configs)
    s = sub.add_parser("sweep", help="seeds x parameter grid of trainings + evaluations on Ray")
    s.add_argument("config", help="TOML file, run's config.json or shipped config name")
    s.add_argument("--seeds", type=int, nargs="+", required=True, help="training seeds (train.seed)")
    s.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2,...",
        help="scan a key over values (repeatable: the product of all grids)",
    )
    _add_set(s)
    s.add_argument("--out", required=True, help="sweep folder (one run folder per trial)")
    s.add_argument(
        "--address", default=None, help="Ray cluster address (e.g. HEAD_IP:6379 or auto); default: a local Ray"
    )
    s.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    s.add_argument(
        "--cpus-per-trial", type=float, default=None, help="CPUs Ray reserves per trial (default: train.workers)"
    )
    s.add_argument("--max-retries", type=int, default=3, help="retries of a trial whose worker died (default: 3)")
    s.add_argument(
        "--no-run-figures",
        action="store_true",
        help="skip each run folder's paper figures and report.md (sweep.md is still written)",
    )
    s.set_defaults(fn=_cmd_sweep)
    st = sub.add_parser(
        "study", help="the studies: scaling (N modes, detector noise; on Ray), robustness (a wrong model)"
    )
    studies = st.add_subparsers(
        dest="study", required=True, metavar="STUDY", help="the study to run: scaling, robustness"
    )
    sc = studies.add_parser(
        "scaling",
        help="how cooling N modes from one signal scales with N and detector noise (optocool.studies.scaling)",
        description="Every grid point: the bounds, the tuned baselines (registry compare) and the "
        "learned recipe (one Ray trial per seed); resumable: a finished point is not recomputed. "
        "Writes OUT/scaling.json, scaling.md, scaling_vs_N.png.",
    )
    sc.add_argument("--out", default=None, help="study folder (default: runs/scaling_<budget>); resumed")
    sc.add_argument(
        "--address", default=None, help="Ray cluster address (e.g. HEAD_IP:6379 or auto); default: a local Ray"
    )
    sc.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    sc.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="training seeds (default: standard and full 0 1 2, smoke 0)"
    )
    sc.add_argument(
        "--points", nargs="+", default=None, metavar="NAME", help="only these grid points (default: all; see --list)"
    )
    sc.add_argument(
        "--budget",
        choices=tuple(BUDGETS),
        default=DEFAULT_BUDGET,
        help="standard (default): the whole grid on 2 cores (600 x 20000 test, 300-trajectory tuning, "
        "3 seeds of the fast recipe; the estimate is printed at start, the measured cost is in "
        "docs/results/scaling/README.md); full: the 4000 x 20000 test set and the full tuning, for a Ray cluster "
        "(--address); smoke: 4 epochs, 200 x 4000; tiny: the tests' (default: %(default)s)",
    )
    sc.add_argument(
        "--warm-start",
        action="store_true",
        help="also the row 'learned, from the best baseline': the recipe fine-tuned from a clone of the point's "
        "best observation-limited baseline (train.teacher, its tuned parameters); doubles the learned cost",
    )
    sc.add_argument("--list", action="store_true", help="print the grid's point names and exit")
    sc.set_defaults(fn=_cmd_study_scaling)
    ro = studies.add_parser(
        "robustness",
        help="controllers built from a wrong model, tuned and tested on the true plant (optocool.studies.robustness)",
        description="Per task and model error (frequencies off by delta with random signs, couplings and "
        "detection weights off by 20 %%, a missing mode, the model identified from an open-loop record of "
        "T = 200, 1000, 5000): the model-based laws built on the wrong model and "
        "tuned on the FMU, beside the model-free laws and learned policies on the same test trajectories; "
        "resumable. Writes OUT/robustness.json, robustness.md, robustness_vs_delta.png.",
    )
    ro.add_argument("--out", default=None, help="study folder (default: runs/robustness_<budget>); resumed")
    ro.add_argument("--budget", choices=tuple(BUDGETS), default=DEFAULT_BUDGET,
                    help="the scaling study's budgets (test set and tuning sizes; default: %(default)s)")  # fmt: skip
    ro.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="four_mode, membrane_N8 (default: both)")
    ro.add_argument("--errors", nargs="+", default=None, metavar="NAME", help="only these model errors (see --list)")
    ro.add_argument("--policy", action="append", default=[], metavar="TASK=RUN",
                    help="a learned run evaluated beside the laws (repeatable; trained on the true plant)")  # fmt: skip
    ro.add_argument("--list", action="store_true", help="print the points (task/error: the model error) and exit")
    ro.set_defaults(fn=_cmd_study_robustness)
    for p in (b, r, t, e, c, th, li, cf, s, st, sc, ro):
        _add_plugin(p)
    _add_tools(sub)
    return ap


def _add_tools(sub) -> None:
    """The commands over files the others wrote: noise files, an FMU's variables, seeds, reports."""
    from optocool import noise_file
    from optocool.studies import fmu_docs, seeds

    nf = sub.add_parser(
        "noise-file",
        help="noise files for the FMU's input noise source: make one, simulate an FMU with one (fmpy)",
        description=noise_file.DESCRIPTION,
    )
    noise_file.add_arguments(nf)
    nf.set_defaults(fn=noise_file.run)
    fd = sub.add_parser(
        "fmu-docs",
        help="an FMU's variables as a Markdown table; a plot of the energies in an fmpy simulate CSV",
        description=fmu_docs.__doc__.split("\n")[0],
    )
    fmu_docs.add_arguments(fd)
    fd.set_defaults(fn=fmu_docs.run)
    se = sub.add_parser(
        "seeds", help="summarise trained seeds into learned_seeds.json and its figure", description=seeds.DESCRIPTION
    )
    seeds.add_arguments(se)
    se.set_defaults(fn=seeds.run)
    rp = sub.add_parser("report", help="rewrite a run's report.md from its metrics.json (optocool evaluate)")
    rp.add_argument("run", help="the run folder")
    rp.set_defaults(fn=_cmd_report)
    re_ = sub.add_parser("replot", help="redraw a comparison's figures and comparison.md from its comparison.json")
    re_.add_argument("out", help="the comparison folder (optocool compare --out)")
    re_.set_defaults(fn=_cmd_replot)
    for p in (nf, fd, se, rp, re_):
        _add_plugin(p)


def _cmd_report(a):
    from optocool.studies.report import write_report

    print(write_report(a.run))
    return 0


def _cmd_replot(a):
    from optocool.studies.compare import replot

    for path in replot(a.out):
        print(path)
    return 0


def os_error_message(e: OSError) -> str:
    """One line for an OSError: the file, the system's reason and the errno name (ENOSPC, EROFS, ...)."""
    name = errno.errorcode.get(e.errno, "") if e.errno else ""
    reason = e.strerror or str(e) or type(e).__name__
    where = f"{e.filename}: " if e.filename else ""
    tail = f" ({name})" if name else ""
    return " ".join(f"{where}{reason}{tail}".split())


class Stopped(BaseException):
    """SIGTERM or SIGHUP arrived (a job scheduler's stop, a closed terminal): unwinds like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: the signals that arrived during this :func:`main` (a signal inside an FMU call reaches the
#: caller as the FMU's error, FMUError: the signal, not that error, is then what is reported)
_SIGNALLED: list[int] = []


def _stop(signum, frame):
    _SIGNALLED.append(signum)
    raise Stopped(signum)


def _interrupt(signum, frame):
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt


def _signal_exit(signum: int, hint: str) -> int:
    """The one line and the exit status of a command stopped by ``signum``."""
    import signal

    if signum == signal.SIGINT:
        print(f"interrupted (checkpoints written so far are kept; {hint})", file=sys.stderr)
        return 130
    name = signal.Signals(signum).name
    print(f"stopped by {name} (checkpoints written so far are kept; {hint})", file=sys.stderr)
    return 128 + signum


#: the errors that are one line "error: ..." and status 2: (module, class); a module is never
#: imported for it (optocool.training.checkpoint loads torch: `optocool configs` would take 4 s)
_ONE_LINE_ERRORS = (
    ("optocool.config", "ConfigError"),
    ("optocool.fmi", "FMUError"),
    ("optocool.training.checkpoint", "CheckpointError"),
    ("optocool.training.guard", "NonFiniteError"),
    ("optocool.files", "RunFolderError"),
)


def _one_line_errors() -> tuple[type[BaseException], ...]:
    """The classes of :data:`_ONE_LINE_ERRORS` whose modules the command imported (an error of a
    module that was never imported cannot have been raised)."""
    return tuple(getattr(sys.modules[m], c) for m, c in _ONE_LINE_ERRORS if m in sys.modules)


def main(argv=None) -> int:
    """The command line; returns the exit status. Ctrl-C (at any moment, start-up and FMU calls
    included) gives one line and 130, SIGTERM and SIGHUP one line and 128 + the signal's number;
    the signal handlers are restored on return."""
    import signal

    _SIGNALLED.clear()
    handlers = {}
    try:
        for sig, fn in ((signal.SIGTERM, _stop), (signal.SIGHUP, _stop), (signal.SIGINT, _interrupt)):
            old = signal.getsignal(sig)
            if sig == signal.SIGINT and old is not signal.default_int_handler:
                continue  # Ctrl-C ignored or handled by the caller: leave it so
            signal.signal(sig, fn)
            handlers[sig] = old
    except ValueError:  # not the main thread: leave the signals alone
        pass
    hint = "resume with --resume"
    try:
        from optocool.plugins import PluginError, load_plugins, plugin_args

        argv = sys.argv[1:] if argv is None else list(argv)
        try:  # before the parser: its help and every registry then include what they add
            load_plugins(plugin_args(argv))
        except PluginError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        a = parser().parse_args(argv)
        if a.cmd in ("sweep", "run", "compare", "study", "limits", "configs", "build-fmu"):
            hint = "re-run the same command"
        try:
            rc = a.fn(a)
            sys.stdout.flush()  # a closed pipe's error comes here, not at the interpreter's exit
        except BrokenPipeError:  # `optocool configs X | head`: a quiet exit
            from optocool.files import closed_pipe

            return closed_pipe()
        except _one_line_errors() as e:
            if _SIGNALLED:  # the signal arrived inside an FMU call and came back as its error
                return _signal_exit(_SIGNALLED[-1], hint)
            print("error: " + " ".join(str(e).split()), file=sys.stderr)
            return 2
        except OSError as e:  # full disk, read-only or forbidden folder, ...: the reason, not a traceback
            if _SIGNALLED:
                return _signal_exit(_SIGNALLED[-1], hint)
            print(f"error: {os_error_message(e)}", file=sys.stderr)
            return 2
        return int(rc or 0)
    except KeyboardInterrupt:
        return _signal_exit(signal.SIGINT, hint)
    except Stopped as e:
        return _signal_exit(e.signum, hint)
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
