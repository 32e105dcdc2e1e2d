"""Feature extraction over a dataset larger than memory (issue 12, item 6).

:func:`fit` fits a study's discretiser on the trials of a :class:`features.data.Store` chunk
by chunk and gives the discretiser that :func:`features.spec.fit` gives on the same trials in
memory; :func:`feature_sets` then yields each chunk's discrete features. Memory is bounded by
the chunk, not the dataset, for every method but ``quantile``:

* ``range`` (the paper's), ``given``, ``codes``: one pass for each feature's minimum and maximum;
* ``otsu``: a second pass for its histogram over that range -- the very histogram
  :func:`numpy.histogram` makes of all samples, so the threshold is the same;
* ``robust``: the second pass counts samples in 4,096 bins over the range, a third keeps only
  the samples of the bins holding the order statistics each percentile interpolates, so the
  percentiles are exact (the interpolation is numpy's ``linear`` rule, written out: its last
  bit may differ from ``numpy.percentile``);
* ``quantile``: equal-count edges between *distinct* values need every value, so this method
  keeps one float per valid sample of the feature (much less than the raw streams, but growing
  with the data) -- documented rather than approximated.

Channel checks and the "every sample in one level" warning of the in-memory fit look at all
samples at once; here the constant-feature warning is given, the others are not.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from features.data import DataError
from features.spec import (Discretiser, FeatureSpec, _warn, assemble, compute, fit_edges, multi_otsu_bins,
                           multi_otsu_of_histogram, otsu_of_histogram)

FINE_BINS = 4096


def _continuous(chunk, spec: FeatureSpec):
    from features.resample import resample

    return [compute(resample(tr, spec.rate), spec, chunk.rig) for tr in chunk]


def _valid_values(items, name: str) -> np.ndarray:
    return np.concatenate([c.values[name][c.valid[name]] for c in items]) if items else np.zeros(0)


def _bin(x: np.ndarray, lo: float, hi: float, bins: int) -> np.ndarray:
    if hi <= lo:
        return np.zeros(len(x), np.int64)
    return np.clip(((x - lo) * (bins / (hi - lo))).astype(np.int64), 0, bins - 1)


def _linear_percentile(before: float, after: float, gamma: float) -> float:
    """numpy's ``linear`` interpolation between two neighbouring order statistics."""
    d = after - before
    return after - d * (1 - gamma) if gamma >= 0.5 else before + d * gamma


def fit(store, spec: FeatureSpec, *, subjects=None, exclude=None, chunk: int = 256,
        progress=None) -> Discretiser:
    """The discretiser of ``spec`` fitted on the trials of ``store`` (of ``subjects``, less
    ``exclude``: the training trials), reading ``chunk`` trials at a time.

    Args:
        store: a :class:`features.data.Store`.
        progress: optional ``callable(str)`` told each pass's progress.
    """
    spec = spec.check(store.rig)
    feats = spec.features
    say = progress or (lambda msg: None)
    n_trials = len(store.indices(subjects, exclude))
    if n_trials == 0:
        raise ValueError("fitting a discretiser needs at least one training trial")

    def passes(what):
        done = 0
        for part in store.chunks(chunk, subjects, exclude):
            items = _continuous(part, spec)
            done += len(part)
            say(f"{what}: {done}/{n_trials} trials")
            yield items

    # pass 1: counts, minima, maxima (and every value of quantile features)
    n = {f.name: 0 for f in feats}
    lo = {f.name: np.inf for f in feats}
    hi = {f.name: -np.inf for f in feats}
    kept = {f.name: [] for f in feats if f.discretise.method == "quantile"}
    for items in passes("features, pass 1 (ranges)"):
        for f in feats:
            x = _valid_values(items, f.name)
            if x.size:
                n[f.name] += x.size
                lo[f.name], hi[f.name] = min(lo[f.name], float(x.min())), max(hi[f.name], float(x.max()))
            if f.name in kept:
                kept[f.name].append(x)
    for f in feats:
        if n[f.name] == 0 and not f.label:
            raise DataError(f"feature {f.name!r}: no valid training samples")
    # pass 2: histograms (otsu over the range; robust: fine counts to find the order statistics)
    hist = {}
    for f in feats:
        if n[f.name] and f.discretise.method == "otsu":
            d = f.discretise
            hist[f.name] = ("otsu", d.bins if d.levels == 2 else multi_otsu_bins(d.levels, d.bins))
        elif n[f.name] and f.discretise.method == "robust":
            hist[f.name] = ("fine", FINE_BINS)
    counts = {k: np.zeros(b, np.int64) for k, (_, b) in hist.items()}
    if hist:
        for items in passes("features, pass 2 (histograms)"):
            for name, (kind, bins) in hist.items():
                x = _valid_values(items, name)
                if kind == "otsu":
                    counts[name] += np.histogram(x, bins=bins, range=(lo[name], hi[name]))[0]
                else:
                    counts[name] += np.bincount(_bin(x, lo[name], hi[name], bins), minlength=bins)
    # pass 3 (robust): the samples of the bins that hold the needed order statistics
    wanted = {}
    for f in feats:
        if f.name in hist and hist[f.name][0] == "fine":
            total = n[f.name]
            cum = np.cumsum(counts[f.name])
            ranks = []  # (lower rank, upper rank, weight) per percentile, in order
            for q in f.discretise.percentiles:
                q = np.float64(q) / 100
                vi = total * q + (1 + q * (1 - 1 - 1)) - 1   # numpy's virtual index, method "linear"
                below = int(np.floor(vi))
                lo_r, hi_r = min(max(below, 0), total - 1), min(max(below + 1, 0), total - 1)
                ranks.append((lo_r, hi_r, float(vi - below)))
            need = {r for lo_r, hi_r, _ in ranks for r in (lo_r, hi_r)}
            bins = {r: int(np.searchsorted(cum, r, side="right")) for r in need}
            wanted[f.name] = (ranks, bins, cum)
    picked = {name: {b: [] for b in set(w[1].values())} for name, w in wanted.items()}
    if wanted:
        for items in passes("features, pass 3 (percentiles)"):
            for name, (ranks, bins, cum) in wanted.items():
                x = _valid_values(items, name)
                idx = _bin(x, lo[name], hi[name], FINE_BINS)
                for b in picked[name]:
                    picked[name][b].append(x[idx == b])
    edges = {}
    for f in feats:
        d, name = f.discretise, f.name
        if n[name] == 0:
            edges[name] = fit_edges(np.zeros(0), d, name)
            continue
        if d.method in ("range", "given", "codes"):
            edges[name] = fit_edges(np.array([lo[name], hi[name]]), d, name)
        elif d.method == "quantile":
            edges[name] = fit_edges(np.concatenate(kept[name]), d, name)
        elif d.method == "otsu":
            # the bin edges np.histogram uses over [lo, hi] (widened by 0.5 each way if lo == hi)
            h, e = counts[name], np.histogram_bin_edges(np.array([lo[name], hi[name]]), bins=len(counts[name]))
            edges[name] = (otsu_of_histogram(h, e),) if d.levels == 2 else multi_otsu_of_histogram(h, e, d.levels)
        elif d.method == "robust":
            ranks, bins, cum = wanted[name]
            values = {}
            for r, b in bins.items():
                inside = np.sort(np.concatenate(picked[name][b]))
                values[r] = float(inside[r - (cum[b - 1] if b else 0)])
            p_lo, p_hi = (_linear_percentile(values[a], values[b], g) for a, b, g in ranks)
            L = d.levels
            edges[name] = tuple(p_lo + k * (p_hi - p_lo) / L for k in range(1, L))
        else:  # pragma: no cover - Discretise.check names the methods
            raise ValueError(f"feature {name!r}: unknown method {d.method!r}")
        if not f.label and lo[name] == hi[name]:
            _warn(name, f"constant in the training data (value {lo[name]:g}): it carries no information")
    return assemble(spec, edges)


def feature_sets(store, discretiser: Discretiser, *, subjects=None, exclude=None, chunk: int = 256) -> Iterator:
    """Each chunk's discrete features (:func:`features.spec.feature_set`) under a fitted
    ``discretiser``, in file order."""
    from features.spec import feature_set

    spec = discretiser.feature_spec().check(store.rig)
    for part in store.chunks(chunk, subjects, exclude):
        yield feature_set(_continuous(part, spec), discretiser, spec)


__all__ = ["fit", "feature_sets", "FINE_BINS"]
