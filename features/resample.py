"""Bring a trial's streams onto one common timeline (30 Hz by default).

Linear interpolation between the two native samples around each grid time. A grid sample is
*invalid* for a stream -- marked in a mask, never filled with zeros -- when it falls in a gap
longer than ``max_gap`` seconds or next to a lost-tracking (NaN) sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features.data import DataError, Stream, Trial

DEFAULT_RATE = 30.0


@dataclass(frozen=True)
class Resampled:
    """A trial on a common timeline.

    Attributes:
        trial: the source trial.
        time: ``(m,)`` grid times in seconds.
        values: stream -> ``(m, channels)`` interpolated values (NaN where invalid).
        valid: stream -> ``(m,)`` validity.
        rate: grid rate in Hz.
    """

    trial: Trial
    time: np.ndarray
    values: dict
    valid: dict
    rate: float

    @property
    def mask(self) -> np.ndarray:
        """Valid in every stream."""
        return np.logical_and.reduce([self.valid[s] for s in self.valid])


def interpolate(stream: Stream, grid: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``stream`` at ``grid``; returns ``(values, valid)``."""
    t, v = stream.time, stream.values
    right = np.searchsorted(t, grid, side="left")
    exact = (right < len(t)) & (t[np.minimum(right, len(t) - 1)] == grid)
    left = np.where(exact, right, right - 1)
    inside = (left >= 0) & (right < len(t))
    left_c = np.clip(left, 0, len(t) - 1)
    right_c = np.clip(right, 0, len(t) - 1)
    span = t[right_c] - t[left_c]
    w = np.where(span > 0, (grid - t[left_c]) / np.where(span > 0, span, 1.0), 0.0)
    out = v[left_c] * (1 - w)[:, None] + v[right_c] * w[:, None]
    finite = np.all(np.isfinite(v), axis=1)
    valid = inside & (span <= max_gap) & finite[left_c] & finite[right_c]
    out[~valid] = np.nan
    return out, valid


def resample(trial: Trial, rate: float = DEFAULT_RATE, max_gap: float | None = None) -> Resampled:
    """Resample every stream of ``trial`` onto ``t0 + k / rate`` over the span all streams cover.

    Args:
        rate: grid rate in Hz.
        max_gap: longest native interval (s) to interpolate across; default 2.5 native sample
            periods of each stream.

    Raises:
        DataError: the streams do not overlap, naming the trial.
    """
    if not rate > 0:
        raise ValueError(f"rate must be > 0 Hz, got {rate}")
    streams = trial.streams
    t0 = max(s.time[0] for s in streams.values())
    t1 = min(s.time[-1] for s in streams.values())
    if t1 <= t0:
        raise DataError(f"trial {trial.trial_id!r}: streams do not overlap in time "
                        f"({', '.join(f'{n} {s.time[0]:.3f}-{s.time[-1]:.3f} s' for n, s in streams.items())})")
    n = int(np.floor((t1 - t0) * rate + 1e-9)) + 1
    grid = t0 + np.arange(n) / rate
    values, valid = {}, {}
    for name, s in streams.items():
        gap = max_gap if max_gap is not None else 2.5 / s.rate if len(s.time) > 1 else np.inf
        values[name], valid[name] = interpolate(s, grid, gap)
    return Resampled(trial, grid, values, valid, float(rate))


def repair_timestamps(stream: Stream) -> Stream:
    """Opt-in repair of non-monotonic or duplicate timestamps: sort by time (stable) and keep the
    first sample of each duplicated timestamp."""
    order = np.argsort(stream.time, kind="stable")
    t = stream.time[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return Stream(t[keep], stream.values[order][keep])
