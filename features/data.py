"""Trials and datasets of raw recordings, and their on-disk format.

A :class:`Trial` holds any named streams -- each ``(time, values)`` with its own timestamps
(seconds) and rate, values ``(n, channels)`` -- plus metadata: ``trial`` id and ``subject``
(required) and any number of labels (object, task, grasp type, repetition, ...), kept as strings
exactly as given. Which streams exist, their channels, units and missing-value rules come from
the study's rig (:mod:`features.rig`); the paper's rig (:func:`features.rig.paper_rig`: tactile,
glove, position, optional power) is the default. Every check names the trial, the stream and the
field (and, for files, the file, line and column).

On disk a dataset is one NetCDF-4 file (:func:`save` / :func:`load`, ``docs/data-format.md``):
every stream's samples of all trials concatenated in the CF contiguous ragged-array layout, with
per-trial counts, labels as variables along ``trial`` and the rig as JSON in the attributes. It
opens lazily with ``xarray.open_dataset``; only NetCDF and JSON are read, so loading can never
run code. The older directory format (``dataset.json`` + one file per trial) still loads.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np

from features.rig import Rig, Sensor, paper_rig, rig_from_layouts

FORMAT = "grasp-hbm-dataset"
VERSION = 2
#: The paper rig's streams (kept for code written against the first version).
STREAMS = ("tactile", "glove", "position", "power")
#: The file a dataset directory holds (``simulate --out DIR`` writes DIR/dataset.nc + truth.json).
DATASET_FILE = "dataset.nc"


class DataError(ValueError):
    """Invalid recording or file; the message names trial, stream and field (or file and line)."""


@dataclass(frozen=True)
class Stream:
    """One sensor stream: ``time`` (n,) seconds, strictly increasing; ``values`` (n, channels)."""

    time: np.ndarray
    values: np.ndarray

    @property
    def rate(self) -> float:
        """Median sampling rate in Hz."""
        return float(1.0 / np.median(np.diff(self.time))) if len(self.time) > 1 else float("nan")

    def __eq__(self, other):
        return (isinstance(other, Stream) and np.array_equal(self.time, other.time)
                and np.array_equal(self.values, other.values, equal_nan=True))

    __hash__ = None


@dataclass(frozen=True)
class Trial:
    """One recorded demonstration. Construct with :func:`build_trial` (or, for the paper's rig,
    :func:`make_trial`), which validate.

    Attributes:
        trial_id, subject: required metadata.
        streams: stream name -> :class:`Stream`.
        labels: every other metadata column, name -> string (``""`` never appears: a missing
            label is simply absent).
    """

    trial_id: str
    subject: str
    streams: Mapping[str, Stream]
    labels: Mapping[str, str] = field(default_factory=dict)

    def metadata(self) -> dict:
        return {"trial": self.trial_id, "subject": self.subject, **dict(self.labels)}

    def label(self, name: str, default: str | None = None) -> str | None:
        return self.labels.get(name, default)

    # The paper's labels, for code written against the first version of this class.
    @property
    def object(self) -> str | None:
        return self.labels.get("object")

    @property
    def task(self) -> str | None:
        return self.labels.get("task")

    @property
    def behaviour(self) -> str | None:
        return self.labels.get("behaviour")

    @property
    def success(self) -> bool | None:
        return _SUCCESS.get(str(self.labels.get("success", "")).lower())


_SUCCESS = {"success": True, "true": True, "1": True, "failure": False, "false": False, "0": False}


def _fail(trial_id, stream, field_, msg):
    where = f"trial {trial_id!r}" + (f", stream {stream!r}" if stream else "") + (f", field {field_!r}" if field_ else "")
    raise DataError(f"{where}: {msg}")


def check_stream(trial_id: str, sensor: Sensor, s: Stream) -> Stream:
    """Validate one stream against its sensor declaration; returns it as float64 arrays.

    Raises:
        DataError: empty, shape or channel count, non-finite or out-of-range value, duplicate or
            non-monotonic timestamp -- naming trial, stream, field, sample and channel.
    """
    name = sensor.name
    t = np.asarray(s.time, dtype=np.float64)
    v = np.asarray(s.values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    if t.ndim != 1:
        _fail(trial_id, name, "time", f"must be 1-D, has shape {t.shape}")
    if len(t) == 0:
        _fail(trial_id, name, "time", "stream is empty")
    if v.ndim != 2 or v.shape[0] != len(t):
        _fail(trial_id, name, "values", f"shape {v.shape} does not match {len(t)} timestamps x channels")
    if v.shape[1] != sensor.n_channels:
        _fail(trial_id, name, "values", f"has {v.shape[1]} channels, the layout expects {sensor.n_channels} "
                                        f"(sensor {name!r} of the rig; declare the rig's channels to match your hardware)")
    if not np.all(np.isfinite(t)):
        _fail(trial_id, name, "time", f"non-finite timestamp at sample {int(np.argmin(np.isfinite(t)))}")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        kind = "duplicate" if d[i] == 0 else "non-monotonic"
        _fail(trial_id, name, "time", f"{kind} timestamp at sample {i + 1} ({float(t[i + 1])} after {float(t[i])}); "
                                      f"see features.resample.repair_timestamps for an opt-in repair")
    if sensor.missing == "rows":
        bad = ~np.isfinite(v) & ~np.all(np.isnan(v), axis=1, keepdims=True)
        if bad.any():
            i, c = np.argwhere(bad)[0]
            _fail(trial_id, name, "values", f"sample {i} channel {c} ({sensor.channels[c]!r}) is {float(v[i, c])}; "
                                            f"a lost sample must be a whole NaN row")
    else:
        bad = ~np.isfinite(v)
        if bad.any():
            i, c = np.argwhere(bad)[0]
            _fail(trial_id, name, "values", f"non-finite value {float(v[i, c])} at sample {i}, channel {c} "
                                            f"({sensor.channels[c]!r})")
    for bound, below in ((sensor.min_value, True), (sensor.max_value, False)):
        if bound is None:
            continue
        out = (v < bound) if below else (v > bound)
        if out.any():
            i, c = np.argwhere(out)[0]
            word = "below the minimum" if below else "above the maximum"
            _fail(trial_id, name, "values", f"value {float(v[i, c])} {sensor.unit} at sample {i}, channel {c} "
                                            f"({sensor.channels[c]!r}) is {word} {bound} of the sensor")
    return Stream(t, v)


def build_trial(trial_id, subject, streams: Mapping[str, Stream | tuple], labels: Mapping[str, object] | None = None,
                rig: Rig | None = None, allowed: Mapping[str, Sequence[str]] | None = None) -> Trial:
    """A validated :class:`Trial` of ``rig`` (default: the paper's rig).

    Args:
        streams: stream name -> :class:`Stream` or ``(time, values)``.
        labels: any metadata besides trial and subject; values become strings, empty or ``None``
            values are dropped.
        allowed: label name -> the values it may take (checked when given).

    Raises:
        DataError: missing trial id or subject, unknown label value, unknown or missing stream,
            and everything :func:`check_stream` checks.
    """
    rig = rig or paper_rig()
    trial_id = "" if trial_id is None else str(trial_id)
    if trial_id.strip() == "":
        raise DataError("a trial without an id: every trial needs metadata 'trial'")
    if subject is None or str(subject).strip() == "":
        _fail(trial_id, None, "subject", "missing metadata")
    clean = {}
    for k, v in (labels or {}).items():
        if k in ("trial", "subject"):
            _fail(trial_id, None, k, "is given twice (as an argument and as a label)")
        if v is None or (isinstance(v, float) and np.isnan(v)) or str(v).strip() == "":
            continue
        clean[str(k)] = str(v).strip() if not isinstance(v, (bool, np.bool_)) else str(bool(v)).lower()
    for k, values in (allowed or {}).items():
        if k in clean and clean[k] not in values:
            _fail(trial_id, None, k, f"unknown label {clean[k]!r}; expected one of {tuple(values)}")
    out = {}
    for name, s in streams.items():
        if name not in rig:
            _fail(trial_id, name, None, f"unknown stream; the rig {rig.name!r} declares {rig.streams} "
                                        f"(add a sensor to the rig for a new stream)")
        if not isinstance(s, Stream):
            s = Stream(np.asarray(s[0]), np.asarray(s[1]))
        out[name] = check_stream(trial_id, rig[name], s)
    for sensor in rig.sensors:
        if sensor.required and sensor.name not in out:
            _fail(trial_id, sensor.name, None, "stream is missing")
    return Trial(trial_id, str(subject).strip(), out, clean)


def make_trial(trial_id: str, subject: str, object: str, task: str, streams: Mapping[str, Stream | tuple],
               behaviour: str | None = None, success: bool | None = None,
               tactile_layout=None, glove_layout=None,
               objects: Sequence[str] | None = None, tasks: Sequence[str] | None = None,
               behaviours: Sequence[str] | None = None, extra: Mapping[str, str] | None = None) -> Trial:
    """A validated trial of the paper's rig (:func:`build_trial` with labels ``object``,
    ``task`` -- both required here -- ``behaviour`` and ``success``, stored as ``"success"`` /
    ``"failure"``, the state labels of S)."""
    from features.layouts import cyberglove_22, tekscan_grip

    rig = rig_from_layouts(tactile_layout or tekscan_grip(), glove_layout or cyberglove_22())
    for fname, value in (("object", object), ("task", task)):
        if value is None or str(value) == "":
            _fail(trial_id, None, fname, "missing metadata")
    if success is not None and not isinstance(success, (bool, np.bool_)):
        _fail(trial_id, None, "success", f"must be True, False or None, got {success!r}")
    labels = {"object": object, "task": task, "behaviour": behaviour,
              "success": None if success is None else ("success" if success else "failure"), **dict(extra or {})}
    allowed = {k: v for k, v in (("object", objects), ("task", tasks), ("behaviour", behaviours)) if v is not None}
    return build_trial(trial_id, subject, streams, labels, rig, allowed)


@dataclass(frozen=True)
class Dataset:
    """A collection of trials recorded with one rig."""

    trials: tuple[Trial, ...]
    rig: Rig = field(default_factory=paper_rig)

    def __post_init__(self):
        object.__setattr__(self, "trials", tuple(self.trials))
        if not isinstance(self.rig, Rig):
            raise TypeError(f"Dataset: rig must be a features.rig.Rig, got {type(self.rig).__name__}")
        ids = [t.trial_id for t in self.trials]
        seen, dup = set(), set()
        for i in ids:
            (dup if i in seen else seen).add(i)
        if dup:
            raise DataError(f"duplicate trial ids {sorted(dup)[:5]}")

    def __len__(self):
        return len(self.trials)

    def __iter__(self):
        return iter(self.trials)

    def __getitem__(self, i):
        return self.trials[i]

    @property
    def subjects(self) -> tuple[str, ...]:
        return tuple(sorted({t.subject for t in self.trials}))

    @property
    def labels(self) -> tuple[str, ...]:
        """Every label name some trial carries, sorted."""
        return tuple(sorted({k for t in self.trials for k in t.labels}))

    @property
    def tactile_layout(self):
        """The paper rig's tactile map (regions from the rig's groups)."""
        from features.rig import layouts_of

        return layouts_of(self.rig)[0]

    @property
    def glove_layout(self):
        """The paper rig's glove map (fingers from the rig's groups)."""
        from features.rig import layouts_of

        return layouts_of(self.rig)[1]

    def select(self, subjects: Iterable[str] | None = None, exclude: Iterable[str] | None = None) -> "Dataset":
        """Trials of the given subjects (or all but ``exclude``)."""
        known = set(self.subjects)
        for s in list(subjects or []) + list(exclude or []):
            if s not in known:
                raise DataError(f"unknown subject {s!r}; subjects are {self.subjects}")
        keep = [t for t in self.trials
                if (subjects is None or t.subject in set(subjects)) and t.subject not in set(exclude or [])]
        return Dataset(tuple(keep), self.rig)


# ------------------------------------------------------------------------------------------------
# On disk: one NetCDF-4 file, CF contiguous ragged arrays.


def to_xarray(dataset: Dataset):
    """The dataset as one ``xarray.Dataset`` in the CF contiguous ragged-array layout: per stream
    ``S``, ``S_time (S_obs)``, ``S (S_obs, S_channel)`` and ``S_count (trial)`` (samples per trial,
    with ``sample_dimension = "S_obs"``; 0 = the trial lacks the stream); ``subject (trial)``
    and one ``label_<name> (trial)`` string variable per label (``""`` = absent)."""
    import xarray as xr

    trials = dataset.trials
    data_vars = {"subject": ("trial", np.array([t.subject for t in trials], dtype=object))}
    coords = {"trial": np.array([t.trial_id for t in trials], dtype=object)}
    for sensor in dataset.rig.sensors:
        name = sensor.name
        counts = np.array([len(t.streams[name].time) if name in t.streams else 0 for t in trials], np.int64)
        parts = [t.streams[name] for t in trials if name in t.streams]
        time = np.concatenate([s.time for s in parts]) if parts else np.zeros(0)
        vals = np.concatenate([s.values for s in parts]) if parts else np.zeros((0, sensor.n_channels))
        data_vars[f"{name}_count"] = ("trial", counts, {"sample_dimension": f"{name}_obs"})
        data_vars[f"{name}_time"] = (f"{name}_obs", time, {"units": "s"})
        data_vars[name] = ((f"{name}_obs", f"{name}_channel"), vals, {"units": sensor.unit})
        coords[f"{name}_channel"] = np.array(sensor.channels, dtype=object)
    for lab in dataset.labels:
        data_vars[f"label_{lab}"] = ("trial", np.array([t.labels.get(lab, "") for t in trials], dtype=object))
    ds = xr.Dataset(data_vars, coords=coords)
    ds.attrs.update({"format": FORMAT, "version": VERSION, "rig": json.dumps(dataset.rig.to_dict()),
                     "featureType": "timeSeries"})
    return ds


def _header(ds, source: str) -> tuple:
    """Format, version and rig of a stored dataset, and its per-trial variables: ``(rig, ids,
    subjects, labels, counts)`` with ``counts[stream]`` the per-trial sample counts."""
    if ds.attrs.get("format") != FORMAT:
        raise DataError(f"{source}: not a {FORMAT} file (format attribute {ds.attrs.get('format')!r})")
    if ds.attrs.get("version") != VERSION:
        raise DataError(f"{source}: format version {ds.attrs.get('version')!r}, this reader knows {VERSION}")
    try:
        rig = Rig.from_dict(json.loads(ds.attrs["rig"]))
    except (KeyError, ValueError, TypeError) as e:
        raise DataError(f"{source}: bad rig attribute ({e})") from None
    for name in ("trial", "subject"):
        if name not in ds.variables:
            raise DataError(f"{source}: no {name!r} variable; every trial needs a {name} (docs/data-format.md)")
    ids = [str(x) for x in ds["trial"].values]
    if len(set(ids)) != len(ids):
        seen, dup = set(), set()
        for i in ids:
            (dup if i in seen else seen).add(i)
        raise DataError(f"{source}: duplicate trial ids {sorted(dup)[:5]}; every trial needs its own id")
    subjects = [str(x) for x in ds["subject"].values]
    labels = {v[len("label_"):]: [str(x) for x in ds[v].values] for v in ds.data_vars if v.startswith("label_")}
    counts = {}
    for sensor in rig.sensors:
        name = sensor.name
        if f"{name}_count" not in ds:
            raise DataError(f"{source}: stream {name!r} of the rig has no data ('{name}_count' missing)")
        c = np.asarray(ds[f"{name}_count"].values, np.int64)
        n_time, n_vals = ds[f"{name}_time"].shape[0], ds[name].shape[0]
        if len(c) != len(ids) or c.min(initial=0) < 0 or c.sum() != n_time or n_time != n_vals:
            raise DataError(f"{source}: stream {name!r}: per-trial counts ({int(c.sum())} samples) do not match "
                            f"the {n_time} stored samples; the file is inconsistent")
        counts[name] = c
    return rig, ids, subjects, labels, counts


def _trials(ds, rig, ids, subjects, labels, counts, lo: int, hi: int, ends_of=None) -> list:
    """Trials ``lo .. hi - 1`` of a stored dataset, reading only their samples (``ends_of``:
    the per-stream cumulative counts, if already computed)."""
    out = []
    spans = {}
    for name, c in counts.items():
        ends = np.cumsum(c) if ends_of is None else ends_of[name]
        a, b = int(ends[lo] - c[lo]) if hi > lo else 0, int(ends[hi - 1]) if hi > lo else 0
        time = np.asarray(ds[f"{name}_time"][a:b].values, np.float64)
        vals = np.asarray(ds[name][a:b].values, np.float64)
        spans[name] = (ends - a, c, time, vals)
    for i in range(lo, hi):
        streams = {}
        for name, (ends, c, time, vals) in spans.items():
            if c[i]:
                a, b = ends[i] - c[i], ends[i]
                streams[name] = Stream(time[a:b], vals[a:b])
        out.append(build_trial(ids[i], subjects[i], streams, {k: v[i] for k, v in labels.items()}, rig))
    return out


def from_xarray(ds, source: str = "dataset") -> Dataset:
    """Inverse of :func:`to_xarray` (validating every trial against the stored rig)."""
    rig, ids, subjects, labels, counts = _header(ds, source)
    return Dataset(tuple(_trials(ds, rig, ids, subjects, labels, counts, 0, len(ids))), rig)


class Store:
    """A dataset file opened lazily: the per-trial metadata is read at once, the samples only
    chunk by chunk (:meth:`chunks`), so a dataset larger than memory streams through feature
    extraction and counting (:func:`features.stream.fit`, :func:`hbm.pipeline.fit_stream`).

    xarray opens the file without reading any samples and slicing a variable reads only that
    slice, so no chunked-array library is needed (docs/architecture.md, "Datasets larger than
    memory"). Use as a context manager, or call :meth:`close`.

    Attributes:
        path, rig, trial_ids, subjects, labels (``{name: [value per trial]}``, ``""`` = absent).
    """

    def __init__(self, path: str | os.PathLike):
        import xarray as xr

        path = Path(path)
        if path.is_dir() and (path / DATASET_FILE).is_file():
            path = path / DATASET_FILE
        if not path.is_file():
            raise DataError(f"{path}: not found" + ("; a per-trial-file directory cannot be streamed: convert it "
                                                   "with 'grasp-hbm convert'" if path.is_dir() else ""))
        self.path = path
        try:
            self._ds = xr.open_dataset(path, engine="h5netcdf", cache=False)
        except Exception as e:
            raise DataError(f"{path}: not a readable dataset file ({type(e).__name__}: {str(e)[:120]})") from None
        try:
            self.rig, self.trial_ids, self.subjects, self.labels, self._counts = _header(self._ds, str(path))
        except DataError:
            self._ds.close()
            raise
        except (OSError, RuntimeError, KeyError, ValueError) as e:  # h5py on a damaged file
            self._ds.close()
            raise DataError(f"{path}: not a readable dataset file ({type(e).__name__}: {str(e)[:120]})") from None
        self._ends = {name: np.cumsum(c) for name, c in self._counts.items()}

    def __len__(self) -> int:
        return len(self.trial_ids)

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._ds.close()

    def samples(self, stream: str) -> np.ndarray:
        """``(n_trials,)`` samples per trial of ``stream`` (0 = the trial lacks it)."""
        return self._counts[stream].copy()

    def indices(self, subjects: Iterable[str] | None = None, exclude: Iterable[str] | None = None) -> np.ndarray:
        """Trial indices of the given subjects (default all), less ``exclude``; unknown ones are
        an error naming them."""
        have = sorted(set(self.subjects))
        keep = np.ones(len(self), bool)
        subj = np.asarray(self.subjects)
        for arg, want in ((subjects, True), (exclude, False)):
            if arg is None:
                continue
            arg = [str(x) for x in ([arg] if isinstance(arg, str) else arg)]
            unknown = sorted(set(arg) - set(have))
            if unknown:
                raise DataError(f"{self.path}: no subject(s) {unknown}; the file has {have}")
            inside = np.isin(subj, arg)
            keep &= inside if want else ~inside
        return np.flatnonzero(keep)

    def chunks(self, size: int = 256, subjects: Iterable[str] | None = None,
               exclude: Iterable[str] | None = None) -> Iterator[Dataset]:
        """The trials (of ``subjects``, less ``exclude``) as :class:`Dataset` chunks of at most
        ``size`` trials, in file order; each reads only its own trials' samples."""
        if int(size) < 1:
            raise ValueError(f"chunk size must be >= 1, got {size}")
        idx = self.indices(subjects, exclude)
        for start in range(0, len(idx), int(size)):
            part = idx[start:start + int(size)]
            trials = []
            # consecutive runs are read in one slice each
            breaks = np.flatnonzero(np.diff(part) != 1) + 1
            for run in np.split(part, breaks):
                try:
                    trials += _trials(self._ds, self.rig, self.trial_ids, self.subjects, self.labels, self._counts,
                                      int(run[0]), int(run[-1]) + 1, self._ends)
                except DataError:
                    raise
                except (OSError, RuntimeError, KeyError) as e:  # h5py on a damaged data region
                    raise DataError(f"{self.path}: cannot read trials {self.trial_ids[run[0]]!r}.."
                                    f"{self.trial_ids[run[-1]]!r} ({type(e).__name__}: {str(e)[:120]}); "
                                    f"the file is damaged") from None
            yield Dataset(tuple(trials), self.rig)


def open_store(path: str | os.PathLike) -> Store:
    """The dataset file ``path`` (or a directory holding ``dataset.nc``), opened lazily."""
    return Store(path)


class StoreWriter:
    """Write a dataset file trial chunk by trial chunk, in bounded memory -- the file
    :func:`save` writes (which uses it), readable by :func:`load` and :class:`Store`.

    The file is built in a temporary sibling and moved into place by :meth:`close` only when
    complete; an error (or leaving the ``with`` block by an exception) removes it and leaves
    ``path`` untouched. An existing ``path`` is refused unless ``overwrite``.

    Args:
        path: the file (a directory gets ``path/dataset.nc``).
        rig: the streams of every trial.
        labels: the label columns; a trial with another label is an error naming it (trials
            may lack a declared label: it is stored as ``""``).
    """

    def __init__(self, path: str | os.PathLike, rig: Rig, labels: Sequence[str] = (), overwrite: bool = False):
        import h5netcdf
        import h5py

        from hbm.outputs import temp_sibling

        path = Path(path)
        if path.is_dir():
            path = path / DATASET_FILE
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        self.path, self.rig, self.labels, self._overwrite = path, rig, tuple(sorted(labels)), overwrite
        path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_sibling(path)
        self.n_trials = 0
        self._ids: set = set()
        self._state = "open"     # "open", then "closed" (the file is in place) or "aborted"
        text = h5py.string_dtype()
        try:
            f = self._f = h5netcdf.File(self._tmp, "w")
            f.dimensions = {"trial": None, **{f"{s.name}_obs": None for s in rig.sensors},
                            **{f"{s.name}_channel": s.n_channels for s in rig.sensors}}
            f.create_variable("trial", ("trial",), dtype=text)
            f.create_variable("subject", ("trial",), dtype=text)
            for s in rig.sensors:
                v = f.create_variable(f"{s.name}_channel", (f"{s.name}_channel",), dtype=text)
                v[:] = np.array(s.channels, dtype=object)
                c = f.create_variable(f"{s.name}_count", ("trial",), np.int64, chunks=(4096,), fletcher32=True)
                c.attrs["sample_dimension"] = f"{s.name}_obs"
                t = f.create_variable(f"{s.name}_time", (f"{s.name}_obs",), np.float64, chunks=(65536,),
                                      fletcher32=True)
                t.attrs["units"] = "s"
                rows = max(1, 65536 // max(1, s.n_channels))
                v = f.create_variable(s.name, (f"{s.name}_obs", f"{s.name}_channel"), np.float64,
                                      chunks=(rows, s.n_channels), fletcher32=True)
                v.attrs["units"] = s.unit
            for lab in self.labels:
                f.create_variable(f"label_{lab}", ("trial",), dtype=text)
            f.attrs.update({"format": FORMAT, "version": VERSION, "rig": json.dumps(rig.to_dict()),
                            "featureType": "timeSeries"})
        except BaseException:
            self._abort()
            raise

    def __enter__(self) -> "StoreWriter":
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is None:
            self.close()
        else:
            self._abort()

    def append(self, trials: Iterable[Trial]) -> None:
        """Add trials (each already checked against its rig by :func:`build_trial`)."""
        self._check_open("append to")
        trials = list(trials)
        if not trials:
            return
        f = self._f
        try:
            ids = [t.trial_id for t in trials]
            dup = sorted({i for i in ids if i in self._ids} | {i for i in ids if ids.count(i) > 1})
            if dup:
                raise DataError(f"{self.path}: duplicate trial ids {dup[:5]}; every trial needs its own id")
            for t in trials:
                extra = sorted(set(t.labels) - set(self.labels))
                if extra:
                    raise DataError(f"trial {t.trial_id!r}: label(s) {extra} not declared to the writer "
                                    f"(declared: {list(self.labels)})")
                unknown = sorted(set(t.streams) - {s.name for s in self.rig.sensors})
                if unknown:
                    raise DataError(f"trial {t.trial_id!r}: stream(s) {unknown} are not in the rig {self.rig.name!r}")
                for sensor in self.rig.sensors:
                    st = t.streams.get(sensor.name)
                    if st is not None and (st.values.ndim != 2 or st.values.shape[1] != sensor.n_channels):
                        raise DataError(f"trial {t.trial_id!r}, stream {sensor.name!r}: values of shape "
                                        f"{st.values.shape}, the rig has {sensor.n_channels} channels")
            n0, n1 = self.n_trials, self.n_trials + len(trials)
            f.resize_dimension("trial", n1)
            f.variables["trial"][n0:n1] = np.array([t.trial_id for t in trials], dtype=object)
            f.variables["subject"][n0:n1] = np.array([t.subject for t in trials], dtype=object)
            for lab in self.labels:
                f.variables[f"label_{lab}"][n0:n1] = np.array([t.labels.get(lab, "") for t in trials], dtype=object)
            for s in self.rig.sensors:
                parts = [t.streams[s.name] for t in trials if s.name in t.streams]
                counts = np.array([len(t.streams[s.name].time) if s.name in t.streams else 0 for t in trials],
                                  np.int64)
                f.variables[f"{s.name}_count"][n0:n1] = counts
                if parts:
                    m0 = f.dimensions[f"{s.name}_obs"].size
                    m1 = m0 + int(counts.sum())
                    f.resize_dimension(f"{s.name}_obs", m1)
                    f.variables[f"{s.name}_time"][m0:m1] = np.concatenate([p.time for p in parts])
                    f.variables[s.name][m0:m1] = np.concatenate([p.values for p in parts])
            self.n_trials = n1
            self._ids.update(ids)
        except BaseException:
            self._abort()
            raise

    def close(self) -> Path:
        """Finish the file and move it into place; returns its path."""
        from hbm.outputs import claim_file

        if self._state == "closed":
            return self.path
        self._check_open("close")
        try:
            self._f.close()
            self._f = None
            claim_file(self._tmp, self.path, self._overwrite)
            self._state = "closed"
        finally:
            if self._state != "closed":
                self._abort()
            self._tmp.unlink(missing_ok=True)
        return self.path

    def _check_open(self, what: str) -> None:
        if self._state != "open":
            raise DataError(f"{self.path}: cannot {what} a writer that is {self._state}"
                            + (" (an earlier error abandoned the file; nothing was written)"
                               if self._state == "aborted" else ""))

    def __del__(self):  # a writer dropped without close() leaves no partial file behind
        if getattr(self, "_state", None) == "open":
            self._abort()

    def _abort(self) -> None:
        self._state = "aborted"
        f, self._f = getattr(self, "_f", None), None
        if f is not None:
            try:
                f.close()
            except Exception:
                pass
        self._tmp.unlink(missing_ok=True)


def save(dataset: Dataset, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``dataset`` to the NetCDF-4 file ``path`` (a directory ``path`` gets
    ``path/dataset.nc``), atomically: a temporary sibling that is moved into place only when
    complete. Refuses an existing file unless ``overwrite`` -- also one that another process
    created while this one was writing. (:class:`StoreWriter` writes one chunk at a time.)"""
    with StoreWriter(path, dataset.rig, dataset.labels, overwrite=overwrite) as w:
        w.append(dataset.trials)
    return w.path


def load(path: str | os.PathLike) -> Dataset:
    """Read a dataset: a NetCDF file written by :func:`save`, a directory holding one
    (``dataset.nc``), or a directory in the first, per-trial-file format (``dataset.json``)."""
    import xarray as xr

    path = Path(path)
    if path.is_dir():
        if (path / DATASET_FILE).is_file():
            path = path / DATASET_FILE
        elif (path / "dataset.json").is_file():
            return load_directory(path)
        else:
            raise DataError(f"{path}: not a dataset (no {DATASET_FILE} or dataset.json in it)")
    if not path.is_file():
        raise DataError(f"{path}: not found")
    try:
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            ds = ds.load()
    except Exception as e:  # h5py/netCDF errors on truncated, corrupt or foreign files
        raise DataError(f"{path}: not a readable dataset file ({type(e).__name__}: {str(e)[:120]})") from None
    return from_xarray(ds, str(path))


def save_directory(dataset: Dataset, path: str | os.PathLike) -> Path:
    """The first on-disk format: ``dataset.json`` + one NetCDF file per trial. Kept for
    benchmarks and for tests of :func:`load_directory`; use :func:`save`."""
    import xarray as xr

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists")
    (path / "trials").mkdir(parents=True)
    index = []
    for i, trial in enumerate(dataset.trials):
        fname = f"{i:05d}.nc"
        data_vars, coords = {}, {}
        for name, s in trial.streams.items():
            coords[f"{name}_time"] = (f"{name}_time", s.time)
            data_vars[name] = ((f"{name}_time", f"{name}_channel"), s.values)
        ds = xr.Dataset(data_vars, coords=coords)
        ds.to_netcdf(path / "trials" / fname, engine="h5netcdf")
        index.append({**trial.metadata(), "file": f"trials/{fname}"})
    meta = {"format": FORMAT, "version": 1, "rig": dataset.rig.to_dict(), "trials": index}
    (path / "dataset.json").write_text(json.dumps(meta))
    return path


def load_directory(path: str | os.PathLike) -> Dataset:
    """Read the first, per-trial-file format (``dataset.json`` + ``trials/*.nc``). Slow for many
    trials (one file open each); convert once with ``save(load_directory(d), "data.nc")``."""
    import xarray as xr

    from features.layouts import GloveLayout, TactileLayout

    path = Path(path)
    index_file = path / "dataset.json"
    if not index_file.is_file():
        raise DataError(f"{index_file}: not found; a dataset directory holds dataset.json")
    try:
        meta = json.loads(index_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{index_file}: corrupt JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(f"{index_file}: not a {FORMAT} index")
    if meta.get("version") != 1:
        raise DataError(f"{index_file}: format version {meta.get('version')!r}, this reader knows 1")
    try:
        if "rig" in meta:
            rig = Rig.from_dict(meta["rig"])
        else:
            rig = rig_from_layouts(TactileLayout.from_dict(meta["tactile_layout"]),
                                   GloveLayout.from_dict(meta["glove_layout"]))
        entries = list(meta["trials"])
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{index_file}: incomplete index ({type(e).__name__}: {e})") from None
    root = path.resolve()
    trials = []
    for n, entry in enumerate(entries):
        if not isinstance(entry, dict) or "file" not in entry:
            raise DataError(f"{index_file}: trial entry {n} has no 'file'")
        f = (path / str(entry["file"])).resolve()
        if root not in f.parents:
            raise DataError(f"{index_file}: trial entry {n} ({entry.get('trial')!r}) names the file "
                            f"{entry['file']!r} outside the dataset directory")
        try:
            with xr.open_dataset(f, engine="h5netcdf") as ds:
                ds.load()
                streams = {name: Stream(np.asarray(ds[f"{name}_time"].values), np.asarray(ds[name].values))
                           for name in rig.streams if name in ds}
        except FileNotFoundError:
            raise DataError(f"{f}: trial file missing (trial {entry.get('trial')!r})") from None
        except Exception as e:  # h5py/netCDF errors on truncated or corrupt files
            raise DataError(f"{f}: corrupt or truncated trial file (trial {entry.get('trial')!r}): {e}") from None
        labels = {k: v for k, v in entry.items() if k not in ("trial", "subject", "file")}
        if isinstance(labels.get("success"), bool):  # version 1 stored success as a JSON boolean
            labels["success"] = "success" if labels["success"] else "failure"
        trials.append(build_trial(entry.get("trial"), entry.get("subject"), streams, labels, rig))
    return Dataset(tuple(trials), rig)


# ------------------------------------------------------------------------------------------------
# CSV import for users' own exports.


def _parse_number_rows(file: Path, header: list, rows: list, first_line: int, missing_ok: bool) -> np.ndarray:
    """Rows of strings -> float array; errors name the file, line and column."""
    width = len(header)
    for k, r in enumerate(rows):
        if len(r) != width:
            raise DataError(f"{file}: line {first_line + k}: {len(r)} fields, expected {width} "
                            f"(header: {', '.join(header[:4])}{', ...' if width > 4 else ''})")
    try:
        return np.array(rows, dtype=np.float64).reshape(len(rows), width)
    except ValueError:
        pass
    out = np.empty((len(rows), width))
    for k, r in enumerate(rows):
        for c, x in enumerate(r):
            x = x.strip()
            if x == "":
                if not missing_ok:
                    raise DataError(f"{file}: line {first_line + k}, column {header[c]!r}: empty field; this "
                                    f"stream allows no missing values (declare missing = \"rows\" for lost samples)")
                out[k, c] = np.nan
                continue
            try:
                out[k, c] = float(x)
            except ValueError:
                raise DataError(f"{file}: line {first_line + k}, column {header[c]!r}: {x[:30]!r} is not a number") \
                    from None
    return out


def _read_table(file: Path) -> tuple[list, list]:
    try:
        with open(file, newline="", encoding="utf-8-sig") as fh:  # utf-8-sig: Excel's byte-order mark
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise DataError(f"{file}: not found") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{file}: not UTF-8 text ({e.reason} at byte {e.start}); export the CSV as UTF-8") from None
    rows = [r for r in rows if any(x.strip() for x in r)]
    if not rows:
        raise DataError(f"{file}: empty file")
    return [h.strip() for h in rows[0]], rows[1:]


def _columns(file: Path, header: list, sensor: Sensor, time_column: str, lead: Sequence[str] = ()) -> list:
    """Column index of ``lead`` columns, time and each declared channel, by name."""
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise DataError(f"{file}: line 1: duplicate column(s) {dup[:5]}")
    need = list(lead) + [time_column] + list(sensor.channels)
    missing = [c for c in need if c not in header]
    extra = [h for h in header if h not in need]
    if missing or extra:
        msg = f"{file}: line 1: the columns do not match sensor {sensor.name!r} of the rig"
        if missing:
            msg += f"; missing {missing[:5]}{' ...' if len(missing) > 5 else ''}"
        if extra:
            msg += f"; not declared {extra[:5]}{' ...' if len(extra) > 5 else ''}"
        msg += f" (expected {time_column!r} and the rig's {sensor.n_channels} channel names: declare a rig whose " \
               f"channels match the file, or rename the columns)"
        raise DataError(msg)
    return [header.index(c) for c in need]


def csv_columns(rig: Rig | None = None, time_column: str = "time") -> dict:
    """The expected header of each stream's per-trial CSV file (columns may come in any order)."""
    rig = rig or paper_rig()
    return {s.name: [time_column, *s.channels] for s in rig.sensors}


def from_csv(directory: str | os.PathLike, rig: Rig | None = None, *, time_column: str = "time",
             trial_column: str = "trial", subject_column: str = "subject",
             allowed: Mapping[str, Sequence[str]] | None = None) -> Dataset:
    """Import CSV exports of a study recorded with ``rig`` (default: the paper's).

    ``directory/metadata.csv`` has one row per trial: columns ``trial`` and ``subject`` and any
    number of label columns, all kept (as strings; empty = absent). Each stream ``S`` of the
    rig is read from either

    * ``directory/S.csv`` -- one long table: columns ``trial``, ``time`` and the channels, rows of
      a trial together in time order; or
    * ``directory/<trial>/S.csv`` -- one file per trial: ``time`` and the channels.

    Columns are matched by name (any order). An optional stream may be absent. Empty fields are
    lost samples where the sensor declares ``missing = "rows"``.

    Raises:
        DataError: naming the file, line and column, and what to declare or rename.
    """
    directory = Path(directory)
    rig = rig or paper_rig()
    meta_file = directory / "metadata.csv"
    header, rows = _read_table(meta_file)
    for c in (trial_column, subject_column):
        if c not in header:
            raise DataError(f"{meta_file}: line 1: no column {c!r} (columns: {header[:8]}); every trial needs "
                            f"its id and subject")
    meta = []
    for ln, r in enumerate(rows, start=2):
        if len(r) != len(header):
            raise DataError(f"{meta_file}: line {ln}: {len(r)} fields, expected {len(header)}")
        row = dict(zip(header, (x.strip() for x in r)))
        for c in (trial_column, subject_column):
            if not row[c]:
                raise DataError(f"{meta_file}: line {ln}, column {c!r}: empty")
        meta.append((ln, row))
    ids = [row[trial_column] for _, row in meta]
    seen = set()
    for (ln, _), tid in zip(meta, ids):
        if tid in seen:
            raise DataError(f"{meta_file}: line {ln}, column {trial_column!r}: trial {tid!r} appears twice")
        seen.add(tid)
        if tid in (".", "..") or "/" in tid or "\\" in tid or "\0" in tid:
            raise DataError(f"{meta_file}: line {ln}, column {trial_column!r}: trial id {tid!r} cannot name a "
                            f"folder (no '/', '\\', '.' or '..')")
    long_tables = {}
    for sensor in rig.sensors:
        f = directory / f"{sensor.name}.csv"
        if f.is_file():
            long_tables[sensor.name] = _read_long(f, sensor, trial_column, time_column, set(ids))
    trials = []
    for (ln, row), tid in zip(meta, ids):
        streams = {}
        for sensor in rig.sensors:
            if sensor.name in long_tables:
                if tid in long_tables[sensor.name]:
                    first, arr = long_tables[sensor.name][tid]
                    streams[sensor.name] = _checked(directory / f"{sensor.name}.csv", tid, sensor, arr, first)
                elif sensor.required:
                    raise DataError(f"{directory / (sensor.name + '.csv')}: no rows for trial {tid!r} ({meta_file} "
                                    f"line {ln}); every trial needs its {sensor.name!r} stream")
                continue
            f = directory / tid / f"{sensor.name}.csv"
            if not f.is_file():
                if sensor.required:
                    raise DataError(f"{f}: not found (stream {sensor.name!r} of trial {tid!r}, {meta_file} line {ln}); "
                                    f"give it per trial there or as one long table {directory / (sensor.name + '.csv')}")
                continue
            h, body = _read_table(f)
            cols = _columns(f, h, sensor, time_column)
            arr = _parse_number_rows(f, h, body, 2, sensor.missing == "rows")[:, cols]
            streams[sensor.name] = _checked(f, tid, sensor, arr, 2)
        labels = {k: v for k, v in row.items() if k not in (trial_column, subject_column)}
        try:
            trials.append(build_trial(tid, row[subject_column], streams, labels, rig, allowed))
        except DataError as e:
            raise DataError(f"{meta_file} line {ln}: {e}") from None
    return Dataset(tuple(trials), rig)


def _read_long(file: Path, sensor: Sensor, trial_column: str, time_column: str, ids: set) -> dict:
    header, body = _read_table(file)
    cols = _columns(file, header, sensor, time_column, lead=(trial_column,))
    if not body:
        return {}
    tcol = cols[0]
    trial_of = [r[tcol].strip() if tcol < len(r) else "" for r in body]
    unknown = sorted(set(trial_of) - ids)
    if unknown:
        ln = 2 + trial_of.index(unknown[0])
        raise DataError(f"{file}: line {ln}, column {trial_column!r}: trial {unknown[0]!r} is not in metadata.csv")
    numeric = [[x for j, x in enumerate(r) if j != tcol] for r in body]
    num_header = [h for j, h in enumerate(header) if j != tcol]
    arr = _parse_number_rows(file, num_header, numeric, 2, sensor.missing == "rows")
    order = [num_header.index(c) for c in [time_column, *sensor.channels]]
    arr = arr[:, order]
    out = {}
    trial_of = np.asarray(trial_of, dtype=object)
    starts = np.flatnonzero(np.r_[True, trial_of[1:] != trial_of[:-1]])
    seen = set()
    for a, b in zip(starts, np.r_[starts[1:], len(trial_of)]):
        tid = trial_of[a]
        if tid in seen:
            raise DataError(f"{file}: line {a + 2}: rows of trial {tid!r} are not together (they also appear "
                            f"earlier); sort the table by trial, then time")
        seen.add(tid)
        out[tid] = (int(a) + 2, arr[a:b])
    return out


def _checked(file: Path, tid: str, sensor: Sensor, arr: np.ndarray, first_line: int) -> Stream:
    """The stream of one trial read from ``file`` (rows from ``first_line``), validated, with
    errors naming the file and the line of the offending sample."""
    import re

    try:
        return check_stream(tid, sensor, Stream(arr[:, 0], arr[:, 1:]))
    except DataError as e:
        msg = str(e)
        m = re.search(r"at sample (\d+)|sample (\d+) channel", msg)
        where = f"line {first_line + int(m.group(1) or m.group(2))}: " if m else ""
        hint = ""
        if "above the maximum" in msg or "below the minimum" in msg:
            hint = " (fix the data, or declare the sensor's min_value / max_value in the rig)"
        raise DataError(f"{file}: {where}{msg}{hint}") from None


__all__ = ["Stream", "Trial", "Dataset", "DataError", "build_trial", "make_trial", "check_stream", "save", "load",
           "from_csv", "to_csv", "csv_columns", "to_xarray", "from_xarray", "save_directory", "load_directory",
           "FORMAT", "VERSION", "STREAMS", "DATASET_FILE"]


def to_csv(dataset: Dataset, directory: str | os.PathLike, layout: str = "per_trial") -> Path:
    """Write ``dataset`` as the CSV files :func:`from_csv` reads: ``metadata.csv`` and, per
    stream, one file per trial (``layout="per_trial"``) or one long table (``"long"``). The
    directory must not exist."""
    if layout not in ("per_trial", "long"):
        raise ValueError(f"layout must be 'per_trial' or 'long', got {layout!r}")
    directory = Path(directory)
    directory.mkdir(parents=True)
    labels = dataset.labels
    with open(directory / "metadata.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", "subject", *labels])
        for t in dataset:
            w.writerow([t.trial_id, t.subject, *(t.labels.get(k, "") for k in labels)])
    fmt = "%.10g"
    for sensor in dataset.rig.sensors:
        header = ",".join(["time", *sensor.channels])
        if not any(sensor.name in t.streams for t in dataset):
            continue
        if layout == "long":
            with open(directory / f"{sensor.name}.csv", "w") as fh:
                fh.write("trial," + header + "\n")
                for t in dataset:
                    if sensor.name in t.streams:
                        s = t.streams[sensor.name]
                        body = np.column_stack([s.time, s.values])
                        lines = [t.trial_id + "," + ",".join("" if np.isnan(x) else fmt % x for x in row)
                                 for row in body]
                        fh.write("\n".join(lines) + "\n")
            continue
        for t in dataset:
            if sensor.name not in t.streams:
                continue
            (directory / t.trial_id).mkdir(exist_ok=True)
            s = t.streams[sensor.name]
            body = np.column_stack([s.time, s.values])
            with open(directory / t.trial_id / f"{sensor.name}.csv", "w") as fh:
                fh.write(header + "\n")
                fh.write("\n".join(",".join("" if np.isnan(x) else fmt % x for x in row) for row in body) + "\n")
    return directory
