"""Which structure fits: Dirichlet (BDeu) evidence of candidate networks on data from each.

For every candidate network as the generator and every seed: random tables (rows from a
Dirichlet(1); a variable with its own lag keeps its level with ``--persistence`` more), fully
labelled trials simulated from them, and the BDeu log marginal likelihood
``log p(data | structure)`` of every candidate computed on the same data -- the conjugate
Dirichlet-multinomial evidence, exact, no fitting. The generating structure should score best on
its own data. Prints, per generator, each candidate's mean score gap to the generator's score
(negative: worse) with its standard error over seeds, and how often the generator won.

    python experiments/structure.py --out out/structure              # ~1 min on 2 cores
    python experiments/structure.py --trials 24 --samples 30 --seeds 3   # a quick look
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import staged, write_json  # noqa: E402


def candidates() -> dict:
    """The structures compared: Eq. 1, its force-velocity variant, and three dynamic ones."""
    from hbm import networks

    return {
        "eq1": networks.eq1(),
        "force_velocity": networks.force_velocity(),
        "persistent_V": networks.grasp_network(persistent=("V",)),
        "persistent_P": networks.grasp_network(persistent=("P",)),
        "eq1_dynamic": networks.eq1_dynamic(),
    }


def main(argv=None) -> dict:
    import jax
    import numpy as np

    from hbm import learn, priors, sample, tables

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=48)
    ap.add_argument("--samples", type=int, default=90)
    ap.add_argument("--persistence", type=float, default=0.8,
                    help="extra probability that a persistent level stays (dynamic generators)")
    ap.add_argument("--ess", type=float, default=1.0, help="BDeu equivalent sample size")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--out", type=Path, help="directory for structure.json")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    folder = staged(args.out, args.force) if args.out is not None else None

    nets = candidates()
    names = list(nets)
    prior = priors.BDeu(ess=args.ess)
    scores = np.zeros((len(names), args.seeds, len(names)))  # generator, seed, candidate
    for g, gen in enumerate(names):
        for s in range(args.seeds):
            key = jax.random.fold_in(jax.random.key(args.seed + s), g)
            t = tables.random(nets[gen], key)
            if nets[gen].dynamic:
                t = tables.with_persistence(nets[gen], t, args.persistence)
            data = sample.ancestral(nets[gen], t, jax.random.fold_in(key, 1), args.trials, args.samples)
            for c, cand in enumerate(names):
                scores[g, s, c] = learn.conjugate(nets[cand], data, prior=prior).log_marginal_likelihood()
        print(f"generator {gen}: {args.seeds} seeds scored", flush=True)

    result = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "candidates": names, "generators": {}}
    print(f"\nBDeu (ess {args.ess:g}) log evidence of each candidate minus the generator's, mean +- se over "
          f"{args.seeds} seeds; {args.trials} trials x {args.samples} samples, persistence {args.persistence:g}")
    print(f"{'generator':>15s} | " + " ".join(f"{c:>16s}" for c in names) + " | generator wins")
    for g, gen in enumerate(names):
        gap = scores[g] - scores[g, :, g:g + 1]
        mean = gap.mean(0)
        se = gap.std(0, ddof=1) / np.sqrt(args.seeds) if args.seeds > 1 else np.full(len(names), np.nan)
        wins = int(np.sum(np.argmax(scores[g], axis=1) == g))
        result["generators"][gen] = {"gap_mean": mean.tolist(), "gap_se": se.tolist(), "wins": wins,
                                     "seeds": args.seeds, "scores": scores[g].tolist()}
        cells = " ".join(f"{'(self)':>16s}" if c == g else f"{m:9.1f} +-{e:5.1f}" for c, (m, e) in enumerate(zip(mean, se)))
        print(f"{gen:>15s} | {cells} | {wins}/{args.seeds}")
    result["all_won"] = all(r["wins"] == args.seeds for r in result["generators"].values())
    print("the generating structure won on every dataset" if result["all_won"]
          else "the generating structure did NOT win on every dataset")
    if folder is not None:
        with folder as d:
            write_json(d / "structure.json", result)
        print(f"wrote {args.out / 'structure.json'}")
    return result


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()
    main()
