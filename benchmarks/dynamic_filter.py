"""Filtering throughput of the dynamic network beside Eq. 1, in one process on one machine.

``eq1_dynamic()`` (P and V persistent; P latent, so the forward algorithm runs over it per
hypothesis of B and S) against ``eq1()`` under the same trial semantics, on evidence simulated
from random tables of each: the same batch of trials x samples, float32, answers P(B, S | ...)
after every sample. Also the direct path (``lookup=False``: the per-sample matrices computed
inside the scan instead of gathered from a table of evidence combinations), with a mask, and
the alternative the package did not take: the same forward algorithm as a parallel
``jax.lax.associative_scan`` over time of the per-sample matrices (written out for
eq1_dynamic here, P latent, O and T observed), its answers compared with the package's.

    python benchmarks/dynamic_filter.py                     # 10,000 trials x 300 samples
    python benchmarks/dynamic_filter.py --trials 200 --samples 50 --repeats 2   # quick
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

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.query_throughput import _time as _best  # noqa: E402  (best and median of repeats)

#: the issue's target for eq1_dynamic on 10,000 x 300 (filtered samples per second)
GOAL = 5e6


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)

    from hbm import infer, networks, sample, tables

    n_samples = args.trials * args.samples
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} on "
                         f"{jax.default_backend()}", "trials": args.trials, "samples_per_trial": args.samples,
              "goal_samples_per_s": GOAL}
    print(f"{args.trials:,} trials x {args.samples} samples = {n_samples:,} samples, float32, trial semantics")
    print(f"machine: {result['machine']}")
    mask = np.random.default_rng(args.seed).random((args.trials, args.samples)) < 0.9
    cases = [("eq1", {}), ("eq1_dynamic", {}), ("eq1_dynamic", {"lookup": False}),
             ("eq1", {"mask": mask}), ("eq1_dynamic", {"mask": mask})]
    for name, options in cases:
        net = getattr(networks, name)()
        key = jax.random.key(args.seed)
        t = tables.random(net, key)
        d = sample.ancestral(net, t, jax.random.fold_in(key, 1), args.trials, args.samples)
        ev = {n: d[n] for n in ("F1", "F2", "F3", "X", "V", "O", "T")}
        run = lambda: infer.filter(net, t, ev, ("B", "S"), semantics="trial",  # noqa: E731
                                   **options).block_until_ready()
        t0 = time.perf_counter()
        run()
        first = time.perf_counter() - t0
        best, median = _best(run, args.repeats)
        rate = n_samples / best
        label = name + "".join(f", {k}={'...' if k == 'mask' else v}" for k, v in options.items())
        result[label] = {"best_s": best, "median_s": median, "first_s": first, "samples_per_s": rate}
        print(f"{label:32s}: best {best * 1e3:8.1f} ms, median {median * 1e3:8.1f} ms (first call incl. compile "
              f"{first:5.2f} s) -> {rate / 1e6:7.2f} M samples/s")
    net = networks.eq1_dynamic()
    key = jax.random.key(args.seed)
    t = tables.random(net, key)
    d = sample.ancestral(net, t, jax.random.fold_in(key, 1), args.trials, args.samples)
    ev = {n: d[n] for n in ("F1", "F2", "F3", "V", "O", "T")}
    ref = np.asarray(infer.filter(net, t, ev, ("B", "S")))
    run = lambda: _associative(t, ev).block_until_ready()  # noqa: E731
    t0 = time.perf_counter()
    diff = float(np.abs(np.asarray(run()) - ref).max())
    first = time.perf_counter() - t0
    best, median = _best(run, args.repeats)
    rate = n_samples / best
    result["eq1_dynamic, associative scan"] = {"best_s": best, "median_s": median, "first_s": first,
                                               "samples_per_s": rate, "max_abs_difference": diff}
    print(f"{'eq1_dynamic, associative scan':32s}: best {best * 1e3:8.1f} ms, median {median * 1e3:8.1f} ms "
          f"(first call incl. compile {first:5.2f} s) -> {rate / 1e6:7.2f} M samples/s; max |difference| "
          f"from the sequential answers {diff:.1e}")
    dyn = result["eq1_dynamic"]["samples_per_s"]
    print(f"eq1_dynamic: {dyn / 1e6:.2f} M samples/s = {dyn / result['eq1']['samples_per_s']:.0%} of eq1's; "
          f"goal >= {GOAL / 1e6:.0f} M samples/s: {'met' if dyn >= GOAL else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


@jax.jit
def _associative(t, ev):
    """P(B, S | evidence up to each sample) for eq1_dynamic, P latent, by prefix products of the
    per-sample 2 x 2 transition-emission matrices (one per hypothesis of B and S), each product
    rescaled to max 1 with its log scale carried beside it."""
    import jax.numpy as jnp

    n, n_t = ev["V"].shape
    lt = {k: jnp.log(v) for k, v in t.items()}
    o, task = ev["O"], ev["T"]
    power = jnp.transpose(jnp.moveaxis(lt["P"], (3, 4), (0, 1))[o, task], (0, 2, 3, 1, 4))  # (n, B, S, P-, P)
    force = jnp.moveaxis(lt["F1"][:, ev["F1"]] + lt["F2"][:, ev["F2"]] + lt["F3"][:, ev["F3"]], 0, -1)
    v_prev = jnp.concatenate([jnp.full((n, 1), 2), ev["V"][:, :-1]], 1)
    velocity = jnp.moveaxis(lt["V"], (2, 3), (0, 1))[o[:, None], task[:, None], v_prev, :, ev["V"]]  # (n, T, S)
    log_m = (power[:, None] + force[:, :, None, None, None, :]
             + velocity[:, :, None, :, None, None]).reshape(n, n_t, 8, 3, 2)
    prior = (lt["B"][:, None] + lt["S"] + lt["O"][:, o].T[:, :, None]
             + jnp.moveaxis(lt["T"], 2, 0)[task, :, o][:, :, None]).reshape(n, 8)
    init, trans = log_m[:, 0, :, 2, :], log_m[:, 1:, :, :2, :]
    top = jnp.max(trans, axis=(-2, -1), keepdims=True)

    def combine(x, y):
        p = jnp.einsum("...ij,...jk->...ik", x[0], y[0])
        norm = jnp.max(p, axis=(-2, -1), keepdims=True)
        return p / norm, x[1] + y[1] + jnp.log(norm[..., 0, 0])

    mats, scales = jax.lax.associative_scan(combine, (jnp.exp(trans - top), top[..., 0, 0]), axis=1)
    top0 = jnp.max(init, -1, keepdims=True)
    v0 = jnp.exp(init - top0)
    log0 = prior + top0[..., 0]
    later = log0[:, None] + scales + jnp.log(jnp.einsum("nzi,ntzij->ntzj", v0, mats).sum(-1))
    log_z = jnp.concatenate([(log0 + jnp.log(v0.sum(-1)))[:, None], later], 1)
    return jax.nn.softmax(log_z, -1).reshape(n, n_t, 4, 2)


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()
    main()
