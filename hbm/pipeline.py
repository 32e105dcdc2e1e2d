"""One pipeline for any study: raw trials -> held-out answers for the study's targets -> scores.

:func:`run` takes a :class:`hbm.study.Study` and a :class:`features.data.Dataset` and

1. computes every declared feature once per trial (continuous values on the study's grid);
2. for each fold of the study (leave one subject out, one label value out, k-fold or a given
   split): fits the discretiser on the fold's training trials only, reads the training data
   (features, per-sample labels, metadata labels; latent variables left out), learns every
   prior's tables and answers the held-out trials' targets after every sample, with the table
   uncertainty integrated out (:func:`hbm.collapsed.predictive` where the rows are Dirichlet, else
   :func:`hbm.infer.predictive`);
3. with known true tables (a simulation), also answers with the population tables plugged in
   and with each subject's own tables (references).

:func:`scores` turns the answers into the scores of ``docs/metrics.md`` for each target;
:func:`save` / :func:`load_run` write and read the run folder. Nothing here names a variable of
any particular network: names come from the study.

Learning per prior (:data:`hbm.fit.PRIORS`): with every variable observed, the conjugate
posterior (``hierarchical``: NUTS on the collapsed model, all folds in one run); with latent
variables, EM with the prior's pseudo-counts (a point estimate, answered plugged in) or -- with
``inference.latent_method = "nuts"`` -- NUTS with the latent variables summed out
(``hierarchical`` always uses NUTS). A latent variable's state labels are arbitrary (swapping
them leaves the likelihood unchanged); answers about the targets do not depend on them.
"""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import jax
import numpy as np

from features.data import DataError
from hbm.study import Study

KIND = "grasp-hbm-predictions"
PAPER_KIND = "grasp-hbm-paper-predictions"  # the demo's run folders before 2026-12 (read by load_run)
#: a grasp whose answer rests on fewer effective table draws than this is named in a warning
#: (docs/metrics.md): with ESS draws, the Monte Carlo standard error of a probability p is
#: about sqrt(p (1 - p) / ESS), 0.16 at p = 0.5 and ESS = 10
ESS_WARN = 10
FRACTIONS = (0.25, 0.5, 0.75, 1.0)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# data of a study


def check_dataset(study: Study, dataset) -> None:
    """The dataset can feed the study: streams and channels of every feature, every label column
    on every trial with a known value. Raises :class:`features.data.DataError` naming the trial,
    column and value -- before any work."""
    try:
        study.features.check(dataset.rig)
    except ValueError as e:
        raise DataError(f"the dataset's rig {dataset.rig.name!r} does not fit the study {study.name!r}: {e}") from None
    if len(dataset) == 0:
        raise DataError("the dataset has no trials")
    net = study.network
    for t in dataset:
        for lab in study.labels:
            v = t.labels.get(lab.column)
            if v is None:
                raise DataError(f"trial {t.trial_id!r}: no label {lab.column!r} (for variable {lab.variable!r}); "
                                f"the trial has {sorted(t.labels)}")
            if lab.state_of(v) not in net[lab.variable].states:
                raise DataError(f"trial {t.trial_id!r}: label {lab.column!r} = {v!r} is not a state of "
                                f"{lab.variable!r} {net[lab.variable].states}"
                                + ("" if lab.map else "; map values to states under [labels]"))
        for f in study.features.features:
            if not f.label and f.source not in t.streams:
                raise DataError(f"trial {t.trial_id!r}: stream {f.source!r} is missing; feature {f.name!r} reads it")


def trial_codes(study: Study, trials) -> dict:
    """``{variable: (n_trials,) int32}`` codes of every labelled trial-level variable."""
    net = study.network
    return {lab.variable: np.array([net[lab.variable].states.index(lab.state_of(t.labels[lab.column]))
                                    for t in trials], np.int32) for lab in study.labels}


def folds(study: Study, trials) -> list[tuple[str, np.ndarray]]:
    """``[(name, test indices)]``: every trial is tested in exactly one fold (``given``: only the
    named subjects' trials are tested)."""
    f = study.folds
    subj = np.array([t.subject for t in trials])
    if f.kind in ("loso", "given"):
        names = sorted(set(subj.tolist()))
        if f.kind == "given":
            unknown = [s for s in f.test_subjects if s not in names]
            if unknown:
                raise DataError(f"folds: test subject(s) {unknown} are not in the data; it has {names}")
            if set(f.test_subjects) == set(names):
                raise DataError("folds: every subject is a test subject; nothing is left to train on")
            return [("+".join(f.test_subjects), np.flatnonzero(np.isin(subj, list(f.test_subjects))))]
        if len(names) < 2:
            raise DataError(f"leave-one-subject-out needs at least 2 subjects, the data have {names}")
        return [(s, np.flatnonzero(subj == s)) for s in names]
    if f.kind == "leave_label_out":
        vals = []
        for t in trials:
            if f.label not in t.labels:
                raise DataError(f"trial {t.trial_id!r}: no label {f.label!r}, which the folds leave out in turn")
            vals.append(t.labels[f.label])
        vals = np.array(vals)
        names = sorted(set(vals.tolist()))
        if len(names) < 2:
            raise DataError(f"folds: label {f.label!r} has only the value(s) {names}; nothing to leave out")
        return [(f"{f.label}={v}", np.flatnonzero(vals == v)) for v in names]
    n = len(trials)
    if n < f.k:
        raise DataError(f"{study.source}: [folds] {f.k}-fold needs at least {f.k} trials, the data have {n}")
    perm = np.random.default_rng(f.seed).permutation(n)
    return [(f"fold{i + 1}", np.sort(part)) for i, part in enumerate(np.array_split(perm, f.k))]


def training_data(study: Study, fs, idx, codes: Mapping) -> tuple[dict, np.ndarray]:
    """Codes of every observed variable of trials ``idx`` and the sample mask (valid evidence
    and valid per-sample labels)."""
    data = {n: np.asarray(fs[n].values[idx], np.int32) for n in study.features.names}
    data.update({n: np.asarray(c)[idx] for n, c in codes.items()})
    mask = np.asarray(fs["mask"].values[idx])
    for n in study.sample_labels:
        m = np.asarray(fs[f"mask_{n}"].values[idx])
        if not m.any():
            raise DataError(f"per-sample label {n!r} has no valid sample in the training trials (no "
                            f"{study.features[n].source!r} stream?); declare it latent = [{n!r}] to learn without it")
        mask = mask & m
    return data, mask


def query_evidence(study: Study, fs, idx, codes: Mapping) -> tuple[dict, np.ndarray]:
    """Evidence of trials ``idx`` at query time: evidence features and non-target labels."""
    ev = {}
    for n in study.evidence:
        ev[n] = np.asarray(fs[n].values[idx], np.int32) if n in fs else np.asarray(codes[n])[idx]
    return ev, np.asarray(fs["mask"].values[idx])


# ------------------------------------------------------------------------------------------------
# the run


@dataclass
class StudyResult:
    """Held-out answers of every prior and semantics, and the references.

    ``probs[(prior, semantics)]`` and ``references[name]`` are ``(trials, time, |t1|, ...)``
    joint answers over the targets after each sample; ``truth[target]`` are ``(trials,)`` codes;
    ``times`` ``(trials, time)`` seconds (NaN in padding); ``mask`` the valid samples;
    ``fold`` the fold name of each trial; ``ess[prior]`` the effective draws at the last sample;
    ``fits[prior]`` the posterior learnt from all trials (``run(..., full_fit=True)``).
    """

    study: Study
    trial_ids: list
    subjects: np.ndarray
    fold: np.ndarray
    truth: dict
    times: np.ndarray
    mask: np.ndarray
    probs: dict
    references: dict
    ess: dict
    discretisers: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    fits: dict = field(default_factory=dict)
    mc_se: dict = field(default_factory=dict)  # (prior, semantics) -> Monte Carlo se of probs
    reference_se: dict = field(default_factory=dict)  # reference -> Monte Carlo se of its answers
    examples: dict = field(default_factory=dict)  # example name -> trial index (the study's [report.examples])
    bands: dict = field(default_factory=dict)  # example -> (prior, semantics) -> target -> (lower, upper)
    baselines: dict = field(default_factory=dict)  # baseline -> joint answers like probs (hbm.baselines)
    # (prior, semantics) or reference -> target -> (trials, time, |target|): the Monte Carlo se of
    # each target's marginal where the estimator gives it (NaN elsewhere; hbm.particles)
    marginal_se: dict = field(default_factory=dict)

    @property
    def priors(self) -> tuple:
        return tuple(dict.fromkeys(p for p, _ in self.probs))


def example_trials(study: Study, trials) -> dict:
    """``{name: index}`` of the first trial matching each of the study's examples (its metadata
    columns equal to the given values); examples no trial matches are left out."""
    out = {}
    for name, match in study.examples:
        for j, t in enumerate(trials):
            if all(t.labels.get(c) == v for c, v in match):
                out[name] = j
                break
    return out


def bands(network, draws, evidence, mask, rows: Mapping[str, int], targets: Sequence[str],
          semantics: Sequence[str], prob: float = 0.9, temper: float | None = None) -> dict:
    """``{name: {semantics: {target: (lower, upper)}}}``: the central ``prob`` interval, after
    every sample, of the answer about each target over the table draws (weighted by the grasp's
    own likelihood, tempered by ``temper`` in the trial semantics), for the trials at ``rows`` of
    ``evidence``."""
    from hbm import infer

    targets = list(targets)
    temper = _tempered(temper)
    out = {}
    for name, r in rows.items():
        ones = _weighted(network, draws, {k: v[r:r + 1] for k, v in evidence.items()}, tuple(targets),
                         tuple(semantics), mask[r:r + 1], temper, keep_draws=True)
        out[name] = {sem: {t: infer.weighted_interval(marginal(one.draws[:, 0], targets, t), one.weights[:, 0], prob)
                           for t in targets} for sem, one in ones.items()}
    return out


def _learn(study: Study, prior: str, data, mask, subjects, key, say):
    """The tables of one prior on one training set (not hierarchical without latent variables,
    which :func:`run` fits for all folds at once): :class:`hbm.collapsed.DirichletTables` where
    the rows are Dirichlet (a conjugate posterior; a hierarchical new subject), else table draws
    ``{name: (n, ...)}``."""
    from hbm import collapsed, fit, learn
    from hbm import priors as _priors

    post = _fit_all(study, prior, data, mask, subjects, key)
    if isinstance(post, learn.DirichletPosterior):
        return collapsed.from_posterior(post)
    if isinstance(post, fit.EMResult):
        if not post.converged:
            say(f"    warning: EM ({prior}) did not converge in {study.setting('em_iterations')} iterations")
        # a zero of the point estimate (a cell the training data never showed, at alpha = 1) would
        # make a held-out grasp that shows it impossible: floored at EM_FLOOR for answering
        return {n: _floored(np.asarray(t, np.float64))[None] for n, t in post.tables.items()}
    return fit.table_draws(post, key, study.setting(_priors.get(prior).draws_setting))


#: the smallest entry of an EM point estimate when it answers held-out grasps (then renormalised)
EM_FLOOR = 1e-9


def _floored(t: np.ndarray) -> np.ndarray:
    t = np.maximum(t, EM_FLOOR)
    return (t / t.sum(-1, keepdims=True)).astype(np.float32)


def answers(network, tables, evidence, targets, semantics, mask, key: jax.Array, n_draws: int,
            want_draws: bool = False, temper: float | None = None,
            target_se: float | None = None, devices=None, fitted_draws: int | None = None) -> tuple[dict, object]:
    """``({semantics: Predictive}, draws)``: the answers of one table distribution.

    :class:`hbm.collapsed.DirichletTables` answer the trial semantics with the collapsed
    predictive (rows integrated where they can be, the rest by ``n_draws`` particles per
    hypothesis, :mod:`hbm.particles`; of a dynamic network
    also the rows read by observed lags, else ``n_draws`` weighted draws); the paper semantics,
    tempered trial answers (``temper`` < 1, ``n_draws`` Dirichlet draws) and table draws go
    through :func:`hbm.infer.predictive`. ``target_se``: the collapsed predictive's adaptive
    budget (:func:`hbm.collapsed.predictive`). ``fitted_draws``: the paper semantics instead
    from that many draws per grasp of a mixture fitted to it (:mod:`hbm.proposal`), weighed
    against ``tables`` -- for a new subject, whose prior draws the grasp soon outgrows; they run
    on one device.
    ``devices``: split the grasps over several devices (:mod:`hbm.shard`; the answers do not
    depend on it beyond rounding). The draws used (or drawn for the caller with ``want_draws``;
    else None) are returned too: ``n_draws`` from ``tables``, not the fitted ones."""
    from hbm import collapsed

    k_c, k_d = jax.random.split(key)
    semantics = tuple(semantics)
    temper = _tempered(temper)
    if not isinstance(tables, collapsed.DirichletTables):   # table draws (one: a point estimate)
        few = devices is not None and next(iter(tables.values())).shape[0] < len(devices)
        return _weighted(network, tables, evidence, targets, semantics, mask, temper,
                         devices=None if few else devices), tables
    out = {}
    collapse = "trial" in semantics and temper is None
    fitted = fitted_draws is not None and "paper" in semantics
    rest = tuple(s for s in semantics if not (collapse and s == "trial") and not (fitted and s == "paper"))
    draws = tables.sample(k_d, n_draws) if rest or want_draws else None
    if collapse:
        out["trial"] = collapsed.predictive(tables, evidence, targets, key=k_c, n_draws=n_draws, mask=mask,
                                            target_se=target_se, devices=devices)
    if fitted:
        from hbm import proposal

        out["paper"] = proposal.predictive(tables, evidence, targets, key=jax.random.fold_in(k_d, 1),
                                           n_draws=int(fitted_draws), mask=mask)
    if rest:
        out.update(_weighted(network, draws, evidence, targets, rest, mask, temper, devices=devices))
    return {s: out[s] for s in semantics}, draws


def _fitted(study: Study, hierarchical: bool, dist) -> int | None:
    """The paper answers' draws per grasp from a mixture fitted to it (:mod:`hbm.proposal`):
    ``new_subject_paper_draws`` for a hierarchical prior's new subject (Dirichlet rows), else
    None (shared draws of the posterior, which a grasp changes little: on a conjugate posterior
    of five training subjects 400 shared draws kept an effective 299, docs/architecture.md)."""
    from hbm import collapsed

    if not hierarchical or not isinstance(dist, collapsed.DirichletTables):
        return None
    return study.setting("new_subject_paper_draws")


def _rerun_note(pred, base: int) -> str:
    """`` (k grasps rerun, up to N draws)`` where an adaptive budget reran grasps beyond the
    first run's ``base`` draws, else ``""``."""
    if pred is None or pred.budget is None:
        return ""
    more = np.asarray(pred.budget) > base
    k = int(more.sum())
    return f" ({k} grasp{'s' if k > 1 else ''} rerun, up to {int(np.max(pred.budget))} draws)" if k else ""


def _name_answer_warnings(caught_now, where: str, caught: list, say) -> None:
    """The particle filter's and the adaptive budget's warnings about a fold's answers
    (:class:`hbm.particles.TinyRowWarning`, :class:`hbm.collapsed.BudgetWarning`), said once each
    with the prior and fold they concern and kept in the run's warnings (metrics.json); any
    other warning goes on as it came."""
    from hbm.collapsed import BudgetWarning
    from hbm.particles import TinyRowWarning

    for x in caught_now:
        if issubclass(x.category, (TinyRowWarning, BudgetWarning)):
            note = f"{where}: {x.message}"
            if note not in caught:
                caught.append(note)
                say(f"  warning: {note}")
        else:
            warnings.warn_explicit(x.message, x.category, x.filename, x.lineno)


def _tempered(temper) -> float | None:
    """A likelihood exponent, or None for none (1 is none)."""
    return None if temper is None or float(temper) == 1.0 else float(temper)


def last_valid(mask) -> np.ndarray:
    """``(trials,)`` index of each trial's last valid sample (the last sample if none is)."""
    mask = np.asarray(mask, bool)
    return np.array([np.flatnonzero(m)[-1] if m.any() else mask.shape[1] - 1 for m in mask])


def _weighted(network, draws, evidence, targets, semantics, mask, temper, **options) -> dict:
    """``{semantics: Predictive}`` of table draws (:func:`hbm.infer.predictive`); the trial
    answers tempered by ``temper`` (None: not), the paper's recursion never."""
    from hbm import infer

    if temper is None:
        return infer.predictive(network, draws, evidence, targets, semantics=tuple(semantics), mask=mask, **options)
    return {s: infer.predictive(network, draws, evidence, targets, semantics=s, mask=mask,
                                temper=temper if s == "trial" else None, **options) for s in semantics}


def choose_temper(study: Study, prior: str, data, mask, subjects, key: jax.Array) -> tuple[float, dict]:
    """The likelihood exponent of ``study``'s ``temper_grid`` with the least held-out log loss
    of the targets' joint answer after each grasp's last sample, leaving one training subject
    out in turn: each inner fold's tables are a point estimate of ``prior`` (the conjugate
    posterior mean -- the base prior's for ``hierarchical`` -- or EM's tables with latent
    variables), answered plugged in with the trial semantics. Uses only the training data given.

    Returns ``(tau, {tau: mean held-out log loss})``.

    Raises:
        DataError: fewer than 2 training subjects.
    """
    from hbm import fit, infer, learn
    from hbm import priors as _priors

    net, targets = study.network, study.targets
    names = sorted(set(np.asarray(subjects).tolist()))
    if len(names) < 2:
        raise DataError(f"temper = \"auto\" leaves one training subject out in turn; the training data have "
                        f"only {names}: give temper a number")
    pr = _priors.get(prior)
    pr = pr.base if pr.hierarchical else pr
    grid = [float(x) for x in study.setting("temper_grid")]
    loss = np.zeros(len(grid))
    subjects = np.asarray(subjects)
    for s, k in zip(names, jax.random.split(key, len(names))):
        tr, te = subjects != s, subjects == s
        d_tr = {n: np.asarray(v)[tr] for n, v in data.items()}
        if study.latent:
            tables = fit.em(net, d_tr, k, pr, latent=study.latent, n_iter=study.setting("em_iterations"),
                            mask=mask[tr]).tables
        else:
            tables = learn.conjugate(net, d_tr, pr, mask=mask[tr]).mean()
        ev = {n: np.asarray(data[n])[te] for n in study.evidence}
        truth = tuple(np.asarray(data[t])[te] for t in targets)
        last = last_valid(mask[te])
        for i, tau in enumerate(grid):
            # a grasp impossible under a point estimate (an EM table entry of zero) is so at every
            # exponent: it is left out of every exponent's loss alike
            p = np.asarray(infer.filter(net, tables, ev, targets, semantics="trial", mask=mask[te],
                                        temper=None if tau == 1.0 else tau, on_impossible="nan"), np.float64)
            p_true = p[(np.arange(te.sum()), last) + truth]
            loss[i] -= np.sum(np.log(np.clip(p_true[np.isfinite(p_true)], 1e-300, None)))
    loss /= len(subjects)
    return grid[int(np.argmin(loss))], {f"{tau:g}": float(v) for tau, v in zip(grid, loss)}


def _truth_network(study: Study, truth: Mapping):
    """The network of the true tables: ``truth["network"]``, or the study's. It must hold the
    study's evidence and targets with the same states, or the references would answer another
    question."""
    tnet = truth.get("network") or study.network
    parts = [("population", truth.get("population") or {})]
    parts += [(f"subject {s!r}", t) for s, t in (truth.get("subjects") or {}).items()]
    for part, tabs in parts:  # the true tables are the truth network's, not (say) the study's static ones
        for n in tnet.names:
            if n in tabs and tuple(np.shape(tabs[n])) != tnet.table_shape(n):
                raise ValueError(f"truth: {part} table {n!r} has shape {np.shape(tabs[n])}; network {tnet.name!r} "
                                 f"needs {tnet.table_shape(n)} (the tables of another network? give truth['network'])")
        missing = [n for n in tnet.names if n not in tabs]
        if missing:
            raise ValueError(f"truth: {part} tables lack {missing} of network {tnet.name!r}")
    if tnet is study.network:
        return tnet
    for n in tuple(study.evidence) + tuple(study.targets):
        if n not in tnet.names:
            raise ValueError(f"truth: network {tnet.name!r} has no variable {n!r}, which study {study.name!r} "
                             f"reads; the references need every evidence and target variable")
        if tnet[n].states != study.network[n].states or tnet.plate(n) != study.network.plate(n):
            raise ValueError(f"truth: variable {n!r} of network {tnet.name!r} has states {tnet[n].states} "
                             f"({tnet.plate(n)}), study {study.name!r} {study.network[n].states} "
                             f"({study.network.plate(n)})")
    return tnet


def _finite_kappa(kappa) -> bool:
    """A concentration that gives a new subject's tables: finite, per row where it is per row."""
    if isinstance(kappa, Mapping):
        return all(np.isfinite(np.asarray(v, np.float64)).all() for v in kappa.values())
    return bool(np.isfinite(kappa))


def run(study: Study, dataset, key: jax.Array, *, priors: Sequence[str] | None = None,
        truth: Mapping | None = None, items: Sequence | None = None, full_fit: bool = False,
        on_fold: Callable | None = None, progress: bool = True,
        say: Callable[[str], None] = _say, devices=None) -> StudyResult:
    """Held-out answers of ``study`` on ``dataset`` (see the module docstring).

    Args:
        key: PRNG key of everything random (MCMC, EM starts, table draws); equal keys give equal
            results.
        priors: override the study's priors.
        truth: ``{"population": tables, "subjects": {subject: tables}, "kappa": ...}`` when
            known (a simulation): adds the ``population_plugin``, (with ``subjects``)
            ``own_tables`` and (with a finite ``kappa``, one number or per table and row as
            :func:`hbm.tables.row_concentrations`) ``oracle_new_subject`` references. With
            ``"network"``, the tables are that network's -- the one that generated the data
            (say, the study's network with levels that last, :meth:`Network.lasting`) -- and
            the references are its answers to the same evidence: it must have the study's
            evidence and target variables, with their states.
        items: the trials' continuous features (:func:`features.spec.continuous`), when already
            computed.
        full_fit: also learn every prior from all trials (``result.fits``; the hierarchical one
            in the same NUTS run as the folds).
        on_fold: called as ``on_fold(fold, prior, draws, evidence, mask, test)`` after each
            prior's answers in each fold (for extra answers from the same draws).
        devices: split the held-out answers' grasps over several devices -- every prior's and
            the references' (a sequence of JAX devices or their number; :mod:`hbm.shard`): the
            answers are one device's up to floating-point rounding. The baselines, the belief
            bands and the tempering choice run on one device; NUTS's chains go on separate
            devices by themselves when there are as many (:class:`hbm.fit.NutsSettings`).
    """
    from features import spec as fspec
    from hbm import baselines, collapsed, fit, infer, shard
    from hbm import priors as _priors

    if devices is not None:
        devices = shard.devices_of(devices)   # checked before any work

    priors = tuple(priors or study.priors)
    for p in priors:
        if p not in fit.PRIORS:
            raise ValueError(f"unknown prior {p!r}; known: {fit.PRIORS}")
    prior_of = {p: _priors.get(p) for p in priors}
    if study.network.dynamic and study.latent and any(prior_of[p].hierarchical for p in priors):
        raise ValueError(f"the hierarchical prior on the dynamic network {study.network.name!r} with latent "
                         f"{list(study.latent)} is not built yet; use a pooled prior")
    pooled_over_folds = [p for p in priors if prior_of[p].hierarchical and not study.latent]
    check_dataset(study, dataset)
    net, targets = study.network, study.targets
    tnet = net if truth is None else _truth_network(study, truth)
    trials = list(dataset)
    fold_list = folds(study, trials)
    codes = trial_codes(study, trials)
    subj = np.array([t.subject for t in trials])
    if any(prior_of[p].hierarchical for p in priors):
        for name, test in fold_list:
            left = sorted(set(np.delete(subj, test).tolist()))
            if len(left) < 2:
                raise DataError(f"fold {name!r}: the hierarchical prior needs at least 2 training subjects to learn "
                                f"how subjects differ; its training data have {left}")
    timings, caught = {}, []
    t0 = time.perf_counter()
    say(f"[1/3] {study.name}: features {', '.join(study.features.names)} of {len(trials)} trials "
        f"at {study.features.rate:g} Hz ...")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", fspec.FeatureWarning)
        if items is None:
            items = fspec.continuous(dataset, study.features)
        elif len(items) != len(trials):
            raise ValueError(f"items: {len(items)} continuous feature sets for {len(trials)} trials")
        # the discretiser of each fold is fitted on its training trials only
        per_fold = []
        for name, test in fold_list:
            train = np.setdiff1d(np.arange(len(trials)), test)
            disc = fspec.fit([items[j] for j in train], study.features, dataset.rig)
            per_fold.append((name, test, train, disc, fspec.feature_set(items, disc, study.features)))
        if full_fit:
            disc = fspec.fit(items, study.features, dataset.rig)
            full = (None, np.arange(0), np.arange(len(trials)), disc, fspec.feature_set(items, disc, study.features))
    for x in w:
        msg = str(x.message)
        if issubclass(x.category, fspec.FeatureWarning) and msg not in caught:
            caught.append(msg)
            say(f"  warning: {msg}")
    timings["features_s"] = time.perf_counter() - t0
    fs0 = per_fold[0][4]
    n, m = len(trials), fs0.sizes["time"]
    times = np.asarray(fs0["t"].values)
    mask_all = np.asarray(fs0["mask"].values)
    shape = (n, m) + tuple(net[t].card for t in targets)
    probs = {(p, s): np.full(shape, np.nan, np.float32) for p in priors for s in study.semantics}
    mc_se = {(p, s): np.full(shape, np.nan, np.float32) for p in priors for s in study.semantics}
    ess = {p: np.full(n, np.nan) for p in priors}
    marg_se = {}     # (prior, semantics) or reference -> target -> (n, m, |target|)

    def keep_marginal(where, test, pred):
        if pred is None or pred.marginal_se is None:
            return
        for t, x in zip(targets, pred.marginal_se):
            marg_se.setdefault(where, {}).setdefault(t, np.full((n, m, net[t].card), np.nan, np.float32))[test] = x
    refs, ref_se = {}, {}
    oracle = None
    if truth is not None:
        refs["population_plugin"] = np.full(shape, np.nan, np.float32)
        kappa = truth.get("kappa")
        if kappa is not None and _finite_kappa(kappa):
            oracle = collapsed.known(tnet, truth["population"], kappa if isinstance(kappa, Mapping) else float(kappa))
            refs["oracle_new_subject"] = np.full(shape, np.nan, np.float32)
            ref_se["oracle_new_subject"] = np.full(shape, np.nan, np.float32)
        if truth.get("subjects") is not None:
            refs["own_tables"] = np.full(shape, np.nan, np.float32)
    base = {b: np.full(shape, np.nan, np.float32) for b in study.baselines}
    base_notes = {}
    fold_of = np.empty(n, dtype=object)
    examples = example_trials(study, trials)
    band = {name: {} for name in examples}
    for name, match in study.examples:
        if name not in examples:
            msg = f"example {name!r}: no trial has {dict(match)}; the report draws no belief for it"
            caught.append(msg)
            say(f"  note: {msg}")
    say(f"[2/3] {len(fold_list)} folds ({study.folds.kind}) x priors {', '.join(priors)}; targets "
        f"{', '.join(targets)}; {'latent ' + ', '.join(study.latent) if study.latent else 'nothing latent'}")
    left_out = [lab.variable for lab in study.labels if study.folds.kind == "leave_label_out"
                and lab.column == study.folds.label and lab.variable in targets]
    if left_out:
        msg = (f"folds leave out label {study.folds.label!r}, which is target {left_out[0]!r}: every held-out trial's "
               f"class is absent from its training trials, so its scores say nothing about recognising it")
        caught.append(msg)
        say(f"  warning: {msg}")
    k_h, k_rest = jax.random.split(key)
    train_sets = []
    for name, test, train, disc, fs in per_fold + ([full] if full_fit else []):
        data, mask = training_data(study, fs, train, codes)
        train_sets.append((data, subj[train], mask))
    diagnostics = {}
    hier = {}
    if pooled_over_folds:  # every hierarchical prior is the same model here: one NUTS run serves them all
        say(f"  {', '.join(pooled_over_folds)}: NUTS on all {len(per_fold) + bool(full_fit)} training sets at once, "
            f"each on its own {study.setting('num_chains')} chains x {study.setting('num_warmup')} + "
            f"{study.setting('num_samples')}")
        t1 = time.perf_counter()
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always", fit.ConvergenceWarning)
            warnings.simplefilter("ignore", UserWarning)
            posts = fit.mcmc_folds(net, train_sets, k_h, prior_of[pooled_over_folds[0]], nuts=study.nuts,
                                   progress=progress)
        for x in w:
            if issubclass(x.category, fit.ConvergenceWarning):
                caught.append(str(x.message))
                say(f"  warning: {x.message}")
        for (name, *_), post in zip(per_fold + ([full] if full_fit else []), posts):
            hier[name] = post
            diagnostics["all" if name is None else name] = post.diagnostics()
        timings["hierarchical_mcmc_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    tempering = {}  # prior -> fold -> the exponent chosen and the inner held-out log losses
    for i, ((name, test, train, disc, fs), (data, s_train, mask), kf) in enumerate(
            zip(per_fold, train_sets, jax.random.split(k_rest, len(per_fold)))):
        fold_of[test] = name
        ev, qmask = query_evidence(study, fs, test, codes)
        rows = {e: int(np.flatnonzero(test == j)[0]) for e, j in examples.items() if j in test}
        spent = []
        for p, kp in zip(priors, jax.random.split(kf, len(priors))):
            tp = time.perf_counter()
            k_learn, k_answer = jax.random.split(kp)
            if p in pooled_over_folds and name in hier:
                dist = collapsed.from_posterior(hier[name])
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    dist = _learn(study, p, data, mask, s_train, k_learn, say)
            n_ans = study.setting(prior_of[p].draws_setting)
            tau = study.setting("temper")
            if tau == "auto":  # chosen on this fold's training subjects only
                tau, losses = choose_temper(study, p, data, mask, s_train, jax.random.fold_in(k_learn, 1))
                tempering.setdefault(p, {})[name] = {"tau": tau, "inner_log_loss": losses}
            with warnings.catch_warnings(record=True) as w_ans:   # the filters' errors still raise
                warnings.simplefilter("always", UserWarning)
                preds, draws = answers(net, dist, ev, targets, study.semantics, qmask, k_answer, n_ans,
                                       want_draws=on_fold is not None or bool(rows), temper=tau,
                                       target_se=study.setting("target_se"), devices=devices,
                                       fitted_draws=_fitted(study, prior_of[p].hierarchical, dist))
            _name_answer_warnings(w_ans, f"prior {p}, fold {name!r}", caught, say)
            for sem, pr in preds.items():
                probs[(p, sem)][test] = pr.mean
                mc_se[(p, sem)][test] = pr.se
                keep_marginal((p, sem), test, pr)
            for e, b in bands(net, draws, ev, qmask, rows, targets, study.semantics, temper=tau).items():
                band[e].update({(p, sem): v for sem, v in b.items()})
            if on_fold is not None:
                on_fold(name, p, draws, ev, qmask, test)
            ess[p][test] = preds["trial"].ess[:, -1] if "trial" in preds else next(iter(preds.values())).ess[:, -1]
            if isinstance(dist, dict) and next(iter(dist.values())).shape[0] == 1:
                ess[p][test] = np.inf  # a point estimate (EM): exact given it, no draws to count
            spent.append(f"{p} {time.perf_counter() - tp:.1f} s" + (f" (temper {tau:g})" if tau != 1.0 else "")
                         + _rerun_note(preds.get("trial"), n_ans))
        for b in study.baselines:  # the same training trials, discretiser and evidence
            tb = time.perf_counter()
            base[b][test], notes = baselines.answers(b, study, data, mask, ev, qmask,
                                                     jax.random.fold_in(kf, 104729 + study.baselines.index(b)))
            if notes:
                base_notes.setdefault(b, {})[name] = notes
            spent.append(f"baseline {b} {time.perf_counter() - tb:.1f} s")
        tr = time.perf_counter()
        if oracle is not None:
            with warnings.catch_warnings(record=True) as w_ans:
                warnings.simplefilter("always", UserWarning)
                o = collapsed.predictive(oracle, ev, targets, key=jax.random.fold_in(kf, 7919),
                                         n_draws=study.setting("oracle_draws"), mask=qmask,
                                         target_se=study.setting("oracle_target_se"), devices=devices)
            _name_answer_warnings(w_ans, f"oracle_new_subject, fold {name!r}", caught, say)
            refs["oracle_new_subject"][test], ref_se["oracle_new_subject"][test] = o.mean, o.se
            keep_marginal("oracle_new_subject", test, o)
            spent.append(f"oracle {time.perf_counter() - tr:.1f} s" + _rerun_note(o, study.setting("oracle_draws")))
        if truth is not None:
            refs["population_plugin"][test] = np.asarray(
                infer.filter(tnet, truth["population"], ev, targets, semantics="trial", mask=qmask, devices=devices))
            for s in sorted(set(subj[test].tolist())) if "own_tables" in refs else ():
                rows = np.flatnonzero(subj[test] == s)
                ev_s = {k: v[rows] for k, v in ev.items()}
                refs["own_tables"][test[rows]] = np.asarray(
                    infer.filter(tnet, truth["subjects"][s], ev_s, targets, semantics="trial", mask=qmask[rows],
                                 devices=devices))
        say(f"  [fold {i + 1}/{len(per_fold)}] {name}: {len(test)} held out, {len(train)} training; "
            + ", ".join(spent))
    timings["classify_s"] = time.perf_counter() - t2
    fits = {}
    if full_fit:
        data, s_all, mask = train_sets[-1]
        for p in priors:
            fits[p] = hier[None] if p in pooled_over_folds and None in hier else _fit_all(study, p, data, mask, s_all,
                                                                                          k_h)
    for p in priors:
        low = np.flatnonzero(ess[p] < ESS_WARN)
        if low.size:
            ids = [trials[i].trial_id for i in low]
            msg = (f"prior {p}: {low.size} of {n} grasps have fewer than {ESS_WARN} effective table draws at the "
                   f"last sample ({', '.join(map(repr, ids[:5]))}{', ...' if low.size > 5 else ''}); their answers "
                   f"carry large Monte Carlo error: raise inference."
                   f"{'new_subject_draws (--new-subject-draws)' if prior_of[p].hierarchical else 'n_draws (--table-draws)'}")
            caught.append(msg)
            say(f"  warning: {msg}")
    tested = np.array([f is not None for f in fold_of], bool)
    if not tested.all():  # folds "given": only the named subjects' trials are answered and scored
        keep = np.flatnonzero(tested)
        new_index = {int(j): i for i, j in enumerate(keep)}
        trials, subj, fold_of, times, mask_all = [trials[j] for j in keep], subj[keep], fold_of[keep], times[keep], \
            mask_all[keep]
        codes = {k: np.asarray(v)[keep] for k, v in codes.items()}
        probs, mc_se, refs, ref_se, base = ({k: v[keep] for k, v in d.items()} for d in (probs, mc_se, refs, ref_se, base))
        ess = {k: v[keep] for k, v in ess.items()}
        marg_se = {k: {t: a[keep] for t, a in d.items()} for k, d in marg_se.items()}
        examples = {e: new_index[j] for e, j in examples.items() if j in new_index}
    for k, a in list(probs.items()) + list(refs.items()) + list(base.items()):
        if not np.all(np.isfinite(a[mask_all.any(axis=1)])):
            raise FloatingPointError(f"answers of {k} are not finite; this is a bug, please report it")
    settings = {"priors": list(priors), "folds": study.folds.to_dict(),
                **{k: study.setting(k) for k in ("n_draws", "new_subject_draws", "new_subject_paper_draws",
                                                 "oracle_draws", "target_se",
                                                 "oracle_target_se", "num_warmup",
                                                 "num_samples", "num_chains", "temper", "temper_grid")}}
    settings["devices"] = 1 if devices is None else len(devices)   # where the queries ran (not what they answer)
    if tempering:
        settings["tempering"] = tempering
    if base_notes:
        settings["baseline_notes"] = base_notes
    return StudyResult(study, [t.trial_id for t in trials], subj, fold_of, codes_for(codes, targets), times,
                       mask_all, probs, refs, ess, {name: disc for name, _, _, disc, _ in per_fold}, diagnostics,
                       caught, timings, settings, fits, mc_se, ref_se, examples, band, base, marg_se)


def _fit_all(study: Study, prior: str, data, mask, subjects, key):
    """A prior's posterior on all trials (conjugate; with latent variables the EM tables, or
    NUTS for ``hierarchical`` / ``latent_method = "nuts"``)."""
    from hbm import fit, learn
    from hbm import priors as _priors

    net, latent = study.network, study.latent
    prior = _priors.get(prior)
    if prior.hierarchical:
        return fit.mcmc(net, data, key, prior, latent=latent, subjects=subjects, nuts=study.nuts, mask=mask,
                        progress=False)
    if not latent:
        return learn.conjugate(net, data, prior, mask=mask)
    if study.setting("latent_method") == "nuts":
        return fit.mcmc(net, data, key, prior, latent=latent, nuts=study.nuts, mask=mask, progress=False)
    return fit.em(net, data, key, prior, latent=latent, n_iter=study.setting("em_iterations"), mask=mask)


def codes_for(codes: Mapping, targets: Sequence[str]) -> dict:
    return {t: np.asarray(codes[t]) for t in targets}


# ------------------------------------------------------------------------------------------------
# scores


def marginal(joint: np.ndarray, targets: Sequence[str], target: str) -> np.ndarray:
    """``(trials, time, |target|)`` from joint answers ``(trials, time, |t1|, |t2|, ...)``."""
    j = targets.index(target)
    axes = tuple(2 + k for k in range(len(targets)) if k != j)
    return np.asarray(joint, np.float64).sum(axis=axes) if axes else np.asarray(joint, np.float64)


def at_fraction(probs: np.ndarray, mask: np.ndarray, fraction: float) -> np.ndarray:
    """The answer of each trial after ``fraction`` of its valid samples: ``(trials, k)`` (a trial
    without valid samples: its last answer)."""
    mask = np.asarray(mask, bool)
    n_valid = mask.sum(axis=1)
    k = np.maximum(np.ceil(fraction * n_valid).astype(np.int64), 1)     # the k-th valid sample, counted from 1
    j = np.argmax(np.cumsum(mask, axis=1) >= k[:, None], axis=1)        # its index
    j = np.where(n_valid > 0, j, mask.shape[1] - 1)
    return np.asarray(np.asarray(probs)[np.arange(len(j)), j], np.float64)    # indexed, then widened


def _target_scores(p: np.ndarray, truth: np.ndarray, times, mask, bins, threshold) -> dict:
    from hbm import metrics as M

    final = at_fraction(p, mask, 1.0)
    ttd = M.time_to_decision(p, times, threshold, truth)
    out = {"accuracy": M.accuracy(final, truth), "log_loss": M.log_loss(final, truth), "brier": M.brier(final, truth),
           "ece": M.ece(final, truth, bins), "ece_debiased": M.ece_debiased(final, truth, bins),
           "time_to_decision_s": ttd["median_s"], "decided_fraction": ttd["decided"],
           "time_to_correct_decision_s": ttd["correct_median_s"], "correct_decided_fraction": ttd["correct_fraction"],
           "n_trials": int(len(truth))}
    out["along_grasp"] = {f"{int(f * 100)}%": {"accuracy": M.accuracy(at_fraction(p, mask, f), truth),
                                               "log_loss": M.log_loss(at_fraction(p, mask, f), truth)}
                          for f in FRACTIONS}
    grid = np.linspace(0.05, 1.0, 20)
    curve = [(float(f), at_fraction(p, mask, f)) for f in grid]
    out["curve"] = {"fraction": [f for f, _ in curve], "accuracy": [M.accuracy(a, truth) for _, a in curve],
                    "log_loss": [M.log_loss(a, truth) for _, a in curve]}
    return out


MC_REPLICATES = 50


def _finite_or_none(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def _mc_error(final: np.ndarray, se: np.ndarray, truth: np.ndarray, bins: int, rng, n: int = MC_REPLICATES) -> dict:
    """Monte Carlo standard error of the final-answer scores: their spread over ``n`` replicate
    answers drawn around the estimate with its own Monte Carlo standard errors (independent
    normal errors per entry, clipped and renormalised) -- the part of a score's uncertainty that
    more table draws would remove, beside the bootstrap's over subjects."""
    from hbm import metrics as M

    vals = []
    for _ in range(n):
        q = np.clip(final + se * rng.standard_normal(final.shape), 1e-9, None)
        q = q / q.sum(-1, keepdims=True)
        vals.append((M.accuracy(q, truth), M.log_loss(q, truth), M.brier(q, truth), M.ece(q, truth, bins),
                     M.ece_debiased(q, truth, bins)))
    sd = np.std(np.asarray(vals), axis=0, ddof=1)
    return {"accuracy": float(sd[0]), "log_loss": float(sd[1]), "brier": float(sd[2]), "ece": float(sd[3]),
            "ece_debiased": float(sd[4]),
            "replicates": n}


def scores(result: StudyResult, rng: np.random.Generator, n_boot: int | None = None) -> dict:
    """Scores of every prior, semantics and target (and of the references), with 90% cluster
    bootstrap intervals over subjects, per-subject scores, reliability bins, confusion matrices,
    the answers at 25/50/75/100% of each grasp and the curve along it, and the priors ranked by
    held-out log loss of the first target. See ``docs/metrics.md``."""
    from hbm import metrics as M

    r, st = result, result.study
    targets = list(st.targets)
    bins, threshold = st.setting("bins"), st.setting("threshold")
    n_boot = n_boot or st.setting("bootstrap")
    boot = M.cluster_counts(r.subjects, rng, n_boot)   # the resamples, as each subject's multiplicity
    subjects = sorted(set(r.subjects.tolist()))

    mc_rng = np.random.default_rng(rng.integers(2**63))  # after the bootstrap: its draws are unchanged

    def one(joint, with_intervals=True, se=None, marg=None) -> dict:
        out = {}
        for t in targets:
            p = marginal(joint, targets, t)
            truth = r.truth[t]
            sc = _target_scores(p, truth, r.times, r.mask, bins, threshold)
            final = at_fraction(p, r.mask, 1.0)
            if with_intervals:
                sc["intervals"] = {k: _interval(v) for k, v in
                                   M.bootstrap_scores(final, truth, r.subjects, boot, bins).items()}
            if se is not None:
                # the marginal's own se where the estimator gave it, else the sum of its joint
                # entries' (a bound, exact for a single target)
                se_t = marginal(se, targets, t)
                if marg is not None and t in marg:
                    own = np.asarray(marg[t], np.float64)
                    se_t = np.where(np.isfinite(own), own, se_t)
                sc["mc_se"] = _mc_error(final, at_fraction(se_t, r.mask, 1.0), truth, bins, mc_rng)
            sc["per_subject"] = {s: {k: v for k, v in _target_scores(p[r.subjects == s], truth[r.subjects == s],
                                                                      r.times[r.subjects == s], r.mask[r.subjects == s],
                                                                      bins, threshold).items()
                                     if k in ("accuracy", "log_loss", "brier", "ece", "n_trials")}
                                 for s in subjects}
            sc["reliability"] = M.reliability(final, truth, bins)
            k = st.network[t].card
            conf = np.zeros((k, k), int)
            np.add.at(conf, (truth, final.argmax(-1)), 1)
            sc["confusion"] = conf.tolist()
            out[t] = sc
        return out

    out = {"kind": "grasp-hbm-metrics", "study": st.name, "targets": targets,
           "states": {t: list(st.network[t].states) for t in targets}, "trials": len(r.trial_ids),
           "subjects": subjects, "folds": st.folds.to_dict(), "bins": bins, "decision_threshold": threshold,
           "priors": {}, "references": {}}
    for (p, sem), a in r.probs.items():
        out["priors"].setdefault(p, {})[sem] = one(a, se=r.mc_se.get((p, sem)), marg=r.marginal_se.get((p, sem)))
        # an exact answer (no table draws to weigh) has infinitely many: null in the JSON
        out["priors"][p][sem]["effective_draws_median"] = _finite_or_none(np.nanmedian(r.ess[p]))
        out["priors"][p][sem]["effective_draws_min"] = _finite_or_none(np.nanmin(r.ess[p]))
        out["priors"][p][sem]["low_effective_draws_trials"] = [r.trial_ids[i] for i in
                                                               np.flatnonzero(r.ess[p] < ESS_WARN)]
    for name, a in r.references.items():
        out["references"][name] = one(a, with_intervals=False, se=r.reference_se.get(name),
                                      marg=r.marginal_se.get(name))
    if r.baselines:  # held-out learners like the priors: intervals over subjects, no Monte Carlo error
        out["baselines"] = {name: one(a) for name, a in r.baselines.items()}
    sem = "trial" if "trial" in st.semantics else st.semantics[0]
    first = targets[0]
    ll = {p: out["priors"][p][sem][first]["log_loss"] for p in out["priors"]}
    ranking = sorted(ll, key=ll.get)
    out["comparison"] = {"criterion": f"log_loss of {first}, {sem} semantics, held-out folds", "semantics": sem,
                         "target": first, "ranking": ranking, "best_prior": ranking[0], "log_loss": ll,
                         "versus_best": _versus_best(r, ranking, ll, sem, first, boot)}
    others = [s_ for s_ in st.semantics if s_ != sem]
    if others:
        keys = ("accuracy", "log_loss", "ece", "brier")
        out["semantics_effect"] = {
            "target": first, "semantics": sem, "versus": others[0],
            "by_prior": {p: {k: d[sem][first][k] - d[others[0]][first][k] for k in keys}
                         for p, d in out["priors"].items() if others[0] in d}}
    out["warnings"] = list(r.warnings)
    ref_name = next((n for n in REFERENCE_ORDER if n in out["references"]), None)
    out["reference"] = ref_name
    if st.goals:
        out["goals"] = _goals(out, st, ref_name)
        skipped = []
        if ref_name is None and ({"accuracy_gap", "log_loss_gap"} & set(st.goals)):
            skipped.append("the accuracy and log-loss goals need a reference (the true tables of a simulation: "
                           "--truth or DATA/truth.json); this run has none")
        if "ece" in st.goals and "ece" not in out["goals"]:
            skipped.append(f"the ECE goal is of prior {st.goals.get('ece_prior')!r}, which this run does not have")
        out["warnings"] += [f"goals: {msg}" for msg in skipped]
    if r.diagnostics:
        # R-hat of one chain is undefined: null in the JSON, not NaN
        out["mcmc_diagnostics"] = {f: {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in d.items()}
                                   for f, d in r.diagnostics.items()}
    out["timings_s"] = dict(r.timings)
    out["settings"] = {**dict(r.settings), "bootstrap": n_boot}
    return out


#: the reference scores are read against, the first present: the exact new-subject predictive
#: under the true population tables and concentration, else those tables plugged in
REFERENCE_ORDER = ("oracle_new_subject", "population_plugin")


def _versus_best(r: StudyResult, ranking, ll, sem, target, boot) -> dict:
    """Every prior against the best: its excess log loss and accuracy deficit on ``target``, each
    with a paired 90% bootstrap interval (the same resampled subjects for both priors)."""
    from hbm import metrics as M

    targets = list(r.study.targets)
    truth = r.truth[target]
    finals = {p: at_fraction(marginal(r.probs[(p, sem)], targets, target), r.mask, 1.0) for p in ranking}
    # every resample's scores of each prior (the same resamples for all: paired differences)
    bs = {p: M.bootstrap_scores(finals[p], truth, r.subjects, boot) for p in ranking}
    best = ranking[0]
    out = {}
    for p in ranking[1:]:
        out[p] = {"log_loss_excess": ll[p] - ll[best],
                  "log_loss_excess_interval": _interval(bs[p]["log_loss"] - bs[best]["log_loss"]),
                  "accuracy_deficit": M.accuracy(finals[best], truth) - M.accuracy(finals[p], truth),
                  "accuracy_deficit_interval": _interval(bs[best]["accuracy"] - bs[p]["accuracy"])}
    return out


def _goals(out: dict, st: Study, ref_name: str | None) -> dict:
    """The study's goals (``[goals]``) on its first target, each with the Monte Carlo error of
    the compared quantity (the two answers' errors are independent: they add in quadrature).
    The gaps need a reference (a simulation's true tables); without one they are left out."""
    g, cmp_ = st.goals, out["comparison"]
    first, sem, best = cmp_["target"], cmp_["semantics"], cmp_["best_prior"]
    bt = out["priors"][best][sem][first]

    def mc(sc, k):
        return float(sc.get("mc_se", {}).get(k, 0.0))

    goals = {}
    if ref_name is not None:
        ref = out["references"][ref_name][first]
        for key, limit, sign in (("accuracy", "accuracy_gap", 1.0), ("log_loss", "log_loss_gap", -1.0)):
            if limit in g:
                gap = sign * (ref[key] - bt[key])
                goals[key] = {"target": first, "semantics": sem, "prior": best, "reference": ref_name,
                              "value": bt[key], "reference_value": ref[key], "gap": gap,
                              "gap_mc_se": float(np.hypot(mc(bt, key), mc(ref, key))), "at_most": float(g[limit]),
                              "met": bool(gap <= g[limit])}
    if "ece" in g:
        prior = g.get("ece_prior", best)
        if prior in out["priors"] and sem in out["priors"][prior]:
            sc = out["priors"][prior][sem][first]
            goals["ece"] = {"target": first, "semantics": sem, "prior": prior, "value": sc["ece"],
                            "mc_se": mc(sc, "ece"), "interval": sc["intervals"]["ece"],
                            "ece_debiased": sc["ece_debiased"], "ece_debiased_interval": sc["intervals"]["ece_debiased"],
                            "at_most": float(g["ece"]), "met": bool(sc["ece"] <= g["ece"])}
    return goals


def _interval(vals):
    """The central 90% interval of a score over the bootstrap resamples."""
    lo, hi = np.quantile(vals, [0.05, 0.95])
    return [float(lo), float(hi)]


# ------------------------------------------------------------------------------------------------
# the run folder


def save(result: StudyResult, directory) -> list:
    """``predictions.nc`` (every answer after every sample, truth, references, ess),
    ``study.json`` and ``discretisers/<fold>.json`` into ``directory`` (which must exist)."""
    import json
    import re
    from pathlib import Path

    import xarray as xr

    r, st = result, result.study
    d = Path(directory)
    targets = list(st.targets)
    priors = list(dict.fromkeys(p for p, _ in r.probs))
    sems = list(st.semantics)
    tdims = tuple(f"state_{t}" for t in targets)
    coords = {"prior": priors, "semantics": sems, "trial": r.trial_ids,
              "subject": ("trial", r.subjects.astype(str)), "fold": ("trial", r.fold.astype(str)),
              **{f"state_{t}": list(st.network[t].states) for t in targets}}
    probs = np.stack([np.stack([r.probs[(p, s)] for s in sems]) for p in priors])
    data = {"probs": (("prior", "semantics", "trial", "time") + tdims, probs),
            "times": (("trial", "time"), r.times), "mask": (("trial", "time"), r.mask),
            "ess": (("prior", "trial"), np.stack([r.ess[p] for p in priors]))}
    if all((p, s_) in r.mc_se for p in priors for s_ in sems):
        data["probs_mc_se"] = (("prior", "semantics", "trial", "time") + tdims,
                               np.stack([np.stack([r.mc_se[(p, s_)] for s_ in sems]) for p in priors]))
    for t in targets:
        data[f"truth_{t}"] = ("trial", r.truth[t].astype(np.int16))
    for name, a in r.references.items():
        data[f"reference_{name}"] = (("trial", "time") + tdims, a)
    for name, a in r.reference_se.items():
        data[f"reference_mc_se_{name}"] = (("trial", "time") + tdims, a)
    for t in targets:  # each target's marginal se, where the estimator gave it (NaN elsewhere)
        if any((p, s_) in r.marginal_se for p in priors for s_ in sems):
            nan = np.full(r.probs[(priors[0], sems[0])].shape[:2] + (st.network[t].card,), np.nan, np.float32)
            data[f"marginal_mc_se__{t}"] = (("prior", "semantics", "trial", "time", f"state_{t}"), np.stack([
                np.stack([r.marginal_se.get((p, s_), {}).get(t, nan) for s_ in sems]) for p in priors]))
        for name in r.references:
            if t in r.marginal_se.get(name, {}):
                data[f"marginal_mc_se__{t}__{name}"] = (("trial", "time", f"state_{t}"), r.marginal_se[name][t])
    for name, a in r.baselines.items():
        data[f"baseline_{name}"] = (("trial", "time") + tdims, a)
    examples = [e for e in r.examples if r.bands.get(e)]
    if examples:
        coords["example"] = examples
        data["example_trial"] = ("example", np.array([r.examples[e] for e in examples], np.int32))
        for t in targets:
            for side, j in (("lower", 0), ("upper", 1)):
                a = np.full((len(examples), len(priors), len(sems), r.times.shape[1], st.network[t].card), np.nan,
                            np.float32)
                for ie, e in enumerate(examples):
                    for ip, p in enumerate(priors):
                        for isem, sem in enumerate(sems):
                            if (p, sem) in r.bands[e]:
                                a[ie, ip, isem] = r.bands[e][(p, sem)][t][j]
                data[f"band_{side}_{t}"] = (("example", "prior", "semantics", "time", f"state_{t}"), a)
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update({"kind": KIND, "study": json.dumps(st.to_dict()), "timings": json.dumps(r.timings),
                     "settings": json.dumps(r.settings), "diagnostics": json.dumps(r.diagnostics, default=float),
                     "warnings": json.dumps(r.warnings)})
    paths = [d / "predictions.nc"]
    ds.to_netcdf(paths[0], engine="h5netcdf")
    paths.append(st.save(d / "study.json"))
    if r.discretisers:
        (d / "discretisers").mkdir(exist_ok=True)
    for i, (name, disc) in enumerate(r.discretisers.items()):
        safe = re.sub(r"[^A-Za-z0-9_.=+-]", "_", str(name))[:60] or "fold"
        paths.append(disc.save(d / "discretisers" / f"{i:02d}-{safe}.json"))
    if r.fits:
        from hbm.outputs import safe_name

        (d / "posteriors").mkdir(exist_ok=True)
        for p, post in r.fits.items():
            if not hasattr(post, "save"):  # an EM point estimate is not a posterior (grasp-hbm fit: NUTS)
                continue
            path = d / "posteriors" / f"{safe_name(p, 'prior')}.nc"
            post.save(path)
            paths.append(path)
    return paths


def load_run(directory) -> StudyResult:
    """Read a run folder written by :func:`save`."""
    import json
    from pathlib import Path

    import xarray as xr

    from hbm.study import Study

    d = Path(directory)
    f = d / "predictions.nc"
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no predictions file (run 'grasp-hbm run' first)")
    try:
        with xr.open_dataset(f, engine="h5netcdf") as ds:
            ds = ds.load()
    except Exception as e:
        raise DataError(f"{f}: not a readable predictions file ({type(e).__name__})") from None
    if ds.attrs.get("kind") == PAPER_KIND:
        ds = _from_paper_run(ds, f)
    elif ds.attrs.get("kind") != KIND:
        raise DataError(f"{f}: not a run's predictions (kind {ds.attrs.get('kind')!r})")
    st = Study.from_dict(json.loads(ds.attrs["study"]), str(f))
    check_answers(ds["probs"].values, f"{f}: probs", n_event=len(st.targets))
    for t in st.targets:
        c = np.asarray(ds[f"truth_{t}"].values)
        card = st.network[t].card
        if ((c < -1) | (c >= card)).any():
            raise DataError(f"{f}: truth_{t} holds code {int(c[(c < -1) | (c >= card)][0])}, not in -1 (unknown) .. "
                            f"{card - 1}")
    from hbm.outputs import safe_name

    try:
        priors = [safe_name(str(p), f"{f}: prior") for p in ds["prior"].values]
    except ValueError as e:
        raise DataError(str(e)) from None
    sems = [str(s) for s in ds["semantics"].values]
    probs = {(p, s): ds["probs"].values[i, j] for i, p in enumerate(priors) for j, s in enumerate(sems)}
    refs = {v[len("reference_"):]: ds[v].values for v in ds.data_vars
            if v.startswith("reference_") and not v.startswith("reference_mc_se_")}
    ref_se = {v[len("reference_mc_se_"):]: ds[v].values for v in ds.data_vars if v.startswith("reference_mc_se_")}
    base = {v[len("baseline_"):]: ds[v].values for v in ds.data_vars if v.startswith("baseline_")}
    marg_se = {}
    for t in st.targets:  # exact names: a target's or a reference's name may hold "__" itself
        if f"marginal_mc_se__{t}" in ds:
            for i, p in enumerate(priors):
                for j, s_ in enumerate(sems):
                    marg_se.setdefault((p, s_), {})[t] = ds[f"marginal_mc_se__{t}"].values[i, j]
        for name in refs:
            if f"marginal_mc_se__{t}__{name}" in ds:
                marg_se.setdefault(name, {})[t] = ds[f"marginal_mc_se__{t}__{name}"].values
    examples, band = {}, {}
    if "example" in ds.coords:
        for ie, e in enumerate(str(x) for x in ds["example"].values):
            examples[e] = int(ds["example_trial"].values[ie])
            band[e] = {(p, sem): {t: (ds[f"band_lower_{t}"].values[ie, ip, isem], ds[f"band_upper_{t}"].values[ie, ip, isem])
                                  for t in st.targets}
                       for ip, p in enumerate(priors) for isem, sem in enumerate(sems)}
    return StudyResult(st, [str(t) for t in ds["trial"].values], ds["subject"].values.astype(str),
                       ds["fold"].values.astype(str), {t: ds[f"truth_{t}"].values.astype(int) for t in st.targets},
                       ds["times"].values, ds["mask"].values.astype(bool), probs, refs,
                       {p: ds["ess"].values[i] for i, p in enumerate(priors)}, {},
                       json.loads(ds.attrs.get("diagnostics", "{}")), json.loads(ds.attrs.get("warnings", "[]")),
                       json.loads(ds.attrs.get("timings", "{}")), json.loads(ds.attrs.get("settings", "{}")),
                       mc_se={(p, s): ds["probs_mc_se"].values[i, j] for i, p in enumerate(priors)
                              for j, s in enumerate(sems)} if "probs_mc_se" in ds else {}, reference_se=ref_se,
                       examples=examples, bands=band, fits=_load_fits(d, priors), baselines=base,
                       marginal_se=marg_se)


def _from_paper_run(ds, f):
    """A run folder written by the demo before it ran the paper's study file (2026-12): the same
    answers, renamed into a study run's layout (the study: ``hbm/studies/paper.toml`` with the
    file's network)."""
    import dataclasses
    import json

    from hbm import study as hs
    from hbm.networks import from_spec

    try:
        net = from_spec(json.loads(ds.attrs["hbm_network"]), name=ds.attrs.get("hbm_network_name", "network"))
        st = dataclasses.replace(hs.paper(), network=net, priors=tuple(str(p) for p in ds["prior"].values),
                                 semantics=tuple(str(s) for s in ds["semantics"].values),
                                 source=f"{f} (a demo run folder of grasp-hbm before 2026-12)")
    except (KeyError, ValueError) as e:
        raise DataError(f"{f}: an older demo run that no longer reads ({type(e).__name__}: {e}); run the demo "
                        f"again") from None
    targets = list(st.targets)
    ren = {t: f"state_{t}" for t in targets}
    out = ds.rename({t: ren[t] for t in targets if t in ds.dims or t in ds.coords})
    for old, new in (("population_plugin", "reference_population_plugin"), ("oracle", "reference_population_plugin"),
                     ("oracle_new_subject", "reference_oracle_new_subject"), ("own_tables", "reference_own_tables")):
        if old in out.data_vars:
            out = out.rename({old: new})
    out = out.rename({v: "reference_mc_se_" + v[len("mc_se_"):] for v in out.data_vars if v.startswith("mc_se_")})
    times = np.asarray(out["times"].values)
    out["mask"] = (("trial", "time"), np.isfinite(times))
    if "fold" not in out.coords:
        out = out.assign_coords(fold=("trial", np.asarray(out["subject"].values).astype(str)))
    out.attrs = {"kind": KIND, "study": json.dumps(st.to_dict()), "timings": ds.attrs.get("timings", "{}"),
                 "settings": ds.attrs.get("settings", "{}"), "diagnostics": ds.attrs.get("diagnostics", "{}"),
                 "warnings": "[]"}
    return out


def check_answers(probs, what: str, n_event: int = 1, tol: float = 1e-3) -> None:
    """Stored answers are probabilities: in [0, 1] and each distribution (the last ``n_event``
    axes) summing to 1; NaN only where a whole distribution is padding."""
    p = np.asarray(probs, np.float64)
    axes = tuple(range(p.ndim - n_event, p.ndim))
    known = ~np.all(np.isnan(p), axis=axes)
    q = p[known]
    if np.isnan(q).any() or (q < -tol).any() or (q > 1 + tol).any():
        raise DataError(f"{what}: values outside [0, 1] or NaN inside an answer; the file is not a run's")
    sums = q.reshape(q.shape[0], -1).sum(-1) if q.size else q
    if q.size and (np.abs(sums - 1) > tol).any():
        raise DataError(f"{what}: an answer sums to {float(sums[np.abs(sums - 1) > tol][0]):.6g}, not 1; "
                        f"the file is not a run's")


def _load_fits(d, priors) -> dict:
    """The posteriors of a run folder's ``posteriors/<prior>.nc`` (those present)."""
    from hbm.fit import load_posterior
    from hbm.outputs import safe_name

    fits = {}
    for p in priors:
        path = d / "posteriors" / f"{safe_name(p, 'prior')}.nc"
        if path.exists():
            try:
                fits[p] = load_posterior(path)
            except Exception as e:  # h5py / ArviZ errors on a truncated or foreign file
                raise DataError(f"{path}: not a readable posterior ({type(e).__name__}: {str(e)[:120]})") from None
    return fits


# ------------------------------------------------------------------------------------------------
# one posterior, one FeatureSet (grasp-hbm fit / classify --study)


def feature_codes(study: Study, fs, required: Sequence[str] | None = None) -> dict:
    """``{variable: (trials,) codes}`` of the study's labels from a FeatureSet's label coords;
    -1 where a trial lacks a label that is not ``required`` (default: every label is).

    Raises:
        DataError: a missing label column, or a value that is no state, naming trial and column.
    """
    net = study.network
    required = set(study.label_of) if required is None else set(required)
    ids = [str(t) for t in fs["trial"].values]
    out = {}
    for lab in study.labels:
        if lab.column not in fs.coords:
            if lab.variable in required:
                raise DataError(f"the features have no label {lab.column!r} (for variable {lab.variable!r}); "
                                f"were they extracted from data with that metadata column?")
            out[lab.variable] = np.full(len(ids), -1, np.int32)
            continue
        codes = []
        for tid, v in zip(ids, (str(x) for x in fs[lab.column].values)):
            state = lab.state_of(v)
            if state not in net[lab.variable].states:
                if v == "" and lab.variable not in required:
                    codes.append(-1)
                    continue
                raise DataError(f"trial {tid!r}: label {lab.column!r} = {v!r} is not a state of {lab.variable!r} "
                                f"{net[lab.variable].states}")
            codes.append(net[lab.variable].states.index(state))
        out[lab.variable] = np.array(codes, np.int32)
    return out


def check_features(study: Study, fs, source: str = "features") -> None:
    """The FeatureSet has every feature of the study, with the study's states."""
    for f in study.features.features:
        if f.name not in fs:
            raise DataError(f"{source}: no feature {f.name!r} of study {study.name!r} (it has "
                            f"{[v for v in fs.data_vars if not v.startswith('mask') and v != 't']}); extract it with "
                            f"'grasp-hbm features --study'")
        states = tuple(fs[f.name].attrs.get("states", ()))
        if states and states != tuple(f.states):
            raise DataError(f"{source}: feature {f.name!r} has states {states}, the study's {tuple(f.states)}")


def fit_features(study: Study, fs, prior: str, key: jax.Array, progress: bool = True):
    """A posterior of ``prior`` from every trial of a FeatureSet (conjugate; NUTS for
    ``hierarchical`` or with latent variables, which are summed out)."""
    from hbm import fit, learn
    from hbm import priors as _priors

    check_features(study, fs)
    codes = feature_codes(study, fs)
    data, mask = training_data(study, fs, np.arange(fs.sizes["trial"]), codes)
    subjects = np.asarray(fs["subject"].values).astype(str)
    prior = _priors.get(prior)
    if prior.hierarchical:
        if len(set(subjects.tolist())) < 2:
            raise DataError(f"the hierarchical prior needs at least 2 subjects to learn how subjects differ; the "
                            f"features have {sorted(set(subjects.tolist()))}")
        return fit.mcmc(study.network, data, key, prior, latent=study.latent, subjects=subjects, nuts=study.nuts,
                        mask=mask, progress=progress)
    if study.latent:
        return fit.mcmc(study.network, data, key, prior, latent=study.latent, nuts=study.nuts, mask=mask,
                        progress=progress)
    return learn.conjugate(study.network, data, prior, mask=mask)


def check_store(study: Study, store, idx) -> None:
    """:func:`check_dataset` for trials ``idx`` of a :class:`features.data.Store`, from its
    per-trial metadata alone (labels and sample counts): no sample is read."""
    try:
        study.features.check(store.rig)
    except ValueError as e:
        raise DataError(f"{store.path}: the rig {store.rig.name!r} does not fit the study {study.name!r}: {e}") from None
    if len(idx) == 0:
        raise DataError(f"{store.path}: no trials to learn from")
    net = study.network
    for lab in study.labels:
        values = store.labels.get(lab.column)
        for i in idx:
            v = values[i] if values is not None else ""
            if v == "":
                raise DataError(f"{store.path}: trial {store.trial_ids[i]!r}: no label {lab.column!r} (for variable "
                                f"{lab.variable!r})")
            if lab.state_of(v) not in net[lab.variable].states:
                raise DataError(f"{store.path}: trial {store.trial_ids[i]!r}: label {lab.column!r} = {v!r} is not a "
                                f"state of {lab.variable!r} {net[lab.variable].states}")
    for f in study.features.features:
        if not f.label:
            missing = idx[store.samples(f.source)[idx] == 0]
            if missing.size:
                raise DataError(f"{store.path}: trial {store.trial_ids[missing[0]]!r}: stream {f.source!r} is "
                                f"missing; feature {f.name!r} reads it")


def fit_stream(study: Study, store, prior: str = "uniform", *, subjects=None, exclude=None, chunk: int = 256,
               discretiser=None, progress: bool = True):
    """Learn a conjugate posterior from a dataset file larger than memory: the discretiser
    (fitted on these trials unless given) and the counts are streamed ``chunk`` trials at a
    time (:mod:`features.stream`), so memory is bounded by the chunk. The answer is the one
    :func:`fit_features` gives on the same trials in memory.

    Args:
        store: a :class:`features.data.Store` (:func:`features.data.open_store`).
        prior: a conjugate prior (``hierarchical`` and latent variables need NUTS on the
            per-trial data: not streamed yet, an error that says so).
        subjects, exclude: the training trials' subjects (default every trial).

    Returns:
        ``(posterior, discretiser)``: a :class:`hbm.learn.DirichletPosterior` and the
        :class:`features.spec.Discretiser`.
    """
    from features import stream
    from hbm import learn
    from hbm import priors as _priors

    p = _priors.get(prior)
    if p.hierarchical or study.latent:
        raise DataError(f"fit_stream learns conjugate posteriors; prior {p.name!r}"
                        + (f" with latent {list(study.latent)}" if study.latent else "")
                        + " needs NUTS on the trials in memory (hbm.pipeline.fit_features)")
    idx = store.indices(subjects, exclude)
    check_store(study, store, idx)
    last = [0.0]

    def say(msg: str) -> None:  # at most every 5 s, and at the end of each pass
        if progress and (msg.endswith(f" {len(idx)}/{len(idx)} trials") or time.monotonic() - last[0] >= 5):
            last[0] = time.monotonic()
            _say(msg)

    if discretiser is None:
        discretiser = stream.fit(store, study.features, subjects=subjects, exclude=exclude, chunk=chunk,
                                 progress=say)
    net = study.network
    total = {n: np.zeros(net.table_shape(n)) for n in net.names}
    done = 0
    for fs in stream.feature_sets(store, discretiser, subjects=subjects, exclude=exclude, chunk=chunk):
        check_features(study, fs)
        data, mask = training_data(study, fs, np.arange(fs.sizes["trial"]), feature_codes(study, fs))
        for n, c in learn.counts(net, data, mask=mask).items():
            total[n] += c
        done += fs.sizes["trial"]
        say(f"counts: {done}/{len(idx)} trials")
    alpha = p.concentration(net)
    return learn.DirichletPosterior(net, {n: alpha[n] + total[n] for n in net.names}, alpha, p.name), discretiser


def classify(study: Study, posterior, fs, key: jax.Array, n_draws: int | None = None,
             devices=None) -> StudyResult:
    """Answers of one posterior for every trial of a FeatureSet (a hierarchical posterior answers
    with a new subject's tables), as a one-prior :class:`StudyResult` (truth -1 where a trial has
    no label for a target). ``devices``: as :func:`run`."""
    from hbm import fit, learn, shard

    if devices is not None:
        devices = shard.devices_of(devices)

    check_features(study, fs)
    if posterior.network != study.network:
        raise DataError(f"the posterior is of network {posterior.network.name!r}, not the study's "
                        f"{study.network.name!r}")
    codes = feature_codes(study, fs, required=[v for v in study.evidence if v in study.label_of])
    idx = np.arange(fs.sizes["trial"])
    ev, mask = query_evidence(study, fs, idx, codes)
    hier = not isinstance(posterior, learn.DirichletPosterior) and posterior.hierarchical
    name = "hierarchical" if hier else posterior.prior
    n = n_draws or study.setting("new_subject_draws" if hier else "n_draws")
    from hbm import collapsed

    dist = collapsed.from_posterior(posterior)
    if dist is None:
        dist = fit.table_draws(posterior, key, n)
    tau = study.setting("temper")
    if tau == "auto":
        raise DataError("the study's temper = \"auto\" is chosen by leaving training subjects out, and classify has "
                        "only the posterior: set temper to a number in the study file (a run's metrics.json has the "
                        "exponents its folds chose under settings.tempering)")
    preds, _ = answers(study.network, dist, ev, study.targets, study.semantics, mask, key, n, temper=tau,
                       target_se=study.setting("target_se"), devices=devices,
                       fitted_draws=_fitted(study, hier, dist))
    probs = {(name, sem): np.asarray(p.mean) for sem, p in preds.items()}
    first = next(iter(preds.values()))
    import dataclasses

    from hbm.study import Folds

    subjects = tuple(sorted(set(np.asarray(fs["subject"].values).astype(str).tolist())))
    study = dataclasses.replace(study, folds=Folds("given", test_subjects=subjects))
    return StudyResult(study, [str(t) for t in fs["trial"].values], np.asarray(fs["subject"].values).astype(str),
                       np.array(["classified"] * len(idx), dtype=object), codes_for(codes, study.targets),
                       np.asarray(fs["t"].values), mask, probs, {}, {name: first.ess[:, -1]}, {}, {}, [], {},
                       {"priors": [name], "n_draws": n, "folds": study.folds.to_dict(), "one_posterior": True,
                        "temper": tau, "devices": 1 if devices is None else len(devices)},
                       fits={name: posterior},
                       mc_se={(name, sem): np.asarray(p.se) for sem, p in preds.items()})


__all__ = ["feature_codes", "check_features", "fit_features", "classify", "run", "scores", "choose_temper", "save", "load_run", "StudyResult", "check_dataset", "folds", "trial_codes",
           "training_data", "query_evidence", "marginal", "at_fraction", "FRACTIONS"]
