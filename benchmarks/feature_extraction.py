"""Feature extraction speed: resample + force/flexure/speed + discretise, raw trials -> FeatureSet.

Renders ``--trials`` simulated demonstrations of ``--seconds`` each (tactile 100 Hz x 360 cells,
glove 90 Hz x 22, camera 30 Hz), then times :func:`features.extract.extract` on them and prints
trials/s and the level-recovery figures.

    python benchmarks/feature_extraction.py                 # 1,000 trials x 10 s
    python benchmarks/feature_extraction.py --trials 20 --seconds 2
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
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--persistence", type=float, default=0.9)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from features import extract, simulate
    from hbm import networks, tables

    net = networks.eq1()
    pop = tables.random(net, jax.random.key(args.seed))
    n_samples = int(round(args.seconds * simulate.RATE))
    cells = 4 * 2 * 2  # behaviours x objects x tasks
    subjects = tuple(f"s{i}" for i in range(max(1, -(-args.trials // (cells * 2)))))
    levels = simulate.simulate_levels(net, pop, jax.random.key(args.seed + 1), subjects=subjects,
                                      repetitions=2, n_samples=n_samples, persistence=args.persistence)
    levels = levels.isel(trial=slice(0, args.trials))
    t0 = time.perf_counter()
    ds = simulate.render(levels, np.random.default_rng(args.seed))
    render_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fs, _ = extract.extract(ds)
    extract_s = time.perf_counter() - t0
    rec = simulate.recovery(levels, fs)
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "trials": len(ds),
              "seconds_per_trial": args.seconds, "render_s": render_s, "extract_s": extract_s,
              "trials_per_s": len(ds) / extract_s, "recovery": rec}
    print(f"{len(ds)} trials x {args.seconds:g} s (tactile 100 Hz x 360, glove 90 Hz x 22, camera 30 Hz); "
          f"machine {result['machine']}")
    print(f"render {render_s:.2f} s; extract {extract_s:.2f} s -> {result['trials_per_s']:.0f} trials/s")
    print("recovered levels: " + ", ".join(f"{k} {v:.4f}" for k, v in rec.items()))
    return result


if __name__ == "__main__":
    main()
