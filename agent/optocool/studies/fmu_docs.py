"""Helpers behind docs/using_the_fmu.md: the variables table from an FMU's model description, and a
plot of the energies in a CSV written by ``fmpy simulate`` (installed with optocool)::

    FMUS=$(optocool build-fmu --where)
    optocool fmu-docs table $FMUS/MembraneCavity_four_mode_linear_b1.fmu
    optocool fmu-docs plot default.csv default.png \\
        --fmu $FMUS/MembraneCavity_four_mode_linear_b1.fmu

``table`` prints a Markdown table with one row per variable family (``q[b,j]`` for all b, j),
``plot`` draws the mode energies E_j(t) and the total with the no-feedback mean
<E_j(t)> = (nbar_j + 1/2)(1 - exp(-gamma_j t)) of a start at rest (gamma, nbar read from the FMU).
"""

from __future__ import annotations

import argparse
import csv
import re
from collections import OrderedDict
from pathlib import Path

import numpy as np


def _fmt(x) -> str:
    if isinstance(x, str):
        return x
    return f"{float(x):g}"


def variables_table(fmu: str | Path) -> str:
    """Markdown table of the FMU's variables, grouped by name with the indices as b, j, k."""
    from fmpy import read_model_description

    md = read_model_description(str(fmu))
    by_name = {v.name: v for v in md.modelVariables}
    n_modes = int(by_name["n_modes"].start)
    batch = int(by_name["batch_size"].start)
    groups: OrderedDict[str, list] = OrderedDict()
    for v in md.modelVariables:
        m = re.match(r"^(\w+)(?:\[([\d,]+)\])?$", v.name)
        groups.setdefault(m.group(1), []).append((m.group(2), v))
    rows = [
        "| name | count | type | causality | variability | unit | start | description |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for base, items in groups.items():
        idx, v = items[0]
        if idx is None:
            pattern = base
        else:
            arity = idx.count(",") + 1
            letters = {1: "j" if len(items) == n_modes and len(items) != batch else "b", 2: "b,j", 3: "b,j,k"}[arity]
            pattern = f"{base}[{letters}]"
        starts = [it[1].start for it in items]
        if all(s is None for s in starts):
            start = "(calculated)"
        elif len(set(map(str, starts))) == 1:
            start = _fmt(starts[0])
        else:
            start = ", ".join(_fmt(s) for s in starts)
        desc = (v.description or "").replace("|", "\\|")
        rows.append(
            f"| `{pattern}` | {len(items)} | {v.type} | {v.causality} | {v.variability} | "
            f"{v.unit or ''} | {start} | {desc} |"
        )
    de = md.defaultExperiment
    head = (
        f"{md.modelName}: {n_modes} mode(s), batch {batch}, FMI {md.fmiVersion} co-simulation; "
        f"default experiment t = {_fmt(de.startTime)} to {_fmt(de.stopTime)}, step {_fmt(de.stepSize)}."
    )
    return head + "\n\n" + "\n".join(rows)


def plot_energies(csv_path: str | Path, png: str | Path, fmu: str | Path | None = None) -> Path:
    """Plot E_j(t) and E_total(t) of trajectory 1 from an ``fmpy simulate`` CSV into ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    head, data = rows[0], np.array(rows[1:], dtype=float)
    col = {h: data[:, i] for i, h in enumerate(head)}
    t = col["time"]
    modes = sorted((h for h in head if re.fullmatch(r"energy\[1,\d+\]", h)), key=lambda h: int(h.split(",")[1][:-1]))
    if not modes:
        raise SystemExit(
            f"{csv_path}: no energy[1,j] columns (simulate with --output-variables energy[1,1] ... energy_total[1])"
        )
    gamma = nbar = None
    if fmu is not None:
        from fmpy import read_model_description

        v = {x.name: x for x in read_model_description(str(fmu)).modelVariables}
        gamma = [float(v[f"gamma[{j + 1}]"].start) for j in range(len(modes))]
        nbar = [float(v[f"nbar[{j + 1}]"].start) for j in range(len(modes))]

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, h in enumerate(modes):
        ax.plot(t, col[h], lw=0.8, color=colors[j], label=f"$E_{j + 1}$")
        if gamma is not None:
            ax.plot(t, (nbar[j] + 0.5) * (1 - np.exp(-gamma[j] * t)), ls="--", lw=1, color=colors[j])
    if "energy_total[1]" in col:
        ax.plot(t, col["energy_total[1]"], lw=1.2, color="k", label="$E$ total")
        if gamma is not None:
            mean = sum((n + 0.5) * (1 - np.exp(-g * t)) for g, n in zip(gamma, nbar))
            ax.plot(t, mean, ls="--", lw=1, color="k", label=r"mean $\sum_j(\bar n_j+\frac{1}{2})(1-e^{-\gamma_j t})$")
    ax.set_xlabel(r"time $t$ [$1/\omega_1$]")
    ax.set_ylabel("energy [quanta]")
    ax.set_title("FMU default experiment: one trajectory thermalising from rest (no feedback)", fontsize=10)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)
    return png


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The arguments of ``optocool fmu-docs`` (table, plot) on ``ap``."""
    sub = ap.add_subparsers(dest="docs_cmd", required=True, metavar="ACTION", help="table or plot")
    a = sub.add_parser("table", help="Markdown table of the FMU's variables")
    a.add_argument("fmu", help="the FMU")
    b = sub.add_parser("plot", help="plot energies from an fmpy simulate CSV")
    b.add_argument("csv", help="the CSV written by fmpy simulate")
    b.add_argument("png", help="the figure to write")
    b.add_argument("--fmu", help="the simulated FMU (adds the mean thermalisation curves)")


def run(args: argparse.Namespace) -> int:
    """``optocool fmu-docs table|plot``."""
    if args.docs_cmd == "table":
        print(variables_table(args.fmu))
    else:
        print(plot_energies(args.csv, args.png, args.fmu))
    return 0


def main(argv=None):
    """``python -m optocool.studies.fmu_docs``: the same command as ``optocool fmu-docs``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(ap)
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    import sys

    from optocool.files import run_main

    sys.exit(run_main(main))
