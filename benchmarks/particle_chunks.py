"""The collapsed particle filter's chunk size (:data:`hbm.particles.PARTICLE_BUDGET`), side by side.

One process, the demo's held-out case (:mod:`benchmarks._held_out`: seed ``--seed``, one held-out
subject's grasps, P latent, ``oracle`` and ``mixture`` tables), ``--particles`` per hypothesis
in float32. Each budget in ``--budgets`` (powers of two: particles in one call of the compiled
filter) answers the same grasps on the same key, in ``--rounds`` interleaved rounds (budget A,
budget B, ..., then again), so that the machine's drift from minute to minute falls on every
budget alike; printed per budget: grasps per call, the median and best warm wall time, the best
process CPU time, and the largest difference of its answers from the first budget's (a grasp
runs on its own key whatever the chunking: 0).

    python benchmarks/particle_chunks.py                          # 8,000 particles, 2^18 and 2^15
    python benchmarks/particle_chunks.py --budgets 18 17 16 15 14 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import jax
import numpy as np

if __package__ in (None, ""):  # run as a script (python benchmarks/...): the repository root on the path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import _held_out  # noqa: E402


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=8000)
    ap.add_argument("--components", type=int, default=4000)
    ap.add_argument("--budgets", type=int, nargs="+", default=[18, 15], help="log2 of the particles a call")
    ap.add_argument("--rounds", type=int, default=4)
    _held_out.add_data_options(ap)
    ap.add_argument("--json", help="also write the figures to this file")
    a = ap.parse_args(argv)
    if a.particles < 1 or a.components < 1 or a.rounds < 1:
        ap.error("--particles, --components and --rounds must be >= 1")
    if any(not 0 <= b <= 40 for b in a.budgets):
        ap.error("--budgets are powers of two between 0 and 40")

    from hbm import collapsed, particles

    c = _held_out.case(ap, a, a.components)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; jax {jax.__version__}; the demo's data "
          f"(seed {a.seed}), {len(c.test)} held-out grasps x {c.ev['F1'].shape[-1]} samples, P latent; "
          f"{a.particles} particles per hypothesis, float32")
    per_grasp = {}
    real_kernel = particles._kernel

    def spy(*args, **kw):  # the particles one grasp-pass holds: replicates x per replicate x hypotheses
        per_grasp["n"] = args[3] * args[4] * args[5]
        return real_kernel(*args, **kw)

    saved = particles.PARTICLE_BUDGET, particles.DTYPE
    rows = {}
    try:
        particles._kernel, particles.DTYPE = spy, "float32"
        for name, tables in c.sources.items():
            times = {b: [] for b in a.budgets}
            answers = {}
            for r in range(a.rounds + 1):             # round 0 compiles each budget's program
                for b in a.budgets:
                    particles.PARTICLE_BUDGET = 1 << b
                    t0, c0 = time.perf_counter(), _cpu()
                    pr = collapsed.predictive(tables, c.ev, ("B",), key=jax.random.key(a.seed + 1),
                                              n_draws=a.particles, mask=c.mask)
                    mean = np.asarray(pr.mean)
                    if r:
                        times[b].append((time.perf_counter() - t0, _cpu() - c0))
                    else:
                        answers[b] = mean
            n = per_grasp["n"]
            rows[name] = {}
            for b in a.budgets:
                wall = [w for w, _ in times[b]]
                most = 1 << max(0, ((1 << b) // n).bit_length() - 1)
                rows[name][b] = {"grasps_per_call": min(most, len(c.test)), "warm_median_s": float(np.median(wall)),
                                 "warm_best_s": float(min(wall)), "cpu_best_s": float(min(x for _, x in times[b])),
                                 "max_diff": float(np.abs(answers[b] - answers[a.budgets[0]]).max())}
    finally:
        particles._kernel = real_kernel
        particles.PARTICLE_BUDGET, particles.DTYPE = saved
    print(f"{'tables':8s} {'budget':>7s} {'grasps/call':>11s} {'median s':>9s} {'best s':>7s} {'cpu s':>7s} "
          f"{'max diff':>9s}")
    for name, res in rows.items():
        for b, x in res.items():
            print(f"{name:8s} {'2^' + str(b):>7s} {x['grasps_per_call']:11d} {x['warm_median_s']:9.2f} "
                  f"{x['warm_best_s']:7.2f} {x['cpu_best_s']:7.2f} {x['max_diff']:9.1e}")
    out = {"seed": a.seed, "particles": a.particles, "components": a.components, "grasps": int(len(c.test)),
           "rounds": a.rounds, "rows": {k: {str(b): x for b, x in v.items()} for k, v in rows.items()}}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
