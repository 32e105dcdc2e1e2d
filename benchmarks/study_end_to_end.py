"""A study from CSV files to its report: the flex-glove study (``hbm/studies/flex_glove.toml``)
at real size -- 3 subjects, 600 trials of 3-10 s at 40 Hz -- timing every stage.

The recordings are simulated from the study's own declaration, cut to random lengths between
3 and 10 s and written as CSV (not timed); then CSV import, features, folds, every prior,
scores, figures and the report are timed as ``grasp-hbm run`` does them.

    python benchmarks/study_end_to_end.py                      # the study's own priors
    python benchmarks/study_end_to_end.py --priors uniform bdeu --trials 60
    python benchmarks/study_end_to_end.py --cache cold         # every program compiled

JAX's compilation cache is on, as for ``grasp-hbm run`` (``hbm.cache``): the first run on a
machine compiles, later ones load what it compiled. ``--cache cold`` uses a new, empty cache
folder (the first run on a machine), ``--cache off`` none; the line printed says which.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", default="flex_glove")
    ap.add_argument("--trials", type=int, default=600, help="trials in all (3 subjects)")
    ap.add_argument("--min-seconds", type=float, default=3.0)
    ap.add_argument("--max-seconds", type=float, default=10.0)
    ap.add_argument("--priors", nargs="+", help="override the study's priors")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", choices=("on", "cold", "off"), default="on",
                    help="JAX's compilation cache: the user's folder (default), a new empty one, or none")
    args = ap.parse_args(argv)
    cache_root = None
    if args.cache == "cold":
        cache_root = tempfile.mkdtemp(prefix="study-bench-cache-")
        os.environ["GRASP_HBM_CACHE"] = cache_root
    elif args.cache == "off":
        os.environ["GRASP_HBM_CACHE"] = "off"
    made = [cache_root] if cache_root else []
    try:  # the temporary folders go whatever happens, an interrupted simulation included
        return _run(args, cache_root, made)
    finally:
        for d in made:
            shutil.rmtree(d, ignore_errors=True)


def _run(args, cache_root, made: list) -> dict:
    import hbm.cache

    folder = hbm.cache.enable()

    from features import data as fd
    from features import simulate
    from hbm import pipeline, report
    from hbm import study as hs

    st = hs.load(args.study)
    rate = st.features.rate
    classes = int(np.prod([st.network[lab.variable].card for lab in st.labels]))
    reps = max(1, -(-args.trials // (3 * classes)))
    n_max = int(args.max_seconds * rate)
    t0 = time.perf_counter()
    sim = simulate.simulate_study(st, jax.random.key(args.seed), subjects=3, repetitions=reps, n_samples=n_max)
    rng = np.random.default_rng(args.seed)
    cut = []
    for tr in list(sim.dataset)[:args.trials]:
        keep = int(rng.uniform(args.min_seconds, args.max_seconds) * rate)
        cut.append(fd.build_trial(tr.trial_id, tr.subject, {k: (s.time[:keep], s.values[:keep]) for k, s in tr.streams.items()},
                                  tr.labels, st.rig))
    root = Path(tempfile.mkdtemp(prefix="study-bench-"))
    made.append(root)
    fd.to_csv(fd.Dataset(tuple(cut), st.rig), root / "csv")
    prep_s = time.perf_counter() - t0
    samples = sum(len(t.streams[st.rig.sensors[0].name].time) for t in cut)
    stages = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    ds = fd.from_csv(root / "csv", st.rig)
    stages["csv import"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # as 'grasp-hbm run' does: every prior also fitted on all trials (the run folder's posteriors/)
    res = pipeline.run(st, ds, jax.random.key(args.seed + 1), priors=args.priors, full_fit=True, progress=False,
                       say=lambda m: None)
    stages.update({"features + discretisers": res.timings["features_s"],
                   **({"hierarchical NUTS (all folds)": res.timings["hierarchical_mcmc_s"]}
                      if "hierarchical_mcmc_s" in res.timings else {}),
                   "learn + classify (all folds, priors)": res.timings["classify_s"]})
    other = time.perf_counter() - t0 - sum(v for k, v in stages.items() if k != "csv import")
    stages["fits on all trials, pipeline other"] = other
    t0 = time.perf_counter()
    m = pipeline.scores(res, np.random.default_rng(0))
    stages["scores (bootstrap)"] = time.perf_counter() - t0
    out = root / "run"
    out.mkdir()
    t0 = time.perf_counter()
    pipeline.save(res, out)
    (out / "metrics.json").write_text(json.dumps(m))
    report.write(out, m, report.make_figures(res, m, out))
    stages["save + figures + report"] = time.perf_counter() - t0
    total = time.perf_counter() - t_all
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs"
    print(f"study {st.name}: {len(cut)} trials, {samples} samples at {rate:g} Hz ({samples / rate / 60:.1f} min of "
          f"recording), priors {', '.join(args.priors or st.priors)}; machine {machine}; data prepared in {prep_s:.1f} s; "
          f"compilation cache {'off' if folder is None else ('new (cold)' if cache_root else str(folder))}")
    for k, v in stages.items():
        print(f"  {k:40s} {v:7.2f} s")
    print(f"  {'total, CSV -> report':40s} {total:7.2f} s")
    best = m["comparison"]["best_prior"]
    g = m["priors"][best][m["comparison"]["semantics"]][m["comparison"]["target"]]
    print(f"best prior {best}: accuracy {g['accuracy']:.3f} {g['intervals']['accuracy']}, log loss {g['log_loss']:.3f}")
    return {"machine": machine, "trials": len(cut), "samples": samples, "stages_s": stages, "total_s": total,
            "cache": args.cache}


if __name__ == "__main__":
    main()
