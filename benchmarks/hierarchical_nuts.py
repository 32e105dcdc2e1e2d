"""Hierarchical NUTS on Eq. 1 from sufficient statistics: wall time, and its growth with data.

Simulates 6 subjects (subject tables around population tables) x 2 objects x 2 tasks x 4
behaviours x ``--reps`` trials of ``--samples`` samples, runs NUTS on the hierarchical model
(4 chains x 1,000 draws by default, P labelled), then the same with 10x the samples per trial.
Because the model sees only counts, the second run should cost about the same: the issue's
target is a ratio under 1.5 and under 2 minutes for the base case.

    python benchmarks/hierarchical_nuts.py
    python benchmarks/hierarchical_nuts.py --draws 50 --warmup 50 --chains 2   # quick
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--samples", type=int, default=30)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--latent", action="store_true", help="leave P unlabelled (summed out)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)

    import warnings

    from features import simulate
    from hbm import fit, networks, tables

    net = networks.eq1()
    pop = tables.random(net, jax.random.key(args.seed), concentration=2.0)
    subjects = tuple(f"s{i + 1}" for i in range(args.subjects))
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}",
              "chains": args.chains, "warmup": args.warmup, "draws": args.draws}
    print(f"hierarchical NUTS, Eq. 1, {args.subjects} subjects, {args.chains} chains x {args.draws} draws "
          f"(+{args.warmup} warm-up); machine {result['machine']}")
    for factor in (1, 10):
        n = args.samples * factor
        lv = simulate.simulate_levels(net, pop, jax.random.key(args.seed + 1), subjects=subjects,
                                      repetitions=args.reps, n_samples=n, kappa=30.0)
        data = {v: lv[v].values.astype(np.int64) for v in net.names if not (args.latent and v == "P")}
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            post = fit.mcmc(net, data, jax.random.key(args.seed + 2), "uniform",
                            latent=("P",) if args.latent else (), subjects=lv["subject"].values,
                            hierarchical=True, num_warmup=args.warmup, num_samples=args.draws,
                            num_chains=args.chains, progress=args.progress)
        wall = time.perf_counter() - t0
        d = post.diagnostics()
        result[f"x{factor}"] = {"samples_per_trial": n, "trials": int(lv.sizes["trial"]), "wall_s": wall, **d}
        print(f"  {lv.sizes['trial']} trials x {n} samples: {wall:7.1f} s  (max R-hat {d['r_hat_max']:.3f}, "
              f"min bulk ESS {d['ess_bulk_min']:.0f}, min tail ESS {d['ess_tail_min']:.0f}, "
              f"{d['divergences']} divergences; {len(caught)} warnings)")
    result["ratio"] = result["x10"]["wall_s"] / result["x1"]["wall_s"]
    print(f"ratio 10x samples / base: {result['ratio']:.2f}")
    return result


if __name__ == "__main__":
    main()
