"""The demo's goals over several seeds (issue 10, item 7): each seed a new simulated world and data
set, run exactly as ``grasp-hbm demo --seed S`` (same defaults, nothing tuned), in one process so
the compiled programs are shared.

For every seed it records the three goals of the paper study with their Monte Carlo errors (the
best prior's accuracy and log-loss gap to ``oracle_new_subject``, the hierarchical ECE with its
subject-bootstrap interval), the Monte Carlo standard error of P(true B) at each grasp's last
sample (hierarchical prior and the oracle), the MCMC diagnostics and the wall time. Prints a
table, writes ``seeds.json``, ``seeds.md`` and ``seeds.png`` (the gaps per seed with +-2 MC se
and the goal lines), and keeps each seed's run folder.

    python experiments/demo_seeds.py --seeds 0 1 2 3 4 --out out/seeds      # ~6 min a seed, 2 cores
    python experiments/demo_seeds.py --seeds 0 1 --out out/s --demo-args --subjects 3 --reps 1
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import check_out, write_json  # noqa: E402


def _last_se(run: Path) -> dict:
    """Quantiles of the MC standard error of P(true B) at each grasp's last valid sample: the
    estimator's own error of B's marginal where predictions.nc has it (``marginal_mc_se__B``),
    else approximated by the root sum of squares of its joint entries' errors (exact where those
    are uncorrelated)."""
    import numpy as np
    import xarray as xr

    with xr.open_dataset(run / "predictions.nc") as d:
        truth = d["truth_B"].values.astype(int)
        mask = d["mask"].values
        last = np.array([np.flatnonzero(m)[-1] if m.any() else mask.shape[1] - 1 for m in mask])
        rows = np.arange(len(truth))
        out = {}
        series = {"hierarchical": None, "oracle_new_subject": d.get("reference_mc_se_oracle_new_subject")}
        own = {"oracle_new_subject": d.get("marginal_mc_se__B__oracle_new_subject")}
        if "hierarchical" in d["prior"].values:
            series["hierarchical"] = d["probs_mc_se"].sel(prior="hierarchical", semantics="trial")
            if "marginal_mc_se__B" in d:
                own["hierarchical"] = d["marginal_mc_se__B"].sel(prior="hierarchical", semantics="trial")
        for name, se in series.items():
            if se is None:
                continue
            s = se.values[rows, last, truth]            # (trial, *other targets)
            s = np.sqrt((s.reshape(len(rows), -1) ** 2).sum(-1))
            if own.get(name) is not None:
                m = own[name].values[rows, last, truth]
                s = np.where(np.isfinite(m), m, s)
            out[name] = {"median": float(np.median(s)), "q95": float(np.quantile(s, 0.95)), "max": float(s.max()),
                         "share_at_most_0.01": float((s <= 0.01).mean()),
                         "share_at_most_0.005": float((s <= 0.005).mean())}
    return out


def main(argv=None) -> dict:
    import json

    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--out", type=Path, required=True, help="folder for seeds.json/.md/.png and a run per seed")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--demo-args", nargs=argparse.REMAINDER, default=[],
                    help="passed to every `grasp-hbm demo` (after --seed and --out)")
    args = ap.parse_args(argv)
    if len(set(args.seeds)) != len(args.seeds):
        ap.error("--seeds repeats a seed")
    check_out(args.out, args.force)
    from hbm import cli

    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, seed in enumerate(args.seeds):
        run = args.out / f"seed{seed}"
        print(f"[seed {seed}: {i + 1}/{len(args.seeds)}] grasp-hbm demo --seed {seed} --out {run} "
              + " ".join(args.demo_args), flush=True)
        t0 = time.perf_counter()
        rc = cli.main(["demo", "--seed", str(seed), "--out", str(run), "--no-progress"]
                      + (["--force"] if args.force else []) + list(args.demo_args))
        if rc != 0:
            raise SystemExit(f"demo_seeds: the demo of seed {seed} failed (exit {rc}); the seeds before it are in "
                             f"{args.out}")
        wall = time.perf_counter() - t0
        m = json.loads((run / "metrics.json").read_text())
        diag = m.get("mcmc_diagnostics") or {}
        r_hat = [v.get("r_hat_max") for v in diag.values() if isinstance(v, dict) and v.get("r_hat_max") is not None]
        ess = [v.get("ess_bulk_min") for v in diag.values() if isinstance(v, dict) and v.get("ess_bulk_min") is not None]
        rows.append({"seed": seed, "wall_s": wall, "goals": m["goals"], "best_prior": m["comparison"]["best_prior"],
                     "mc_se_true_B_last": _last_se(run),
                     "r_hat_max": max(r_hat) if r_hat else None, "ess_bulk_min": min(ess) if ess else None})
    g = {k: np.array([r["goals"][k]["gap" if k != "ece" else "value"] for r in rows]) for k in ("accuracy", "log_loss", "ece")}
    summary = {k: {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                   "se_of_mean": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0,
                   "met": int(sum(r["goals"][k]["met"] for r in rows)), "of": len(rows),
                   "at_most": rows[0]["goals"][k]["at_most"]} for k, v in g.items()}
    out = {"seeds": args.seeds, "demo_args": args.demo_args, "per_seed": rows, "summary": summary}
    write_json(args.out / "seeds.json", out)
    lines = ["| seed | best prior | accuracy gap (MC se) | log-loss gap (MC se) | hierarchical ECE (MC se) [90% interval] "
             "| MC se of P(true B), hierarchical: median / q95 / share <= 0.01 | oracle: q95 / share <= 0.005 "
             "| max R-hat | min bulk ESS | wall s |", "|" + " --- |" * 10]
    for r in rows:
        a, l, e = (r["goals"][k] for k in ("accuracy", "log_loss", "ece"))
        h = r["mc_se_true_B_last"].get("hierarchical", {})
        o = r["mc_se_true_B_last"].get("oracle_new_subject", {})
        lines.append(
            f"| {r['seed']} | {r['best_prior']} | {a['gap']:+.3f} ({a['gap_mc_se']:.3f}) | {l['gap']:+.3f} "
            f"({l['gap_mc_se']:.3f}) | {e['value']:.3f} ({e['mc_se']:.3f}) [{e['interval'][0]:.3f}, {e['interval'][1]:.3f}] "
            f"| {h.get('median', float('nan')):.4f} / {h.get('q95', float('nan')):.4f} / {h.get('share_at_most_0.01', float('nan')):.2f} "
            f"| {o.get('q95', float('nan')):.4f} / {o.get('share_at_most_0.005', float('nan')):.2f} "
            f"| {'None' if r['r_hat_max'] is None else format(r['r_hat_max'], '.4f')} "
            f"| {r['ess_bulk_min'] if r['ess_bulk_min'] is None else round(r['ess_bulk_min'])} | {r['wall_s']:.0f} |")
    lines.append("")
    for k, s in summary.items():
        lines.append(f"* {k}: mean {s['mean']:.3f} (sd over seeds {s['sd']:.3f}, se of the mean {s['se_of_mean']:.3f}); "
                     f"goal <= {s['at_most']} met on {s['met']} of {s['of']} seeds")
    (args.out / "seeds.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, (k, label) in zip(axes, (("accuracy", "accuracy gap of B to oracle_new_subject"),
                                     ("log_loss", "log-loss gap of B (nats)"), ("ece", "hierarchical ECE of B"))):
        v = g[k]
        err = [2 * (r["goals"][k]["gap_mc_se"] if k != "ece" else r["goals"][k]["mc_se"]) for r in rows]
        ax.errorbar(range(len(v)), v, yerr=err, fmt="o", capsize=3, label="+-2 Monte Carlo se")
        ax.axhline(summary[k]["at_most"], color="k", ls="--", lw=1, label="goal")
        ax.set_xticks(range(len(v)))
        ax.set_xticklabels([str(s) for s in args.seeds])
        ax.set_xlabel("seed")
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(f"the demo's goals over {len(rows)} seeds")
    fig.tight_layout()
    fig.savefig(args.out / "seeds.png", dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}/seeds.json, seeds.md, seeds.png")
    return out


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (GRASP_HBM_CACHE=off: never)
    main()
