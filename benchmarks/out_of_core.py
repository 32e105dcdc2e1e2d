"""A dataset larger than memory, streamed (issue 12, item 6).

Writes the flex-glove study (``hbm/studies/flex_glove.toml``: 8 flex channels at 40 Hz)
simulated in chunks of trials -- ``--trials`` trials of ``--seconds`` s -- to one dataset file
with :class:`features.data.StoreWriter` (never all in memory), then learns the study's ``bdeu``
posterior from it twice, each in a fresh interpreter:

* ``in memory`` -- :func:`features.data.load`, :func:`features.spec.extract`,
  :func:`hbm.pipeline.fit_features`: every trial, its features and codes in memory at once;
* ``streamed`` -- :func:`features.data.open_store` and :func:`hbm.pipeline.fit_stream`,
  ``--chunk`` trials at a time.

Prints the wall time and peak resident memory (``ru_maxrss``) of each, the memory of the bare
interpreter with the package imported (the floor of both), and whether the two posteriors are
equal.

    python benchmarks/out_of_core.py                       # 10,000 trials x 10 s
    python benchmarks/out_of_core.py --trials 300 --seconds 2 --chunk 64
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def _write(path: Path, trials: int, seconds: float, seed: int) -> dict:
    import dataclasses

    import jax

    from features import data, simulate
    from hbm import study

    st = study.load("flex_glove")
    n_samples = int(round(seconds * st.features.rate))
    t0 = time.perf_counter()
    written = 0
    with data.StoreWriter(path, st.rig, ("grasp", "repetition")) as w:
        k = 0
        while written < trials:
            sim = simulate.simulate_study(st, jax.random.fold_in(jax.random.key(seed), k), subjects=3,
                                          repetitions=17, n_samples=n_samples)
            part = [dataclasses.replace(t, trial_id=f"c{k:04d}-{t.trial_id}") for t in sim.dataset.trials]
            part = part[:trials - written]
            w.append(part)
            written += len(part)
            k += 1
            print(f"written {written}/{trials} trials", file=sys.stderr, flush=True)
    return {"write_s": time.perf_counter() - t0, "trials": written, "file_mb": path.stat().st_size / 2**20}


def _learn(path: str, how: str, chunk: int, out: str) -> dict:
    import jax
    import numpy as np

    from features import data, spec
    from hbm import pipeline, study

    st = study.load("flex_glove")
    floor = _peak_mb()
    t0 = time.perf_counter()
    if how == "memory":
        ds = data.load(path)
        fs, _ = spec.extract(ds, st.features)
        post = pipeline.fit_features(st, fs, "bdeu", jax.random.key(0), progress=False)
    else:
        with data.open_store(path) as store:
            post, _ = pipeline.fit_stream(st, store, "bdeu", chunk=chunk, progress=False)
    wall = time.perf_counter() - t0
    np.savez(out, **{n: post.concentration[n] for n in st.network.names})
    return {"wall_s": wall, "peak_mb": _peak_mb(), "floor_mb": floor}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10_000)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", help="where to write the dataset file (default: a temporary folder, removed)")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--learn", nargs=3, metavar=("FILE", "HOW", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.learn:
        r = _learn(a.learn[0], a.learn[1], a.chunk, a.learn[2])
        print(json.dumps(r))
        return r
    for n in ("trials", "chunk"):
        if getattr(a, n) < 1:
            ap.error(f"--{n} must be >= 1")
    if not a.seconds > 0:
        ap.error("--seconds must be > 0")

    import tempfile

    import numpy as np

    with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
        path = Path(tmp) / "big.nc"
        wrote = _write(path, a.trials, a.seconds, a.seed)
        rows = {}
        for how in ("memory", "stream"):
            out = Path(tmp) / f"{how}.npz"
            r = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--chunk", str(a.chunk), "--learn",
                                str(path), how, str(out)], env={**os.environ, "PYTHONPATH": str(ROOT)},
                               capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(f"the {how} run failed:\n{r.stderr[-2000:]}")
            rows[how] = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"{how} done", file=sys.stderr, flush=True)
        m, s = np.load(Path(tmp) / "memory.npz"), np.load(Path(tmp) / "stream.npz")
        diff = max(float(np.abs(m[k] - s[k]).max()) for k in m.files)
    samples = wrote["trials"] * int(round(a.seconds * 40))
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; flex-glove study, {wrote['trials']} trials x "
          f"{a.seconds:g} s at 40 Hz ({samples:,} samples x 8 channels), file {wrote['file_mb']:.0f} MiB, "
          f"written in chunks in {wrote['write_s']:.1f} s")
    print(f"{'path':<10} {'wall s':>8} {'peak MiB':>9} {'above import':>13}")
    for how, r in rows.items():
        print(f"{how:<10} {r['wall_s']:>8.1f} {r['peak_mb']:>9.0f} {r['peak_mb'] - r['floor_mb']:>13.0f}")
    print(f"bare interpreter with the package imported: {rows['stream']['floor_mb']:.0f} MiB; "
          f"streamed chunk: {a.chunk} trials; posteriors equal: {diff == 0} (max |difference| {diff:.3g})")
    out = {"write": wrote, "rows": rows, "max_diff": diff, "args": vars(a)}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
