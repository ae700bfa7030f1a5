"""Wall time of the light commands, from process start to exit (issue 31, friction 6: `optocool
build-fmu --where` and `optocool configs` took 4.7-4.9 s importing torch; target < 1 s).

    python benchmarks/cli_startup.py [--repeats 5]

Runs each command ``--repeats`` times through the installed ``optocool`` beside this interpreter
(else ``python -m optocool``) and prints the minimum and median wall time, with the load average
(the machine is shared: the minimum is the figure to compare).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

COMMANDS = (["--help"], ["--version"], ["build-fmu", "--where"], ["configs"], ["configs", "four_mode_linear"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="runs per command (default 5)")
    a = ap.parse_args(argv)
    exe = Path(sys.executable).with_name("optocool")
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "optocool"]
    print(f"{' '.join(base)}; load average {os.getloadavg()[0]:.2f} (1 min); {os.cpu_count()} CPUs")
    for cmd in COMMANDS:
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            subprocess.run(base + cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
            times.append(time.perf_counter() - t0)
        print(f"  optocool {' '.join(cmd):34s} min {min(times):.2f} s, median {statistics.median(times):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
