"""Compare the priors across several simulated data sets (seeds): held-out log loss, accuracy
and ECE of the first target (the paper's B) per prior, the mean over seeds with the spread, and how often each prior wins.

One seed's intervals (``grasp-hbm demo``) say how sure we are on that data; several seeds say
whether the ranking holds on other draws of the same world.

    python experiments/compare_priors.py --seeds 0 1 2 --out out/priors       # pooled priors: ~1 min
    python experiments/compare_priors.py --seeds 0 1 --priors uniform hierarchical
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import (add_data_args, check_lasting, check_out, check_priors, first_target, run_loso,  # noqa: E402
                                 staged, write_json)


def main(argv=None) -> dict:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(ap)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--priors", nargs="+", default=["uniform", "jeffreys", "bdeu", "k2", "informative"])
    ap.add_argument("--semantics", choices=("trial", "paper"), default="trial")
    ap.add_argument("--out", type=Path, help="directory for comparison.json and compare_priors.png")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    check_lasting(args)
    check_out(args.out, args.force)
    priors = check_priors(args.priors)
    keys = ("log_loss", "accuracy", "ece")
    target = None
    per_seed = {p: {k: [] for k in keys} for p in priors}
    oracle = {k: [] for k in keys}
    wins = {p: 0 for p in priors}
    for i, seed in enumerate(args.seeds):
        print(f"[seed {seed}: {i + 1}/{len(args.seeds)}]", flush=True)
        _, m = run_loso(args, priors, seed=seed)
        target = m["comparison"]["target"]
        for p in priors:
            for k in keys:
                per_seed[p][k].append(first_target(m, p, args.semantics)[k])
        ref = first_target(m)
        if ref is not None:
            for k in keys:
                oracle[k].append(ref[k])
        wins[m["comparison"]["best_prior"]] += 1
    out = {"seeds": args.seeds, "semantics": args.semantics, "target": target, "priors": {}, "wins": wins,
           "oracle": {k: float(np.mean(v)) for k, v in oracle.items() if v}}
    print(f"{'prior':13s} " + "  ".join(f"{k + ' of ' + target:>20s}" for k in keys) + "   wins")
    for p in priors:
        row = {k: {"mean": float(np.mean(v)), "sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "values": v}
               for k, v in per_seed[p].items()}
        out["priors"][p] = row
        print(f"{p:13s} " + "  ".join(f"{row[k]['mean']:12.3f} +- {row[k]['sd']:.3f}" for k in keys)
              + f"   {wins[p]}/{len(args.seeds)}")
    if out["oracle"]:
        print(f"{'oracle':13s} " + "  ".join(f"{out['oracle'][k]:12.3f}        " for k in keys))
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        with staged(args.out, args.force) as out_dir:  # appears whole, or not at all
            write_json(out_dir / "comparison.json", out)
            fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.4))
            for ax, k in zip(axes, keys):
                for j, p in enumerate(priors):
                    v = per_seed[p][k]
                    ax.plot(np.full(len(v), j), v, "o", alpha=0.5, color=f"C{j}")
                    ax.plot([j - 0.25, j + 0.25], [np.mean(v)] * 2, color=f"C{j}", lw=2)
                if out["oracle"]:
                    ax.axhline(out["oracle"][k], color="k", ls="--", lw=1, label="oracle")
                    ax.legend(fontsize=7)
                ax.set_xticks(range(len(priors)))
                ax.set_xticklabels(priors, rotation=30, ha="right")
                ax.set_title(f"{k} of {target} ({args.semantics} semantics)")
            fig.suptitle(f"held-out subjects, {len(args.seeds)} simulated data sets (dots) and their mean")
            fig.tight_layout()
            fig.savefig(out_dir / "compare_priors.png", dpi=110)
            plt.close(fig)
            print(f"wrote {args.out}/comparison.json and compare_priors.png")
    return out


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
