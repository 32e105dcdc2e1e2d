"""Quick start: learn Eq. 1 from simulated demonstrations and classify held-out grasps.

Draws "true" tables (seeded), simulates labelled training trials and test trials from them by
ancestral sampling, learns the tables with a named Dirichlet prior (conjugate posterior), and
asks P(B, S | evidence) along every test grasp under both query semantics. Prints accuracies
and log loss next to the oracle that knows the true tables; with ``--out`` it also writes
``results.json`` and ``belief.png`` (belief in B along one test grasp, with a 90% band over
posterior table draws).

    python experiments/quickstart.py                    # defaults, ~10 s on 2 cores
    python experiments/quickstart.py --out out/quickstart --prior bdeu
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np


def _scores(probs_last: np.ndarray, truth_b: np.ndarray, truth_s: np.ndarray) -> dict:
    """Trial-level scores from the answer after the last sample, (trials, |B|, |S|)."""
    pb = probs_last.sum(-1)
    ps = probs_last.sum(-2)
    eps = 1e-12
    return {
        "accuracy_B": float(np.mean(pb.argmax(-1) == truth_b)),
        "accuracy_S": float(np.mean(ps.argmax(-1) == truth_s)),
        "log_loss_B": float(-np.mean(np.log(np.maximum(pb[np.arange(len(truth_b)), truth_b], eps)))),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train-trials", type=int, default=400)
    ap.add_argument("--test-trials", type=int, default=400)
    ap.add_argument("--samples", type=int, default=30, help="samples per trial (30 Hz: 1 s)")
    ap.add_argument("--prior", default="uniform", help="uniform, jeffreys, bdeu, k2")
    ap.add_argument("--draws", type=int, default=100, help="posterior table draws for the band")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="directory for results.json and belief.png")
    ap.add_argument("--force", action="store_true", help="write into a non-empty --out")
    args = ap.parse_args(argv)
    if args.out is not None and args.out.exists() and any(args.out.iterdir()) and not args.force:
        print(f"error: output directory {args.out} is not empty (use --force)", file=sys.stderr)
        raise SystemExit(2)

    from hbm import infer, learn, networks, priors, sample, tables

    try:
        prior = priors.get(args.prior)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    net = networks.eq1()
    k_true, k_train, k_test, k_draws = jax.random.split(jax.random.key(args.seed), 4)
    truth = tables.random(net, k_true, concentration=0.5)
    n_b = net["B"].card
    train = sample.ancestral(net, truth, k_train, args.train_trials, args.samples,
                             fixed={"B": np.arange(args.train_trials) % n_b})
    test = sample.ancestral(net, truth, k_test, args.test_trials, args.samples)

    post = learn.conjugate(net, train, prior)
    evidence = {n: test[n] for n in ("F1", "F2", "F3", "X", "V", "O", "T")}
    results = {"network": net.name, "prior": prior.name, "seed": args.seed,
               "train_trials": args.train_trials, "test_trials": args.test_trials, "samples": args.samples}
    print(f"Eq. 1: {args.train_trials} training / {args.test_trials} test trials x {args.samples} samples, "
          f"prior {prior.name}")
    for semantics in ("paper", "trial"):
        probs = np.asarray(infer.filter(net, post.mean(), evidence, ("B", "S"), semantics=semantics))
        results[semantics] = _scores(probs[:, -1], test["B"], test["S"])
    oracle = np.asarray(infer.filter(net, truth, evidence, ("B", "S"), semantics="trial"))
    results["oracle_trial"] = _scores(oracle[:, -1], test["B"], test["S"])
    for name in ("paper", "trial", "oracle_trial"):
        r = results[name]
        print(f"  {name:13s} accuracy_B {r['accuracy_B']:.3f}  accuracy_S {r['accuracy_S']:.3f}  "
              f"log_loss_B {r['log_loss_B']:.3f}")

    # uncertainty over the tables: one test grasp, belief in its true behaviour, 90% band
    draws = post.sample(k_draws, args.draws)
    one = {n: v[:1] for n, v in evidence.items()}
    belief = np.asarray(infer.filter(net, draws, one, ("B",), semantics="trial"))[:, 0]  # (draws, T, |B|)
    true_b = int(test["B"][0])
    lo, mid, hi = np.quantile(belief[..., true_b], [0.05, 0.5, 0.95], axis=0)
    results["example_trial"] = {"behaviour": net["B"].states[true_b],
                                "final_belief_median": float(mid[-1]),
                                "final_belief_90": [float(lo[-1]), float(hi[-1])]}
    print(f"  test trial 0 ({net['B'].states[true_b]}): P(B = true | all samples) = {mid[-1]:.3f} "
          f"[90% over table draws: {lo[-1]:.3f}, {hi[-1]:.3f}]")

    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from hbm.outputs import StagedDir

        with StagedDir(args.out, args.force) as out_dir:  # appears whole, or not at all
            (out_dir / "results.json").write_text(json.dumps(results, indent=2))
            t = np.arange(args.samples) / 30.0
            fig, ax = plt.subplots(figsize=(6, 3.2))
            for b, label in enumerate(net["B"].states):
                q = np.quantile(belief[..., b], [0.05, 0.5, 0.95], axis=0)
                ax.plot(t, q[1], label=label, lw=2 if b == true_b else 1)
                ax.fill_between(t, q[0], q[2], alpha=0.2)
            ax.set(xlabel="time (s)", ylabel="P(B | samples so far)", ylim=(0, 1),
                   title=f"test grasp 0, true behaviour {net['B'].states[true_b]} (trial semantics)")
            ax.legend(fontsize=7, loc="center right")
            fig.tight_layout()
            fig.savefig(out_dir / "belief.png", dpi=120)
            plt.close(fig)
            print(f"wrote {args.out / 'results.json'} and {args.out / 'belief.png'}")
    return results


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
