"""Motion whose level lasts (issue 10, item 4): is V recovered from the raw streams, and do the
learnt tables cover the truth?

The demo simulates independent samples given the trial, so its velocity level V flips every
33 ms, which a hand does not do and which no velocity extractor on a 30 Hz camera can follow
(recovered in ~74% of samples). Here, for each ``--velocity-persistence`` rho, the demo's design
(``--subjects`` x 2 objects x 2 tasks x 4 behaviours x ``--reps``, 90 samples at 30 Hz, subject
tables ``Dirichlet(kappa * population)``) is simulated from Eq. 1 with V's own lag,
``V | V[t-1], S, O, T`` (``hbm.networks.grasp_network(persistent=("V",))``), whose rows are the
demo's lifted along time (``features.simulate.default_population``, ``hbm.tables.lift``): the
same per-sample marginals, a velocity level lasting at least ``1 / (1 - rho)`` samples on
average (0.33 s at rho = 0.9). Subjects differ as in the demo (``--subject-scatter static``):
each subject's rows are ``Dirichlet(kappa * static row)``, then lifted, so only the durations
change with rho (``lifted`` draws them around the lifted rows instead: a small switching
probability then scatters widely, and subjects differ far more in V). Everything else is the demo's: raw streams rendered
(``features.simulate.render``), the paper's features extracted with the discretiser fitted on
all trials, P labelled from the power stream.

Reported per seed and rho:

1. recovery: per feature, the share of valid samples whose extracted level is the simulated one;
2. coverage: for each learner, the share of the true population entries of the sample-level
   tables (P, F1..F3, X, V) inside their 90% highest-density intervals, overall and per table.
   Learners: the demo's hierarchical NUTS fit (its settings) on all subjects, with Eq. 1 (samples independent
   given the trial: its V row is read against the true stationary row, which the lift keeps)
   and with the network that generated the data (V's lag).

A statistic over rho and seeds is the mean with its standard error over seeds.

    python experiments/motion.py --out out/motion                   # 3 seeds x 2 rho, ~6 min
    python experiments/motion.py --seeds 0 --subjects 3 --reps 1 --warmup 50 --draws 50   # quick
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np

SAMPLE_TABLES = ("P", "F1", "F2", "F3", "X", "V")


def _mean_se(values) -> tuple:
    """Mean over seeds and its standard error (None from a single seed)."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), (float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None)


def _coverage(draws, truth, prob=0.9) -> np.ndarray:
    from hbm.infer import summarize

    s = summarize(np.asarray(draws), prob)
    return ((s.lower <= truth) & (truth <= s.upper)).ravel()


def _static_scatter(key, net_v, static_population, rho: float, args):
    """Level codes and raw streams whose subjects differ as the demo's do: each subject's rows
    ``Dirichlet(kappa * static row)``, then lifted along time with ``rho`` (so the subjects'
    per-sample marginals scatter as at rho = 0 and only the durations change)."""
    import xarray as xr

    from features import simulate
    from hbm import tables

    names = tuple(f"s{i + 1}" for i in range(args.subjects))
    k_sub, k_lev, k_render = jax.random.split(key, 3)
    own = simulate.subject_tables(net_v.without_lags(), static_population, k_sub, names, args.kappa)
    parts = []
    for s, k in zip(names, jax.random.split(k_lev, len(names))):
        lifted = {n: np.asarray(t, np.float64) for n, t in tables.lift(net_v, own[s], {"V": rho}).items()}
        lv, _ = simulate.paper_levels(net_v, lifted, k, subjects=(s,), repetitions=args.reps, n_samples=90,
                                      kappa=np.inf)
        parts.append(lv)
    levels = xr.concat(parts, dim="trial")
    return levels, simulate.render(levels, k_render)


def one(seed: int, rho: float, args) -> dict:
    """One simulation: recovery per feature and the coverage of each learner."""
    import dataclasses

    from features import simulate, spec
    from hbm import evaluation, networks, pipeline, study

    net_v = networks.grasp_network(persistent=("V",), name="eq1_persistent_velocity")
    truth_v = simulate.default_population(net_v, persistence={"V": rho})
    truth_static = simulate.default_population(net_v.without_lags())
    k_sim, k_fit = jax.random.split(jax.random.key(seed))
    t0 = time.perf_counter()
    if args.subject_scatter == "lifted":
        sim = evaluation.simulate(k_sim, args.subjects, args.reps, 90, args.kappa, network=net_v, population=truth_v)
        levels, dataset = sim.levels, sim.dataset
    else:
        levels, dataset = _static_scatter(k_sim, net_v, truth_static, rho, args)
    paper = study.paper()
    fs, _ = spec.extract(dataset, paper.features)
    rec = simulate.recovery(levels, fs)
    out = {"seed": seed, "rho": rho, "trials": int(levels.sizes["trial"]), "subject_scatter": args.subject_scatter,
           "recovery": {k: float(v) for k, v in rec.items()}, "coverage": {}}
    nuts = {k: v for k, v in (("num_warmup", args.warmup), ("num_samples", args.draws)) if v is not None}
    paper = dataclasses.replace(paper, inference={**paper.inference, **nuts})
    learners = {"eq1 (independent samples)": (paper, truth_static),
                "eq1 + V lag (the generator)": (dataclasses.replace(paper, network=net_v, semantics=("trial",)), truth_v)}
    for name, (st, truth) in learners.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            post = pipeline.fit_features(st, fs, "hierarchical", k_fit, progress=False)
        mu = post.population()
        hits = {n: _coverage(mu[n], truth[n]) for n in SAMPLE_TABLES}
        allhits = np.concatenate(list(hits.values()))
        d = post.diagnostics()
        out["coverage"][name] = {"all": float(allhits.mean()), "entries": int(allhits.size),
                                 **{n: float(h.mean()) for n, h in hits.items()},
                                 "r_hat_max": float(d["r_hat_max"]), "ess_bulk_min": float(d["ess_bulk_min"]),
                                 "warnings": len(caught)}
    out["wall_s"] = time.perf_counter() - t0
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--velocity-persistence", type=float, nargs="+", default=[0.0, 0.9])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--kappa", type=float, default=50.0)
    ap.add_argument("--subject-scatter", choices=("static", "lifted"), default="static",
                    help="static (default): each subject's rows drawn around the static rows, then lifted, so "
                         "subjects differ in V's marginal as in the demo; lifted: drawn around the lifted rows, "
                         "so a small switching probability scatters widely and subjects differ far more")
    ap.add_argument("--warmup", type=int, help="NUTS warm-up per chain (default: the demo's)")
    ap.add_argument("--draws", type=int, help="NUTS draws per chain (default: the demo's)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    for rho in args.velocity_persistence:
        if not 0.0 <= rho < 1.0:
            ap.error(f"--velocity-persistence must be in [0, 1), got {rho}")
    for name, vals in (("--velocity-persistence", args.velocity_persistence), ("--seeds", args.seeds)):
        if len(set(vals)) != len(vals):
            ap.error(f"{name} names a value twice ({vals}): each run would count twice in the summary")
    if args.out is not None:  # before any work: a run that cannot be written is not started
        if args.out.exists() and not args.out.is_dir():
            ap.error(f"--out {args.out} is a file, not a folder")
        if args.out.exists() and any(args.out.iterdir()):
            ap.error(f"--out {args.out} is not empty; choose a new folder")
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            ap.error(f"--out {args.out}: cannot create it ({e.strerror})")
    runs = []
    todo = [(s, r) for r in args.velocity_persistence for s in args.seeds]
    for i, (seed, rho) in enumerate(todo, 1):
        print(f"[{i}/{len(todo)}] seed {seed}, velocity persistence {rho:g} ...", flush=True)
        r = one(seed, rho, args)
        runs.append(r)
        rec = r["recovery"]
        print("      recovery " + ", ".join(f"{k} {v:.3f}" for k, v in rec.items()) + f"  ({r['wall_s']:.0f} s)")
        for name, c in r["coverage"].items():
            print(f"      {name:28s} 90% coverage {c['all']:.3f} of {c['entries']} entries; "
                  + ", ".join(f"{n} {c[n]:.2f}" for n in SAMPLE_TABLES)
                  + f"; R-hat {c['r_hat_max']:.3f}, bulk ESS {c['ess_bulk_min']:.0f}")
    summary = {}
    for rho in args.velocity_persistence:
        rs = [r for r in runs if r["rho"] == rho]
        row = {f"recovery {k}": _mean_se([r["recovery"][k] for r in rs]) for k in rs[0]["recovery"]}
        row.update({f"coverage {name} {k}": _mean_se([r["coverage"][name][k] for r in rs])
                    for name in rs[0]["coverage"] for k in ("all",) + SAMPLE_TABLES})
        summary[f"rho={rho:g}"] = row
    print(f"\nmean +- standard error over seeds {args.seeds}:")
    for key, row in summary.items():
        print(f"  {key}")
        for k, (m, se) in row.items():
            print(f"    {k:50s} {m:.3f}" + (f" +- {se:.3f}" if se is not None else ""))
    result = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "runs": runs, "summary": summary}
    if args.out is not None:
        (args.out / "motion.json").write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out / 'motion.json'}")
    return result


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
    sys.exit(0)
