"""Checks of the Bayesian learners against simulated truth (issue 4).

1. recovery: hierarchical NUTS on data simulated from known population and subject tables
   (P labelled): worst R-hat, and how often the 90% HDI of each table entry contains the true
   value (population ``mu`` and subject ``theta``; the tables of B, O and T are left out -- the
   balanced design fixes those variables, so their data do not come from the tables).
2. latent: pooled NUTS with P unlabelled and the informative prior, on data whose true tables
   tie P to the power B names: error and 90% coverage of the P-related tables (F1..F3 | P).
3. new subject: leave subjects out; their trials are classified (B after the last sample,
   trial semantics) with the hierarchical new-subject predictive and with the pooled conjugate
   fit; log loss of each.

    python experiments/pooling_checks.py               # ~8 min on 2 cores
    python experiments/pooling_checks.py --draws 100 --warmup 100 --reps 1 --held-out 1   # quick
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import jax
import numpy as np


def _coverage(draws: np.ndarray, truth: np.ndarray, prob: float = 0.9) -> np.ndarray:
    from hbm.infer import summarize

    s = summarize(draws, prob)
    return (s.lower <= truth) & (truth <= s.upper)


def _powered(net, key):
    from hbm import tables

    t = {n: np.asarray(a, np.float64) for n, a in tables.random(net, key, 2.0).items()}
    p = np.zeros(net.table_shape("P"))
    strong = np.array([s.startswith("strong") for s in net["B"].states])
    p[strong] = [0.15, 0.85]
    p[~strong] = [0.85, 0.15]
    t["P"] = p
    return t


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--samples", type=int, default=30)
    ap.add_argument("--kappa", type=float, default=30.0, help="true subject concentration")
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=1000)
    ap.add_argument("--draws", type=int, default=1000)
    ap.add_argument("--held-out", type=int, default=2, help="subjects held out in check 3")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)

    from features import simulate
    from hbm import fit, infer, learn, networks

    net = networks.eq1()
    subjects = tuple(f"s{i + 1}" for i in range(args.subjects))
    mc = dict(num_warmup=args.warmup, num_samples=args.draws, num_chains=args.chains, progress=args.progress)
    k = jax.random.split(jax.random.key(args.seed), 6)
    out = {"settings": vars(args) | {"json": str(args.json)}}

    # 1. recovery of population and subject tables
    pop = _powered(net, k[0])
    lv, true_subject = simulate.paper_levels(net, pop, k[1], subjects=subjects, repetitions=args.reps,
                                             n_samples=args.samples, kappa=args.kappa)
    data = {v: lv[v].values.astype(np.int64) for v in net.names}
    print(f"[1/3] hierarchical NUTS on {lv.sizes['trial']} trials x {args.samples} samples ...", flush=True)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        post = fit.mcmc(net, data, k[2], "uniform", subjects=lv["subject"].values, hierarchical=True, **mc)
    d = post.diagnostics()
    checked = [n for n in net.names if n not in ("B", "O", "T")]
    mu_hits, th_hits = [], []
    for n in checked:
        mu_hits.append(_coverage(np.asarray(post.population()[n]), pop[n]).ravel())
        for s in subjects:
            th_hits.append(_coverage(np.asarray(post.tables(s)[n]), np.asarray(true_subject[s][n])).ravel())
    out["recovery"] = {**d, "coverage90_mu": float(np.concatenate(mu_hits).mean()),
                       "coverage90_theta": float(np.concatenate(th_hits).mean()),
                       "entries_mu": int(np.concatenate(mu_hits).size),
                       "entries_theta": int(np.concatenate(th_hits).size)}
    r = out["recovery"]
    print(f"      max R-hat {r['r_hat_max']:.4f}, min bulk ESS {r['ess_bulk_min']:.0f}, {r['divergences']} divergences; "
          f"90% HDI coverage: population {r['coverage90_mu']:.3f} ({r['entries_mu']} entries), "
          f"subjects {r['coverage90_theta']:.3f} ({r['entries_theta']} entries)")

    # 2. latent power level
    lv2 = simulate.simulate_levels(net, pop, k[3], subjects=subjects, repetitions=args.reps,
                                   n_samples=args.samples, kappa=np.inf)
    observed = {v: lv2[v].values.astype(np.int64) for v in net.names if v != "P"}
    print("[2/3] pooled NUTS with P latent (informative prior) ...", flush=True)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        post2 = fit.mcmc(net, observed, k[4], "informative", latent=("P",), **mc)
    d2 = post2.diagnostics()
    tabs = post2.tables()
    err = max(float(np.abs(np.asarray(tabs[n]).mean(0) - pop[n]).max()) for n in ("F1", "F2", "F3"))
    cov = float(np.concatenate([_coverage(np.asarray(tabs[n]), pop[n]).ravel() for n in ("F1", "F2", "F3")]).mean())
    em = fit.em(net, observed, k[4], "informative", latent=("P",))
    em_err = max(float(np.abs(np.asarray(em.tables[n]) - pop[n]).max()) for n in ("F1", "F2", "F3"))
    out["latent"] = {**d2, "max_abs_error_F_given_P": err, "coverage90_F_given_P": cov, "em_max_abs_error": em_err}
    print(f"      max R-hat {d2['r_hat_max']:.4f}; F|P posterior mean max error {err:.3f}, 90% coverage {cov:.3f}; "
          f"EM max error {em_err:.3f}")

    # 3. held-out subjects: new-subject predictive vs pooled conjugate
    held = subjects[-args.held_out:]
    train = ~np.isin(lv["subject"].values, held)
    test = ~train
    tr = {v: a[train] for v, a in data.items()}
    print(f"[3/3] hierarchical NUTS without {held}, then classify their {int(test.sum())} trials ...", flush=True)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        post3 = fit.mcmc(net, tr, k[5], "uniform", subjects=lv["subject"].values[train], hierarchical=True, **mc)
    ev = {v: data[v][test] for v in ("F1", "F2", "F3", "X", "V", "O", "T")}
    truth_b = data["B"][test]
    new = post3.tables(key=jax.random.key(args.seed + 99))
    p_hier = np.asarray(infer.filter(net, new, ev, ("B",), semantics="trial"))[:, :, -1].mean(0)
    pooled = learn.conjugate(net, tr, "uniform").mean()
    p_pool = np.asarray(infer.filter(net, pooled, ev, ("B",), semantics="trial"))[:, -1]
    oracle = np.asarray(infer.filter(net, {n: np.asarray(t, np.float32) for n, t in pop.items()}, ev, ("B",),
                                     semantics="trial"))[:, -1]

    def ll(p):
        return float(-np.mean(np.log(np.maximum(p[np.arange(len(truth_b)), truth_b], 1e-12))))

    out["new_subject"] = {"held_out": list(held), "trials": int(test.sum()),
                          "log_loss_hierarchical": ll(p_hier), "log_loss_pooled_conjugate": ll(p_pool),
                          "log_loss_oracle_population": ll(oracle),
                          "accuracy_hierarchical": float(np.mean(p_hier.argmax(-1) == truth_b)),
                          "accuracy_pooled_conjugate": float(np.mean(p_pool.argmax(-1) == truth_b))}
    r3 = out["new_subject"]
    print(f"      log loss B: hierarchical new-subject {r3['log_loss_hierarchical']:.3f}, pooled conjugate "
          f"{r3['log_loss_pooled_conjugate']:.3f} (population oracle {r3['log_loss_oracle_population']:.3f}); "
          f"accuracy {r3['accuracy_hierarchical']:.3f} vs {r3['accuracy_pooled_conjugate']:.3f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=float))
    return out


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    sys.exit(0 if main() else 1)
