"""Exact-query throughput: hbm.infer.filter against pgmpy VariableElimination on Eq. 1.

Both run in this one process on the same random tables. pgmpy answers one evidence row per
``query`` call (the way one would use it for the paper's per-sample question); hbm filters a
whole batch of trials x samples in one jitted call. Prints samples/s for both and their ratio.

    python benchmarks/query_throughput.py                      # 10,000 trials x 300 samples
    python benchmarks/query_throughput.py --trials 100 --samples 30 --pgmpy-rows 20   # quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np


def _time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--pgmpy-rows", type=int, default=200, help="evidence rows pgmpy answers (0: skip pgmpy)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)

    from hbm import infer, networks, tables

    net = networks.eq1()
    key = jax.random.key(args.seed)
    t = tables.random(net, key)
    rng = np.random.default_rng(args.seed)
    shape = (args.trials, args.samples)
    evidence = {n: rng.integers(0, net[n].card, size=shape, dtype=np.int32) for n in ("F1", "F2", "F3", "X", "V")}
    evidence.update({n: rng.integers(0, net[n].card, size=args.trials, dtype=np.int32) for n in ("O", "T")})
    n_samples = args.trials * args.samples

    result = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} on {jax.default_backend()}",
              "trials": args.trials, "samples_per_trial": args.samples}
    print(f"Eq. 1, {args.trials:,} trials x {args.samples} samples = {n_samples:,} samples, float32")
    print(f"machine: {result['machine']}")
    for sem in ("paper", "trial"):
        run = lambda: infer.filter(net, t, evidence, ("B", "S"), semantics=sem).block_until_ready()  # noqa: E731
        t0 = time.perf_counter()
        run()
        first = time.perf_counter() - t0
        best, median = _time(run, args.repeats)
        rate = n_samples / best
        result[f"hbm_{sem}_samples_per_s"] = rate
        result[f"hbm_{sem}_median_s"] = median
        print(f"hbm.infer.filter semantics={sem:5s}: best {best * 1e3:8.1f} ms, median {median * 1e3:8.1f} ms "
              f"(first call incl. compile {first:.2f} s) -> {rate / 1e6:8.2f} M samples/s")

    if args.pgmpy_rows:
        import warnings

        warnings.filterwarnings("ignore", category=FutureWarning)
        from pgmpy.factors.discrete import TabularCPD
        from pgmpy.inference import VariableElimination
        from pgmpy.models import DiscreteBayesianNetwork

        model = DiscreteBayesianNetwork([(p, v.name) for v in net for p in v.parents])
        for v in net:
            values = np.asarray(t[v.name], dtype=np.float64).reshape(-1, v.card).T
            values = values / values.sum(0, keepdims=True)
            model.add_cpds(TabularCPD(v.name, v.card, values, evidence=list(v.parents) or None,
                                      evidence_card=[net[p].card for p in v.parents] or None))
        ve = VariableElimination(model)
        rows = [{n: int(evidence[n][i % args.trials] if evidence[n].ndim == 1 else evidence[n][i % args.trials, i // args.trials])
                 for n in evidence} for i in range(args.pgmpy_rows)]
        ve.query(["B", "S"], evidence=rows[0], show_progress=False)
        t0 = time.perf_counter()
        for r in rows:
            ve.query(["B", "S"], evidence=r, show_progress=False)
        per_row = (time.perf_counter() - t0) / len(rows)
        result["pgmpy_rows_per_s"] = 1 / per_row
        print(f"pgmpy VariableElimination.query per row: {per_row * 1e3:8.2f} ms -> {1 / per_row:10.1f} rows/s "
              f"({len(rows)} rows)")
        for sem in ("paper", "trial"):
            ratio = result[f"hbm_{sem}_samples_per_s"] * per_row
            result[f"ratio_{sem}"] = ratio
            print(f"ratio hbm ({sem}) / pgmpy: {ratio:,.0f}x")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()
