"""Command-line start-up: wall time of ``--help`` and of bad-option errors (issue 12, item 3).

Each command runs in a fresh interpreter, as a user's shell would start it, ``--repeats`` times;
the median and the slowest are printed beside two baselines measured in the same run: an empty
interpreter (``python -c pass``) and ``import jax`` (what every command paid before the
submodules of ``hbm`` loaded lazily). The goal is <= 0.3 s for every line but the baselines.

    python benchmarks/cli_startup.py              # 7 repeats of each
    python benchmarks/cli_startup.py --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

GOAL_S = 0.3

CASES = {
    "baseline: python -c pass": ["-c", "pass"],
    "baseline: import jax": ["-c", "import jax"],
    "grasp-hbm --help": ["-m", "hbm.cli", "--help"],
    **{f"grasp-hbm {c} --help": ["-m", "hbm.cli", c, "--help"]
       for c in ("demo", "simulate", "run", "features", "fit", "classify", "evaluate", "report")},
    "grasp-hbm demo --bogus": ["-m", "hbm.cli", "demo", "--bogus"],
    "grasp-hbm demo --priors flat": ["-m", "hbm.cli", "demo", "--out", "unused", "--priors", "flat"],
    "grasp-hbm fit (missing --prior)": ["-m", "hbm.cli", "fit", "--features", "f.nc"],
}


def _wall(args) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats must be >= 1")

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"{'command':40s} {'median s':>9s} {'max s':>7s}  goal <= {GOAL_S} s")
    rows = {}
    for name, args in CASES.items():
        _wall(args)  # the first start fills the OS file cache; not counted
        times = [_wall(args) for _ in range(a.repeats)]
        med, worst = statistics.median(times), max(times)
        rows[name] = {"median_s": med, "max_s": worst}
        mark = "" if name.startswith("baseline") else ("met" if med <= GOAL_S else "MISSED")
        print(f"{name:40s} {med:9.3f} {worst:7.3f}  {mark}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"repeats": a.repeats, "goal_s": GOAL_S, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
