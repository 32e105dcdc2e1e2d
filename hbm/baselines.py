"""Baselines of a study: what the network's structure buys, on the same folds and features.

A study's ``baselines = [...]`` names some of :data:`NAMES`; :func:`hbm.pipeline.run` learns
each on every fold's training trials (with the fold's discretiser) and answers its held-out
trials from the same evidence as the network (the study's evidence features and labels; latent
variables, per-sample labels, other targets and hidden labels are not used):

``naive_bayes``  every evidence variable a child of the target alone (:func:`hbm.networks.naive_bayes`),
                 the conjugate posterior mean under a uniform prior, answered exactly (trial semantics)
``class_hmm``    one hidden Markov model per class of the target (:func:`hbm.networks.class_hmm`,
                 ``hidden_states`` states), learnt by EM (Jeffreys pseudo-counts), answered by the
                 forward algorithm
``logistic``     multinomial logistic regression (scikit-learn: ``pip install grasp-hbm[baselines]``)
                 on each grasp's level histograms so far plus one-hot trial-level evidence

Each baseline answers one target at a time; with several targets its joint answer is the
product of its per-target answers (so each target's scores are that baseline's own). Answers are
plug-in point estimates: they carry no Monte Carlo error.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import jax
import numpy as np

NAMES = ("naive_bayes", "class_hmm", "logistic")
HMM_STATES = 3
HMM_ITERATIONS = 100


def check(names: Sequence[str]) -> None:
    """Raise a ValueError naming unknown baselines, or ``logistic`` without scikit-learn."""
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; known: {list(NAMES)}")
    if "logistic" in names:
        import importlib.util

        if importlib.util.find_spec("sklearn") is None:
            raise ValueError("baseline 'logistic' needs scikit-learn: pip install 'grasp-hbm[baselines]'")


def answers(name: str, study, data: Mapping, mask: np.ndarray, evidence: Mapping, query_mask: np.ndarray,
            key: jax.Array) -> tuple[np.ndarray, dict]:
    """``(joint answers (trials, time, |t1|, ...), notes)`` of baseline ``name`` for the trials
    of ``evidence``, learnt from the training ``data`` (codes of every observed variable, as
    :func:`hbm.pipeline.training_data` gives) and its sample ``mask``. ``notes`` says what a
    reader should know (EM convergence)."""
    net = study.network
    per_target, notes = [], {}
    for t, k in zip(study.targets, jax.random.split(key, len(study.targets))):
        used = (t,) + tuple(study.evidence)
        drop = tuple(n for n in net.names if n not in used)
        if name == "naive_bayes":
            p = _naive_bayes(net, t, drop, data, mask, evidence, query_mask)
        elif name == "class_hmm":
            p, converged = _class_hmm(net, t, drop, data, mask, evidence, query_mask, k)
            notes.setdefault("em_converged", {})[t] = converged
        elif name == "logistic":
            p = _logistic(study, t, data, mask, evidence, query_mask)
        else:
            raise ValueError(f"unknown baseline {name!r}; known: {list(NAMES)}")
        per_target.append(np.asarray(p, np.float64))
    joint = per_target[0]
    for p in per_target[1:]:  # (n, T, a) x (n, T, b) -> (n, T, a, b), and so on
        joint = joint[..., None] * p.reshape(p.shape[:2] + (1,) * (joint.ndim - 2) + p.shape[2:])
    return joint.astype(np.float32), notes


def _naive_bayes(net, target, drop, data, mask, evidence, query_mask):
    from hbm import infer, learn, networks

    nb = networks.naive_bayes(net, target, drop=drop)
    tables = learn.conjugate(nb, {n: data[n] for n in nb.names}, "uniform", mask=mask).mean()
    ev = {n: evidence[n] for n in nb.names if n in evidence}
    return infer.filter(nb, tables, ev, target, semantics="trial", mask=query_mask)


def _class_hmm(net, target, drop, data, mask, evidence, query_mask, key):
    from hbm import fit, infer, networks

    hidden = "H"
    while hidden in net.names:
        hidden += "_"
    hmm = networks.class_hmm(net, target, drop=drop, hidden_states=HMM_STATES, hidden=hidden)
    # Jeffreys pseudo-counts (0.5 < 1): EM's update is then the posterior mean, never a zero
    # entry that would make a held-out grasp impossible
    em = fit.em(hmm, {n: data[n] for n in hmm.names if n != hidden}, key, "jeffreys", latent=(hidden,),
                n_iter=HMM_ITERATIONS, mask=mask)
    ev = {n: evidence[n] for n in hmm.names if n in evidence}
    return infer.filter(hmm, em.tables, ev, target, mask=query_mask), bool(em.converged)


def _histograms(study, codes: Mapping, mask: np.ndarray) -> np.ndarray:
    """``(trials, time, features)``: each grasp's level proportions over its valid samples so
    far (sample-level evidence) and one-hot trial-level evidence."""
    net = study.network
    m = np.asarray(mask, np.float64)
    seen = np.maximum(np.cumsum(m, axis=1), 1.0)[..., None]
    parts = []
    for n in study.evidence:
        k = net[n].card
        x = np.asarray(codes[n])
        if net.plate(n) == "sample":
            onehot = np.eye(k)[np.clip(x, 0, k - 1)] * m[..., None]
            parts.append(np.cumsum(onehot, axis=1) / seen)
        else:
            parts.append(np.repeat(np.eye(k)[x][:, None], m.shape[1], axis=1))
    return np.concatenate(parts, axis=-1)


def _logistic(study, target, data, mask, evidence, query_mask):
    from sklearn.linear_model import LogisticRegression

    from hbm.pipeline import last_valid

    k = study.network[target].card
    h_train = _histograms(study, data, mask)
    last = last_valid(mask)
    x = h_train[np.arange(len(last)), last]
    y = np.asarray(data[target])
    h = _histograms(study, evidence, query_mask)
    n, t, f = h.shape
    out = np.zeros((n, t, k))
    classes = np.unique(y)
    if classes.size == 1:  # one class in training: it is certain
        out[..., classes[0]] = 1.0
        return out
    model = LogisticRegression(max_iter=2000).fit(x, y)
    out[..., model.classes_] = model.predict_proba(h.reshape(n * t, f)).reshape(n, t, -1)
    return out


__all__ = ["NAMES", "answers", "check"]
