"""Monte Carlo error of the new-subject predictive on the demo's data, measured.

For each seed: simulate the demo's data (``grasp-hbm demo`` defaults, its velocity lasting unless
``--lasting none``; ``--subjects``, ``--reps`` and ``--samples`` change its size), hold out one
subject, fit the hierarchical prior on the others (the demo's NUTS settings unless
``--mcmc-warmup`` / ``--mcmc-draws`` say otherwise), and answer the held-out grasps
with a new subject's tables two ways at the same budget:

* ``sampled`` -- every table drawn from ``Dirichlet(kappa mu)`` and weighted by the grasp's
  likelihood (:func:`hbm.infer.predictive`, the estimator before 2026-12);
* ``importance`` -- rows integrated where they can be, the rest importance-sampled from
  per-grasp proposals (:func:`hbm.collapsed.predictive`, ``method="importance"``);
* ``particles`` -- rows integrated where they can be, the rest by the collapsed particle filter
  (:mod:`hbm.particles`, the default);
* ``adaptive`` -- the particle filter with the demo's adaptive budget: grasps whose error at the
  last sample is above ``--target-se`` (the oracle's: ``--oracle-target-se``) rerun with 4x the
  particles, up to 64x (:func:`hbm.collapsed.predictive`, ``target_se``);

and the reference ``oracle_new_subject`` (true mu and kappa) with both collapsed estimators.
The error of P(true behaviour) at the last sample is measured against a reference run of the
particle filter with ``--reference-factor`` times the draws, and its spread over
``--replicates`` independent runs; the reported standard errors are compared with both.

    python -m experiments.predictive_error --seeds 0 1 --out results/predictive_error.json
    python -m experiments.predictive_error --estimators particles adaptive --draws 8000   # the demo's
    python -m experiments.predictive_error --estimators particles --draws 8000 --resample-below 0.5 0 \
        --replicates 4 --reference-factor 8        # the filter with and without resampling
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np


def _p_true(pred, truth):
    p = np.asarray(pred.mean, np.float64)[:, -1].sum(-1)
    return p[np.arange(len(truth)), truth]


def _se_true(pred, truth):
    """The se of P(true B): the estimator's own where it gives it (``marginal_se``), else bounded by
    the sum of its joint entries' se (over S)."""
    se = np.asarray(pred.se, np.float64)[:, -1].sum(-1)
    if pred.marginal_se is not None:   # NaN where a grasp was answered another way: the bound there
        own = np.asarray(pred.marginal_se[0], np.float64)[:, -1]
        se = np.where(np.isfinite(own), own, se)
    return se[np.arange(len(truth)), truth]


def _summary(x) -> dict:
    x = np.asarray(x, np.float64)
    return {"median": float(np.median(x)), "q90": float(np.quantile(x, 0.9)), "q95": float(np.quantile(x, 0.95)),
            "max": float(x.max())}


def one_seed(seed: int, args, say) -> dict:
    import jax

    from features import spec as fspec
    from hbm import collapsed, evaluation, fit, infer, pipeline

    from hbm.cli import _lasting

    k_sim, k_fit, k_ans = jax.random.split(jax.random.key(seed), 3)
    sim = evaluation.simulate(k_sim, subjects=args.subjects, repetitions=args.reps, n_samples=args.samples,
                              lasting=evaluation.paper_lasting() if args.lasting is None else _lasting(args.lasting))
    items = evaluation.continuous_features(sim.dataset)
    study = evaluation.paper_study(sim.network, ("hierarchical",))
    trials = list(sim.dataset)
    codes = pipeline.trial_codes(study, trials)
    subj = np.array([t.subject for t in trials])
    held = sorted(set(subj.tolist()))[0]
    test, train = np.flatnonzero(subj == held), np.flatnonzero(subj != held)
    disc = fspec.fit([items[j] for j in train], study.features, sim.dataset.rig)
    fs = fspec.feature_set(items, disc, study.features)
    data, mask = pipeline.training_data(study, fs, train, codes)
    say(f"  seed {seed}: NUTS on {len(train)} training grasps (held out {held}) ...")
    t0 = time.perf_counter()
    post = fit.mcmc_folds(study.network, [(data, subj[train], mask)], k_fit, "uniform", num_warmup=args.mcmc_warmup,
                          num_samples=args.mcmc_draws, num_chains=4, progress=False)[0]
    t_fit = time.perf_counter() - t0
    ev, qmask = pipeline.query_evidence(study, fs, test, codes)
    if args.grasps:
        test = test[:args.grasps]
        ev, qmask = {k: v[:args.grasps] for k, v in ev.items()}, qmask[:args.grasps]
    truth = np.asarray(codes["B"])[test]
    n = args.draws
    out = {"seed": seed, "held_out": held, "grasps": int(len(test)), "draws": n, "fit_s": t_fit}
    sources = {"hierarchical": collapsed.from_posterior(post),
               "oracle_new_subject": collapsed.known(sim.truth["network"], sim.truth["population"],
                                                     sim.truth["kappa"])}   # on the generating network
    keys = iter(jax.random.split(k_ans, 1000))
    for name, tables in sources.items():
        say(f"  seed {seed}: {name}: reference with {args.reference_factor * n} draws ...")
        t0 = time.perf_counter()
        ref = collapsed.predictive(tables, ev, ("B", "S"), key=next(keys), n_draws=args.reference_factor * n,
                                   mask=qmask, method="particles")
        t_ref = time.perf_counter() - t0
        p_ref, se_ref = _p_true(ref, truth), _se_true(ref, truth)
        res = {"reference_draws": args.reference_factor * n, "reference_s": t_ref,
               "reference_se_of_p_true": _summary(_se_true(ref, truth))}
        estimators = {m: (lambda k, m=m: collapsed.predictive(tables, ev, ("B", "S"), key=k, n_draws=n, mask=qmask,
                                                             method=m)) for m in ("particles", "importance")}
        target = args.target_se if name == "hierarchical" else args.oracle_target_se
        estimators["adaptive"] = lambda k: collapsed.predictive(tables, ev, ("B", "S"), key=k, n_draws=n,
                                                                mask=qmask, target_se=target)
        if name == "hierarchical":
            estimators["sampled"] = lambda k: infer.predictive(study.network, fit.table_draws(post, k, n), ev,
                                                               ("B", "S"), semantics="trial", mask=qmask)
        runs = [(est, fn, b) for est, fn in estimators.items() if est in args.estimators
                for b in (args.resample_below if est in ("particles", "adaptive") else [None])]
        for est, fn, below in runs:
            if below is not None and len(args.resample_below) > 1:
                est = f"{est}@{below:g}"     # the particle filter resampling below that share
            say(f"  seed {seed}: {name}: {est}, {args.replicates} replicates of {n} draws ...")
            reps, ses, secs, budgets = [], [], [], []
            for _ in range(args.replicates):
                t0 = time.perf_counter()
                with _resampling(below):
                    pr = fn(next(keys))
                secs.append(time.perf_counter() - t0)
                if pr.budget is not None:
                    budgets.append(np.asarray(pr.budget))
                reps.append(_p_true(pr, truth))
                ses.append(_se_true(pr, truth))
            reps, ses = np.asarray(reps), np.asarray(ses)
            err = np.abs(reps - p_ref)
            res[est] = {"seconds_per_run": float(np.mean(secs)),
                        "abs_error_vs_reference": _summary(err.ravel()),
                        "rms_error_vs_reference": float(np.sqrt(np.mean(err ** 2))),
                        "replicate_sd": _summary(reps.std(0, ddof=1)) if args.replicates > 1 else None,
                        "reported_se": _summary(ses.ravel()),
                        "share_of_grasps_se_at_most_0.01": float(np.mean(ses <= 0.01)),
                        "share_of_grasps_se_at_most_0.005": float(np.mean(ses <= 0.005)),
                        "share_of_grasps_error_at_most_0.01": float(np.mean(err <= 0.01)),
                        # calibration of the reported se: |error| / se should be ~ |N(0, 1)| (median 0.67)
                        "median_error_over_se": float(np.median(err / np.maximum(ses, 1e-12))),
                        # the same with the reference's own error in: the rms of the z-scores, ~1 if calibrated
                        "rms_z_with_reference_error": float(np.sqrt(np.mean(err ** 2 / np.maximum(
                            ses ** 2 + se_ref[None] ** 2, 1e-24))))}
            if below is not None:
                res[est]["resample_below"] = float(below)
            if est.startswith("adaptive") and budgets:
                res[est]["target_se"] = target
                res[est]["grasps_rerun_share"] = float(np.mean([np.mean(b > n) for b in budgets]))
                res[est]["largest_budget"] = int(max(b.max() for b in budgets))
        out[name] = res
    return out


@contextlib.contextmanager
def _resampling(below):
    """The particle filter resampling below ``below`` of its particles (``None``: as it is)."""
    from hbm import particles

    before = particles.RESAMPLE_BELOW
    if below is not None:
        particles.RESAMPLE_BELOW = float(below)
    try:
        yield
    finally:
        particles.RESAMPLE_BELOW = before


def _share(text: str) -> float:
    x = float(text)
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"a share in [0, 1], got {text!r}")
    return x


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(argv=None) -> int:
    from hbm.cli import _target

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--draws", type=int, default=4000, help="the budget compared (the demo's new_subject_draws: "
                                                             "8000)")
    ap.add_argument("--mcmc-draws", type=int, default=1000, help="NUTS draws per chain (4 chains; the demo's)")
    ap.add_argument("--mcmc-warmup", type=int, default=300, help="NUTS warmup iterations per chain (the demo's)")
    ap.add_argument("--subjects", type=int, default=6, help="simulated subjects (the demo's)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of every object x task x behaviour (the demo's)")
    ap.add_argument("--samples", type=int, default=90, help="samples per grasp (the demo's)")
    ap.add_argument("--estimators", nargs="+", default=["sampled", "importance", "particles", "adaptive"],
                    choices=["sampled", "importance", "particles", "adaptive"])
    ap.add_argument("--target-se", type=_target, default=0.01, help="the adaptive estimator's (the demo's)")
    ap.add_argument("--oracle-target-se", type=_target, default=0.005, help="the same for the oracle (the demo's)")
    ap.add_argument("--reference-factor", type=int, default=25)
    ap.add_argument("--replicates", type=int, default=3)
    ap.add_argument("--grasps", type=int, default=0, help="only the first N held-out grasps (0: all)")
    ap.add_argument("--lasting", nargs="+", default=None, metavar="VAR=RHO",
                    help="simulated levels that last (default the paper study file's; 'none': independent samples)")
    ap.add_argument("--resample-below", type=_share, nargs="+", default=[0.0], metavar="SHARE",
                    help="the particle filter (particles, adaptive) resampling when its effective number falls below "
                         "this share of its particles; several: each in turn (default 0: never, the package's default; "
                         "the reference always runs at the package's default)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    for flag, value, least in (("--subjects", args.subjects, 2), ("--reps", args.reps, 1),
                               ("--samples", args.samples, 1), ("--mcmc-warmup", args.mcmc_warmup, 1),
                               ("--mcmc-draws", args.mcmc_draws, 1), ("--draws", args.draws, 1),
                               ("--reference-factor", args.reference_factor, 1),
                               ("--replicates", args.replicates, 1), ("--grasps", args.grasps, 0)):
        if value < least:   # before the simulation and NUTS (one subject is held out, the rest train)
            ap.error(f"{flag} must be at least {least}, got {value}")
    results = []
    for i, seed in enumerate(args.seeds):
        say(f"[seed {seed}: {i + 1}/{len(args.seeds)}]")
        r = one_seed(seed, args, say)
        results.append(r)
        for name in ("hierarchical", "oracle_new_subject"):
            for est in [k for k in r[name] if isinstance(r[name][k], dict) and "seconds_per_run" in r[name][k]]:
                x = r[name][est]
                print(f"seed {seed} {name:18s} {est:9s} |error| of P(true B) vs {r[name]['reference_draws']} "
                      f"draws: median {x['abs_error_vs_reference']['median']:.4f} 95% "
                      f"{x['abs_error_vs_reference']['q95']:.4f}, rms {x['rms_error_vs_reference']:.4f}; reported se median {x['reported_se']['median']:.4f}"
                      f" 95% {x['reported_se']['q95']:.4f}; se <= 0.01 in {x['share_of_grasps_se_at_most_0.01']:.0%}"
                      f", <= 0.005 in {x['share_of_grasps_se_at_most_0.005']:.0%}"
                      f"; rms z (reference's error in) {x['rms_z_with_reference_error']:.2f}"
                      f"; {x['seconds_per_run']:.1f} s per run", flush=True)
    if args.out:
        from hbm.outputs import write_file

        text = json.dumps({"settings": vars(args) | {"out": str(args.out)}, "seeds": results}, indent=1)
        write_file(args.out, lambda tmp: Path(tmp).write_text(text))
    return 0


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    raise SystemExit(main())
