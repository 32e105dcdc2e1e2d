"""The held-out case the table-distribution benchmarks share (``particle_filter``,
``paper_new_subject``): the demo's simulated data, the paper's features extracted as the demo
does, the first subject held out, and a new subject's tables two ways."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import numpy as np


def add_data_options(ap) -> None:
    """``--seed``, ``--subjects``, ``--reps``, ``--samples`` (the demo's defaults)."""
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--subjects", type=int, default=6, help="simulated subjects (the demo's 6)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions of each condition (the demo's 3)")
    ap.add_argument("--samples", type=int, default=90, help="samples a grasp (the demo's 90)")


def case(ap, a, components: int, grasps: int | None = None) -> SimpleNamespace:
    """The first subject's grasps (the first ``grasps`` of them) held out: ``sim``, ``study``,
    ``codes``, ``test`` (their indices), ``ev``, ``mask``, and ``sources`` -- ``oracle`` (the
    true ``kappa mu``, one component) and ``mixture`` (``components`` components ``kappa_d
    mu_d``, mu_d around the true rows and kappa_d scattered around kappa: the shape of a
    hierarchical posterior's new subject, without the NUTS run)."""
    from features import spec as fspec
    from hbm import collapsed, evaluation, pipeline

    if a.subjects < 2 or a.reps < 1 or a.samples < 1:
        ap.error("--subjects must be >= 2 (one is held out), --reps and --samples >= 1")
    sim = evaluation.simulate(jax.random.key(a.seed), a.subjects, a.reps, a.samples)
    items = evaluation.continuous_features(sim.dataset)
    study = evaluation.paper_study(sim.network, ("hierarchical",))
    trials = list(sim.dataset)
    codes = pipeline.trial_codes(study, trials)
    subj = np.array([t.subject for t in trials])
    test = np.flatnonzero(subj == sorted(set(subj.tolist()))[0])[:grasps]
    train = np.setdiff1d(np.arange(len(trials)), test)
    disc = fspec.fit([items[j] for j in train], study.features, sim.dataset.rig)
    fs = fspec.feature_set(items, disc, study.features)
    ev, mask = pipeline.query_evidence(study, fs, test, codes)
    kappa = float(sim.settings["kappa"])
    rng = np.random.default_rng(a.seed)
    conc = {}
    for n, mu in sim.population.items():
        mu = np.asarray(mu, np.float64)
        g = rng.gamma(200.0 * mu, size=(components,) + mu.shape)
        mu_d = np.maximum(g / g.sum(-1, keepdims=True), 1e-12)
        kap = kappa * np.exp(rng.normal(0.0, 0.3, (components,) + (1,) * mu.ndim))
        conc[n] = kap * mu_d
    sources = {"oracle": collapsed.known(study.network, sim.population, kappa),
               "mixture": collapsed.DirichletTables(study.network, conc)}
    return SimpleNamespace(sim=sim, study=study, codes=codes, test=test, ev=ev, mask=mask, sources=sources)
