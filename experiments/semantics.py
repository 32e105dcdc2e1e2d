"""Paper vs trial query semantics: accuracy and calibration of B on held-out subjects.

The paper (section 5) treats every sample as a full instance of the network and carries the
posterior of B as the next prior; the trial semantics is the exact plate model (one B and one S
per grasp). This runs leave-one-subject-out for each ``--persistence`` (how strongly a sample
repeats the previous one: 0 gives independent samples, where the trial semantics is exact;
higher values break its independence assumption) and prints accuracy, log loss and ECE of both
semantics, with a reliability diagram per setting.

    python experiments/semantics.py --out out/semantics                 # ~1 min on 2 cores
    python experiments/semantics.py --persistence-values 0 0.9 --priors uniform hierarchical
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import add_data_args, check_lasting, check_out, check_priors, run_loso, write_json, staged  # noqa: E402


def main(argv=None) -> dict:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(ap)
    ap.add_argument("--persistence-values", type=float, nargs="+", default=[0.0, 0.5, 0.9])
    ap.add_argument("--priors", nargs="+", default=["uniform"])
    ap.add_argument("--out", type=Path, help="directory for semantics.json and semantics.png")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    check_lasting(args, sweep=True)
    check_out(args.out, args.force)
    priors = check_priors(args.priors)
    out = {"priors": list(priors), "settings": {}}
    rel = {}
    targets = None
    for rho in args.persistence_values:
        _, m = run_loso(args, priors, persistence=rho)
        if targets is None:
            targets = list(m["targets"])
            first = targets[0]
            print(f"{'persistence':>11s} {'prior':13s} {'semantics':9s} {'accuracy_' + first:>10s} "
                  f"{'log_loss_' + first:>10s} {'ece_' + first:>7s} " + " ".join(f"{'accuracy_' + t:>10s}"
                                                                             for t in targets[1:]))
        key = f"persistence={rho:g}"
        out["settings"][key] = {}
        rows = [(p, sem, m["priors"][p][sem]) for p in priors for sem in ("paper", "trial")]
        ref = m.get("reference")
        if ref:
            rows.append((ref, "trial", m["references"][ref]))
        for p, sem, x in rows:
            y = x[first]
            out["settings"][key].setdefault(p, {})[sem] = {
                **{f"{k}_{first}": y[k] for k in ("accuracy", "log_loss", "brier", "ece", "time_to_decision_s")},
                **{f"accuracy_{t}": x[t]["accuracy"] for t in targets[1:]}}
            if "intervals" in y:
                out["settings"][key][p][sem][f"ece_{first}_interval"] = y["intervals"]["ece"]
                rel[(rho, p, sem)] = y["reliability"]
            print(f"{rho:11g} {p:13s} {sem:9s} {y['accuracy']:10.3f} {y['log_loss']:10.3f} {y['ece']:7.3f} "
                  + " ".join(f"{x[t]['accuracy']:10.3f}" for t in targets[1:]))
    out["targets"] = targets
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        with staged(args.out, args.force) as out_dir:  # appears whole, or not at all
            write_json(out_dir / "semantics.json", out)
            vals = args.persistence_values
            fig, axes = plt.subplots(1, len(vals), figsize=(3.6 * len(vals), 3.4), squeeze=False, sharey=True)
            for ax, rho in zip(axes[0], vals):
                ax.plot([0, 1], [0, 1], color="0.7", lw=1)
                for j, p in enumerate(priors):
                    for sem, style in (("trial", "-"), ("paper", "--")):
                        r = rel[(rho, p, sem)]
                        ok = np.asarray(r["count"]) > 0
                        ece = out["settings"][f"persistence={rho:g}"][p][sem][f"ece_{first}"]
                        ax.plot(np.asarray(r["confidence"])[ok], np.asarray(r["accuracy"])[ok], style, marker="o", ms=3,
                                color=f"C{j}", label=f"{p} {sem} (ECE {ece:.3f})")
                ax.set(xlim=(0, 1), ylim=(0, 1), xlabel=f"confidence in top {first}", title=f"persistence {rho:g}")
                ax.legend(fontsize=6, loc="upper left")
            axes[0][0].set_ylabel("accuracy")
            fig.suptitle(f"reliability of {first} on held-out subjects: paper vs trial semantics")
            fig.tight_layout()
            fig.savefig(out_dir / "semantics.png", dpi=110)
            plt.close(fig)
            print(f"wrote {args.out}/semantics.json and semantics.png")
    return out


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
