"""Leave-one-subject-out evaluation of any set of priors, on simulated data or a dataset.

Every subject is classified while held out; the discretiser and the tables are learnt from the
other subjects only. Writes ``metrics.json``, ``predictions.nc``, the full-data posteriors, the
figures and the report into ``--out`` (the same layout as ``grasp-hbm demo``).

    python experiments/loso.py --out out/loso                       # all priors, ~4 min on 2 cores
    python experiments/loso.py --out out/loso --priors uniform bdeu --data path/to/dataset
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import check_lasting, add_data_args, check_out, check_priors, run_loso, write_json, staged  # noqa: E402


def main(argv=None) -> dict:
    from hbm.fit import PRIORS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(ap)
    ap.add_argument("--priors", nargs="+", default=list(PRIORS))
    ap.add_argument("--out", type=Path, help="output directory")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    check_lasting(args)
    check_out(args.out, args.force)
    priors = check_priors(args.priors)
    res, m = run_loso(args, priors)
    t = m["comparison"]["target"]
    for p, d in m["priors"].items():
        for sem, x in d.items():
            if isinstance(x, dict) and t in x:
                x = x[t]
                print(f"{p:13s} {sem:5s} accuracy_{t} {x['accuracy']:.3f} {x['intervals']['accuracy']}  "
                      f"log_loss_{t} {x['log_loss']:.3f}  ece_{t} {x['ece']:.3f}")
    for name, x in m.get("references", {}).items():
        x = x[t]
        print(f"{name:13s} trial accuracy_{t} {x['accuracy']:.3f}  log_loss_{t} {x['log_loss']:.3f}  "
              f"ece_{t} {x['ece']:.3f}")
    print(f"best prior: {m['comparison']['best_prior']}")
    if args.out is not None:
        from hbm import pipeline, report

        with staged(args.out, args.force) as out_dir:  # appears whole, or not at all
            pipeline.save(res, out_dir)
            figs = report.make_figures(res, m, out_dir, None)
            write_json(out_dir / "metrics.json", m)
            report.write(out_dir, m, figs)
            print(f"wrote {args.out}")
    return m


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
