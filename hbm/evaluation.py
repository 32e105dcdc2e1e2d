"""The paper's simulated study: demonstrations drawn from known tables, held out one subject at a
time.

The package's main job (``grasp-hbm demo``) is :func:`simulate` followed by :func:`loso`, which
runs the paper's study file (``hbm/studies/paper.toml``) through :func:`hbm.pipeline.run` with
the true tables as references, then :func:`hbm.pipeline.scores` and :mod:`hbm.report`:

1. raw sensor streams are simulated from known population and subject tables;
2. continuous features are computed once per trial; then, for every held-out subject, the
   discretiser is fitted on the *other* subjects only and applied to everyone;
3. every named prior learns the tables from the training subjects (conjugate posteriors, and
   hierarchical NUTS for all folds in one run, :func:`hbm.fit.mcmc_folds`);
4. every held-out grasp is answered sample by sample under both query semantics, with the
   table uncertainty integrated out (:func:`hbm.collapsed.predictive`);
5. the answers are read against three references: the exact new-subject predictive under the
   simulator's true population tables and concentration (``oracle_new_subject``), those tables
   plugged in (``population_plugin``), and each subject's *own* true tables (``own_tables``: an
   upper bound no learner can reach from other subjects).

Nothing here names a variable of Eq. 1: the study file does. Randomness comes from one
``jax.random`` key; equal keys give equal results.
"""

from __future__ import annotations

import sys
import dataclasses
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import jax
import numpy as np

from hbm.fit import PRIORS
from hbm.networks import Network, eq1


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class Simulation:
    """Simulated demonstrations and the truth behind them.

    ``population`` are the tables of ``network`` (the study's, which the learners use): where
    levels last (``simulate(..., lasting=...)``) they are the stationary rows, the per-sample
    marginals. The data come from ``generator`` (``network`` itself, or it with the lasting
    variables' own lags) with the tables ``generator_population``, each subject's rows drawn at
    ``concentration`` (:func:`hbm.tables.lasting_concentrations`); ``subject_tables`` are the
    generator's. :attr:`truth` is what the references of :func:`loso` read.
    """

    network: Network
    levels: object          # xarray.Dataset of level codes (features.simulate.simulate_levels)
    dataset: object         # features.data.Dataset of raw streams
    population: dict        # true population tables of ``network``
    subject_tables: dict    # subject -> true tables of ``generator``
    settings: dict
    generator: Network | None = None      # default: ``network``
    generator_population: dict | None = None
    concentration: object = None          # one number, or {table: row concentrations}

    @property
    def truth(self) -> dict:
        """``{"network", "population", "subjects", "kappa"}`` of the generating model."""
        gen = self.generator or self.network
        return {"network": gen, "population": self.generator_population or self.population,
                "subjects": self.subject_tables,
                "kappa": self.settings["kappa"] if self.concentration is None else self.concentration}


def simulate(key: jax.Array, subjects: int = 6, repetitions: int = 3, n_samples: int = 90, kappa: float = 50.0,
             persistence: float = 0.0, network: Network | None = None, population: Mapping | None = None,
             lasting: Mapping[str, float] | None = None) -> Simulation:
    """Raw demonstrations of a balanced design (every subject x object x task x behaviour x
    ``repetitions``) from :func:`features.simulate.default_population` or given tables.

    ``lasting`` (``{variable: rho}``, sample-level variables of a static ``network``): those
    levels last -- the data come from ``network.lasting(...)`` (each such variable's own lag a
    parent) with the rows lifted along time (:func:`hbm.tables.lift`: the same per-sample
    marginals, a level lasting ``1 / (1 - rho)`` samples or more on average) and the subjects'
    rows drawn at :func:`hbm.tables.lasting_concentrations` (so they differ as much as the
    static rows at ``kappa`` say). ``persistence`` copies whole samples forward instead (the
    older model, whose oracle is not exact). The default here is Eq. 1's own assumption
    (independent samples given the trial); ``grasp-hbm demo`` simulates the paper study file's
    (:func:`paper_lasting`)."""
    from features import simulate as sim
    from hbm import tables

    net = network or eq1()
    pop = {n: np.asarray(t, np.float32) for n, t in (population or sim.default_population(net)).items()}
    gen, gen_pop, conc = net, None, None
    if lasting:
        if net.dynamic:
            raise ValueError(f"lasting: network {net.name!r} has lags already ({net.lag_links}); give its static "
                             f"counterpart")
        if persistence:
            raise ValueError("lasting and persistence are two models of lasting levels: choose one")
        rhos = {str(v): float(r) for v, r in lasting.items()}
        gen = net.lasting(tuple(rhos))
        gen_pop = {n: np.asarray(t, np.float32) for n, t in tables.lift(gen, pop, rhos).items()}
        conc = tables.lasting_concentrations(gen, kappa, rhos)
    names = tuple(f"s{i + 1}" for i in range(subjects))
    k_levels, k_render = jax.random.split(key)
    levels, own = sim.paper_levels(gen, gen_pop or pop, k_levels, subjects=names, repetitions=repetitions,
                                   n_samples=n_samples, kappa=kappa if conc is None else conc,
                                   persistence=persistence)
    dataset = sim.render(levels, k_render)
    settings = {"subjects": subjects, "repetitions": repetitions, "n_samples": n_samples, "kappa": kappa,
                "persistence": persistence, "lasting": dict(lasting or {}), "trials": int(levels.sizes["trial"])}
    return Simulation(net, levels, dataset, pop, own, settings, gen if lasting else None, gen_pop, conc)


def paper_lasting() -> dict:
    """The levels that last in the paper's simulated study, ``{variable: rho}``: the paper study
    file's ``[simulation] lasting`` (what ``grasp-hbm demo`` simulates unless told otherwise)."""
    from hbm import study as hs

    return {str(v): float(r) for v, r in hs.paper().simulation.get("lasting", {}).items()}


def stationary_tables(truth: Mapping) -> dict:
    """The true tables of the study's network from :func:`load_truth` (what figures compare the
    learnt ones with): the stationary rows where the generating network has levels that last."""
    return truth.get("stationary") or truth["population"]


def continuous_features(dataset, rate: float = 30.0) -> list:
    """:class:`features.extract.Continuous` of every trial (computed once, discretised per fold)."""
    from features import spec

    return spec.continuous(dataset, spec.paper_features(rate))


def paper_study(network: Network | None = None, priors: Sequence[str] = PRIORS, n_draws: int = 400,
                new_subject_draws: int = 4000, method: str = "range", mcmc: Mapping | None = None,
                target_se: float | None = None):
    """The paper's study file (``hbm/studies/paper.toml``) with these settings: its network
    replaced by ``network`` (Eq. 1 or a variant over the same variables), the force and flexure
    discretiser ``method``, and the inference settings (``target_se``: the answers' adaptive
    Monte Carlo budget, :func:`hbm.collapsed.predictive`)."""
    from features.spec import with_method
    from hbm import study as hs

    mc = {"num_warmup": 300, "num_samples": 250, "num_chains": 4, **dict(mcmc or {})}
    base = hs.paper()
    return dataclasses.replace(base, network=network or base.network, priors=tuple(priors),
                               features=with_method(base.features, method),
                               inference={**dict(base.inference), "n_draws": n_draws,
                                          "new_subject_draws": new_subject_draws, **mc,
                                          **({} if target_se is None else {"target_se": float(target_se)})})


def loso(network: Network, items: Sequence, key: jax.Array, *, priors: Sequence[str] = PRIORS,
         population: Mapping | None = None, subject_tables: Mapping | None = None, kappa=None,
         truth: Mapping | None = None,
         n_draws: int = 400, new_subject_draws: int = 4000, oracle_draws: int = 4000, method: str = "range",
         mcmc: Mapping | None = None, target_se: float | None = None, oracle_target_se: float | None = None,
         progress: bool = True, say: Callable[[str], None] = _say, devices=None):
    """Leave-one-subject-out answers of every trial for each prior: the paper's study
    (:func:`paper_study`) through :func:`hbm.pipeline.run`, with the fits on all subjects, the
    belief bands of the study's example grasps and the references, as a
    :class:`hbm.pipeline.StudyResult`.

    Args:
        items: :class:`features.extract.Continuous` per trial (:func:`continuous_features`).
        key: PRNG key of everything random here (MCMC, table draws).
        priors: names from :data:`hbm.fit.PRIORS`.
        population, subject_tables, kappa: the true tables and subject concentration, when known
            (simulation): they give the ``population_plugin``, ``own_tables`` and (with a finite
            ``kappa``) ``oracle_new_subject`` references.
        truth: instead, the generating model as :attr:`Simulation.truth` gives it
            (``network``, ``population``, ``subjects``, ``kappa``; see :func:`hbm.pipeline.run`).
        n_draws: Monte Carlo budget per answer for the pooled priors (table draws; particles per
            hypothesis where a latent sample variable is integrated, :mod:`hbm.particles`).
        new_subject_draws: the same for a new subject under the hierarchical prior.
        oracle_draws: the same for the new-subject oracle.
        target_se, oracle_target_se: an adaptive budget for the answers and for the oracle: the
            grasps whose Monte Carlo error at their last sample is above it run again with more
            draws (:func:`hbm.collapsed.predictive`); None: the budgets above, fixed.
        method: discretiser method of force and flexure, fitted per fold on the training
            subjects only.
        mcmc: NUTS settings of the hierarchical prior (``num_warmup``, ``num_samples``,
            ``num_chains``).
        devices: split the held-out queries' grasps over several devices (:func:`hbm.pipeline.run`).
    """
    from features.data import Dataset
    from features.rig import paper_rig
    from hbm import pipeline

    if not items:
        raise ValueError("loso needs trials")
    study = paper_study(network, priors, n_draws, new_subject_draws, method, mcmc, target_se)
    study = dataclasses.replace(study, inference={**dict(study.inference), "oracle_draws": int(oracle_draws),
                                                  **({} if oracle_target_se is None else
                                                     {"oracle_target_se": float(oracle_target_se)})})
    dataset = Dataset(tuple(c.resampled.trial for c in items), paper_rig())
    if truth is not None and population is not None:
        raise ValueError("loso: give the truth as truth= or as population=, subject_tables=, kappa=, not both")
    if truth is None and population is not None:
        truth = {"population": population, "subjects": subject_tables, "kappa": kappa}
    r = pipeline.run(study, dataset, key, truth=truth, items=items, full_fit=True, progress=progress, say=say,
                     devices=devices)
    r.settings.update({"method": method,
                       "mcmc": {k: study.setting(k) for k in ("num_warmup", "num_samples", "num_chains")}})
    return r


def save_truth(population: Mapping, subject_tables: Mapping, path, settings: Mapping | None = None, *,
               network: Network | None = None, kappa: Mapping | None = None,
               stationary: Mapping | None = None) -> None:
    """The simulator's true tables as JSON (nested lists). Where the generating network is not
    the study's (levels that last): ``network`` (its spec), ``kappa`` (the subjects' row
    concentrations per table) and ``stationary`` (the study network's tables, the per-sample
    marginals, which figures compare the learnt tables with)."""
    import json
    from pathlib import Path

    from hbm.networks import to_spec

    d = {"kind": "grasp-hbm-truth",
         "population": {n: np.asarray(t).tolist() for n, t in population.items()},
         "subjects": {s: {n: np.asarray(t).tolist() for n, t in tabs.items()} for s, tabs in subject_tables.items()},
         "settings": dict(settings or {})}
    if network is not None:
        d["network"] = {"name": network.name, "variables": to_spec(network)}
    if kappa is not None:
        d["kappa_rows"] = {n: np.asarray(k, np.float64).tolist() for n, k in kappa.items()}
    if stationary is not None:
        d["stationary"] = {n: np.asarray(t).tolist() for n, t in stationary.items()}
    Path(path).write_text(json.dumps(d))


def save_simulation_truth(sim: Simulation, path, settings: Mapping | None = None) -> None:
    """:func:`save_truth` of a :class:`Simulation`: the generator's tables, and where it is not
    the study's network, its spec, row concentrations and the stationary tables."""
    t = sim.truth
    if sim.generator is None:
        save_truth(sim.population, sim.subject_tables, path, settings if settings is not None else sim.settings)
    else:
        finite = all(np.isfinite(k).all() for k in t["kappa"].values())   # kappa = inf: no new-subject oracle
        save_truth(t["population"], t["subjects"], path, settings if settings is not None else sim.settings,
                   network=t["network"], kappa=t["kappa"] if finite else None, stationary=sim.population)


def load_truth(path) -> dict:
    """``{"population": {name: array}, "subjects": {subject: {name: array}}, "settings": ...,
    "kappa": ...}``, and where the file has them ``"network"`` (the generating network),
    ``"stationary"`` (the study network's tables, for figures); ``kappa`` is per table and row
    where the file's ``kappa_rows`` say so."""
    import json
    from pathlib import Path

    from hbm.networks import from_spec

    try:
        d = json.loads(Path(path).read_text(encoding="utf-8-sig"))
        if isinstance(d, dict) and d.get("kind", "grasp-hbm-truth") != "grasp-hbm-truth":
            raise ValueError(f"{path}: not a truth file (kind {d.get('kind')!r})")
        out = {"population": {n: _table(path, "population", n, t) for n, t in d["population"].items()},
               "subjects": {s: {n: _table(path, f"subject {s!r}", n, t) for n, t in tabs.items()}
                            for s, tabs in d["subjects"].items()},
               "settings": d.get("settings", {})}
        kappa = out["settings"].get("kappa") if isinstance(out["settings"], dict) else None
        out["kappa"] = None if kappa is None else float(kappa)
        if "network" in d:
            out["network"] = from_spec(d["network"]["variables"], str(d["network"].get("name", "generator")))
        if "stationary" in d:
            out["stationary"] = {n: _table(path, "stationary", n, t) for n, t in d["stationary"].items()}
        rows = {n: _concentration(path, n, k) for n, k in d["kappa_rows"].items()} if "kappa_rows" in d else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, AttributeError, ValueError) as e:
        if isinstance(e, ValueError) and str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a truth file ({type(e).__name__}: {e})") from None
    if out["kappa"] is not None and not (np.isfinite(out["kappa"]) and out["kappa"] > 0):
        out["kappa"] = None  # subjects identical to the population (kappa = inf): no new-subject oracle
    if rows is not None:  # the subjects' concentration per table and row
        out["kappa"] = rows
    return out


def _concentration(path, name: str, rows) -> np.ndarray:
    """A table's row concentrations read from a file: finite and > 0."""
    try:
        k = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: kappa_rows of table {name!r} is not a nested list of numbers") from None
    if not np.isfinite(k).all() or (k <= 0).any():
        raise ValueError(f"{path}: kappa_rows of table {name!r} has a value that is not finite and > 0")
    return k


def _table(path, part: str, name: str, rows) -> np.ndarray:
    """A conditional table read from a file: finite, non-negative, every row summing to 1."""
    try:
        t = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {part} table {name!r} is not a nested list of numbers") from None
    if t.ndim < 1 or t.shape[-1] < 1:
        raise ValueError(f"{path}: {part} table {name!r} has shape {t.shape}, not (parents..., states)")
    bad = ~np.isfinite(t) | (t < 0)
    if bad.any():
        raise ValueError(f"{path}: {part} table {name!r}, entry {tuple(int(i) for i in np.argwhere(bad)[0])}: "
                         f"{t[tuple(np.argwhere(bad)[0])]!r} is not a probability")
    sums = t.sum(-1)
    off = np.abs(sums - 1) > 1e-4
    if off.any():
        row = tuple(int(i) for i in np.argwhere(off)[0])
        raise ValueError(f"{path}: {part} table {name!r}, row {row} sums to {float(sums[row]):.6g}, not 1")
    return t


__all__ = ["simulate", "Simulation", "continuous_features", "paper_study", "loso", "save_truth", "save_simulation_truth",
           "load_truth", "paper_lasting", "stationary_tables"]
