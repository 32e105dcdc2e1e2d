"""Features as data: which stream, which channels, which reduction, which discretiser.

A :class:`Feature` declares one variable of the network that is measured per sample:

* ``source``: a stream of the rig; ``channels``: channel and/or group names (regions, fingers),
  default all;
* ``reduction``: ``mean`` / ``max`` / ``min`` over the channels, ``channel`` (exactly one),
  ``norm`` (Euclidean norm) or ``speed`` (norm of the Savitzky-Golay derivative of a 3-D
  position, m/s);
* ``smoothing``: a centred moving average over that many grid samples (1 = none); for ``speed``
  the Savitzky-Golay window (with ``polyorder``). Or ``smoothing_s``: the same window in seconds,
  turned into samples at the spec's rate (:func:`window_samples`), so the smoothing spans the same
  time whatever the rate;
* ``discretise``: a :class:`Discretise` -- the method and number of levels (any >= 2), from
  which the state labels follow unless given.

With ``label = true`` the feature is a per-sample *training label* read from a stream (the
paper's power level P from the ``power`` stream): it is coded like a feature, kept out of the
evidence mask and never used as evidence.

A :class:`FeatureSpec` is the features of a study plus the common grid rate. Only declared
features are computed. :func:`paper_features` is the paper's F1..F3 (mean pressure of the index
finger's distal, middle, proximal regions), X (mean index flexion), V (hand speed, slow/fast at
Otsu's threshold) and the power label P.

Discretisers (fitted on training trials only, :func:`fit`):

=============  =================================================================================
``range``      equal-width levels over the training range (the paper's choice)
``robust``     equal-width levels over the ``percentiles`` of the training data, so one outlier
               cannot stretch the levels (values outside go to the end levels)
``quantile``   equal-count levels with distinct edges between distinct values; with too many
               tied values fewer edges are possible, and a warning says so
``otsu``       Otsu's threshold(s) maximising the between-class variance (2 to 4 levels)
``given``      the ``edges`` as declared
``codes``      the values are integer codes already (a label stream); others are an error
=============  =================================================================================

Warnings (:class:`FeatureWarning`) name the feature and the reason: a constant channel, every
training sample in one level, a channel pinned at a rail (its maximum held by >= 10% of the
samples, or a declared limit of the sensor reached), a channel moving against the others of its
feature (an inverted scale).
"""

from __future__ import annotations

import itertools
import numbers
import json
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from features.data import DataError
from features.rig import Rig

METHODS = ("range", "robust", "quantile", "otsu", "given", "codes")
REDUCTIONS = ("mean", "max", "min", "channel", "norm", "speed")
DEFAULT_RATE = 30.0
#: fraction of samples at a channel's maximum from which it counts as pinned at a rail
RAIL_FRACTION = 0.10


class FeatureWarning(UserWarning):
    """A feature whose training data look wrong (constant, saturated, inverted, one level)."""


def default_states(levels: int) -> tuple[str, ...]:
    """State labels that follow from the number of levels."""
    named = {2: ("low", "high"), 3: ("low", "medium", "high"), 4: ("low", "medium_low", "medium_high", "high"),
             5: ("very_low", "low", "medium", "high", "very_high")}
    return named.get(levels, tuple(f"level{k}" for k in range(levels)))


@dataclass(frozen=True)
class Discretise:
    """How a continuous feature becomes level codes.

    Attributes:
        method: one of :data:`METHODS`.
        levels: number of levels, >= 2.
        states: state labels, low to high (default :func:`default_states`).
        edges: for ``given``: ``levels - 1`` increasing edges.
        percentiles: for ``robust``: the range, e.g. ``(1, 99)``.
        bins: histogram bins for ``otsu``.
    """

    method: str = "range"
    levels: int = 3
    states: tuple[str, ...] | None = None
    edges: tuple[float, ...] | None = None
    percentiles: tuple[float, float] = (1.0, 99.0)
    bins: int = 256

    def __post_init__(self):
        if self.states is not None:
            object.__setattr__(self, "states", tuple(str(s) for s in self.states))
        if self.edges is not None:
            object.__setattr__(self, "edges", tuple(float(e) for e in self.edges))
        object.__setattr__(self, "percentiles", tuple(float(p) for p in self.percentiles))

    def check(self, where: str) -> None:
        if self.method not in METHODS:
            raise ValueError(f"{where}: discretiser method must be one of {METHODS}, got {self.method!r}")
        if isinstance(self.levels, bool) or not isinstance(self.levels, int) or self.levels < 2:
            raise ValueError(f"{where}: levels must be an integer >= 2, got {self.levels!r}")
        if len(self.state_labels) != self.levels:
            raise ValueError(f"{where}: {len(self.state_labels)} state labels {self.state_labels} for "
                             f"{self.levels} levels")
        if len(set(self.state_labels)) != self.levels:
            raise ValueError(f"{where}: duplicate state labels {self.state_labels}")
        if self.method == "given":
            e = self.edges
            if e is None or len(e) != self.levels - 1:
                raise ValueError(f"{where}: method 'given' needs {self.levels - 1} edges, got {e!r}")
            if not all(np.isfinite(e)) or any(b <= a for a, b in zip(e, e[1:])):
                raise ValueError(f"{where}: edges must be finite and increasing, got {e}")
        elif self.edges is not None:
            raise ValueError(f"{where}: edges are only for method 'given' (method is {self.method!r})")
        lo, hi = self.percentiles
        if self.method == "robust" and not 0 <= lo < hi <= 100:
            raise ValueError(f"{where}: percentiles must satisfy 0 <= low < high <= 100, got {self.percentiles}")
        if self.method == "otsu" and not 2 <= self.levels <= 4:
            raise ValueError(f"{where}: method 'otsu' supports 2 to 4 levels, got {self.levels}")

    @property
    def state_labels(self) -> tuple[str, ...]:
        return self.states if self.states is not None else default_states(self.levels)


@dataclass(frozen=True)
class Feature:
    """One per-sample variable computed from a stream (see the module docstring)."""

    name: str
    source: str
    channels: tuple[str, ...] | None = None
    reduction: str = "mean"
    smoothing: int = 1
    polyorder: int = 2
    discretise: Discretise = field(default_factory=Discretise)
    label: bool = False
    doc: str = ""
    #: the window in seconds, if declared so: :class:`FeatureSpec` sets ``smoothing`` from it
    smoothing_s: float | None = None
    #: set by :class:`FeatureSpec` once ``smoothing`` is the window of ``smoothing_s`` at its rate
    _resolved: bool = field(default=False, repr=False, compare=False)

    def __post_init__(self):
        if self.smoothing_s is not None:
            ok = (isinstance(self.smoothing_s, numbers.Real) and not isinstance(self.smoothing_s, bool)
                  and np.isfinite(self.smoothing_s) and self.smoothing_s > 0)
            if not ok:
                raise ValueError(f"feature {self.name!r}: smoothing_s must be a number of seconds > 0, "
                                 f"got {self.smoothing_s!r}")
            object.__setattr__(self, "smoothing_s", float(self.smoothing_s))
            if self.smoothing != 1 and not self._resolved:
                raise ValueError(f"feature {self.name!r}: give smoothing (samples) or smoothing_s (seconds), "
                                 f"not both")
        if isinstance(self.channels, str):
            object.__setattr__(self, "channels", (self.channels,))
        elif self.channels is not None:
            object.__setattr__(self, "channels", tuple(str(c) for c in self.channels))

    @property
    def states(self) -> tuple[str, ...]:
        return self.discretise.state_labels

    def check(self, rig: Rig | None = None) -> None:
        where = f"feature {self.name!r}"
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"{where}: name must be an identifier (it is a network variable)")
        if self.reduction not in REDUCTIONS:
            raise ValueError(f"{where}: reduction must be one of {REDUCTIONS}, got {self.reduction!r}")
        # with smoothing_s the samples follow from a FeatureSpec's rate (and are checked there)
        if self.smoothing_s is None or self._resolved:
            if isinstance(self.smoothing, bool) or not isinstance(self.smoothing, int) or self.smoothing < 1:
                raise ValueError(f"{where}: smoothing must be an integer >= 1 (samples), got {self.smoothing!r}")
            if self.reduction == "speed":
                if self.smoothing % 2 == 0 or self.smoothing <= self.polyorder:
                    raise ValueError(f"{where}: the speed's Savitzky-Golay window (smoothing) must be odd and > "
                                     f"polyorder {self.polyorder}, got {self.smoothing}")
            elif self.smoothing > 1 and self.smoothing % 2 == 0:
                raise ValueError(f"{where}: smoothing window must be odd (centred), got {self.smoothing}")
        self.discretise.check(where)
        if self.label and self.discretise.method != "codes":
            raise ValueError(f"{where}: a label feature is read as integer codes (discretise method 'codes')")
        if rig is not None:
            if self.source not in rig:
                raise ValueError(f"{where}: source stream {self.source!r} is not in the rig; its streams are "
                                 f"{rig.streams}")
            idx = rig[self.source].select(self.channels)
            if self.reduction == "channel" and len(idx) != 1:
                raise ValueError(f"{where}: reduction 'channel' needs exactly one channel, got {len(idx)}")
            if self.reduction == "speed" and len(idx) != 3:
                raise ValueError(f"{where}: reduction 'speed' needs the 3 channels of a position, got {len(idx)}")

    def to_dict(self) -> dict:
        d = {"source": self.source, "reduction": self.reduction,
             **({"smoothing": self.smoothing} if self.smoothing_s is None else {"smoothing_s": self.smoothing_s}),
             "method": self.discretise.method, "levels": self.discretise.levels,
             "states": list(self.states)}
        if self.channels is not None:
            d["channels"] = list(self.channels)
        if self.reduction == "speed":
            d["polyorder"] = self.polyorder
        if self.discretise.edges is not None:
            d["edges"] = list(self.discretise.edges)
        if self.discretise.method == "robust":
            d["percentiles"] = list(self.discretise.percentiles)
        if self.discretise.method == "otsu":
            d["bins"] = self.discretise.bins
        if self.label:
            d["label"] = True
        if self.doc:
            d["doc"] = self.doc
        return d

    @classmethod
    def from_dict(cls, name: str, d: Mapping) -> "Feature":
        where = f"feature {name!r}"
        if not isinstance(d, Mapping):
            raise ValueError(f"{where}: expected a table of settings, got {type(d).__name__}")
        known = {"source", "channels", "reduction", "smoothing", "smoothing_s", "polyorder", "method", "levels",
                 "states", "edges", "percentiles", "bins", "label", "doc"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{where}: unknown setting(s) {unknown}; known: {sorted(known)}")
        if "source" not in d:
            raise ValueError(f"{where}: needs 'source' (a stream of the rig)")
        if "smoothing" in d and "smoothing_s" in d:
            raise ValueError(f"{where}: give 'smoothing' (samples) or 'smoothing_s' (seconds), not both")
        states = d.get("states")
        levels = d.get("levels", len(states) if states is not None else 3)
        disc = Discretise(d.get("method", "range"), levels, tuple(states) if states is not None else None,
                          tuple(d["edges"]) if d.get("edges") is not None else None,
                          tuple(d.get("percentiles", (1.0, 99.0))), int(d.get("bins", 256)))
        return cls(name, str(d["source"]), d.get("channels"), d.get("reduction", "mean"), d.get("smoothing", 1),
                   int(d.get("polyorder", 2)), disc, bool(d.get("label", False)), str(d.get("doc", "")),
                   d.get("smoothing_s"))


@dataclass(frozen=True)
class FeatureSpec:
    """The features of a study and the common grid they are computed on."""

    features: tuple[Feature, ...]
    rate: float = DEFAULT_RATE

    def __post_init__(self):
        object.__setattr__(self, "features", tuple(self.features))
        names = [f.name for f in self.features]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"features: duplicate names {dup}")
        if not self.features:
            raise ValueError("features: none declared")
        if not (isinstance(self.rate, (int, float)) and self.rate > 0 and np.isfinite(self.rate)):
            raise ValueError(f"features: rate must be a positive number of Hz, got {self.rate!r}")
        resolved = []
        for f in self.features:
            if f.smoothing_s is not None:
                try:
                    w = window_samples(self.rate, f.smoothing_s, f.polyorder if f.reduction == "speed" else None)
                except ValueError as e:
                    raise ValueError(f"feature {f.name!r}: smoothing_s = {f.smoothing_s:g} s at {self.rate:g} Hz: "
                                     f"{e}") from None
                f = replace(f, smoothing=w, _resolved=True)
            resolved.append(f)
        object.__setattr__(self, "features", tuple(resolved))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    @property
    def evidence(self) -> tuple[str, ...]:
        """Names of the features that are evidence (not training labels)."""
        return tuple(f.name for f in self.features if not f.label)

    def __getitem__(self, name: str) -> Feature:
        for f in self.features:
            if f.name == name:
                return f
        raise KeyError(f"no feature {name!r}; features are {self.names}")

    def check(self, rig: Rig | None = None) -> "FeatureSpec":
        for f in self.features:
            f.check(rig)
        return self

    def to_dict(self) -> dict:
        return {"rate": self.rate, "features": {f.name: f.to_dict() for f in self.features}}

    @classmethod
    def from_dict(cls, d: Mapping) -> "FeatureSpec":
        if not isinstance(d, Mapping) or not isinstance(d.get("features"), Mapping):
            raise ValueError("features: expected a table with 'features' (variable name -> settings)")
        return cls(tuple(Feature.from_dict(n, f) for n, f in d["features"].items()), float(d.get("rate", DEFAULT_RATE)))


#: The span of the hand speed's Savitzky-Golay window (s): 9 samples at the paper's 30 Hz.
SPEED_WINDOW_S = 0.3


def window_samples(rate: float, seconds: float, polyorder: int | None = None) -> int:
    """A centred window (samples, odd) spanning about ``seconds`` at ``rate`` Hz: ``seconds *
    rate`` rounded to an integer (half to even), at least 1 -- at least ``polyorder + 1`` for a
    Savitzky-Golay window (:func:`speed_window`) -- then up to the next odd number."""
    if not (np.isfinite(rate) and np.isfinite(seconds) and rate > 0 and seconds > 0):
        raise ValueError(f"window of {seconds} s at {rate} Hz: rate and seconds must be finite and > 0")
    if seconds * rate > 1e9:
        raise ValueError(f"a window of {seconds:g} s at {rate:g} Hz is over 1e9 samples, longer than any recording")
    n = max(int(round(seconds * rate)), 1 if polyorder is None else polyorder + 1)
    return n if n % 2 else n + 1


def speed_window(rate: float, seconds: float = SPEED_WINDOW_S, polyorder: int = 2) -> int:
    """The Savitzky-Golay window (samples) spanning about ``seconds`` at ``rate`` Hz:
    ``seconds * rate`` rounded to an integer (half to even), at least ``polyorder + 1``, then up
    to the next odd number (25 Hz: 7.5 -> 8 -> 9 samples, 0.36 s). A window fixed in samples
    would span 0.09 s at 100 Hz and 0.9 s at 10 Hz; in seconds the smoothing (and the shortest
    velocity level it can follow) is about the same at every rate. A trial must be at least one
    window long (:func:`hand_speed` says so, naming it)."""
    return window_samples(rate, seconds, polyorder)


def paper_features(rate: float = DEFAULT_RATE, method: str = "range", speed_threshold: float | None = None,
                   window: int | None = None, polyorder: int = 2, tactile_layout=None,
                   glove_layout=None) -> FeatureSpec:
    """The paper's features (section 4.2) on the paper's rig.

    ``method`` is the force and flexure discretiser (``range``, the paper's, or any other);
    V is slow/fast at ``speed_threshold`` (m/s) or Otsu's threshold; ``window`` / ``polyorder``
    are the speed's Savitzky-Golay filter (``window=None``: :func:`speed_window` of ``rate``,
    0.3 s -- 9 samples at 30 Hz). The regions / finger come from the layouts'
    ``force_variables`` / ``flexure_variables`` (F1..F3 = index distal..proximal, X = index).
    """
    from features.layouts import cyberglove_22, tekscan_grip

    if window is None:
        window = speed_window(rate, polyorder=polyorder)

    tl, gl = tactile_layout or tekscan_grip(), glove_layout or cyberglove_22()
    levels = ("low", "medium", "high")
    feats = [Feature(var, "tactile", (region,), "mean", discretise=Discretise(method, 3, levels),
                     doc=f"mean pressure of the {region} region (kPa)") for var, region in tl.force_variables]
    feats += [Feature(var, "glove", (finger,), "mean", discretise=Discretise(method, 3, levels),
                      doc=f"mean flexion of the {finger} finger's joints (degrees)")
              for var, finger in gl.flexure_variables]
    speed = (Discretise("given", 2, ("slow", "fast"), (float(speed_threshold),)) if speed_threshold is not None
             else Discretise("otsu", 2, ("slow", "fast")))
    feats.append(Feature("V", "position", None, "speed", window, polyorder, speed, doc="hand speed (m/s)"))
    feats.append(Feature("P", "power", None, "channel", discretise=Discretise("codes", 2, ("light", "strong")),
                         label=True, doc="labelled power level"))
    return FeatureSpec(tuple(feats), float(rate))


# ------------------------------------------------------------------------------------------------
# Continuous values on the grid


@dataclass(frozen=True)
class Continuous:
    """Per-sample continuous features of one trial on its grid: name -> ``(m,)``, plus validity."""

    resampled: object       # features.resample.Resampled
    values: dict
    valid: dict


def moving_average(x: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """Centred mean over ``window`` samples of the valid values around each sample."""
    if window <= 1:
        return x
    k = np.ones(window)
    w = valid.astype(float)
    num = np.convolve(np.where(valid, x, 0.0), k, mode="same")
    den = np.convolve(w, k, mode="same")
    return np.where(den > 0, num / np.maximum(den, 1e-300), np.nan)


def hand_speed(position: np.ndarray, valid: np.ndarray, rate: float, window: int = 9, polyorder: int = 2,
               trial_id: str = "?", stream: str = "position", max_gap: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) of a ``(m, 3)`` position track from a Savitzky-Golay derivative.

    Invalid samples are bridged by linear interpolation. A speed sample is valid when its
    window holds at most ``max_gap`` invalid samples (default ``window // 2``, 4 at 30 Hz: more
    measured positions than interpolated ones) and every invalid run reaching into it is a gap
    inside the track, with valid samples on both sides. A camera that loses the hand for a few
    frames then costs no speed samples; a longer loss, losses that add up within a window, or
    one at the track's start or end (nothing to interpolate towards) invalidate every window
    they reach. ``max_gap=0``: every window must be wholly valid.

    Raises:
        DataError: fewer samples than the window, naming the trial and stream.
    """
    from scipy.signal import savgol_filter

    if window % 2 == 0 or window <= polyorder:
        raise ValueError(f"window must be odd and > polyorder, got {window}, {polyorder}")
    if max_gap is None:
        max_gap = window // 2
    if max_gap < 0:
        raise ValueError(f"max_gap must be >= 0 samples, got {max_gap}")
    m = len(position)
    if m < window or valid.sum() < 2:
        raise DataError(f"trial {trial_id!r}, stream {stream!r}: {m} samples ({int(valid.sum())} valid) "
                        f"at {rate:g} Hz, shorter than the smoothing window of {window}")
    idx = np.arange(m)
    filled = np.empty_like(position)
    for c in range(position.shape[1]):
        filled[:, c] = np.interp(idx, idx[valid], position[valid, c])
    vel = savgol_filter(filled, window, polyorder, deriv=1, delta=1.0 / rate, axis=0, mode="interp")
    speed = np.linalg.norm(vel, axis=1)
    unbridged = _unbridged(valid, max_gap)
    half = window // 2
    lost = np.convolve((~valid).astype(float), np.ones(window), mode="same")   # interpolated, per window
    bad = (np.convolve(unbridged.astype(float), np.ones(window), mode="same") > 0) | (lost > max_gap)
    # the edge samples' windows are the first and last full ones
    bad[:half] |= np.any(unbridged[:window]) or (~valid[:window]).sum() > max_gap
    bad[-half:] |= np.any(unbridged[-window:]) or (~valid[-window:]).sum() > max_gap
    return speed, ~bad


def _unbridged(valid: np.ndarray, max_gap: int) -> np.ndarray:
    """The invalid samples that interpolation does not bridge: runs longer than ``max_gap``, and
    runs at either end of the track."""
    out = ~valid
    bad = np.flatnonzero(~valid)
    if bad.size == 0:
        return out
    breaks = np.flatnonzero(np.diff(bad) > 1)
    starts, ends = bad[np.r_[0, breaks + 1]], bad[np.r_[breaks, bad.size - 1]]
    for a, b in zip(starts, ends):
        if b - a + 1 <= max_gap and a > 0 and b < len(valid) - 1:
            out[a:b + 1] = False
    return out


def compute(resampled, spec: FeatureSpec, rig: Rig) -> Continuous:
    """The declared features of one resampled trial (streams it lacks give invalid samples for
    label features and an error for evidence)."""
    r = resampled
    m = len(r.time)
    values, valid = {}, {}
    for f in spec.features:
        if f.source not in r.values:
            if f.label:
                values[f.name], valid[f.name] = np.full(m, np.nan), np.zeros(m, bool)
                continue
            raise DataError(f"trial {r.trial.trial_id!r}: stream {f.source!r} is missing; feature {f.name!r} "
                            f"reads it")
        cols = rig[f.source].select(f.channels)
        x = r.values[f.source][:, cols]
        ok = r.valid[f.source].copy()
        if f.reduction == "speed":
            v, ok = hand_speed(x, ok, r.rate, f.smoothing, f.polyorder, r.trial.trial_id, f.source)
        else:
            v = {"mean": lambda a: a.mean(axis=1), "max": lambda a: a.max(axis=1), "min": lambda a: a.min(axis=1),
                 "channel": lambda a: a[:, 0], "norm": lambda a: np.linalg.norm(a, axis=1)}[f.reduction](x)
            v = moving_average(v, ok, f.smoothing)
        values[f.name], valid[f.name] = v, ok
    return Continuous(r, values, valid)


# ------------------------------------------------------------------------------------------------
# Discretisers


def _otsu(x: np.ndarray, bins: int = 256) -> float:
    """Threshold maximising the between-class variance of ``x`` (Otsu 1979)."""
    return otsu_of_histogram(*np.histogram(x, bins=bins))


def otsu_of_histogram(hist: np.ndarray, edges: np.ndarray) -> float:
    """:func:`_otsu` from the histogram counts and bin edges of the samples."""
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    s0 = np.cumsum(hist * centres)
    mu0 = s0 / np.maximum(w0, 1)
    mu1 = (s0[-1] - s0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(edges[1:][np.argmax(between)])


def multi_otsu_bins(levels: int, bins: int) -> int:
    """The histogram bins of :func:`_multi_otsu` for ``levels`` classes (an exhaustive search)."""
    return min(bins, {3: 128, 4: 48}[levels])


def _multi_otsu(x: np.ndarray, levels: int, bins: int) -> tuple[float, ...]:
    """Otsu's criterion for ``levels`` classes by exhaustive search over histogram bin edges."""
    return multi_otsu_of_histogram(*np.histogram(x, bins=multi_otsu_bins(levels, bins)), levels)


def multi_otsu_of_histogram(hist: np.ndarray, edges: np.ndarray, levels: int) -> tuple[float, ...]:
    """:func:`_multi_otsu` from the histogram counts and bin edges of the samples."""
    bins = len(hist)
    centres = (edges[:-1] + edges[1:]) / 2
    cw = np.r_[0, np.cumsum(hist)]
    cs = np.r_[0, np.cumsum(hist * centres)]
    best, arg = -1.0, None
    for cut in itertools.combinations(range(1, bins), levels - 1):
        b = (0, *cut, bins)
        total = 0.0
        for a, c in zip(b, b[1:]):
            w = cw[c] - cw[a]
            if w > 0:
                total += (cs[c] - cs[a]) ** 2 / w
        if total > best:
            best, arg = total, cut
    return tuple(float(edges[c]) for c in arg)


def _quantile_edges(x: np.ndarray, levels: int, name: str) -> tuple[float, ...]:
    """Equal-count edges placed between distinct values, so that tied values never straddle an
    edge and no edge sits at the minimum (which would leave the lowest level empty)."""
    u, c = np.unique(x, return_counts=True)
    if len(u) < 2:
        return ()
    below = np.cumsum(c)[:-1] / len(x)                 # fraction at or below u[j]
    mids = (u[:-1] + u[1:]) / 2
    chosen = []
    for k in range(1, levels):
        j = int(np.argmin(np.abs(below - k / levels)))
        if not chosen or mids[j] > chosen[-1]:
            chosen.append(float(mids[j]))
    if len(chosen) < levels - 1:
        warnings.warn(f"feature {name!r}: quantile edges tie (too many equal values); {len(chosen) + 1} levels "
                      f"instead of {levels} -- the top states are never observed", FeatureWarning, stacklevel=4)
    return tuple(chosen)


def fit_edges(x: np.ndarray, d: Discretise, name: str) -> tuple[float, ...]:
    """Level edges of one feature from its valid training values ``x``."""
    L = d.levels
    if d.method == "given":
        return tuple(d.edges)
    if d.method == "codes":
        return tuple(k - 0.5 for k in range(1, L))
    if d.method == "range":
        lo, hi = float(x.min()), float(x.max())
        return tuple(lo + k * (hi - lo) / L for k in range(1, L))
    if d.method == "robust":
        lo, hi = (float(v) for v in np.percentile(x, d.percentiles))
        return tuple(lo + k * (hi - lo) / L for k in range(1, L))
    if d.method == "quantile":
        return _quantile_edges(x, L, name)
    if d.method == "otsu":
        return (_otsu(x, d.bins),) if L == 2 else _multi_otsu(x, L, d.bins)
    raise ValueError(f"feature {name!r}: unknown method {d.method!r}")


@dataclass(frozen=True)
class Discretiser:
    """Fitted level edges per feature: ``edges[var]`` increasing; level = number of edges at or
    below the value. ``states[var]`` are the level labels. Carries the feature spec it was
    fitted for, so applying it recomputes exactly those features on the same grid."""

    edges: dict
    method: str = "range"
    rate: float = DEFAULT_RATE
    window: int = 9  # the speed window of files of the first version (no spec), whatever their rate
    polyorder: int = 2
    meta: dict = field(default_factory=dict)
    states: dict = field(default_factory=dict)
    spec: FeatureSpec | None = None

    def codes(self, var: str, x: np.ndarray) -> np.ndarray:
        return np.searchsorted(np.asarray(self.edges[var]), x, side="right").astype(np.int8)

    def feature_spec(self) -> FeatureSpec:
        """The spec this discretiser applies (the paper's, for files of the first version)."""
        if self.spec is not None:
            return self.spec
        return paper_features(self.rate, self.method, None, self.window, self.polyorder)

    def __eq__(self, other):
        return (isinstance(other, Discretiser) and self.to_dict() == other.to_dict())

    __hash__ = None

    def to_dict(self) -> dict:
        d = {"kind": "grasp-hbm-discretiser", "edges": {k: list(map(float, v)) for k, v in self.edges.items()},
             "method": self.method, "rate": self.rate, "window": self.window, "polyorder": self.polyorder,
             "meta": self.meta, "states": {k: list(v) for k, v in self.states.items()}}
        if self.spec is not None:
            d["spec"] = self.spec.to_dict()
        return d

    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def from_dict(cls, d: Mapping) -> "Discretiser":
        """Raises ``KeyError``/``TypeError``/``ValueError`` naming the field that is wrong."""
        if not isinstance(d, Mapping):
            raise TypeError(f"a discretiser is a JSON object, not {type(d).__name__}")
        for k in ("edges", "method", "rate", "window", "polyorder"):
            if k not in d:
                raise KeyError(f"field {k!r} is missing")
        if not isinstance(d["edges"], Mapping):
            raise TypeError(f"field 'edges' must map feature names to lists of numbers, not {type(d['edges']).__name__}")
        edges = {}
        for k, v in d["edges"].items():
            try:
                e = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"edges of {k!r}: {v!r} is not a list of numbers") from None
            if not all(np.isfinite(e)) or any(b < a for a, b in zip(e, e[1:])):
                raise ValueError(f"edges of {k!r}: {list(e)} must be finite and in increasing order")
            edges[k] = e
        spec = FeatureSpec.from_dict(d["spec"]) if d.get("spec") else None
        out = cls(edges, d["method"], float(d["rate"]), int(d["window"]), int(d["polyorder"]), dict(d.get("meta", {})),
                  {k: tuple(v) for k, v in d.get("states", {}).items()}, spec)
        missing = [f.name for f in out.feature_spec().features if f.name not in edges]
        if missing:
            raise ValueError(f"no edges for feature(s) {missing} (field 'edges')")
        return out

    @classmethod
    def load(cls, path: str | Path) -> "Discretiser":
        """From a discretiser JSON file, or from a features file (which carries the
        discretiser that made it)."""
        path = Path(path)
        with open(path, "rb") as fh:
            netcdf = fh.read(8) == b"\x89HDF\r\n\x1a\n"
        if netcdf:
            import h5py

            try:
                with h5py.File(path, "r") as h:
                    kind, text = h.attrs.get("kind"), h.attrs.get("discretiser")
            except OSError as e:
                raise DataError(f"{path}: not a readable NetCDF file ({e})") from None
            if kind is None or (kind.decode() if isinstance(kind, bytes) else kind) != "grasp-hbm-features":
                raise DataError(f"{path}: a NetCDF file but not a features file; a discretiser is a JSON file or "
                                f"the features file it made")
            if text is None:
                raise DataError(f"{path}: a features file of an earlier version, without its discretiser; pass the "
                                f"discretiser JSON written beside it")
            try:
                return cls.from_dict(json.loads(text))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise DataError(f"{path}: its discretiser attribute is unreadable ({e})") from None
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataError(f"{path}: not a discretiser file (not JSON text: {type(e).__name__})") from None
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{path}: not a discretiser file ({type(e).__name__}: {e})") from None


def _warn(name: str, msg: str) -> None:
    warnings.warn(f"feature {name!r}: {msg}", FeatureWarning, stacklevel=3)


def _check_channels(items: Sequence[Continuous], f: Feature, rig: Rig) -> None:
    """Warnings about the raw channels a feature reads, on the training grid samples."""
    sensor = rig[f.source]
    cols = sensor.select(f.channels)
    rows = [c.resampled.values[f.source][c.resampled.valid[f.source]][:, cols]
            for c in items if f.source in c.resampled.values]
    if not rows:
        return
    x = np.concatenate(rows)
    if len(x) < 2:
        return
    names = [str(sensor.channels[c]) for c in cols]
    ptp = np.ptp(x, axis=0)
    const = [n for n, p in zip(names, ptp) if p == 0]
    if const:
        _warn(f.name, f"channel(s) {const[:4]}{' ...' if len(const) > 4 else ''} of stream {f.source!r} are "
                      f"constant in the training data (a dead or disconnected sensor?)")
    live = ptp > 0
    top = x.max(axis=0)
    at_top = np.mean(x == top[None, :], axis=0)
    pinned = [n for n, a, ok in zip(names, at_top, live) if ok and a >= RAIL_FRACTION]
    if sensor.max_value is not None:
        pinned += [n for n, t in zip(names, top) if t >= sensor.max_value and n not in pinned]
    if pinned:
        _warn(f.name, f"channel(s) {pinned[:4]} of stream {f.source!r} sit at their maximum for a large share of "
                      f"the training samples (pinned at a rail: saturated?)")
    if f.reduction in ("mean", "max", "min", "norm") and live.sum() >= 2:
        # channels of one feature should move together: find the dominant direction (first
        # principal component of the correlations) and the channels that go against the majority
        z = x[:, live]
        z = (z - z.mean(0)) / z.std(0)
        c = np.corrcoef(z.T)
        score = z @ np.linalg.eigh(c)[1][:, -1]
        r = np.array([np.corrcoef(col, score)[0, 1] for col in z.T])
        names_live = [str(n) for n, ok in zip(names, live) if ok]
        majority = np.sign(np.sum(np.sign(r[np.abs(r) > 0.5])))
        if majority == 0 and np.any(np.abs(r) > 0.5):
            inv = [n for n, v in zip(names_live, r) if abs(v) > 0.5]
            _warn(f.name, f"channel(s) {inv[:4]} of stream {f.source!r} move against each other (one of them "
                          f"an inverted scale?)")
        else:
            inv = [n for n, v in zip(names_live, r) if v * majority < -0.5]
            if inv:
                _warn(f.name, f"channel(s) {inv[:4]} of stream {f.source!r} move against the other channels of "
                              f"the feature (an inverted scale?)")


def fit(items: Sequence[Continuous], spec: FeatureSpec, rig: Rig | None = None) -> Discretiser:
    """Fit every feature's edges on training trials' valid samples (warning about suspicious
    channels and features, see the module docstring)."""
    if not items:
        raise ValueError("fitting a discretiser needs at least one training trial")
    edges, states = {}, {}
    for f in spec.features:
        x = np.concatenate([c.values[f.name][c.valid[f.name]] for c in items])
        if x.size == 0:
            if f.label:
                edges[f.name], states[f.name] = fit_edges(x, f.discretise, f.name), f.states
                continue
            raise DataError(f"feature {f.name!r}: no valid training samples")
        if rig is not None and not f.label and f.source in rig:
            _check_channels(items, f, rig)
        e = fit_edges(x, f.discretise, f.name)
        if not f.label:
            if np.ptp(x) == 0:
                _warn(f.name, f"constant in the training data (value {float(x[0]):g}): it carries no information")
            else:
                used = np.unique(np.searchsorted(np.asarray(e), x, side="right"))
                if len(used) == 1:
                    _warn(f.name, f"every training sample falls in level {f.states[int(used[0])]!r} "
                                  f"(edges {[round(v, 4) for v in e]})")
        edges[f.name], states[f.name] = e, f.states
    return assemble(spec, edges)


def assemble(spec: FeatureSpec, edges: Mapping[str, tuple]) -> Discretiser:
    """The :class:`Discretiser` of ``spec`` with fitted ``edges`` per feature."""
    states = {f.name: f.states for f in spec.features}
    speed = [f for f in spec.features if f.reduction == "speed"]
    window = speed[0].smoothing if speed else 9
    polyorder = speed[0].polyorder if speed else 2
    methods = {f.discretise.method for f in spec.features if not f.label and f.reduction != "speed"}
    method = methods.pop() if len(methods) == 1 else "mixed"
    meta = {}
    if speed:
        meta["speed_threshold"] = "given" if speed[0].discretise.method == "given" else speed[0].discretise.method
    return Discretiser(edges, method, spec.rate, window, polyorder, meta, states, spec)


def codes_of(c: Continuous, f: Feature, disc: Discretiser) -> tuple[np.ndarray, np.ndarray]:
    """Level codes (0 where invalid) and validity of one feature of one trial."""
    ok = c.valid[f.name]
    x = c.values[f.name]
    if f.discretise.method == "codes":
        r = np.round(np.nan_to_num(x))
        bad = ok & ((np.abs(np.nan_to_num(x) - r) > 1e-6) | (r < 0) | (r >= f.discretise.levels))
        if bad.any():
            j = int(np.argmax(bad))
            raise DataError(f"trial {c.resampled.trial.trial_id!r}, stream {f.source!r}: label {f.name!r} is "
                            f"{float(x[j])!r} at grid sample {j} ({float(c.resampled.time[j]):.3f} s); it must be "
                            f"an integer code 0..{f.discretise.levels - 1} ({', '.join(f.states)})")
        return np.where(ok, r, 0).astype(np.int8), ok
    return np.where(ok, disc.codes(f.name, np.nan_to_num(x)), 0).astype(np.int8), ok


RESERVED = ("trial", "time", "mask", "t", "subject")


def feature_set(items: Sequence[Continuous], discretiser: Discretiser, spec: FeatureSpec | None = None):
    """Discrete features of several trials as an ``xarray.Dataset`` (dims ``trial``, ``time``).

    Variables: one int8 level code per feature (0 where invalid; attrs ``states`` and
    ``edges``), ``mask_<var>`` per feature, ``mask`` (valid in every *evidence* feature; label
    features are outside it), ``t`` (seconds from the trial's first grid sample, NaN in
    padding); coords ``trial``, ``subject`` and one per label of the trials (strings, ``""``
    where a trial lacks it). Trials are padded to the longest with ``mask = False``.
    """
    import xarray as xr

    spec = spec or discretiser.feature_spec()
    n = len(items)
    m = max(len(c.resampled.time) for c in items)
    data = {f.name: np.zeros((n, m), np.int8) for f in spec.features}
    masks = {f.name: np.zeros((n, m), bool) for f in spec.features}
    t = np.full((n, m), np.nan)
    for i, c in enumerate(items):
        k = len(c.resampled.time)
        t[i, :k] = c.resampled.time - c.resampled.time[0]
        for f in spec.features:
            data[f.name][i, :k], masks[f.name][i, :k] = codes_of(c, f, discretiser)
    ev = [f.name for f in spec.features if not f.label]
    mask = np.logical_and.reduce([masks[v] for v in ev]) if ev else np.zeros((n, m), bool)
    trials = [c.resampled.trial for c in items]
    label_names = sorted({k for tr in trials for k in tr.labels})
    clash = [k for k in label_names if k in RESERVED or k in data or k.startswith("mask_")]
    if clash:
        raise DataError(f"label(s) {clash} have the name of a feature or of a FeatureSet field {RESERVED}; "
                        f"rename the metadata column(s)")
    ds = xr.Dataset(
        {**{v: (("trial", "time"), data[v]) for v in data},
         **{f"mask_{v}": (("trial", "time"), masks[v]) for v in data},
         "mask": (("trial", "time"), mask), "t": (("trial", "time"), t)},
        coords={"trial": [tr.trial_id for tr in trials], "subject": ("trial", [tr.subject for tr in trials]),
                **{k: ("trial", [tr.labels.get(k, "") for tr in trials]) for k in label_names}},
    )
    for f in spec.features:
        ds[f.name].attrs["states"] = list(f.states)
        ds[f.name].attrs["edges"] = list(discretiser.edges[f.name])
        if f.label:
            ds[f.name].attrs["label"] = 1
    ds.attrs["rate_hz"] = spec.rate
    ds.attrs["kind"] = "grasp-hbm-features"
    ds.attrs["features"] = json.dumps(spec.to_dict())
    # the discretiser travels inside the file it made, so the two can never be mismatched
    ds.attrs["discretiser"] = json.dumps(discretiser.to_dict())
    return ds


def check_codes(fs, source: str = "features") -> None:
    """Every feature's codes are integers in ``0 .. len(states) - 1``: a float code (0.9 is
    not level 0), a NaN or one out of range is a :class:`DataError` naming feature, trial and
    sample -- codes are never truncated or wrapped."""
    ids = [str(t) for t in fs["trial"].values] if "trial" in fs.coords else None
    for name in fs.data_vars:
        states = fs[name].attrs.get("states")
        if states is None or name.startswith("mask"):
            continue
        a = np.asarray(fs[name].values)
        where = None
        if a.dtype.kind == "f":
            bad = ~np.isfinite(a)
            if bad.any():
                where, what = np.argwhere(bad)[0], "NaN"
            else:
                bad = a != np.round(a)
                if bad.any():
                    where = np.argwhere(bad)[0]
                    what = f"{float(a[tuple(where)])!r} (not an integer code)"
        elif a.dtype.kind not in "iu":
            raise DataError(f"{source}: feature {name!r} holds {a.dtype} values, not integer level codes")
        if where is None:
            bad = (a < 0) | (a >= len(states))
            if bad.any():
                where = np.argwhere(bad)[0]
                what = f"{int(a[tuple(where)])} (states are 0..{len(states) - 1}: {list(states)})"
        if where is not None:
            at = f"trial {ids[where[0]]!r}" if ids is not None and len(where) else "index"
            rest = f", sample {int(where[1])}" if len(where) > 1 else ""
            raise DataError(f"{source}: feature {name!r}, {at}{rest}: code {what}")


def extract(dataset, spec: FeatureSpec | None = None, discretiser: Discretiser | None = None):
    """Raw trials -> ``(FeatureSet, discretiser)`` for ``spec`` (default: the discretiser's, or
    the paper's). With ``discretiser=None`` it is fitted on ``dataset`` (use this on training
    trials only); otherwise it is applied unchanged, with its own grid and features."""
    from features.resample import resample

    if discretiser is not None:
        spec = discretiser.feature_spec()
    spec = (spec or paper_features()).check(dataset.rig)
    items = [compute(resample(tr, spec.rate), spec, dataset.rig) for tr in dataset]
    if discretiser is None:
        discretiser = fit(items, spec, dataset.rig)
    return feature_set(items, discretiser, spec), discretiser


def continuous(dataset, spec: FeatureSpec) -> list:
    """:class:`Continuous` of every trial (computed once, discretised per fold)."""
    from features.resample import resample

    spec.check(dataset.rig)
    return [compute(resample(tr, spec.rate), spec, dataset.rig) for tr in dataset]


def with_method(spec: FeatureSpec, method: str) -> FeatureSpec:
    """``spec`` with every non-label, non-``given`` feature discretised by ``method``."""
    out = []
    for f in spec.features:
        if f.label or f.discretise.method in ("given", "codes") or f.reduction == "speed":
            out.append(f)
        else:
            out.append(replace(f, discretise=replace(f.discretise, method=method)))
    return replace(spec, features=tuple(out))


__all__ = ["Feature", "FeatureSpec", "Discretise", "Discretiser", "Continuous", "FeatureWarning", "paper_features", "check_codes",
           "compute", "fit", "fit_edges", "feature_set", "extract", "continuous", "default_states", "hand_speed",
           "moving_average", "with_method", "METHODS", "REDUCTIONS"]
