"""Dataset store: save + load of many trials, the one-file store against the first version's
directory of one NetCDF file per trial, in one run (after one untimed warm-up save and load, so
the shared imports count for neither).

    python benchmarks/dataset_store.py                    # 1,000 trials x 10 s x 30 channels at 40 Hz
    python benchmarks/dataset_store.py --trials 20 --seconds 1
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--channels", type=int, default=30)
    ap.add_argument("--rate", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from features import data as fd
    from features.rig import Rig, Sensor

    rig = Rig((Sensor("glove", tuple(f"ch{i}" for i in range(args.channels)), "deg"),), "bench")
    rng = np.random.default_rng(args.seed)
    n = int(args.seconds * args.rate)
    t = np.arange(n) / args.rate
    trials = tuple(fd.build_trial(f"t{i:05d}", f"s{i % 10}", {"glove": (t, rng.normal(size=(n, args.channels)))},
                                  {"grasp": str(i % 5), "repetition": str(i // 50)}, rig) for i in range(args.trials))
    ds = fd.Dataset(trials, rig)
    root = Path(tempfile.mkdtemp(prefix="store-bench-"))
    try:
        # imports and first-call set-up of xarray / h5netcdf, which both layouts share, untimed
        fd.load(fd.save(fd.Dataset(trials[:2], rig), root / "warm.nc"))
        t0 = time.perf_counter()
        fd.save(ds, root / "one.nc")
        one_save = time.perf_counter() - t0
        t0 = time.perf_counter()
        a = fd.load(root / "one.nc")
        one_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        fd.save_directory(ds, root / "dir")
        dir_save = time.perf_counter() - t0
        t0 = time.perf_counter()
        b = fd.load(root / "dir")
        dir_load = time.perf_counter() - t0
        assert len(a) == len(b) == len(ds) and a[-1].streams["glove"] == ds[-1].streams["glove"]
        size = (root / "one.nc").stat().st_size
    finally:
        shutil.rmtree(root, ignore_errors=True)
    res = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "trials": args.trials,
           "one_file": {"save_s": one_save, "load_s": one_load}, "per_trial_files": {"save_s": dir_save, "load_s": dir_load},
           "speedup": (dir_save + dir_load) / (one_save + one_load), "file_mb": size / 2**20}
    print(f"{args.trials} trials x {args.seconds:g} s x {args.channels} channels at {args.rate:g} Hz; machine {res['machine']}")
    print(f"one file (CF ragged):  save {one_save:6.2f} s  load {one_load:6.2f} s  ({res['file_mb']:.0f} MiB)")
    print(f"one file per trial:    save {dir_save:6.2f} s  load {dir_load:6.2f} s")
    print(f"save + load speed-up: {res['speedup']:.1f}x")
    return res


if __name__ == "__main__":
    main()
