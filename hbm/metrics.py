"""Scores of answers along grasps: accuracy, log loss, Brier score, calibration, time to decide.

Every function takes the answers after each sample, ``probs`` of shape ``(trials, time, |B|)``
(or ``(trials, |B|)`` for a single answer), and the true codes ``(trials,)``. The trial-level
answer is the one after the last sample (``probs[:, -1]``; :func:`hbm.infer.filter` holds the
last valid answer through masked or padded samples). Definitions, as in ``docs/metrics.md``:

* ``accuracy``: fraction of trials whose most probable state is the true one;
* ``log_loss``: mean ``-log p(true state)``, with ``p`` floored at ``EPS`` (so a confidently
  wrong answer costs ``-log EPS`` = 34.5 nats, not infinity);
* ``brier``: mean over trials of ``sum_k (p_k - [k = true])**2`` (0 best, 2 worst);
* ``ece``: expected calibration error of the top-state confidence over ``bins`` equal-width
  bins, ``sum_b n_b / N * |accuracy_b - confidence_b|``;
* ``time_to_decision``: the first time after which the top class no longer changes and its
  probability stays at or above ``threshold`` to the end of the trial (a trial that never
  settles has no decision time).

Intervals come from :func:`cluster_bootstrap`: subjects are resampled with all their trials,
because trials of one subject are not independent. (Resampling trials again inside each drawn
subject, as the first version did, counts the within-subject variance twice: the subject
resample already carries it.)
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

EPS = 1e-15


def final(probs: np.ndarray) -> np.ndarray:
    """The answer after the last sample: ``(trials, time, k) -> (trials, k)``."""
    p = np.asarray(probs)
    return p[:, -1] if p.ndim == 3 else p


def _check(p: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, np.float64)
    t = np.asarray(truth)
    if p.ndim != 2 or t.shape != (p.shape[0],):
        raise ValueError(f"expected answers (trials, states) and truth (trials,), got {p.shape} and {t.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.argwhere(~np.isfinite(p))[0][0])
        raise ValueError(f"answers of trial {bad} are not finite")
    if t.size and (t.min() < 0 or t.max() >= p.shape[1]):
        raise ValueError(f"true codes must be in [0, {p.shape[1]}), got {t.min()}..{t.max()}")
    return p, t.astype(int)


def accuracy(probs, truth) -> float:
    p, t = _check(final(probs), truth)
    return float(np.mean(p.argmax(-1) == t))


def log_loss(probs, truth) -> float:
    p, t = _check(final(probs), truth)
    return float(-np.mean(np.log(np.clip(p[np.arange(len(t)), t], EPS, 1.0)))) + 0.0  # never -0.0


def brier(probs, truth) -> float:
    p, t = _check(final(probs), truth)
    onehot = np.eye(p.shape[1])[t]
    return float(np.mean(np.sum((p - onehot) ** 2, axis=-1)))


def reliability(probs, truth, bins: int = 10) -> dict:
    """Per confidence bin (equal width on [0, 1]): ``count``, mean ``confidence``, ``accuracy``
    (NaN-free: empty bins have count 0 and confidence/accuracy of the bin centre / 0)."""
    p, t = _check(final(probs), truth)
    conf = p.max(-1)
    hit = (p.argmax(-1) == t).astype(float)
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(conf, edges[1:-1], right=True), 0, bins - 1)
    count = np.bincount(idx, minlength=bins)
    sum_c = np.bincount(idx, weights=conf, minlength=bins)
    sum_h = np.bincount(idx, weights=hit, minlength=bins)
    centre = (edges[:-1] + edges[1:]) / 2
    nz = count > 0
    return {"edges": edges.tolist(), "count": count.tolist(),
            "confidence": np.where(nz, sum_c / np.maximum(count, 1), centre).tolist(),
            "accuracy": np.where(nz, sum_h / np.maximum(count, 1), 0.0).tolist()}


def ece(probs, truth, bins: int = 10) -> float:
    r = reliability(probs, truth, bins)
    count = np.asarray(r["count"], float)
    if count.sum() == 0:
        raise ValueError("ece of zero trials")
    gap = np.abs(np.asarray(r["accuracy"]) - np.asarray(r["confidence"]))
    return float(np.sum(count / count.sum() * gap))


def ece_debiased(probs, truth, bins: int = 10) -> float:
    """The top-label calibration error with the binning bias removed (the debiased L2 estimator
    of Kumar, Liang and Ma 2019): ``sqrt(max(0, sum_b n_b/N [(acc_b - conf_b)^2 -
    acc_b (1 - acc_b) / (n_b - 1)]))``. The plain ECE of a perfectly calibrated model is
    positive -- each bin's accuracy is a noisy mean -- and the more so the fewer trials per bin;
    subtracting each bin's sampling variance removes that bias from the squared error, so the
    estimate lies near zero for calibrated answers and inside its bootstrap interval. Bins with
    one trial carry no variance estimate and count with their squared gap alone."""
    r = reliability(probs, truth, bins)
    n = np.asarray(r["count"], float)
    if n.sum() == 0:
        raise ValueError("ece of zero trials")
    acc, conf = np.asarray(r["accuracy"]), np.asarray(r["confidence"])
    var = np.where(n > 1, acc * (1 - acc) / np.maximum(n - 1, 1), 0.0)
    sq = float(np.sum(n / n.sum() * ((acc - conf) ** 2 - var)))
    return float(np.sqrt(max(sq, 0.0)))


def decisions(probs, times, threshold: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Per trial, the decision and when it was made: the first sample after which the top class
    no longer changes and its probability stays at or above ``threshold`` to the end. Returns
    ``(time, class)``: NaN and -1 where the answer never settles. A switch of the top class
    between two confident answers (0 at 0.95, then 1 at 0.95) restarts the clock.

    ``probs (trials, time, k)``, ``times (trials, time)`` in seconds (NaN in padding, whose
    answers are held and so never change the result)."""
    p = np.asarray(probs)
    tm = np.asarray(times, np.float64)
    if p.ndim != 3 or tm.shape != p.shape[:2]:
        raise ValueError(f"expected probs (trials, time, k) and times (trials, time), got {p.shape}, {tm.shape}")
    n = len(p)
    if p.shape[1] == 0:
        return np.full(n, np.nan), np.full(n, -1)
    top = p.argmax(-1)
    last = top[:, -1:]
    ok = (p.max(-1) >= threshold) & (top == last)
    # holds from index j on: suffix-all along time
    stays = np.flip(np.logical_and.accumulate(np.flip(ok, axis=1), axis=1), axis=1)
    first = np.argmax(stays, axis=1)
    decided = stays[np.arange(n), first]
    t = tm[np.arange(n), first]
    decided &= np.isfinite(t)
    return np.where(decided, t, np.nan), np.where(decided, last[:, 0], -1)


def decision_times(probs, times, threshold: float = 0.9) -> np.ndarray:
    """The times of :func:`decisions` (NaN where the answer never settles)."""
    return decisions(probs, times, threshold)[0]


def time_to_decision(probs, times, threshold: float = 0.9, truth=None) -> dict:
    """``median_s`` and ``mean_s`` over the trials that settle, and the ``decided`` fraction
    (:func:`decisions`). With ``truth``, also ``correct_median_s``: the median time to a
    *correct* decision over the trials whose settled class is the true one, and their fraction
    ``correct_fraction`` of all trials. With no trial settling the times are ``None`` (JSON
    null), never NaN."""
    d, cls = decisions(probs, times, threshold)
    ok = np.isfinite(d)
    out = {"median_s": float(np.median(d[ok])) if ok.any() else None,
           "mean_s": float(np.mean(d[ok])) if ok.any() else None,
           "decided": float(ok.mean()) if len(d) else 0.0, "threshold": threshold}
    if truth is not None:
        right = ok & (cls == np.asarray(truth))
        out["correct_median_s"] = float(np.median(d[right])) if right.any() else None
        out["correct_fraction"] = float(right.mean()) if len(d) else 0.0
    return out


def cluster_bootstrap(subjects: Sequence, rng: np.random.Generator, n_boot: int = 1000):
    """Index arrays of ``n_boot`` cluster bootstrap resamples: subjects drawn with replacement,
    each with all its trials."""
    subjects = np.asarray(subjects)
    groups = [np.flatnonzero(subjects == s) for s in sorted(set(subjects.tolist()))]
    for _ in range(n_boot):
        pick = rng.integers(0, len(groups), len(groups))
        yield np.concatenate([groups[g] for g in pick])


def cluster_counts(subjects: Sequence, rng: np.random.Generator, n_boot: int = 1000) -> np.ndarray:
    """The resamples of :func:`cluster_bootstrap` -- the same draws of ``rng``, so the same
    resamples -- as how often each subject (sorted) is drawn: ``(n_boot, subjects)`` int64.
    Every score of :func:`bootstrap_scores` is a ratio of sums over trials, so a resample's score
    is its counts times the subjects' sums: no trial array is built per resample."""
    subjects = np.asarray(subjects)
    g = len(set(subjects.tolist()))
    return np.stack([np.bincount(rng.integers(0, g, g), minlength=g) for _ in range(n_boot)]) if n_boot else \
        np.zeros((0, g), np.int64)


def bootstrap_scores(probs, truth, subjects, counts: np.ndarray, bins: int = 10) -> dict:
    """:func:`accuracy`, :func:`log_loss`, :func:`ece` and :func:`ece_debiased` of every
    resample ``counts`` (:func:`cluster_counts`), ``(n_boot,)`` each: equal to each function on
    the resample's trials (:func:`cluster_bootstrap`) up to the order of float64 sums
    (``tests/test_metrics.py``): the four scores of 288 trials over 1,000 resamples in 8 ms,
    against 0.23 s on the resamples' trial arrays."""
    p, t = _check(final(probs), truth)
    subjects = np.asarray(subjects)
    if subjects.shape != t.shape:
        raise ValueError(f"subjects {subjects.shape} do not match the answers' trials {t.shape}")
    names = sorted(set(subjects.tolist()))
    counts = np.asarray(counts, np.float64)
    if counts.ndim != 2 or counts.shape[1] != len(names):
        raise ValueError(f"counts must be (resamples, {len(names)} subjects), got {counts.shape}")
    g = np.searchsorted(np.array(names, dtype=subjects.dtype), subjects)   # each trial's subject
    conf = p.max(-1)
    hit = (p.argmax(-1) == t).astype(np.float64)
    loss = -np.log(np.clip(p[np.arange(len(t)), t], EPS, 1.0))
    edges = np.linspace(0.0, 1.0, bins + 1)
    b = np.clip(np.digitize(conf, edges[1:-1], right=True), 0, bins - 1)
    per = np.zeros((len(names), 3 + 3 * bins))          # per subject: trials, hits, loss; per bin n, conf, hits
    np.add.at(per, (g, 0), 1.0)
    np.add.at(per, (g, 1), hit)
    np.add.at(per, (g, 2), loss)
    np.add.at(per, (g, 3 + b), 1.0)
    np.add.at(per, (g, 3 + bins + b), conf)
    np.add.at(per, (g, 3 + 2 * bins + b), hit)
    s = counts @ per                                                        # (n_boot, ...)
    n = s[:, 0]
    cnt, sum_c, sum_h = s[:, 3:3 + bins], s[:, 3 + bins:3 + 2 * bins], s[:, 3 + 2 * bins:]
    nz = cnt > 0
    centre = (edges[:-1] + edges[1:]) / 2
    acc_b = np.where(nz, sum_h / np.maximum(cnt, 1), 0.0)
    conf_b = np.where(nz, sum_c / np.maximum(cnt, 1), centre)
    share = cnt / n[:, None]
    var = np.where(cnt > 1, acc_b * (1 - acc_b) / np.maximum(cnt - 1, 1), 0.0)
    sq = np.sum(share * ((acc_b - conf_b) ** 2 - var), axis=1)
    return {"accuracy": s[:, 1] / n, "log_loss": s[:, 2] / n + 0.0,
            "ece": np.sum(share * np.abs(acc_b - conf_b), axis=1), "ece_debiased": np.sqrt(np.maximum(sq, 0.0))}


def interval(stat: Callable[[np.ndarray], float], subjects, rng: np.random.Generator, n_boot: int = 1000,
             prob: float = 0.9) -> list:
    """Central ``prob`` bootstrap interval of ``stat(indices)`` (see :func:`cluster_bootstrap`)."""
    vals = np.array([stat(idx) for idx in cluster_bootstrap(subjects, rng, n_boot)])
    lo, hi = np.quantile(vals, [(1 - prob) / 2, 1 - (1 - prob) / 2])
    return [float(lo), float(hi)]


__all__ = ["accuracy", "log_loss", "brier", "ece", "ece_debiased", "reliability", "decisions", "decision_times", "time_to_decision",
           "cluster_bootstrap", "cluster_counts", "bootstrap_scores", "interval", "final", "EPS"]
