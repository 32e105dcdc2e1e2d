"""The collapsed particle filter on the demo's held-out case, in float64 and float32, side by side.

One process. The demo's data (:func:`hbm.evaluation.simulate`, seed ``--seed``; the paper's
features extracted as the demo does), one held-out subject's grasps (P not in the evidence: the
open rows P, F1..F3, X go through :mod:`hbm.particles`), answered under two table distributions:

* ``oracle`` -- ``Dirichlet(kappa mu)`` with the true mu and kappa (one component; the demo's
  ``oracle_new_subject``);
* ``mixture`` -- ``--components`` components ``kappa_d mu_d``, mu_d around the true rows and
  kappa_d scattered around kappa, the shape of a hierarchical posterior's new-subject
  distribution (:func:`hbm.collapsed.from_posterior`), without the NUTS run.

For each, ``--particles`` particles per hypothesis in each floating point asked for; printed: the
floating point that ran and whether in logs (:func:`hbm.particles._precision` may overrule the
request), the first call's time (compilation included, unless the persistent compile cache
already holds it; float64 runs first), the best warm time of ``--repeats``, and how far the
float32 answers lie from the float64 ones in units of their combined Monte Carlo error. The two
runs draw different random numbers, so they differ by Monte Carlo error; |z| of P(true B) at the
last sample (median, 99th percentile) and the mean z (|value| * sqrt(grasps) ~ N(0, 1) when
nothing is biased) detect a shift only. Whether float32 is noisier shows in the median se
column (each run's own replicate error) and, with ``--keys K``, in the answers' sd over K runs
on independent keys (each grasp's, root mean square over the grasps).

    python benchmarks/particle_filter.py                      # 4,000 particles, 48 grasps
    python benchmarks/particle_filter.py --particles 256 --components 64 --repeats 1
    python benchmarks/particle_filter.py --keys 4                  # + the answers' sd over 4 keys
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

if __package__ in (None, ""):  # run as a script (python benchmarks/...): the repository root on the path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _held_out  # noqa: E402


def _timed(fn, repeats):
    t0 = time.perf_counter()
    out = fn()
    cold = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return out, cold, best


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=4000)
    ap.add_argument("--components", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=2)
    _held_out.add_data_options(ap)
    ap.add_argument("--keys", type=int, default=1,
                    help="also run each floating point on this many keys and print the answers' sd over them")
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    for n in ("particles", "components", "repeats", "keys"):
        if getattr(a, n) < 1:
            ap.error(f"--{n} must be >= 1")

    from hbm import collapsed, particles

    c = _held_out.case(ap, a, a.components)
    ev, qmask, sources = c.ev, c.mask, c.sources
    truth = np.asarray(c.codes["B"])[c.test]
    test = c.test

    ran = []
    real_precision = particles._precision

    def precision(*args):  # what the filter chose to run in
        out = real_precision(*args)
        ran.append(out)
        return out

    particles._precision = precision

    def answer(tables, dtype, key):
        old = particles.DTYPE
        particles.DTYPE = dtype
        try:
            return collapsed.predictive(tables, ev, ("B",), key=key, n_draws=a.particles, mask=qmask)
        finally:
            particles.DTYPE = old

    def p_true(pr):
        p = np.asarray(pr.mean, np.float64)[:, -1]
        s = np.asarray(pr.se, np.float64)[:, -1]
        return p[np.arange(len(truth)), truth], s[np.arange(len(truth)), truth]

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}; the demo's data "
          f"(seed {a.seed}), {len(test)} held-out grasps x {ev['F1'].shape[-1]} samples, P latent; "
          f"{a.particles} particles per hypothesis")
    print(f"{'tables':8s} {'asked':8s} {'ran':13s} {'first s':>8s} {'warm s':>8s} {'speed-up':>9s} "
          f"{'median |z|':>11s} {'q99 |z|':>8s} {'mean z':>8s} {'median se':>10s}"
          + (f" {'sd over ' + str(a.keys) + ' keys':>14s}" if a.keys > 1 else ""))
    rows = {}
    try:
        rows = _compare(sources, answer, p_true, ran, truth, a)
    finally:
        particles._precision = real_precision
    out = {"seed": a.seed, "particles": a.particles, "components": a.components, "grasps": int(len(test)),
           "rows": rows}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


def _compare(sources, answer, p_true, ran, truth, a) -> dict:
    rows = {}
    for name, tables in sources.items():
        res = {}
        for dtype in ("float64", "float32"):
            pr, cold, warm = _timed(lambda: answer(tables, dtype, jax.random.key(a.seed + 1)), a.repeats)
            used, logs = ran[-1]
            res[dtype] = {"ran": used + (" logs" if logs else ""), "cold_s": cold, "warm_s": warm,
                          "p_true": p_true(pr)}
            if a.keys > 1:  # the answers' spread over independent runs, each grasp's sd, rms over grasps
                ps = [res[dtype]["p_true"][0]] + [p_true(answer(tables, dtype, jax.random.key(a.seed + 1 + i)))[0]
                                                  for i in range(1, a.keys)]
                res[dtype]["replicate_sd"] = float(np.sqrt(np.mean(np.var(np.asarray(ps), axis=0, ddof=1))))
        (p64, s64), (p32, s32) = res["float64"]["p_true"], res["float32"]["p_true"]
        z = (p32 - p64) / np.sqrt(np.maximum(s64 ** 2 + s32 ** 2, 1e-30))
        for dtype in ("float64", "float32"):
            r = res[dtype]
            r["speed_up"] = res["float64"]["warm_s"] / r["warm_s"]
            r["median_se"] = float(np.median(r.pop("p_true")[1]))
        res["float32"].update(median_abs_z=float(np.median(np.abs(z))), q99_abs_z=float(np.quantile(np.abs(z), 0.99)),
                              mean_z=float(z.mean()))
        for dtype, r in res.items():
            extra = (f"{r['median_abs_z']:11.2f} {r['q99_abs_z']:8.2f} {r['mean_z']:8.2f}" if dtype == "float32"
                     else f"{'':11s} {'':8s} {'':8s}")
            print(f"{name:8s} {dtype:8s} {r['ran']:13s} {r['cold_s']:8.2f} {r['warm_s']:8.3f} {r['speed_up']:8.2f}x "
                  f"{extra} {r['median_se']:10.4f}" + (f" {r['replicate_sd']:14.5f}" if "replicate_sd" in r else ""))
        rows[name] = res
    return rows


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (GRASP_HBM_CACHE=off: never)
    main()
