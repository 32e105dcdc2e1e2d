"""Shared arguments and the leave-one-subject-out run of the experiment scripts."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_data_args(ap: argparse.ArgumentParser, reps: int = 3) -> None:
    from hbm.cli import _target

    ap.add_argument("--data", type=Path, help="a dataset directory instead of simulated data (truth.json in it, "
                                              "if present, gives the oracle)")
    ap.add_argument("--subjects", type=int, default=6, help="simulated subjects")
    ap.add_argument("--reps", type=int, default=reps, help="simulated repetitions of every condition")
    ap.add_argument("--samples", type=int, default=90, help="simulated samples per trial (30 Hz)")
    ap.add_argument("--kappa", type=float, default=50.0, help="simulated subject concentration")
    ap.add_argument("--persistence", type=float, default=0.0, help="simulated sample persistence")
    ap.add_argument("--lasting", nargs="+", default=None, metavar="VAR=RHO",
                    help="simulated levels that last, each with its own lag (grasp-hbm demo --lasting; default the "
                         "paper study file's; 'none': samples independent given the trial)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--table-draws", type=int, default=400)
    ap.add_argument("--new-subject-draws", type=int, default=8000, help="the demo's (hbm/cli.py: the MC target)")
    ap.add_argument("--oracle-draws", type=int, default=8000, help="evaluations of the oracle_new_subject reference")
    ap.add_argument("--target-se", type=_target, default=0.01, help="the demo's adaptive budget (grasp-hbm demo "
                                                                     "--target-se; 'none': fixed)")
    ap.add_argument("--oracle-target-se", type=_target, default=0.005, help="the same for the oracle (the demo's)")
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--draws", type=int, default=1000, help="NUTS draws per chain (the demo's)")
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--bootstrap", type=int, default=1000)
    ap.add_argument("--progress", action="store_true", help="MCMC progress bar")


def check_out(out: Path | None, force: bool = False) -> None:
    if out is not None and out.exists() and any(out.iterdir()) and not force:
        print(f"error: output directory {out} is not empty (use --force)", file=sys.stderr)
        raise SystemExit(2)


def check_priors(priors) -> tuple:
    from hbm.fit import PRIORS

    bad = [p for p in priors if p not in PRIORS]
    if bad:
        print(f"error: unknown prior(s) {bad}; known: {', '.join(PRIORS)}", file=sys.stderr)
        raise SystemExit(2)
    return tuple(priors)


def run_loso(args, priors, seed: int | None = None, persistence: float | None = None):
    """Simulate (or load ``--data``), run leave-one-subject-out, score: ``(result, metrics)``."""
    import jax
    import numpy as np

    from hbm import evaluation, pipeline
    from hbm.networks import eq1

    seed = args.seed if seed is None else seed
    k_sim, k_loso = jax.random.split(jax.random.key(seed))
    truth = None
    if args.data is not None:
        from features.data import load

        dataset = load(args.data)
        if (args.data / "truth.json").exists():
            truth = evaluation.load_truth(args.data / "truth.json")
        network, sim_settings = eq1(), {"data": str(args.data)}
    else:
        sim = evaluation.simulate(k_sim, args.subjects, args.reps, args.samples, args.kappa,
                                  args.persistence if persistence is None else persistence,
                                  lasting=_levels(args))
        dataset, network, sim_settings = sim.dataset, sim.network, sim.settings
        truth = sim.truth
    items = evaluation.continuous_features(dataset)
    mc = {"num_warmup": args.warmup, "num_samples": args.draws, "num_chains": args.chains}
    res = evaluation.loso(network, items, k_loso, priors=priors, truth=truth,
                          n_draws=args.table_draws, new_subject_draws=args.new_subject_draws,
                          oracle_draws=args.oracle_draws, mcmc=mc, target_se=args.target_se,
                          oracle_target_se=args.oracle_target_se, progress=args.progress)
    res.settings["simulation"] = sim_settings
    res.settings["seed"] = seed
    m = pipeline.scores(res, np.random.default_rng(seed), n_boot=args.bootstrap)
    return res, m


def _levels(args) -> dict:
    if not hasattr(args, "lasting_levels"):
        check_lasting(args)
    if args.lasting_levels is None:  # the paper study file's default
        from hbm.evaluation import paper_lasting

        return paper_lasting()
    return args.lasting_levels


def check_lasting(args, sweep: bool = False) -> None:
    """``--lasting`` checked before any work (one line and exit status 2 when it is bad), kept
    as ``args.lasting_levels`` (:func:`hbm.cli.resolve_lasting`; ``None``: the paper study
    file's default). ``sweep``: the script runs its own sweep over sample persistence (rho = 0
    meaning independent samples), so ``--lasting`` is refused and nothing lasts."""
    from hbm.cli import UsageError, resolve_lasting

    given = getattr(args, "lasting", None)
    try:
        if given is not None and sweep:
            raise UsageError("--lasting: this script sweeps the sample persistence itself; run it without --lasting")
        args.lasting_levels = resolve_lasting(given, args.persistence, sweep)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


def first_target(m: dict, prior: str | None = None, semantics: str = "trial") -> dict:
    """The scores of the study's first target (the one priors are ranked by) for ``prior`` and
    ``semantics``, or of the reference with ``prior=None`` (None where the run has none)."""
    t = m["comparison"]["target"]
    if prior is None:
        ref = m.get("reference")
        return m["references"][ref][t] if ref else None
    return m["priors"][prior][semantics][t]


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1))


def staged(out: Path, force: bool = False):
    """The output folder of an experiment, written whole at the end (``hbm.outputs.StagedDir``):
    ``with staged(args.out, args.force) as d: ...write into d...``. A failure leaves no partial
    folder, and a folder that another run filled meanwhile is not replaced."""
    from hbm.outputs import OutputExists, StagedDir

    try:
        return StagedDir(out, force)
    except (OutputExists, NotADirectoryError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
