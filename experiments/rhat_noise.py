"""How large is the worst R-hat of chains that mix perfectly? (issue 10, item 6)

The convergence check (``hbm.fit.diagnostics``) takes the *maximum* rank-normalised split R-hat
over every entry of every site -- about 2,000 numbers for one hierarchical fit of the paper's
study. Even for independent, perfectly mixed chains each R-hat is a noisy statistic, so its
maximum over thousands of entries sits above 1 by an amount that shrinks only with the number of
draws. This script draws such chains -- ``--chains`` chains of AR(1) draws with lag-one
correlation ``--phi`` (0: independent draws; 0.25 gives a bulk ESS near the demo's) for
``--entries`` entries -- and prints, per number of draws per chain, the median bulk ESS and the
mean and spread of the maximum R-hat over ``--repeats`` independent sets, against the 1.01
threshold. Seeded (``--seed``), so the table is reproducible.

    python experiments/rhat_noise.py
    python experiments/rhat_noise.py --draws 250 500 1000 --phi 0.25 --repeats 10
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def ar1(rng: np.random.Generator, chains: int, draws: int, entries: int, phi: float) -> np.ndarray:
    """``(chains, draws, entries)`` stationary AR(1) draws of unit variance."""
    e = rng.normal(size=(chains, draws, entries))
    x = np.empty_like(e)
    x[:, 0] = e[:, 0]
    scale = np.sqrt(1 - phi**2)
    for t in range(1, draws):
        x[:, t] = phi * x[:, t - 1] + scale * e[:, t]
    return x


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, nargs="+", default=[250, 500, 1000], help="draws per chain")
    ap.add_argument("--phi", type=float, nargs="+", default=[0.0, 0.25], help="lag-one autocorrelations")
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--entries", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the table to this file")
    a = ap.parse_args(argv)
    if min(a.draws) < 4 or a.chains < 2 or a.entries < 1 or a.repeats < 1:
        ap.error("need --draws >= 4, --chains >= 2, --entries >= 1, --repeats >= 1")
    if any(not -1 < p < 1 for p in a.phi):
        ap.error("--phi must be in (-1, 1)")
    from hbm.fit import RHAT_MAX, rank_diagnostics

    rng = np.random.default_rng(a.seed)
    rows = []
    total = len(a.draws) * len(a.phi) * a.repeats
    done = 0
    for phi in a.phi:
        for n in a.draws:
            worst, ess = [], []
            for _ in range(a.repeats):
                r, b, _ = rank_diagnostics(ar1(rng, a.chains, n, a.entries, phi))
                worst.append(float(np.nanmax(r)))
                ess.append(float(np.nanmedian(b)))
                done += 1
                print(f"\r{done}/{total} sets", end="", file=sys.stderr, flush=True)
            w = np.array(worst)
            rows.append({"phi": phi, "draws": n, "median_ess_bulk": float(np.median(ess)),
                         "max_rhat_mean": float(w.mean()), "max_rhat_sd": float(w.std(ddof=1)) if len(w) > 1 else 0.0,
                         "share_at_most_1_01": float(np.mean(w <= RHAT_MAX))})
    print(file=sys.stderr)
    print(f"worst of {a.entries} rank-normalised split R-hats, {a.chains} chains, {a.repeats} sets each "
          f"(seed {a.seed})")
    print(f"{'phi':>5} {'draws/chain':>12} {'median bulk ESS':>16} {'max R-hat: mean':>16} {'sd':>7} "
          f"{'share <= ' + str(RHAT_MAX):>14}")
    for r in rows:
        print(f"{r['phi']:>5.2f} {r['draws']:>12} {r['median_ess_bulk']:>16.0f} {r['max_rhat_mean']:>16.4f} "
              f"{r['max_rhat_sd']:>7.4f} {r['share_at_most_1_01']:>14.2f}")
    out = {"rows": rows, "args": vars(a)}
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
