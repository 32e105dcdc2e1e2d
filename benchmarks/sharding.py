"""Scaling of batched queries over devices (issue 12, item 6).

For each device count (``--devices``, default 1 2 4) a fresh interpreter poses the host CPU as
that many devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``; on a GPU machine
the real devices are used and no flag is set) and times, warm (best of ``--repeats`` after one
untimed call), Eq. 1 with P observed:

* ``filter, grasps split`` -- :func:`hbm.infer.filter` on one table set, ``--grasps`` grasps x
  ``--samples`` samples, the grasp axis split over the devices;
* ``filter, draws split`` -- the same on ``--draws`` table draws x ``--grasps // 8`` grasps, the
  draw axis split;
* ``particles, grasps split`` -- the study pipeline's held-out path with P latent:
  :func:`hbm.collapsed.predictive` (the collapsed particle filter, ``--particles`` per
  hypothesis) on a 64-component mixture of Dirichlet tables, ``--particle-grasps`` grasps, the
  grasp axis split.

It prints samples/s (draw-samples/s for the second, particle-samples/s per hypothesis for the
third), the speed-up over one device, and checks that every device count gives the answers of
one device (max |difference|).

    python benchmarks/sharding.py                        # 8,192 grasps x 90 samples; 256 draws; 64 x 2,000
    python benchmarks/sharding.py --grasps 64 --draws 8 --samples 10 --particle-grasps 8 --particles 64 \
        --repeats 1 --devices 1 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _worker(a) -> dict:
    import jax
    import numpy as np

    from hbm import collapsed, infer, networks, tables

    net = networks.eq1()
    rng = np.random.default_rng(a.seed)

    def evidence(g):
        ev = {n: rng.integers(0, net[n].card, (g, a.samples)) for n in ("F1", "F2", "F3", "X", "V", "P")}
        ev.update(O=rng.integers(0, net["O"].card, g), T=rng.integers(0, net["T"].card, g))
        return ev

    n = len(jax.devices())
    one = tables.random(net, jax.random.key(a.seed))
    draws = tables.random(net, jax.random.key(a.seed + 1), n_draws=a.draws)
    dev = n if n > 1 else None

    def filter_on(t, ev, split):
        return lambda: infer.filter(net, t, ev, semantics="paper", devices=dev, split=split)

    mixture = collapsed.DirichletTables(net, {v: rng.gamma(2.0, 2.0, (64,) + net.table_shape(v)) + 0.5
                                              for v in net.names})
    ev_p = evidence(a.particle_grasps)
    del ev_p["P"]

    def particles():
        return collapsed.predictive(mixture, ev_p, ("B", "S"), key=jax.random.key(a.seed), n_draws=a.particles,
                                    devices=dev).mean

    cases = {"filter, grasps split": (filter_on(one, evidence(a.grasps), "grasp"), a.grasps * a.samples),
             "filter, draws split": (filter_on(draws, evidence(max(1, a.grasps // 8)), "draw"),
                                     a.draws * max(1, a.grasps // 8) * a.samples),
             "particles, grasps split": (particles, a.particle_grasps * a.samples * a.particles)}
    out = {"devices": n, "platform": jax.devices()[0].platform, "rows": {}}
    for name, (call, work) in cases.items():
        t0 = time.perf_counter()
        ans = np.asarray(jax.block_until_ready(call()))
        cold = time.perf_counter() - t0
        best = float("inf")
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            best = min(best, time.perf_counter() - t0)
        if a.reference:
            ref = np.load(a.reference)[name.replace(" ", "_").replace(",", "")]
            diff = float(np.abs(ans - ref).max())
        else:
            diff = 0.0
            if a.save:
                np.savez(a.save, **{**(dict(np.load(a.save)) if os.path.exists(a.save) else {}),
                                    name.replace(" ", "_").replace(",", ""): ans})
        out["rows"][name] = {"cold_s": cold, "warm_s": best, "per_s": work / best, "max_diff": diff}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--grasps", type=int, default=8192)
    ap.add_argument("--draws", type=int, default=256)
    ap.add_argument("--samples", type=int, default=90)
    ap.add_argument("--particle-grasps", type=int, default=64, help="grasps of the particle filter's case")
    ap.add_argument("--particles", type=int, default=2000, help="particles per hypothesis there")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--reference", help=argparse.SUPPRESS)
    ap.add_argument("--save", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    for n in ("grasps", "draws", "samples", "repeats", "particle_grasps", "particles"):
        if getattr(a, n) < 1:
            ap.error(f"--{n} must be >= 1")
    if any(d < 1 for d in a.devices):
        ap.error("--devices must be >= 1")
    if a.worker:
        r = _worker(a)
        print(json.dumps(r))
        return r

    import tempfile

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        ref = os.path.join(tmp, "reference.npz")
        for i, d in enumerate(sorted(set(a.devices))):
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            if "--xla_force_host_platform_device_count" not in env.get("XLA_FLAGS", ""):
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={d}").strip()
            args = [sys.executable, str(Path(__file__).resolve()), "--worker", "--grasps", str(a.grasps),
                    "--draws", str(a.draws), "--samples", str(a.samples), "--repeats", str(a.repeats),
                    "--seed", str(a.seed), "--particle-grasps", str(a.particle_grasps),
                    "--particles", str(a.particles)]
            args += ["--save", ref] if i == 0 else ["--reference", ref]
            r = subprocess.run(args, env=env, capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(f"the {d}-device run failed:\n{r.stderr[-2000:]}")
            results.append(json.loads(r.stdout.strip().splitlines()[-1]))
            print(f"{d} device(s) done", file=sys.stderr, flush=True)
    base = {name: row["per_s"] for name, row in results[0]["rows"].items()}
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {results[0]['platform']}; Eq. 1, paper "
          f"semantics, {a.grasps} grasps x {a.samples} samples (draws split: {a.draws} draws x "
          f"{max(1, a.grasps // 8)} grasps); particles: {a.particle_grasps} grasps, P latent, {a.particles} "
          f"particles per hypothesis, 64 components; warm = best of {a.repeats}")
    print(f"{'devices':>7}  {'path':<24} {'cold s':>8} {'warm s':>8} {'M /s':>12} {'speed-up':>9} {'max diff':>9}"
          "   (M /s: samples; draw-samples; particle-samples per hypothesis)")
    for r in results:
        for name, row in r["rows"].items():
            print(f"{r['devices']:>7}  {name:<24} {row['cold_s']:>8.2f} {row['warm_s']:>8.3f} "
                  f"{row['per_s'] / 1e6:>12.2f} {row['per_s'] / base[name]:>8.2f}x {row['max_diff']:>9.2g}")
    out = {"results": results, "args": vars(a)}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
