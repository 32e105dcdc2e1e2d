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

from experiments._common import add_data_args, check_out, check_priors, run_loso, write_json, staged  # noqa: E402


def main(argv=None) -> dict:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(ap)
    ap.add_argument("--persistence-values", type=float, nargs="+", default=[0.0, 0.5, 0.9])
    ap.add_argument("--priors", nargs="+", default=["uniform"])
    ap.add_argument("--out", type=Path, help="directory for semantics.json and semantics.png")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    check_out(args.out, args.force)
    priors = check_priors(args.priors)
    out = {"priors": list(priors), "settings": {}}
    rel = {}
    print(f"{'persistence':>11s} {'prior':13s} {'semantics':9s} {'accuracy_B':>10s} {'log_loss_B':>10s} "
          f"{'ece_B':>7s} {'accuracy_S':>10s}")
    for rho in args.persistence_values:
        _, m = run_loso(args, priors, persistence=rho)
        key = f"persistence={rho:g}"
        out["settings"][key] = {}
        for p in priors:
            out["settings"][key][p] = {}
            for sem in ("paper", "trial"):
                x = m["priors"][p][sem]
                out["settings"][key][p][sem] = {k: x[k] for k in ("accuracy_B", "accuracy_S", "log_loss_B", "brier_B",
                                                                  "ece_B", "time_to_decision_s")}
                out["settings"][key][p][sem]["ece_B_interval"] = x["intervals"]["ece_B"]
                rel[(rho, p, sem)] = x["reliability"]
                print(f"{rho:11g} {p:13s} {sem:9s} {x['accuracy_B']:10.3f} {x['log_loss_B']:10.3f} "
                      f"{x['ece_B']:7.3f} {x['accuracy_S']:10.3f}")
        if "oracle" in m.get("references", {}):
            o = m["references"]["oracle"]
            out["settings"][key]["oracle"] = {k: o[k] for k in ("accuracy_B", "log_loss_B", "ece_B")}
            print(f"{rho:11g} {'oracle':13s} {'trial':9s} {o['accuracy_B']:10.3f} {o['log_loss_B']:10.3f} "
                  f"{o['ece_B']:7.3f}")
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
                        ece = out["settings"][f"persistence={rho:g}"][p][sem]["ece_B"]
                        ax.plot(np.asarray(r["confidence"])[ok], np.asarray(r["accuracy"])[ok], style, marker="o", ms=3,
                                color=f"C{j}", label=f"{p} {sem} (ECE {ece:.3f})")
                ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="confidence in top B", title=f"persistence {rho:g}")
                ax.legend(fontsize=6, loc="upper left")
            axes[0][0].set_ylabel("accuracy")
            fig.suptitle("reliability of B on held-out subjects: paper vs trial semantics")
            fig.tight_layout()
            fig.savefig(out_dir / "semantics.png", dpi=110)
            plt.close(fig)
            print(f"wrote {args.out}/semantics.json and semantics.png")
    return out


if __name__ == "__main__":
    main()
