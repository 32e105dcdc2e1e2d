"""A new subject's paper-semantics answers: shared prior draws against draws fitted to each grasp.

One process. The demo's data (:func:`hbm.evaluation.simulate`, seed ``--seed``; the paper's
features extracted as the demo does), one held-out subject's grasps, answered with the paper's
recursion averaged over a new subject's tables (:func:`hbm.infer.predictive`) in two ways:

* ``shared`` -- ``--shared`` draws of the new subject's prior, the same for every grasp, weighed
  by each grasp (the pipeline's path before 2026-12-21);
* ``fitted`` -- ``--fitted`` draws a grasp from the mixture fitted to it, weighed against the
  prior (:mod:`hbm.proposal`; the pipeline's path for a hierarchical prior).

Under two table distributions, as ``benchmarks/particle_filter.py``: ``oracle`` (the true
``kappa mu``, one component) and ``mixture`` (``--components`` components ``kappa_d mu_d``
around the truth, the shape of a hierarchical posterior's new subject). Printed per row: the
first call's time and the best warm time of ``--repeats`` (fitting, drawing and answering), the
effective draws at each grasp's last valid sample (median), the worst cell's Monte Carlo se at
the last sample (median, 95% quantile, max over the grasps) and its largest along each grasp
(median), and how far the two ways' answers lie apart in units of their combined se (median and
99th percentile of |z| over every cell; both estimate the same posterior predictive).

    python benchmarks/paper_new_subject.py                    # 8,000 shared against 1,000 fitted
    python benchmarks/paper_new_subject.py --fitted 2000 --components 256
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


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=int, default=8000, help="shared prior draws (the demo's new_subject_draws)")
    ap.add_argument("--fitted", type=int, default=1000, help="fitted draws a grasp (new_subject_paper_draws)")
    ap.add_argument("--components", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=2)
    _held_out.add_data_options(ap)
    ap.add_argument("--grasps", type=int, default=None, help="only the first this many held-out grasps")
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    for n in ("shared", "fitted", "components", "repeats"):
        if getattr(a, n) < 1:
            ap.error(f"--{n} must be >= 1")
    if a.grasps is not None and a.grasps < 1:
        ap.error("--grasps must be >= 1")

    from hbm import infer, pipeline, proposal

    c = _held_out.case(ap, a, a.components, a.grasps)
    study, test, ev, qmask, sources = c.study, c.test, c.ev, c.mask, c.sources
    net, query = study.network, tuple(study.targets)
    last = pipeline.last_valid(qmask)
    rows_at = np.arange(len(test))

    def shared(tables, key):
        return infer.predictive(net, tables.sample(key, a.shared), ev, query, semantics="paper", mask=qmask)

    def fitted(tables, key):
        draws, log_w = proposal.draws(tables, ev, query, key=key, n_draws=a.fitted, mask=qmask)
        return infer.predictive(net, draws, ev, query, semantics="paper", mask=qmask, log_weights=log_w,
                                per_trial=True)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}; the demo's data "
          f"(seed {a.seed}), {len(test)} held-out grasps x {ev['F1'].shape[-1]} samples; paper semantics, "
          f"query {', '.join(query)}")
    print(f"{'tables':8s} {'draws':18s} {'first s':>8s} {'warm s':>8s} {'ESS last':>9s} "
          f"{'se last: median':>16s} {'q95':>7s} {'max':>7s} {'se along: median':>17s}")
    out = {"seed": a.seed, "grasps": int(len(test)), "shared": a.shared, "fitted": a.fitted,
           "components": a.components, "rows": {}}
    for name, tables in sources.items():
        res = {}
        for way, fn, n in (("shared", shared, a.shared), ("fitted", fitted, a.fitted)):
            t0 = time.perf_counter()
            pred = fn(tables, jax.random.key(a.seed + 1))
            np.asarray(pred.mean)
            first = time.perf_counter() - t0
            best = np.inf
            for r in range(a.repeats):
                t0 = time.perf_counter()
                np.asarray(fn(tables, jax.random.key(a.seed + 2 + r)).mean)
                best = min(best, time.perf_counter() - t0)
            se = np.asarray(pred.se, np.float64).reshape(pred.se.shape[:2] + (-1,)).max(-1)
            at_last = se[rows_at, last]
            along = np.where(np.asarray(qmask, bool), se, 0.0).max(1)
            row = {"draws": n, "first_s": first, "warm_s": best,
                   "ess_last_median": float(np.median(np.asarray(pred.ess)[rows_at, last])),
                   "se_last_median": float(np.median(at_last)), "se_last_q95": float(np.quantile(at_last, 0.95)),
                   "se_last_max": float(at_last.max()), "se_along_median": float(np.median(along))}
            res[way] = (row, pred)
            label = f"{n:,} {'shared' if way == 'shared' else 'a grasp'}"
            print(f"{name:8s} {label:18s} {first:8.2f} {best:8.2f} {row['ess_last_median']:9.0f} "
                  f"{row['se_last_median']:16.4f} {row['se_last_q95']:7.4f} {row['se_last_max']:7.4f} "
                  f"{row['se_along_median']:17.4f}")
        (_, ps), (_, pf) = res["shared"], res["fitted"]
        valid = np.asarray(qmask, bool)
        both = np.sqrt(np.asarray(ps.se, np.float64) ** 2 + np.asarray(pf.se, np.float64) ** 2)
        z = np.abs(np.asarray(ps.mean, np.float64) - np.asarray(pf.mean, np.float64)) / np.maximum(both, 1e-9)
        z = z[valid]
        agree = {"z_median": float(np.median(z)), "z_q99": float(np.quantile(z, 0.99))}
        print(f"{'':8s} the two ways' answers: |z| median {agree['z_median']:.2f}, 99th percentile {agree['z_q99']:.2f}")
        out["rows"][name] = {"shared": res["shared"][0], "fitted": res["fitted"][0], "agreement": agree}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
