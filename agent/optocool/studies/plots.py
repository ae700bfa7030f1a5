"""The paper's figures from a :class:`~optocool.rollout.RolloutResult` (matplotlib, Agg, PNG).

``plot_run(cfg, result, run_dir)`` writes ``run_dir/figures/``:

* ``fig2.png`` (one mode, the parametric task) or ``fig3.png`` (several modes): all seven panels
  (a)-(g) of paper Fig. 2 / Fig. 3, plus each panel alone as ``fig2a.png`` ... ``fig3g.png``;
* ``fig_a1e.png``: the learning curve (paper Fig. A1 (e)) from ``run_dir/learning_curve.csv`` if
  training wrote one.

Panels (lettered as in the paper; Fig. 2 puts the mean energy in (d) and the zoom in (e), Fig. 3
the zoom in (d), the phase-space clouds in (e) and the mean energy in (f)):

* trajectories q_j(t) of two example trajectories, all modes;
* their phase-space paths (q_j, p_j);
* the action sequences (for the parametric task the frequency shift Delta omega = 2 g2 I);
* a zoom on the actions with q and p over a few periods;
* the ensemble's mean energy vs time (log scale, band = +-1 standard error), per mode and total;
* initial (orange) vs final (blue) phase-space clouds per mode;
* histograms of initial vs final total energy (log-spaced bins).

:func:`plot_fig_a1` draws paper Fig. A1 (a)-(d) for :mod:`optocool.studies.thermalization`.
Units: time in 1/omega_1, energies in quanta, q and p dimensionless (E = (q^2 + p^2)/2).
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from optocool.config import ExperimentConfig  # noqa: E402
from optocool.rollout import RolloutResult  # noqa: E402
from optocool.training.runfolder import write_file  # noqa: E402

INITIAL = "#ff7f0e"  # orange, as in the paper
FINAL = "#1f77b4"  # blue
MODE_COLORS = ("#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666")
TRAJ_COLORS = ("#6a3d9a", "#33a02c")
T_LABEL = r"time $t$ [$1/\omega_1$]"
E_LABEL = "energy [quanta]"
DPI = 110


def save_figure(fig, path, dpi: int = DPI) -> Path:
    """Write ``fig`` to ``path`` atomically (its format from the suffix) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_file(path, lambda f: fig.savefig(f, format=path.suffix[1:] or "png", dpi=dpi))
    finally:
        plt.close(fig)
    return path


def _mode_color(j: int) -> str:
    return MODE_COLORS[j % len(MODE_COLORS)]


def _letter(ax, letter: str):
    ax.text(-0.02, 1.02, f"({letter})", transform=ax.transAxes, ha="right", va="bottom", fontsize=12, fontweight="bold")


#: above this many modes the per-mode axes of panels (b) and (e) get short titles and small ticks
#: (at N = 16 the long titles ran into each other)
MANY_MODES = 4
OMEGA = r"\omega"


def _sub(symbol: str, k: int) -> str:
    """Mathtext ``symbol`` with subscript k: braced, so that 10 is one subscript (not "q_1 0")."""
    return f"${symbol}_{{{k}}}$"


def _mode_label(j: int, cfg: ExperimentConfig) -> str:
    return f"mode {j + 1} ({_sub(OMEGA, j + 1)} = {cfg.plant.omega[j]:g})"


def _mode_title(j: int, cfg: ExperimentConfig, N: int) -> str:
    """The title of mode j's axis: :func:`_mode_label`, or "omega_j = 3.16" with many modes."""
    return _mode_label(j, cfg) if N <= MANY_MODES else f"{_sub(OMEGA, j + 1)} = {cfg.plant.omega[j]:.3g}"


def _mode_axes(ax, j: int, N: int, ticks: bool) -> None:
    """Labels q_j, p_j (q, p with one mode); with many modes small ticks (``ticks``), or none and
    one label "(q_j, p_j)" at the side (a grid of small axes has no room below each)."""
    if N > MANY_MODES and not ticks:
        ax.tick_params(labelbottom=False, labelleft=False)
        ax.set_ylabel(f"({_sub('q', j + 1)}, {_sub('p', j + 1)})", labelpad=1, fontsize=7)
        return
    ax.set_xlabel(_sub("q", j + 1) if N > 1 else "$q$", labelpad=1)
    ax.set_ylabel(_sub("p", j + 1) if N > 1 else "$p$", labelpad=1)
    if N > MANY_MODES:
        ax.tick_params(labelsize=6)
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(3))
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(3))


def action_signal(cfg: ExperimentConfig, actions: np.ndarray, quantised: bool = True) -> tuple[np.ndarray, str]:
    """What to plot for the actions: Delta omega = 2 g2 I (parametric task) or the action index.

    ``actions`` are action indices (``quantised``) or real drive values. Without a cavity the
    intensity I equals the drive level; with one the drive (input amplitude) is plotted instead.
    """
    a = np.asarray(actions)
    drive = cfg.drive_levels()[a.astype(int)] if quantised else a.astype(float)
    if cfg.plant.coupling == "quadratic" and not cfg.plant.cavity:
        return 2 * cfg.plant.g2[0] * drive, r"$\Delta\omega = 2 g^{(2)} I$ [$\omega_1$]"
    if quantised:
        return a.astype(float), "action $a$"
    return drive, "drive"


def _times(r: RolloutResult, dt: float) -> np.ndarray:
    return np.arange(r.example_q.shape[0]) * dt


# ----------------------------------------------------------------------------- panels
def panel_trajectories(fig, spec, cfg, r, letter="a"):
    """q_j(t) of the example trajectories (one axis per trajectory when there are several modes)."""
    t = _times(r, cfg.plant.dt)
    K, N = r.example_q.shape[1], r.example_q.shape[2]
    lw = 0.5 if t.size < 5000 else 0.35
    if N == 1:
        ax = fig.add_subplot(spec)
        for k in range(K):
            ax.plot(t, r.example_q[:, k, 0], lw=lw, color=TRAJ_COLORS[k % 2], label=f"trajectory {k + 1}")
        ax.set_ylabel("$q$")
        ax.set_xlabel(T_LABEL)
        ax.legend(loc="upper right", fontsize=8)
        _letter(ax, letter)
        return [ax]
    gs = spec.subgridspec(K, 1, hspace=0.08)
    axes = []
    for k in range(K):
        ax = fig.add_subplot(gs[k], sharex=axes[0] if axes else None)
        for j in range(N):
            ax.plot(t, r.example_q[:, k, j], lw=lw, color=_mode_color(j), label=_mode_label(j, cfg))
        ax.set_ylabel(f"$q_j$ (trajectory {k + 1})")
        if k < K - 1:
            ax.tick_params(labelbottom=False)
        axes.append(ax)
    axes[0].legend(loc="upper right", fontsize=7, ncol=min(N, 4))
    axes[-1].set_xlabel(T_LABEL)
    _letter(axes[0], letter)
    return axes


def _square(ax, x, y):
    lim = 1.05 * max(np.max(np.abs(x)), np.max(np.abs(y)), 1e-12)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal", adjustable="box")


def panel_phase_paths(fig, spec, cfg, r, letter="b"):
    """Phase-space paths (q_j, p_j) of the example trajectories, one axis per mode."""
    K, N = r.example_q.shape[1], r.example_q.shape[2]
    cols = 1 if N == 1 else 2
    rows = -(-N // cols)
    gs = spec.subgridspec(rows, cols, hspace=0.3, wspace=0.3)
    axes = []
    for j in range(N):
        ax = fig.add_subplot(gs[j // cols, j % cols])
        for k in range(K):
            q, p = r.example_q[:, k, j], r.example_p[:, k, j]
            ax.plot(q, p, lw=0.25 if q.size > 5000 else 0.5, color=TRAJ_COLORS[k % 2], label=f"trajectory {k + 1}")
            ax.plot(q[:1], p[:1], "o", ms=4, color=TRAJ_COLORS[k % 2])
        _square(ax, r.example_q[:, :, j], r.example_p[:, :, j])
        _mode_axes(ax, j, N, ticks=False)  # the scales are (e)'s
        if 1 < N <= MANY_MODES:  # with more, the labels q_j, p_j name the mode (titles would overlap)
            ax.set_title(_mode_label(j, cfg), fontsize=8)
        axes.append(ax)
    if N == 1:
        axes[0].set_title("colours: the trajectories of (a); dot: start", fontsize=8)
    else:
        axes[-1].legend(loc="lower right", fontsize=6, handlelength=1.0, framealpha=0.8)
    _letter(axes[0], letter)
    return axes


def _running_mean(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or x.size < n:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = (c[n:] - c[:-n]) / n
    return np.concatenate([np.full(n // 2, np.nan), out, np.full(x.size - out.size - n // 2, np.nan)])


def panel_actions(fig, spec, cfg, r, letter="c", quantised=True):
    """Action sequences of the example trajectories, with their running mean over one period."""
    K = r.example_actions.shape[1]
    t = np.arange(r.example_actions.shape[0]) * cfg.plant.dt
    period = int(round(2 * np.pi / min(cfg.plant.omega) / cfg.plant.dt))
    gs = spec.subgridspec(K, 1, hspace=0.08)
    axes = []
    for k in range(K):
        ax = fig.add_subplot(gs[k], sharex=axes[0] if axes else None)
        y, label = action_signal(cfg, r.example_actions[:, k], quantised)
        ax.plot(t, y, lw=0.2 if t.size > 5000 else 0.6, color=TRAJ_COLORS[k % 2], alpha=0.7)
        ax.plot(t, _running_mean(y, period), lw=1.2, color="k", label=f"running mean over {period * cfg.plant.dt:.3g}")
        ax.set_ylabel(label, fontsize=8)
        ax.text(
            0.01,
            0.97,
            f"trajectory {k + 1}",
            transform=ax.transAxes,
            fontsize=8,
            va="top",
            color=TRAJ_COLORS[k % 2],
            bbox=dict(facecolor="white", alpha=0.7, lw=0),
        )
        if k < K - 1:
            ax.tick_params(labelbottom=False)
        axes.append(ax)
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel(T_LABEL)
    _letter(axes[0], letter)
    return axes


def panel_zoom(fig, spec, cfg, r, letter="e", quantised=True, start: float = 0.0, periods: float = 4.0):
    """Zoom on a few periods: the action (top), q (middle) and p (bottom).

    One mode: both example trajectories. Several modes: trajectory 1, every mode.
    """
    dt = cfg.plant.dt
    S = r.example_actions.shape[0]
    n = max(2, min(S, int(round(periods * 2 * np.pi / min(cfg.plant.omega) / dt))))
    i0 = min(max(int(round(start / dt)), 0), S - n)
    edges = (i0 + np.arange(n + 1)) * dt
    K, N = r.example_q.shape[1], r.example_q.shape[2]
    gs = spec.subgridspec(3, 1, hspace=0.08)
    axa = fig.add_subplot(gs[0])
    axq = fig.add_subplot(gs[1], sharex=axa)
    axp = fig.add_subplot(gs[2], sharex=axa)
    series = (
        [(k, 0, TRAJ_COLORS[k % 2], f"trajectory {k + 1}") for k in range(K)]
        if N == 1
        else [(0, j, _mode_color(j), f"mode {j + 1}") for j in range(N)]
    )
    for k in range(K) if N == 1 else [0]:
        y, label = action_signal(cfg, r.example_actions[i0 : i0 + n, k], quantised)
        axa.stairs(y, edges, color=TRAJ_COLORS[k % 2] if N == 1 else "k", lw=1.0, label=f"trajectory {k + 1}")
    axa.set_ylabel(label, fontsize=8)
    for k, j, col, lab in series:
        axq.plot(edges, r.example_q[i0 : i0 + n + 1, k, j], color=col, lw=1.0, label=lab)
        axp.plot(edges, r.example_p[i0 : i0 + n + 1, k, j], color=col, lw=1.0, label=lab)
    axq.set_ylabel("$q$" if N == 1 else "$q_j$ (traj. 1)")
    axp.set_ylabel("$p$" if N == 1 else "$p_j$ (traj. 1)")
    for ax in (axq, axp):
        ax.axhline(0, color="0.7", lw=0.5, zorder=0)
    (axa if N == 1 else axq).legend(loc="upper right", fontsize=7, ncol=2 if N > 1 else 1)
    for ax in (axa, axq):
        ax.tick_params(labelbottom=False)
    axp.set_xlabel(T_LABEL)
    axp.set_xlim(edges[0], edges[-1])
    _letter(axa, letter)
    return [axa, axq, axp]


def panel_mean_energy(fig, spec, cfg, r, letter="d"):
    """Ensemble mean energy vs time (log y), band = +-1 SE; every mode and the total."""
    ax = fig.add_subplot(spec)
    t = r.times
    N = r.mean_energy.shape[1]
    if N > 1:
        for j in range(N):
            m, s = r.mean_energy[:, j], r.se_energy[:, j]
            ax.fill_between(t, np.maximum(m - s, 1e-12), m + s, color=_mode_color(j), alpha=0.25, lw=0)
            ax.plot(t, m, color=_mode_color(j), lw=1.0, label=f"mode {j + 1}")
    ax.fill_between(
        t, np.maximum(r.mean_total - r.se_total, 1e-12), r.mean_total + r.se_total, color="k", alpha=0.2, lw=0
    )
    ax.plot(t, r.mean_total, color="k", lw=1.6, label="total" if N > 1 else "mean energy")
    thermal = float(np.sum(np.asarray(cfg.plant.nbar) + 0.5))
    ax.axhline(thermal, color="0.5", ls="--", lw=0.8, label=rf"thermal $\sum_j(\bar n_j + 1/2)$ = {thermal:g}")
    ax.set_yscale("log")
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel(T_LABEL)
    ax.set_ylabel(f"mean {E_LABEL}")
    ax.legend(loc="upper right", fontsize=7, ncol=2 if N > 1 else 1)
    ax.grid(True, which="major", alpha=0.3)
    M = r.initial.shape[0]
    ax.text(0.02, 0.03, f"{M} trajectories, band: $\\pm$1 SE", transform=ax.transAxes, fontsize=7)
    _letter(ax, letter)
    return [ax]


def panel_clouds(fig, spec, cfg, r, letter="f", max_points: int = 4000):
    """Initial (orange) vs final (blue) phase-space points of every trajectory, one axis per mode."""
    N = r.initial.shape[1]
    gs = spec.subgridspec(1, N, wspace=0.25)
    M = r.initial.shape[0]
    idx = np.arange(M) if M <= max_points else np.linspace(0, M - 1, max_points).astype(int)
    size = float(np.clip(6000 / idx.size, 1.5, 16))
    axes = []
    for j in range(N):
        ax = fig.add_subplot(gs[j])
        qi, pi_ = r.initial[idx, j, 0], r.initial[idx, j, 1]
        qf, pf = r.final[idx, j, 0], r.final[idx, j, 1]
        ax.scatter(qi, pi_, s=size, color=INITIAL, alpha=0.5, lw=0, label="initial", rasterized=True)
        ax.scatter(qf, pf, s=size, color=FINAL, alpha=0.8, lw=0, label="final", rasterized=True)
        lim = np.quantile(np.abs(np.concatenate([qi, pi_, qf, pf])), 0.999) * 1.1
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal", adjustable="box")
        _mode_axes(ax, j, N, ticks=True)
        if N > 1:
            ax.set_title(_mode_title(j, cfg, N), fontsize=8 if N <= MANY_MODES else 7)
        axes.append(ax)
    axes[-1].legend(loc="upper right", fontsize=7, markerscale=max(1.0, 4 / np.sqrt(size)))
    _letter(axes[0], letter)
    return axes


def _log_bins(*samples, n: int = 60) -> np.ndarray:
    allv = np.concatenate([np.asarray(s).ravel() for s in samples])
    pos = allv[allv > 0]
    lo, hi = (np.quantile(pos, 1e-4), pos.max()) if pos.size else (1e-3, 1.0)
    return np.logspace(np.log10(lo) - 0.05, np.log10(hi) + 0.05, n + 1)


def panel_energy_histogram(fig, spec, cfg, r, letter="g"):
    """Histograms of the initial and final total energies (log-spaced bins, counts per bin)."""
    ax = fig.add_subplot(spec)
    e0 = 0.5 * (r.initial**2).sum(axis=(1, 2))
    ef = 0.5 * (r.final**2).sum(axis=(1, 2))
    bins = _log_bins(e0, ef, n=int(np.clip(2 * np.sqrt(e0.size), 15, 60)))
    ax.hist(e0, bins=bins, color=INITIAL, alpha=0.6, label=f"initial (mean {e0.mean():.3g})")
    ax.hist(ef, bins=bins, color=FINAL, alpha=0.6, label=f"final (mean {ef.mean():.3g})")
    for e, c in ((e0, INITIAL), (ef, FINAL)):
        ax.axvline(e.mean(), color=c, lw=1.2, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel(f"total {E_LABEL}")
    ax.set_ylabel(f"trajectories per bin (of {e0.size})")
    ax.legend(loc="upper left", fontsize=7)
    _letter(ax, letter)
    return [ax]


# ----------------------------------------------------------------------------- figures
def _panels(cfg: ExperimentConfig, quantised: bool):
    """(letter, function, kwargs, individual figsize) in paper order for Fig. 2 (N = 1) or Fig. 3."""
    if cfg.plant.n_modes == 1:
        return [
            ("a", panel_trajectories, {}, (8, 3)),
            ("b", panel_phase_paths, {}, (4.5, 4.5)),
            ("c", panel_actions, {"quantised": quantised}, (8, 4)),
            ("d", panel_mean_energy, {}, (5.5, 4)),
            ("e", panel_zoom, {"quantised": quantised}, (6, 5)),
            ("f", panel_clouds, {}, (4.5, 4.5)),
            ("g", panel_energy_histogram, {}, (5.5, 4)),
        ]
    return [
        ("a", panel_trajectories, {}, (9, 5)),
        ("b", panel_phase_paths, {}, (6, 6)),
        ("c", panel_actions, {"quantised": quantised}, (9, 4)),
        ("d", panel_zoom, {"quantised": quantised}, (7, 6)),
        ("e", panel_clouds, {}, (14, 4)),
        ("f", panel_mean_energy, {}, (7, 4.5)),
        ("g", panel_energy_histogram, {}, (6, 4.5)),
    ]


def task_figure(cfg: ExperimentConfig, r: RolloutResult, path: str | Path, quantised: bool = True) -> Path:
    """All panels of paper Fig. 2 (one mode) or Fig. 3 (several modes) in one PNG."""
    panels = {p[0]: p for p in _panels(cfg, quantised)}
    single = cfg.plant.n_modes == 1
    # a fixed grid (not constrained layout, which shrinks the equal-aspect phase-space axes)
    if single:
        fig = plt.figure(figsize=(16, 13))
        gs = fig.add_gridspec(
            3,
            3,
            width_ratios=[1.1, 1.1, 1],
            height_ratios=[0.8, 1, 1.1],
            left=0.05,
            right=0.98,
            bottom=0.05,
            top=0.93,
            wspace=0.25,
            hspace=0.28,
        )
        where = {
            "a": gs[0, :2],
            "b": gs[0, 2],
            "c": gs[1, :2],
            "d": gs[1, 2],
            "e": gs[2, 0],
            "f": gs[2, 1],
            "g": gs[2, 2],
        }
        title = "Single-mode parametric cooling (paper Fig. 2)"
    else:
        fig = plt.figure(figsize=(17, 19))
        gs = fig.add_gridspec(
            4,
            3,
            height_ratios=[1.15, 1.1, 0.75, 0.9],
            width_ratios=[1, 1, 0.9],
            left=0.055,
            right=0.98,
            bottom=0.035,
            top=0.95,
            wspace=0.3,
            hspace=0.25,
        )
        where = {
            "a": gs[0, :2],
            "b": gs[0, 2],
            "c": gs[1, :2],
            "d": gs[1, 2],
            "e": gs[2, :],
            "f": gs[3, :2],
            "g": gs[3, 2],
        }
        title = f"Simultaneous cooling of {cfg.plant.n_modes} modes (paper Fig. 3)"
    for letter, (_, fn, kw, _) in panels.items():
        fn(fig, where[letter], cfg, r, letter=letter, **kw)
    M, T = r.initial.shape[0], r.times[-1]
    fig.suptitle(
        f"{title}: {r.name}, {M} trajectories, T = {T:g} / $\\omega_1$ "
        f"({int(round(T / cfg.plant.dt))} steps of dt = {cfg.plant.dt:g})",
        fontsize=13,
    )
    return save_figure(fig, path)


def panel_figures(
    cfg: ExperimentConfig,
    r: RolloutResult,
    out_dir: str | Path,
    prefix: str,
    quantised: bool = True,
    on_figure: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Each panel alone: ``<prefix><letter>.png``; ``on_figure(path)`` after each is written."""
    out = []
    for letter, fn, kw, size in _panels(cfg, quantised):
        fig = plt.figure(figsize=size, layout="constrained")
        fn(fig, fig.add_gridspec(1, 1)[0], cfg, r, letter=letter, **kw)
        out.append(save_figure(fig, Path(out_dir) / f"{prefix}{letter}.png"))
        if on_figure is not None:
            on_figure(out[-1])
    return out


def read_learning_curve(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of learning_curve.csv (written by training) as float arrays. A file written before the
    rename of its ``baseline`` column gives that column as ``return_baseline``."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    cols = {}
    for k in rows[0]:
        try:
            cols[k] = np.array([float(r[k]) if r[k] not in ("", None) else np.nan for r in rows])
        except ValueError:
            continue
    if "baseline" in cols and "return_baseline" not in cols:
        cols["return_baseline"] = cols.pop("baseline")
    return cols


def plot_learning_curve(csv_path: str | Path, out_path: str | Path, label: str = "") -> Path | None:
    """Paper Fig. A1 (e): mean return per epoch (band: +-1 std over the batch) and the batch's mean
    final energy. Returns None when ``csv_path`` does not exist or has no ``epoch``/``mean_return``."""
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        return None
    c = read_learning_curve(csv_path)
    if "epoch" not in c or "mean_return" not in c:
        return None
    has_e = "mean_final_energy" in c
    fig, axes = plt.subplots(
        2 if has_e else 1, 1, figsize=(7, 6 if has_e else 3.5), sharex=True, layout="constrained", squeeze=False
    )
    ax = axes[0, 0]
    ep, m = c["epoch"], c["mean_return"]
    if "std_return" in c:
        ax.fill_between(
            ep,
            m - c["std_return"],
            m + c["std_return"],
            color="C0",
            alpha=0.2,
            lw=0,
            label=r"$\pm$1 std over the batch",
        )
    ax.plot(ep, m, color="C0", lw=1.2, label=f"mean return {label}".strip())
    ax.set_ylabel("return $R$ [quanta]")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    _letter(ax, "e")
    if has_e:
        ax2 = axes[1, 0]
        ax2.plot(ep, c["mean_final_energy"], color="C3", lw=1.2)
        ax2.set_yscale("log")
        ax2.set_ylabel(f"mean final {E_LABEL}")
        ax2.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("epoch")
    fig.suptitle("Learning curve (paper Fig. A1 (e))" + (f": {label}" if label else ""))
    return save_figure(fig, out_path)


def plot_run(
    cfg: ExperimentConfig,
    r: RolloutResult,
    run_dir: str | Path,
    individual: bool = True,
    quantised: bool = True,
    progress: bool = False,
) -> list[Path]:
    """Every figure of an evaluated run into ``run_dir/figures`` (see the module docstring);
    ``progress``: a bar counting the figures (they take 17-33 s after a 1 s evaluation)."""
    from optocool.progress import tqdm

    fig_dir = Path(run_dir) / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    prefix = "fig2" if cfg.plant.n_modes == 1 else "fig3"
    n = 2 + (len(_panels(cfg, quantised)) if individual else 0)  # the task figure, the panels, the curve
    with tqdm(total=n, desc=f"figures {cfg.name}", unit="figure", disable=not progress) as bar:

        def done(path: Path) -> None:
            bar.set_postfix_str(path.name, refresh=False)
            bar.update(1)

        out = [task_figure(cfg, r, fig_dir / f"{prefix}.png", quantised)]
        done(out[0])
        if individual:
            out += panel_figures(cfg, r, fig_dir, prefix, quantised, on_figure=done)
        lc = plot_learning_curve(Path(run_dir) / "learning_curve.csv", fig_dir / "fig_a1e.png", cfg.name)
        if lc:
            out.append(lc)
        done(lc or fig_dir / "fig_a1e.png (no learning curve)")
    return out


# ----------------------------------------------------------------------------- Fig. A1 (a)-(d)
def plot_fig_a1(d: dict, path: str | Path) -> Path:
    """Paper Fig. A1 (a)-(d), thermalisation without feedback, from the arrays of
    :func:`optocool.studies.thermalization.thermalization` (keys documented there)."""
    fig = plt.figure(figsize=(13, 10.5), layout="constrained")
    gs = fig.add_gridspec(2, 2)
    ebar = d["ebar"]
    cols = {"boltzmann": "k", "initial": "#1f5fd6", "final": "#d62728"}
    names = {
        "boltzmann": rf"Boltzmann sample ($\bar n$ + 1/2 = {ebar:g})",
        "initial": f"initial (t = 0, mean {d['e_initial_mean']:.3g})",
        "final": f"evolved (t = {d['t_end']:.3g})",
    }
    # (a) phase space
    ax = fig.add_subplot(gs[0, 0])
    for key in ("boltzmann", "final", "initial"):
        q, p = d[key][:, 0], d[key][:, 1]
        ax.scatter(
            q, p, s=2, color=cols[key], alpha=0.45 if key != "initial" else 0.9, lw=0, label=names[key], rasterized=True
        )
    lim = 1.05 * np.abs(np.concatenate([d["boltzmann"], d["final"]])).max()
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("$q$")
    ax.set_ylabel("$p$")
    ax.legend(loc="upper right", fontsize=7, markerscale=4)
    _letter(ax, "a")
    # (b) energy histograms on a log axis: density per unit ln E, with the exponential laws
    ax = fig.add_subplot(gs[0, 1])
    es = {k: 0.5 * (d[k] ** 2).sum(1) for k in ("boltzmann", "initial", "final")}
    bins = _log_bins(*es.values(), n=70)
    for key in ("boltzmann", "final", "initial"):
        if not np.any(es[key] > 0):
            continue
        w = np.full(es[key].size, 1.0 / (es[key].size * np.log(bins[1] / bins[0])))
        ax.hist(es[key], bins=bins, weights=w, histtype="step", lw=1.4, color=cols[key], label=names[key])
    x = np.logspace(np.log10(bins[0]), np.log10(bins[-1]), 400)
    ax.plot(
        x,
        x / ebar * np.exp(-x / ebar),
        color="0.4",
        ls="--",
        lw=1.2,
        label=r"Boltzmann: $(E/\bar E)\,e^{-E/\bar E}$, $\bar E = \bar n + 1/2$",
    )
    e0 = d["initial_energy"]
    if e0 > 0:
        ax.plot(
            x,
            x / e0 * np.exp(-x / e0),
            color=cols["initial"],
            ls=":",
            lw=1.2,
            label=rf"$(E/E_0)\,e^{{-E/E_0}}$, $E_0$ = {e0:.3g}",
        )
    else:
        ax.text(
            0.02,
            0.95,
            "initial state: all at the origin (E = 0)",
            transform=ax.transAxes,
            color=cols["initial"],
            fontsize=8,
            va="top",
        )
    ax.set_xscale("log")
    ax.set_xlim(bins[0], bins[-1])
    ax.set_ylim(0, 0.62)
    ax.set_xlabel(E_LABEL)
    ax.set_ylabel(r"probability density per unit $\ln E$")
    ax.legend(loc="upper center", fontsize=7, ncol=2)
    ax.set_title(f"KS test of the evolved energies against the exponential law: p = {d['ks_pvalue']:.2f}", fontsize=8)
    _letter(ax, "b")
    # (c) two example trajectories from near zero energy
    sub = gs[1, 0].subgridspec(2, 2, height_ratios=[1.6, 1], hspace=0.15)
    ax = fig.add_subplot(sub[0, :])
    for k in range(d["example_e"].shape[1]):
        amp = np.sqrt(2 * d["example_e"][:, k])
        ax.fill_between(
            d["times"],
            -amp,
            amp,
            color=TRAJ_COLORS[k % 2],
            alpha=0.35,
            lw=0,
            label=f"trajectory {k + 1} ($E_0$ = {d['example_e0'][k]:.2g})",
        )
    env = np.sqrt(2 * d["analytic"])
    ax.plot(d["times"], env, color="0.2", ls="--", lw=0.9, label=r"$\pm\sqrt{2\langle E\rangle}$ (analytic)")
    ax.plot(d["times"], -env, color="0.2", ls="--", lw=0.9)
    ax.set_xlim(0, d["t_end"])
    ax.set_xlabel(T_LABEL)
    ax.set_ylabel("$q$")
    ax.set_title(
        r"$q(t)$ oscillates (period $2\pi$) within $\pm\sqrt{2E(t)}$, shaded; "
        f"E sampled every h = {d['h']:g}",
        fontsize=8,
    )
    ax.legend(loc="upper left", fontsize=7)
    _letter(ax, "c")
    for i, (tk, qk, title) in enumerate(
        ((d["fine_start_t"], d["fine_start_q"], "start"), (d["fine_end_t"], d["fine_end_q"], "end"))
    ):
        a2 = fig.add_subplot(sub[1, i])
        for k in range(qk.shape[1]):
            a2.plot(tk, qk[:, k], lw=0.8, color=TRAJ_COLORS[k % 2])
        a2.set_xlim(tk[0], tk[-1])
        a2.set_title(f"{title}, every step dt = {d['fine_dt']:g}", fontsize=8)
        a2.set_xlabel(T_LABEL, fontsize=8)
        a2.set_ylabel("$q$", fontsize=8)
        a2.tick_params(labelsize=7)
        a2.ticklabel_format(axis="x", useOffset=False)
        a2.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(4))
    # (d) mean energy vs time with the analytic law and the residuals in SE
    sub = gs[1, 1].subgridspec(2, 1, height_ratios=[3, 1], hspace=0.05)
    ax = fig.add_subplot(sub[0])
    t, m, se = d["times"], d["mean"], d["se"]
    ax.fill_between(t, m - se, m + se, color="#d62728", alpha=0.25, lw=0)
    ax.plot(t, m, color="#d62728", lw=1.2, label=f"simulation (FMU, {d['trajectories']} trajectories, $\\pm$1 SE)")
    ax.plot(
        t,
        d["analytic"],
        color="k",
        ls="--",
        lw=1.0,
        label=r"$(\bar n+\frac{1}{2})(1-e^{-\gamma t}) + E_0 e^{-\gamma t}$",
    )
    ax.axhline(ebar, color="0.6", lw=0.6)
    ax.set_xlim(0, d["t_end"])
    ax.set_ylabel(f"mean {E_LABEL}")
    ax.tick_params(labelbottom=False)
    ax.legend(loc="lower right", fontsize=7)
    sec = ax.secondary_xaxis("top", functions=(lambda x: x * d["gamma"], lambda x: x / d["gamma"]))
    sec.set_xlabel(r"$\gamma t$", fontsize=8)
    _letter(ax, "d")
    ax = fig.add_subplot(sub[1], sharex=ax)
    z = (m - d["analytic"]) / np.where(se > 0, se, np.inf)
    ax.plot(t, z, color="#d62728", lw=0.6)
    ax.axhline(0, color="k", lw=0.6)
    for s in (-2, 2):
        ax.axhline(s, color="0.6", lw=0.6, ls=":")
    ax.set_ylim(-5, 5)
    ax.set_ylabel("(sim - analytic)/SE", fontsize=8)
    ax.set_xlabel(T_LABEL)
    fig.suptitle(
        rf"Thermalisation of one mode without feedback (paper Fig. A1): $\gamma$ = {d['gamma']:g}, "
        rf"$\bar n$ = {ebar - 0.5:g}, exact FMU steps h = {d['h']:g}",
        fontsize=12,
    )
    return save_figure(fig, path)
