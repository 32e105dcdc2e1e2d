"""The paper's Fig. 3 (learnt tables) and Fig. 5 (belief in B and S along a grasp), with
credible intervals, from a leave-one-subject-out run.

Either reads a run directory written by ``grasp-hbm demo`` / ``experiments/loso.py`` (``--run``)
or makes one (``--priors``, simulated data). Fig. 5 shows a successful strong/sustained mug pour
and an unsuccessful light/sudden cube place, each classified while its subject was held out.

    python experiments/paper_figures.py --run out/demo --out out/figures
    python experiments/paper_figures.py --out out/figures --priors uniform      # ~30 s
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import check_lasting, add_data_args, check_out, check_priors, run_loso, staged  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_args(ap)
    ap.add_argument("--run", type=Path, help="an existing run directory to draw from")
    ap.add_argument("--priors", nargs="+", default=["uniform", "hierarchical"])
    ap.add_argument("--prior", help="which prior's answers and tables to show (default: hierarchical if run, "
                                    "else the first)")
    ap.add_argument("--out", type=Path, required=True, help="directory for fig3_tables.png and fig5_belief.png")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    check_lasting(args)
    check_out(args.out, args.force)
    from hbm import evaluation, pipeline, report

    truth = None
    if args.run is not None:
        try:
            res = pipeline.load_run(args.run)
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2)
        if (args.run / "truth.json").exists():
            truth = evaluation.stationary_tables(evaluation.load_truth(args.run / "truth.json"))
    else:
        res, _ = run_loso(args, check_priors(args.priors))
        if args.data is None:
            from features.simulate import default_population

            truth = default_population(res.study.network)
    prior = args.prior or ("hierarchical" if "hierarchical" in res.priors else res.priors[0])
    if prior not in res.priors:
        print(f"error: prior {prior!r} is not in the run; it has {list(res.priors)}", file=sys.stderr)
        raise SystemExit(2)
    with staged(args.out, args.force) as out_dir:  # appears whole, or not at all
        written = {}
        f3 = report.fig_tables(res, prior, out_dir / "fig3_tables.png", truth)
        if f3 is not None:
            written["fig3"] = str(args.out / Path(f3).name)
        f5 = report.fig_belief(res, prior, out_dir / "fig5_belief.png")
        if f5 is not None:
            written["fig5"] = str(args.out / Path(f5).name)
        missing = [name for name, _ in res.study.examples if name not in res.examples]
        for name in missing:
            print(f"note: no held-out trial '{name}' in the data; Fig. 5 shows the others")
    for k, v in written.items():
        print(f"wrote {v}")
    return written


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()  # compile once per machine (docs/architecture.md; GRASP_HBM_CACHE=off: never)
    main()
