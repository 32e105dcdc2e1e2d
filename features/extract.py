"""The paper's features (section 4.2) -- a thin layer over :mod:`features.spec` kept for code
written against the first version.

* force ``F1..F3``: mean pressure (kPa) over the cells of each index-finger region, in three
  levels low/medium/high that split the training data range in equal parts ("proportionally
  distributed over the whole data range"), or at tertiles with ``method="quantile"``;
* flexure ``X``: mean flexion (degrees) of the index finger's joints, three levels the same way;
* velocity ``V``: hand speed (m/s) from Savitzky-Golay differentiation of the 3-D position,
  slow/fast at a threshold -- given, or fitted on training data (Otsu's two-class split);
* the labelled power level ``P`` where trials carry a ``power`` stream (a training label).

Any other study declares its own :class:`features.spec.FeatureSpec`; this module is
:func:`features.spec.paper_features` on the paper's rig. A :class:`Discretiser` is fitted on
training trials and applied unchanged to test trials, so no information leaks from held-out
subjects; it saves to and loads from JSON.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from features import spec as _spec
from features.data import Dataset
from features.layouts import GloveLayout, TactileLayout
from features.resample import DEFAULT_RATE, Resampled
from features.rig import rig_from_layouts
from features.spec import Continuous, Discretiser, hand_speed  # noqa: F401  (public here too)

LEVELS = ("low", "medium", "high")
SPEED = ("slow", "fast")
POWER = ("light", "strong")


def region_activation(tactile: np.ndarray, layout: TactileLayout) -> dict:
    """Mean pressure (kPa) of each force variable's region: ``{var: (m,)}``."""
    return {var: tactile[:, layout.cells(region)].mean(axis=1) for var, region in layout.force_variables}


def finger_flexure(glove: np.ndarray, layout: GloveLayout) -> dict:
    """Mean joint flexion (degrees) of each flexure variable's finger: ``{var: (m,)}``."""
    return {var: glove[:, layout.columns(finger)].mean(axis=1) for var, finger in layout.flexure_variables}


def continuous(resampled: Resampled, tactile_layout: TactileLayout, glove_layout: GloveLayout,
               window: int | None = None, polyorder: int = 2) -> Continuous:
    """Force activations, flexures, speed (and the power label) of one resampled trial."""
    spec = _spec.paper_features(resampled.rate, window=window, polyorder=polyorder,
                                tactile_layout=tactile_layout, glove_layout=glove_layout)
    return _spec.compute(resampled, spec, rig_from_layouts(tactile_layout, glove_layout))


def fit_discretiser(items: Sequence[Continuous], method: str = "range", speed_threshold: float | None = None,
                    rate: float = DEFAULT_RATE, window: int | None = None, polyorder: int = 2) -> Discretiser:
    """Fit level edges on training trials' valid samples (the paper's features)."""
    if method not in ("range", "quantile"):
        raise ValueError(f"method must be 'range' or 'quantile', got {method!r}")
    if not items:
        raise ValueError("fit_discretiser needs at least one training trial")
    return _spec.fit(items, _spec.paper_features(rate, method, speed_threshold, window, polyorder))


def feature_set(items: Sequence[Continuous], discretiser: Discretiser):
    """Discrete features of several trials as an ``xarray.Dataset``; see
    :func:`features.spec.feature_set`."""
    return _spec.feature_set(items, discretiser)


def extract(dataset: Dataset, discretiser: Discretiser | None = None, rate: float = DEFAULT_RATE,
            method: str = "range", speed_threshold: float | None = None, window: int | None = None,
            polyorder: int = 2):
    """Raw trials -> ``(FeatureSet, discretiser)`` with the paper's features.

    With ``discretiser=None`` it is fitted on ``dataset`` (use this on training trials only);
    otherwise the given one is applied unchanged, with its own rate and smoothing window.
    """
    if discretiser is None and method not in ("range", "quantile"):
        raise ValueError(f"method must be 'range' or 'quantile', got {method!r}")
    spec = _spec.paper_features(rate, method, speed_threshold, window, polyorder)
    return _spec.extract(dataset, spec, discretiser)
