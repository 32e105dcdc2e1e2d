"""Does the hierarchical posterior cover the true tables, and what would a calibrated one give?
(issue 10, item 4)

For each run folder of simulated data (``grasp-hbm demo``, ``experiments/demo_seeds.py``'s seed
folders, or ``grasp-hbm run`` with a truth file): the full fit's posterior draws of the
population tables ``mu``, the true tables (``truth.json``'s stationary tables where the
generator's levels last, else its population), and for every sample-level table of the study's
network the share of its entries inside their ``--prob`` HDI (per entry, as
:func:`hbm.infer.summarize`).

A share is a count over few entries -- a table of 6 entries moves by 0.17 with one -- and the
entries of a row are tied (a binary row's two entries are covered together). So each share is
read against its distribution under calibration: were the truth a draw of the posterior itself,
the intervals would be calibrated by construction, so ``--pseudo`` posterior draws, each taken
as the truth in turn, give the coverage a calibrated posterior shows on these very tables. For
each table it prints the observed share, the calibrated mean, ``P(share <= observed)`` under
calibration (small: intervals too narrow) and ``P(share >= --floor)``; over the tables,
``P(every table >= --floor)`` and ``P(overall >= --overall)``; and the same pooled over the runs.
Nothing here names a network's variable: any study's sample-level tables are read.

    python -m experiments.coverage /tmp/seeds/seed0 /tmp/seeds/seed1 --out coverage.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _inside(draws: np.ndarray, truth: np.ndarray, prob: float) -> np.ndarray:
    """Whether each entry of ``truth`` ``(K, *shape)`` lies in its ``prob`` HDI over ``draws``
    ``(D, *shape)``: ``(K, *shape)`` booleans."""
    from hbm.infer import summarize

    s = summarize(draws, prob)
    return (s.lower[None] <= truth) & (truth <= s.upper[None])


def one_run(run: Path, rng: np.random.Generator, prob: float, pseudo: int, prior: str) -> dict:
    from hbm import evaluation, pipeline

    r = pipeline.load_run(run)
    if prior not in r.fits:
        raise SystemExit(f"coverage: {run} has no full fit of prior {prior!r} (fits: {sorted(r.fits)}); run the "
                         f"demo or a study with full_fit")
    truth_file = run / "truth.json"
    if not truth_file.exists():
        raise SystemExit(f"coverage: {run} has no truth.json: the true tables are needed")
    truth = evaluation.stationary_tables(evaluation.load_truth(truth_file))
    post = r.fits[prior]
    mu = {n: np.asarray(v, np.float64) for n, v in post.population().items()}
    net = r.study.network
    tables = [n for n in net.in_plate("sample") if n in truth]
    n_draws = next(iter(mu.values())).shape[0]
    pick = rng.choice(n_draws, size=min(pseudo, n_draws), replace=False)
    out = {"run": str(run), "tables": {}, "draws": int(n_draws), "pseudo": int(len(pick))}
    obs_all, cal_all = [], []
    for n in tables:
        draws = mu[n].reshape(n_draws, -1)
        true = np.asarray(truth[n], np.float64).reshape(1, -1)
        if true.shape[1] != draws.shape[1]:
            raise SystemExit(f"coverage: {run}: table {n!r} has {true.shape[1]} true entries and {draws.shape[1]} "
                             f"learnt ones")
        obs = _inside(draws, true, prob)[0]                         # (E,)
        cal = _inside(draws, draws[pick], prob)                     # (K, E): each pseudo-truth's
        obs_all.append(obs)
        cal_all.append(cal)
        out["tables"][n] = {"entries": int(obs.size), "observed": float(obs.mean()),
                            "calibrated_mean": float(cal.mean()),
                            "calibrated_sd": float(cal.mean(1).std(ddof=1)),
                            "p_at_most_observed": float(np.mean(cal.mean(1) <= obs.mean() + 1e-12)),
                            "hits": int(obs.sum()), "calibrated_hits": cal.sum(1).tolist()}
    obs_all, cal_all = np.concatenate(obs_all), np.concatenate(cal_all, axis=1)
    out["overall"] = {"entries": int(obs_all.size), "observed": float(obs_all.mean()),
                      "calibrated_mean": float(cal_all.mean()),
                      "p_at_most_observed": float(np.mean(cal_all.mean(1) <= obs_all.mean() + 1e-12)),
                      "calibrated": cal_all.mean(1).tolist()}
    out["per_table_calibrated"] = {n: (np.asarray(t["calibrated_hits"]) / t["entries"]).tolist()
                                   for n, t in out["tables"].items()}
    return out


def _chances(res: dict, floor: float, overall: float) -> dict:
    per = {n: np.asarray(v) for n, v in res["per_table_calibrated"].items()}
    every = np.all(np.stack([v >= floor - 1e-12 for v in per.values()]), axis=0)
    return {"p_every_table_at_least_floor": float(every.mean()),
            "p_overall_at_least": float(np.mean(np.asarray(res["overall"]["calibrated"]) >= overall - 1e-12)),
            **{f"p_{n}_at_least_floor": float(np.mean(v >= floor - 1e-12)) for n, v in per.items()}}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="run folders with truth.json and a hierarchical full fit")
    ap.add_argument("--prior", default="hierarchical", help="the fit whose population tables are read")
    ap.add_argument("--prob", type=float, default=0.9, help="the HDI's probability (default 0.9)")
    ap.add_argument("--pseudo", type=int, default=400, help="posterior draws taken as pseudo-truths (default 400)")
    ap.add_argument("--floor", type=float, default=0.70, help="the per-table goal (default 0.70)")
    ap.add_argument("--overall", type=float, default=0.85, help="the overall goal (default 0.85)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pseudo-truths' choice")
    ap.add_argument("--out", type=Path, help="write the results as JSON")
    args = ap.parse_args(argv)
    if not 0 < args.prob < 1 or args.pseudo < 2:
        ap.error("--prob must be in (0, 1) and --pseudo >= 2")
    rng = np.random.default_rng(args.seed)
    runs = []
    for run in args.runs:
        res = one_run(run, rng, args.prob, args.pseudo, args.prior)
        res["chances"] = _chances(res, args.floor, args.overall)
        runs.append(res)
        t = res["tables"]
        print(f"{run}: overall {res['overall']['observed']:.3f} (calibrated {res['overall']['calibrated_mean']:.3f}, "
              f"P(<= observed) {res['overall']['p_at_most_observed']:.2f}); "
              + "; ".join(f"{n} {v['observed']:.2f} (cal. {v['calibrated_mean']:.2f}, P<= {v['p_at_most_observed']:.2f})"
                          for n, v in t.items())
              + f"; a calibrated posterior has every table >= {args.floor:g} with P "
                f"{res['chances']['p_every_table_at_least_floor']:.2f}", flush=True)
    pooled = {}
    if len(runs) > 1:  # the runs are independent worlds: their calibrated counts add
        k = min(r["pseudo"] for r in runs)
        for n in runs[0]["tables"]:
            if not all(n in r["tables"] for r in runs):
                continue
            e = sum(r["tables"][n]["entries"] for r in runs)
            hits = sum(r["tables"][n]["hits"] for r in runs)
            cal = sum(np.asarray(r["tables"][n]["calibrated_hits"][:k]) for r in runs)
            pooled[n] = {"entries": e, "observed": hits / e, "calibrated_mean": float(cal.mean() / e),
                         "p_at_most_observed": float(np.mean(cal <= hits))}
        e = sum(r["overall"]["entries"] for r in runs)
        hits = sum(r["overall"]["observed"] * r["overall"]["entries"] for r in runs)
        cal = sum(np.asarray(r["overall"]["calibrated"][:k]) * r["overall"]["entries"] for r in runs)
        pooled["overall"] = {"entries": e, "observed": hits / e, "calibrated_mean": float(cal.mean() / e),
                             "p_at_most_observed": float(np.mean(cal <= hits + 1e-9))}
        print("pooled over the runs: " + "; ".join(
            f"{n} {v['observed']:.3f} (cal. {v['calibrated_mean']:.3f}, P<= {v['p_at_most_observed']:.2f})"
            for n, v in pooled.items()), flush=True)
    result = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                           if k != "runs"} | {"runs": [str(r) for r in args.runs]},
              "runs": [{k: v for k, v in r.items() if k not in ("per_table_calibrated",)} for r in runs],
              "pooled": pooled}
    if args.out:
        from hbm.outputs import write_file

        text = json.dumps(result, indent=1)
        write_file(args.out, lambda tmp: Path(tmp).write_text(text))
    return result


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
