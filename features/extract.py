"""The paper's features (section 4.2) from resampled streams, and their discretisation.

* force ``F1..F3``: mean pressure (kPa) over the cells of each index-finger region, in three
  levels low/medium/high that split the training data range in equal parts ("proportionally
  distributed over the whole data range"), or at tertiles with ``method="quantile"``;
* flexure ``X``: mean flexion (degrees) of the index finger's joints, three levels the same way;
* velocity ``V``: hand speed (m/s) from Savitzky-Golay differentiation of the 3-D position,
  slow/fast at a threshold -- given, or fitted on training data (Otsu's two-class split).

A :class:`Discretiser` is fitted on training trials and applied unchanged to test trials, so no
information leaks from held-out subjects; it saves to and loads from JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.signal import savgol_filter

from features.data import DataError, Dataset
from features.layouts import GloveLayout, TactileLayout
from features.resample import DEFAULT_RATE, Resampled, resample

LEVELS = ("low", "medium", "high")
SPEED = ("slow", "fast")
POWER = ("light", "strong")


@dataclass(frozen=True)
class Continuous:
    """Per-sample continuous features of one trial on its grid: name -> ``(m,)``, plus validity."""

    resampled: Resampled
    values: dict
    valid: dict


def region_activation(tactile: np.ndarray, layout: TactileLayout) -> dict:
    """Mean pressure (kPa) of each force variable's region: ``{var: (m,)}``."""
    return {var: tactile[:, layout.cells(region)].mean(axis=1) for var, region in layout.force_variables}


def finger_flexure(glove: np.ndarray, layout: GloveLayout) -> dict:
    """Mean joint flexion (degrees) of each flexure variable's finger: ``{var: (m,)}``."""
    return {var: glove[:, layout.columns(finger)].mean(axis=1) for var, finger in layout.flexure_variables}


def hand_speed(position: np.ndarray, valid: np.ndarray, rate: float, window: int = 9, polyorder: int = 2,
               trial_id: str = "?") -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) of a ``(m, 3)`` position track from a Savitzky-Golay derivative.

    Invalid samples are bridged by linear interpolation for the filter only; a speed sample is
    valid when every position in its window was valid.

    Raises:
        DataError: fewer valid samples than the window, naming the trial.
    """
    if window % 2 == 0 or window <= polyorder:
        raise ValueError(f"window must be odd and > polyorder, got {window}, {polyorder}")
    m = len(position)
    if m < window or valid.sum() < 2:
        raise DataError(f"trial {trial_id!r}, stream 'position': {m} samples ({int(valid.sum())} valid) "
                        f"at {rate:g} Hz, shorter than the smoothing window of {window}")
    idx = np.arange(m)
    filled = np.empty_like(position)
    for c in range(3):
        filled[:, c] = np.interp(idx, idx[valid], position[valid, c])
    vel = savgol_filter(filled, window, polyorder, deriv=1, delta=1.0 / rate, axis=0, mode="interp")
    speed = np.linalg.norm(vel, axis=1)
    half = window // 2
    bad = np.convolve((~valid).astype(float), np.ones(window), mode="same") > 0
    bad[:half] |= np.any(~valid[:window])
    bad[-half:] |= np.any(~valid[-window:])
    return speed, ~bad


def continuous(resampled: Resampled, tactile_layout: TactileLayout, glove_layout: GloveLayout,
               window: int = 9, polyorder: int = 2) -> Continuous:
    """Force activations, flexures and speed of one resampled trial."""
    r = resampled
    values, valid = {}, {}
    for var, v in region_activation(r.values["tactile"], tactile_layout).items():
        values[var], valid[var] = v, r.valid["tactile"]
    for var, v in finger_flexure(r.values["glove"], glove_layout).items():
        values[var], valid[var] = v, r.valid["glove"]
    values["V"], valid["V"] = hand_speed(r.values["position"], r.valid["position"], r.rate, window, polyorder,
                                         r.trial.trial_id)
    return Continuous(r, values, valid)


def _otsu(x: np.ndarray, bins: int = 256) -> float:
    """Threshold maximising the between-class variance of ``x`` (Otsu 1979)."""
    hist, edges = np.histogram(x, bins=bins)
    centres = (edges[:-1] + edges[1:]) / 2
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    s0 = np.cumsum(hist * centres)
    mu0 = s0 / np.maximum(w0, 1)
    mu1 = (s0[-1] - s0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(edges[1:][np.argmax(between)])


@dataclass(frozen=True)
class Discretiser:
    """Bin edges per continuous feature: ``edges[var]`` is increasing; level = number of edges
    at or below the value (so two edges give low/medium/high, one gives slow/fast)."""

    edges: dict
    method: str = "range"
    rate: float = DEFAULT_RATE
    window: int = 9
    polyorder: int = 2
    meta: dict = field(default_factory=dict)

    def codes(self, var: str, x: np.ndarray) -> np.ndarray:
        return np.searchsorted(np.asarray(self.edges[var]), x, side="right").astype(np.int8)

    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        path.write_text(json.dumps({"edges": {k: list(map(float, v)) for k, v in self.edges.items()},
                                    "method": self.method, "rate": self.rate, "window": self.window,
                                    "polyorder": self.polyorder, "meta": self.meta}, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Discretiser":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
            return cls({k: tuple(v) for k, v in d["edges"].items()}, d["method"], d["rate"], d["window"],
                       d["polyorder"], d.get("meta", {}))
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise DataError(f"{path}: not a discretiser file ({e})") from None


def fit_discretiser(items: Sequence[Continuous], method: str = "range", speed_threshold: float | None = None,
                    rate: float = DEFAULT_RATE, window: int = 9, polyorder: int = 2) -> Discretiser:
    """Fit level edges on training trials' valid samples."""
    if method not in ("range", "quantile"):
        raise ValueError(f"method must be 'range' or 'quantile', got {method!r}")
    if not items:
        raise ValueError("fit_discretiser needs at least one training trial")
    edges = {}
    for var in items[0].values:
        x = np.concatenate([c.values[var][c.valid[var]] for c in items])
        if x.size == 0:
            raise DataError(f"feature {var!r}: no valid training samples")
        if var == "V":
            edges[var] = (float(speed_threshold) if speed_threshold is not None else _otsu(x),)
        elif method == "range":
            lo, hi = float(x.min()), float(x.max())
            edges[var] = (lo + (hi - lo) / 3, lo + 2 * (hi - lo) / 3)
        else:
            edges[var] = tuple(float(q) for q in np.quantile(x, [1 / 3, 2 / 3]))
    return Discretiser(edges, method, rate, window, polyorder,
                       {"speed_threshold": "given" if speed_threshold is not None else "otsu"})


def feature_set(items: Sequence[Continuous], discretiser: Discretiser, extra: dict | None = None):
    """Discrete features of several trials as an ``xarray.Dataset`` (dims ``trial``, ``time``).

    Variables: one int8 level code per feature (0 where invalid), ``mask`` (valid in every
    feature), ``mask_<var>`` per feature, ``t`` (seconds from the trial's first common sample);
    where trials carry a ``power`` stream, the labelled power level ``P`` and ``mask_P`` (a
    label for learning, not part of ``mask``);
    trial coords ``subject``, ``object``, ``task``, ``behaviour``, ``success``. Trials are padded
    to the longest with ``mask = False``.
    """
    import xarray as xr

    n = len(items)
    m = max(len(c.resampled.time) for c in items)
    names = list(items[0].values)
    data = {v: np.zeros((n, m), np.int8) for v in names}
    masks = {v: np.zeros((n, m), bool) for v in names}
    t = np.full((n, m), np.nan)
    for i, c in enumerate(items):
        k = len(c.resampled.time)
        t[i, :k] = c.resampled.time - c.resampled.time[0]
        for v in names:
            ok = c.valid[v]
            data[v][i, :k] = np.where(ok, discretiser.codes(v, np.nan_to_num(c.values[v])), 0)
            masks[v][i, :k] = ok
    mask = np.logical_and.reduce([masks[v] for v in names])
    trials = [c.resampled.trial for c in items]
    ds = xr.Dataset(
        {**{v: (("trial", "time"), data[v]) for v in names},
         **{f"mask_{v}": (("trial", "time"), masks[v]) for v in names},
         "mask": (("trial", "time"), mask), "t": (("trial", "time"), t)},
        coords={"trial": [tr.trial_id for tr in trials],
                "subject": ("trial", [tr.subject for tr in trials]),
                "object": ("trial", [tr.object for tr in trials]),
                "task": ("trial", [tr.task for tr in trials]),
                "behaviour": ("trial", [tr.behaviour or "" for tr in trials]),
                "success": ("trial", [(-1 if tr.success is None else int(tr.success)) for tr in trials])},
    )
    for v in names:
        ds[v].attrs["states"] = list(SPEED if v == "V" else LEVELS)
        ds[v].attrs["edges"] = list(discretiser.edges[v])
    if any("power" in c.resampled.values for c in items):
        # the labelled power level P (a label, not a feature: it is not in ``mask``)
        p = np.zeros((n, m), np.int8)
        mp = np.zeros((n, m), bool)
        for i, c in enumerate(items):
            if "power" in c.resampled.values:
                k = len(c.resampled.time)
                raw = c.resampled.values["power"][:, 0]
                ok = c.resampled.valid["power"]
                p[i, :k] = np.where(ok, np.clip(np.round(np.nan_to_num(raw)), 0, len(POWER) - 1), 0)
                mp[i, :k] = ok
        ds["P"] = (("trial", "time"), p)
        ds["mask_P"] = (("trial", "time"), mp)
        ds["P"].attrs["states"] = list(POWER)
    ds.attrs["rate_hz"] = discretiser.rate
    if extra:
        for k, a in extra.items():
            ds[k] = (("trial", "time"), a)
    return ds


def extract(dataset: Dataset, discretiser: Discretiser | None = None, rate: float = DEFAULT_RATE,
            method: str = "range", speed_threshold: float | None = None, window: int = 9,
            polyorder: int = 2):
    """Raw trials -> ``(FeatureSet, discretiser)``.

    With ``discretiser=None`` it is fitted on ``dataset`` (use this on training trials only);
    otherwise the given one is applied unchanged, with its own rate and smoothing window.
    """
    if discretiser is not None:
        rate, window, polyorder = discretiser.rate, discretiser.window, discretiser.polyorder
    items = [continuous(resample(tr, rate), dataset.tactile_layout, dataset.glove_layout, window, polyorder)
             for tr in dataset]
    if discretiser is None:
        discretiser = fit_discretiser(items, method, speed_threshold, rate, window, polyorder)
    return feature_set(items, discretiser), discretiser


def evidence(fs, names: Iterable[str] = ("F1", "F2", "F3", "X", "V"), objects=None, tasks=None) -> dict:
    """Integer evidence for :func:`hbm.infer.filter` from a FeatureSet: per-sample codes of
    ``names`` and, if the label orders are given, per-trial O and T codes."""
    ev = {n: np.asarray(fs[n].values, dtype=np.int32) for n in names}
    for var, coord, labels in (("O", "object", objects), ("T", "task", tasks)):
        if labels is not None:
            vals = [str(x) for x in fs[coord].values]
            unknown = sorted(set(vals) - set(labels))
            if unknown:
                raise DataError(f"FeatureSet: unknown {coord} labels {unknown}; expected {tuple(labels)}")
            ev[var] = np.array([list(labels).index(x) for x in vals], dtype=np.int32)
    return ev
