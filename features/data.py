"""Trials and datasets of raw visuo-haptic recordings, and their on-disk format.

A :class:`Trial` holds streams, each with its own timestamps (seconds) and native rate:

=============  ====================  ======  ===============================================
stream         values                unit    notes
=============  ====================  ======  ===============================================
``tactile``    ``(n, 360)``          kPa     Tekscan cells (layout: :mod:`features.layouts`)
``glove``      ``(n, 22)``           degrees CyberGlove joint angles
``position``   ``(n, 3)``            metres  hand position from the stereo camera; NaN rows
                                             where tracking was lost
``power``      ``(n, 1)``            code    optional label of the applied power level P
=============  ====================  ======  ===============================================

plus metadata: ``subject``, ``object``, ``task`` and, where known, ``behaviour``, ``success``.
Every check names the trial, the stream and the field. The on-disk format is described in
``docs/data-format.md``; it is NetCDF-4 (via xarray and h5netcdf) plus a JSON index, so loading
a dataset can never run code.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from features.layouts import GloveLayout, TactileLayout, cyberglove_22, tekscan_grip

FORMAT = "grasp-hbm-dataset"
VERSION = 1
STREAMS = ("tactile", "glove", "position", "power")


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
    """One demonstration. Construct with :func:`make_trial`, which validates."""

    trial_id: str
    subject: str
    object: str
    task: str
    streams: Mapping[str, Stream]
    behaviour: str | None = None
    success: bool | None = None
    extra: Mapping[str, str] = field(default_factory=dict)

    def metadata(self) -> dict:
        return {"trial": self.trial_id, "subject": self.subject, "object": self.object, "task": self.task,
                "behaviour": self.behaviour, "success": self.success, **dict(self.extra)}


def _fail(trial_id, stream, field_, msg):
    where = f"trial {trial_id!r}" + (f", stream {stream!r}" if stream else "") + (f", field {field_!r}" if field_ else "")
    raise DataError(f"{where}: {msg}")


def _check_stream(trial_id: str, name: str, s: Stream, channels: int | None, tactile=False, position=False):
    t = np.asarray(s.time)
    v = np.asarray(s.values)
    if t.ndim != 1:
        _fail(trial_id, name, "time", f"must be 1-D, has shape {t.shape}")
    if len(t) == 0:
        _fail(trial_id, name, "time", "stream is empty")
    if v.ndim != 2 or v.shape[0] != len(t):
        _fail(trial_id, name, "values", f"shape {v.shape} does not match {len(t)} timestamps x channels")
    if channels is not None and v.shape[1] != channels:
        _fail(trial_id, name, "values", f"has {v.shape[1]} channels, the layout expects {channels}")
    if not np.all(np.isfinite(t)):
        _fail(trial_id, name, "time", f"non-finite timestamp at sample {int(np.argmin(np.isfinite(t)))}")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        kind = "duplicate" if d[i] == 0 else "non-monotonic"
        _fail(trial_id, name, "time", f"{kind} timestamp at sample {i + 1} ({float(t[i + 1])} after {float(t[i])}); "
                                      f"see features.resample.repair_timestamps for an opt-in repair")
    if position:
        bad = ~np.isfinite(v) & ~np.all(np.isnan(v), axis=1, keepdims=True)
        if bad.any():
            i, c = np.argwhere(bad)[0]
            _fail(trial_id, name, "values", f"sample {i} channel {c} is {float(v[i, c])}; lost tracking must be a whole NaN row")
    else:
        bad = ~np.isfinite(v)
        if bad.any():
            i, c = np.argwhere(bad)[0]
            _fail(trial_id, name, "values", f"non-finite value {float(v[i, c])} at sample {i}, channel {c}")
    if tactile and np.any(v < 0):
        i, c = np.argwhere(v < 0)[0]
        _fail(trial_id, name, "values", f"negative pressure {float(v[i, c])} kPa at sample {i}, cell {c}")


def make_trial(trial_id: str, subject: str, object: str, task: str, streams: Mapping[str, Stream | tuple],
               behaviour: str | None = None, success: bool | None = None,
               tactile_layout: TactileLayout | None = None, glove_layout: GloveLayout | None = None,
               objects: Sequence[str] | None = None, tasks: Sequence[str] | None = None,
               behaviours: Sequence[str] | None = None, extra: Mapping[str, str] | None = None) -> Trial:
    """A validated :class:`Trial`. ``streams`` values may be ``Stream`` or ``(time, values)``.

    Raises:
        DataError: missing metadata, unknown object/task/behaviour label (when the allowed
            labels are given), missing or empty stream, wrong cell or joint count, NaN/Inf or
            negative pressure, non-monotonic or duplicate timestamps -- naming trial, stream, field.
    """
    tactile_layout = tactile_layout or tekscan_grip()
    glove_layout = glove_layout or cyberglove_22()
    trial_id = str(trial_id)
    for fname, value in (("subject", subject), ("object", object), ("task", task)):
        if value is None or str(value) == "":
            _fail(trial_id, None, fname, "missing metadata")
    for fname, value, allowed in (("object", object, objects), ("task", task, tasks),
                                  ("behaviour", behaviour, behaviours)):
        if allowed is not None and value is not None and value not in allowed:
            _fail(trial_id, None, fname, f"unknown label {value!r}; expected one of {tuple(allowed)}")
    if success is not None and not isinstance(success, (bool, np.bool_)):
        _fail(trial_id, None, "success", f"must be True, False or None, got {success!r}")
    out = {}
    for name, s in streams.items():
        if name not in STREAMS:
            _fail(trial_id, name, None, f"unknown stream; known streams are {STREAMS}")
        if not isinstance(s, Stream):
            s = Stream(np.asarray(s[0], dtype=np.float64), np.asarray(s[1], dtype=np.float64))
        else:
            s = Stream(np.asarray(s.time, dtype=np.float64), np.asarray(s.values, dtype=np.float64))
        if s.values.ndim == 1:
            s = Stream(s.time, s.values[:, None])
        channels = {"tactile": tactile_layout.n_cells, "glove": glove_layout.n_joints,
                    "position": 3, "power": 1}[name]
        _check_stream(trial_id, name, s, channels, tactile=name == "tactile", position=name == "position")
        out[name] = s
    for name in ("tactile", "glove", "position"):
        if name not in out:
            _fail(trial_id, name, None, "stream is missing")
    return Trial(trial_id, str(subject), str(object), str(task), out, behaviour,
                 None if success is None else bool(success), dict(extra or {}))


@dataclass(frozen=True)
class Dataset:
    """A collection of trials with the sensor layouts they were recorded with."""

    trials: tuple[Trial, ...]
    tactile_layout: TactileLayout = field(default_factory=tekscan_grip)
    glove_layout: GloveLayout = field(default_factory=cyberglove_22)

    def __post_init__(self):
        object.__setattr__(self, "trials", tuple(self.trials))
        ids = [t.trial_id for t in self.trials]
        dup = {i for i in ids if ids.count(i) > 1}
        if dup:
            raise DataError(f"duplicate trial ids {sorted(dup)}")

    def __len__(self):
        return len(self.trials)

    def __iter__(self):
        return iter(self.trials)

    def __getitem__(self, i):
        return self.trials[i]

    @property
    def subjects(self) -> tuple[str, ...]:
        return tuple(sorted({t.subject for t in self.trials}))

    def select(self, subjects: Iterable[str] | None = None, exclude: Iterable[str] | None = None) -> "Dataset":
        """Trials of the given subjects (or all but ``exclude``)."""
        known = set(self.subjects)
        for s in list(subjects or []) + list(exclude or []):
            if s not in known:
                raise DataError(f"unknown subject {s!r}; subjects are {self.subjects}")
        keep = [t for t in self.trials
                if (subjects is None or t.subject in set(subjects)) and t.subject not in set(exclude or [])]
        return Dataset(tuple(keep), self.tactile_layout, self.glove_layout)


# ------------------------------------------------------------------------------------------------
# On disk: directory with dataset.json and one NetCDF-4 file per trial.


def _safe_name(trial_id: str, i: int) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "_" for c in trial_id)
    return f"{i:05d}_{keep[:60]}.nc"


def save(dataset: Dataset, path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write ``dataset`` to directory ``path`` atomically (a temporary sibling, then a rename).

    Refuses an existing non-empty ``path`` unless ``overwrite``; even then the old directory is
    only replaced after the new one is complete.
    """
    import xarray as xr

    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())) and not overwrite:
        raise FileExistsError(f"{path} exists and is not empty; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        (tmp / "trials").mkdir()
        index = []
        for i, trial in enumerate(dataset.trials):
            fname = _safe_name(trial.trial_id, i)
            data_vars, coords = {}, {}
            for name, s in trial.streams.items():
                coords[f"{name}_time"] = (f"{name}_time", s.time)
                data_vars[name] = ((f"{name}_time", f"{name}_channel"), s.values)
            ds = xr.Dataset(data_vars, coords=coords)
            ds.attrs["trial"] = trial.trial_id
            ds.to_netcdf(tmp / "trials" / fname, engine="h5netcdf")
            index.append({**trial.metadata(), "file": f"trials/{fname}"})
        meta = {"format": FORMAT, "version": VERSION, "tactile_layout": dataset.tactile_layout.to_dict(),
                "glove_layout": dataset.glove_layout.to_dict(), "trials": index}
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=1))
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load(path: str | os.PathLike) -> Dataset:
    """Read a dataset directory written by :func:`save` (validating every trial)."""
    import xarray as xr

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
    if meta.get("version") != VERSION:
        raise DataError(f"{index_file}: format version {meta.get('version')!r}, this reader knows {VERSION}")
    tl = TactileLayout.from_dict(meta["tactile_layout"])
    gl = GloveLayout.from_dict(meta["glove_layout"])
    trials = []
    for entry in meta["trials"]:
        f = path / entry["file"]
        try:
            with xr.open_dataset(f, engine="h5netcdf") as ds:
                ds.load()
                streams = {name: Stream(np.asarray(ds[f"{name}_time"].values), np.asarray(ds[name].values))
                           for name in STREAMS if name in ds}
        except FileNotFoundError:
            raise DataError(f"{f}: trial file missing (trial {entry.get('trial')!r})") from None
        except Exception as e:  # h5py/netCDF errors on truncated or corrupt files
            raise DataError(f"{f}: corrupt or truncated trial file (trial {entry.get('trial')!r}): {e}") from None
        extra = {k: v for k, v in entry.items()
                 if k not in ("trial", "subject", "object", "task", "behaviour", "success", "file")}
        trials.append(make_trial(entry["trial"], entry["subject"], entry["object"], entry["task"], streams,
                                 entry.get("behaviour"), entry.get("success"), tl, gl, extra=extra))
    return Dataset(tuple(trials), tl, gl)


# ------------------------------------------------------------------------------------------------
# CSV import for users' own exports.


def _read_csv(file: Path, expected: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(file, newline="") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise DataError(f"{file}: not found") from None
    if not rows:
        raise DataError(f"{file}: empty file")
    header = [h.strip() for h in rows[0]]
    if header != list(expected):
        missing = [c for c in expected if c not in header]
        raise DataError(f"{file}: line 1: columns {header[:5]}... do not match the expected "
                        f"{list(expected)[:5]}... ({len(expected)} columns; missing {missing[:5]})")
    data = np.empty((len(rows) - 1, len(expected)))
    for ln, r in enumerate(rows[1:], start=2):
        if len(r) != len(expected):
            raise DataError(f"{file}: line {ln}: {len(r)} fields, expected {len(expected)}")
        try:
            data[ln - 2] = [float(x) if x.strip() != "" else np.nan for x in r]
        except ValueError as e:
            raise DataError(f"{file}: line {ln}: {e}") from None
    return data[:, 0], data[:, 1:]


def csv_columns(tactile_layout: TactileLayout | None = None, glove_layout: GloveLayout | None = None) -> dict:
    """The expected header of each stream's CSV file."""
    tactile_layout = tactile_layout or tekscan_grip()
    glove_layout = glove_layout or cyberglove_22()
    return {"tactile": ["time"] + [f"c{i}" for i in range(tactile_layout.n_cells)],
            "glove": ["time"] + list(glove_layout.joints),
            "position": ["time", "x", "y", "z"],
            "power": ["time", "power"]}


def from_csv(directory: str | os.PathLike, tactile_layout: TactileLayout | None = None,
             glove_layout: GloveLayout | None = None, objects: Sequence[str] | None = None,
             tasks: Sequence[str] | None = None, behaviours: Sequence[str] | None = None) -> Dataset:
    """Import ``directory/metadata.csv`` (columns trial, subject, object, task[, behaviour,
    success]) and, per trial, ``directory/<trial>/{tactile,glove,position}.csv`` (and optionally
    ``power.csv``) with the headers of :func:`csv_columns`. Empty position fields are lost tracking.
    """
    directory = Path(directory)
    tactile_layout = tactile_layout or tekscan_grip()
    glove_layout = glove_layout or cyberglove_22()
    cols = csv_columns(tactile_layout, glove_layout)
    meta_file = directory / "metadata.csv"
    try:
        with open(meta_file, newline="") as fh:
            meta = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise DataError(f"{meta_file}: not found") from None
    trials = []
    for ln, row in enumerate(meta, start=2):
        for c in ("trial", "subject", "object", "task"):
            if not (row.get(c) or "").strip():
                raise DataError(f"{meta_file}: line {ln}: missing {c!r}")
        tid = row["trial"].strip()
        streams = {}
        for name in STREAMS:
            f = directory / tid / f"{name}.csv"
            if name == "power" and not f.exists():
                continue
            streams[name] = _read_csv(f, cols[name])
        success = (row.get("success") or "").strip().lower()
        success = {"": None, "true": True, "1": True, "false": False, "0": False}.get(success, success)
        if isinstance(success, str):
            raise DataError(f"{meta_file}: line {ln}: success must be true/false/1/0 or empty, got {success!r}")
        trials.append(make_trial(tid, row["subject"].strip(), row["object"].strip(), row["task"].strip(), streams,
                                 (row.get("behaviour") or "").strip() or None, success,
                                 tactile_layout, glove_layout, objects, tasks, behaviours))
    return Dataset(tuple(trials), tactile_layout, glove_layout)
