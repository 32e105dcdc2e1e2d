"""P labelled or P hidden: the paper's study on the simulator, trained with the power level P
read from the power stream, and again with P latent (learnt with it summed out, as it must be on
real recordings, where no sensor gives it). Several seeds; held-out accuracy and log loss of B
with their 90% cluster-bootstrap intervals.

    python experiments/latent_power.py                       # 5 seeds, uniform and informative
    python experiments/latent_power.py --seeds 0 --subjects 3 --reps 1 --samples 30
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import check_out, check_priors, write_json, staged  # noqa: E402


def latent_study(study, variable: str):
    """``study`` with ``variable`` learnt latent instead of read from a stream."""
    from hbm.study import Study

    d = study.to_dict()
    d["features"].pop(variable)
    d["latent"] = sorted(set(d["latent"]) | {variable})
    return Study.from_dict(d, f"{study.source} ({variable} latent)")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--priors", nargs="+", default=["uniform", "informative"])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--samples", type=int, default=90)
    ap.add_argument("--bootstrap", type=int, default=500)
    ap.add_argument("--latent", default="P", help="the per-sample label to hide (default the paper's power level P)")
    ap.add_argument("--out", type=Path, default=None, help="write results.json here")
    args = ap.parse_args(argv)
    priors = check_priors(args.priors)
    if "hierarchical" in priors:
        print("error: this experiment compares the pooled priors (hierarchical with P latent samples every "
              "subject's tables and takes minutes per fold)", file=sys.stderr)
        raise SystemExit(2)
    check_out(args.out)
    import dataclasses

    import jax
    import numpy as np

    from hbm import evaluation, pipeline
    from hbm import study as hs

    labelled = dataclasses.replace(hs.paper(), semantics=("trial",))
    hidden = latent_study(labelled, args.latent)
    t = labelled.targets[0]
    rows = {}
    for seed in args.seeds:
        k_sim, k_run = jax.random.split(jax.random.key(seed))
        sim = evaluation.simulate(k_sim, args.subjects, args.reps, args.samples)
        for name, st in ((f"{args.latent} labelled", labelled), (f"{args.latent} latent", hidden)):
            res = pipeline.run(st, sim.dataset, k_run, priors=priors, say=lambda m: None)
            m = pipeline.scores(res, np.random.default_rng(seed), n_boot=args.bootstrap)
            for p in priors:
                b = m["priors"][p]["trial"][t]
                rows.setdefault((name, p), []).append((b["accuracy"], b["log_loss"], b["intervals"]["accuracy"]))
                print(f"seed {seed}  {name:10s}  {p:12s} accuracy_{t} {b['accuracy']:.3f} "
                      f"{np.round(b['intervals']['accuracy'], 3)}  log_loss_{t} {b['log_loss']:.3f}", flush=True)
    out = {"seeds": args.seeds, "settings": vars(args) | {"out": str(args.out)}, "results": {}}
    print(f"\nover {len(args.seeds)} seeds (mean +- standard error of the mean over seeds):")
    for (name, p), v in rows.items():
        acc = np.array([x[0] for x in v])
        ll = np.array([x[1] for x in v])
        se = (lambda a: float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else float("nan"))
        out["results"][f"{name} / {p}"] = {"target": t, "accuracy": acc.tolist(), "log_loss": ll.tolist(),
                                           "accuracy_mean": float(acc.mean()), "accuracy_sem": se(acc),
                                           "log_loss_mean": float(ll.mean()), "log_loss_sem": se(ll)}
        print(f"  {name:10s} {p:12s} accuracy_{t} {acc.mean():.3f} +- {se(acc):.3f}   log_loss_{t} {ll.mean():.3f} "
              f"+- {se(ll):.3f}")
    if args.out is not None:
        with staged(args.out, False) as out_dir:  # appears whole, or not at all
            write_json(out_dir / "results.json", out)
    return out


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
