"""Predictive throughput against the filter it is measured by (issue 12, item 1).

One process, Eq. 1 with P observed (every sample row closed, the paper study's case), ``--draws``
table draws (or Dirichlet components) x ``--grasps`` grasps x ``--samples`` samples. Prints
draw-samples/s (draws x grasps x samples per second, warm: the best of ``--repeats`` after one
untimed call) for:

* ``filter, draw axis`` -- :func:`hbm.infer.filter` on the draws at once: the kernel, no
  weighting (the reference the issue's ">= 70%" is measured against);
* ``infer.predictive`` -- every table drawn, each draw weighted by its likelihood;
* ``collapsed.predictive`` -- the same tables' rows integrated (the held-out path of every
  Dirichlet posterior), one component per draw, exact;
* ``collapsed, P latent`` -- the same without P in the evidence (the paper demo's held-out
  case): P's and F1..F3's rows are open and go through the collapsed particle filter (the
  default; ``--draws`` particles per hypothesis, its draw-samples count particles x samples);
* ``... importance`` -- the same by importance sampling (``method="importance"``: each of the
  draws an importance-sampled evaluation of the filter).

and the cold time (first call, compilation included) of each.

    python benchmarks/predictive_throughput.py                 # 1,000 draws x 48 grasps x 90 samples
    python benchmarks/predictive_throughput.py --draws 64 --grasps 8 --samples 20 --repeats 1
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np


def _timed(fn, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    cold = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return cold, best


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--grasps", type=int, default=48)
    ap.add_argument("--samples", type=int, default=90)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    for n in ("draws", "grasps", "samples", "repeats"):
        if getattr(a, n) < 1:
            ap.error(f"--{n} must be >= 1")

    from hbm import collapsed, infer, networks

    net = networks.eq1()
    rng = np.random.default_rng(a.seed)
    conc = {v.name: rng.gamma(2.0, 1.5, (a.draws,) + net.table_shape(v.name)) + 0.2 for v in net.variables}
    dirichlet = collapsed.DirichletTables(net, conc)
    draws = {n: np.asarray(x) for n, x in dirichlet.sample(jax.random.key(a.seed), a.draws).items()}
    ev = {v: rng.integers(0, net[v].card, (a.grasps, a.samples)) for v in ("F1", "F2", "F3", "X", "V", "P")}
    ev["O"] = rng.integers(0, net["O"].card, a.grasps)
    ev["T"] = rng.integers(0, net["T"].card, a.grasps)
    hidden = {n: e for n, e in ev.items() if n != "P"}
    work = a.draws * a.grasps * a.samples

    cases = {
        "filter, draw axis": lambda: infer.filter(net, draws, ev, ("B", "S"), semantics="trial"),
        "infer.predictive": lambda: infer.predictive(net, draws, ev, ("B", "S")).mean,
        "collapsed.predictive": lambda: collapsed.predictive(dirichlet, ev, ("B", "S"), key=jax.random.key(1),
                                                             n_draws=a.draws).mean,
        "collapsed, P latent": lambda: collapsed.predictive(dirichlet, hidden, ("B", "S"), key=jax.random.key(1),
                                                            n_draws=a.draws).mean,
        "... importance": lambda: collapsed.predictive(dirichlet, hidden, ("B", "S"), key=jax.random.key(1),
                                                       n_draws=a.draws, method="importance").mean,
    }
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}; "
          f"{a.draws} draws x {a.grasps} grasps x {a.samples} samples (Eq. 1, P observed)")
    print(f"{'path':24s} {'cold s':>8s} {'warm s':>8s} {'draw-samples/s':>15s} {'vs filter':>10s}")
    rows = {}
    for name, fn in cases.items():
        cold, warm = _timed(fn, a.repeats)
        rows[name] = {"cold_s": cold, "warm_s": warm, "draw_samples_per_s": work / warm}
    ref = rows["filter, draw axis"]["draw_samples_per_s"]
    for name, r in rows.items():
        r["vs_filter"] = r["draw_samples_per_s"] / ref
        print(f"{name:24s} {r['cold_s']:8.2f} {r['warm_s']:8.3f} {r['draw_samples_per_s']:15.3e} {r['vs_filter']:9.0%}")
    out = {"draws": a.draws, "grasps": a.grasps, "samples": a.samples, "rows": rows}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (GRASP_HBM_CACHE=off: never)
    main()
