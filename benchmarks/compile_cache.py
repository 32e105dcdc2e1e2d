"""Cold and warm compilation cache: wall time of the demo and of each notebook (issue 12, item 2).

Each job runs three times in fresh processes, in this order, with an empty cache folder of its
own: ``off`` (``GRASP_HBM_CACHE=off``, the time before the cache existed), ``cold`` (the cache
on and empty: compiles and writes) and ``warm`` (the same folder again: loads). The answers of
the three demo runs are compared array by array -- the cache must change nothing but time.

    python benchmarks/compile_cache.py                          # the full demo and every notebook
    python benchmarks/compile_cache.py --demo-args "--subjects 3 --reps 1 --samples 20" --notebooks 01
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODES = ("off", "cold", "warm")


def _run(cmd, env) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    if r.returncode:
        raise SystemExit(f"failed ({r.returncode}): {shlex.join(map(str, cmd))}\n{r.stderr[-2000:]}")
    return time.perf_counter() - t0


def _env(mode, folder) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("GRASP_HBM_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env["GRASP_HBM_CACHE"] = "off" if mode == "off" else str(folder)
    return env


def _same_answers(runs) -> bool:
    import numpy as np
    import xarray as xr

    ds = [xr.open_dataset(r / "predictions.nc").load() for r in runs]
    return all(np.array_equal(ds[0][v].values, d[v].values, equal_nan=True) for d in ds[1:] for v in ds[0].data_vars)


def _notebook_cmd(path: Path, out: Path) -> list:
    code = ("import sys, nbformat; from nbclient import NotebookClient; "
            f"nb = nbformat.read({str(path)!r}, as_version=4); "
            f"NotebookClient(nb, timeout=1800, kernel_name='python3', "
            f"resources={{'metadata': {{'path': {str(path.parent)!r}}}}}).execute(); "
            f"nbformat.write(nb, {str(out)!r})")
    return [sys.executable, "-c", code]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo-args", default="", help="extra arguments of grasp-hbm demo (default: none, the full demo)")
    ap.add_argument("--no-demo", action="store_true")
    ap.add_argument("--notebooks", nargs="*", default=None,
                    help="notebook name prefixes (default: every notebook; give none for no notebook)")
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"{'job':44s} " + " ".join(f"{m + ' s':>9s}" for m in MODES) + "   off/warm")
    rows = {}
    with tempfile.TemporaryDirectory(prefix="grasp-hbm-cache-bench-") as tmp:
        tmp = Path(tmp)
        jobs = []
        if not a.no_demo:
            jobs.append(("grasp-hbm demo " + a.demo_args, "demo"))
        every = sorted((ROOT / "notebooks").glob("*.ipynb"))
        chosen = every if a.notebooks is None else [p for p in every if any(p.name.startswith(n) for n in a.notebooks)]
        jobs += [(p.name, p) for p in chosen]
        for name, job in jobs:
            folder = tmp / f"cache-{len(rows)}"
            times, runs = {}, []
            for mode in MODES:
                if job == "demo":
                    out = tmp / f"demo-{mode}"
                    cmd = [sys.executable, "-m", "hbm.cli", "demo", "--out", out, "--no-progress",
                           *shlex.split(a.demo_args)]
                    runs.append(out)
                else:
                    cmd = _notebook_cmd(job, tmp / f"{job.stem}-{mode}.ipynb")
                times[mode] = _run([str(c) for c in cmd], _env(mode, folder))
            row = {**{f"{m}_s": times[m] for m in MODES}, "speedup_warm_vs_off": times["off"] / times["warm"]}
            if job == "demo":
                row["same_answers"] = _same_answers(runs)
            rows[name] = row
            extra = "" if "same_answers" not in row else f"   answers identical: {row['same_answers']}"
            print(f"{name[:44]:44s} " + " ".join(f"{times[m]:9.1f}" for m in MODES)
                  + f"   {row['speedup_warm_vs_off']:.2f}x{extra}", flush=True)
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "rows": rows}
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
