"""What a file is: every file the package writes carries a kind marker, read back before use.

A command given the wrong file (a features file as ``--posterior``, a NetCDF file as a
discretiser) says which kind it found and which it wanted, instead of failing somewhere inside
the work with a message about a missing variable or a decode error. Files written before the
markers existed are recognised by their structure.

NetCDF files carry the marker in the root attribute ``kind`` (the Dirichlet posterior's is
``hbm_kind``; an ArviZ posterior is recognised by its ``posterior`` group), JSON files in the
top-level field ``"kind"``.
"""

from __future__ import annotations

import json
from pathlib import Path

DATASET = "grasp-hbm-dataset"
FEATURES = "grasp-hbm-features"
DISCRETISER = "grasp-hbm-discretiser"
POSTERIOR = "grasp-hbm-posterior"
PREDICTIONS = "grasp-hbm-predictions"              # a run's (grasp-hbm demo, run, classify)
PAPER_PREDICTIONS = "grasp-hbm-paper-predictions"  # a demo / classify run of before 2026-12 (still read)
METRICS = "grasp-hbm-metrics"
PAPER_METRICS = "grasp-hbm-paper-metrics"          # their metrics.json (rewritten by evaluate --force)
TRUTH = "grasp-hbm-truth"

WORDS = {
    DATASET: "a dataset (grasp-hbm simulate, features.data.save)",
    FEATURES: "a features file (grasp-hbm features)",
    DISCRETISER: "a discretiser (JSON)",
    POSTERIOR: "a posterior (grasp-hbm fit)",
    PREDICTIONS: "a run's predictions (grasp-hbm demo / run / classify)",
    PAPER_PREDICTIONS: "the predictions of a demo or classify run of before 2026-12",
    METRICS: "a run's metrics (grasp-hbm evaluate / run / demo)",
    PAPER_METRICS: "the metrics of a demo or classify run of before 2026-12",
    TRUTH: "the true tables of a simulation (truth.json)",
}

_HDF5 = b"\x89HDF\r\n\x1a\n"


def _text(v):
    return v.decode() if isinstance(v, bytes) else v


def kind_of(path: str | Path) -> str | None:
    """The kind marker of ``path`` (one of this module's constants), ``"netcdf"`` for another
    NetCDF-4 file, ``"json"`` for other JSON, or ``None`` for anything else. Never raises for
    an unreadable file's content; a missing file is a ``FileNotFoundError``."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head == _HDF5:
        return _netcdf_kind(path)
    if head.lstrip()[:1] in (b"{", b"[") or head.startswith(b"\xef\xbb\xbf"):
        try:
            d = json.loads(path.read_text(encoding="utf-8-sig"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            return None
        return _json_kind(d)
    return None


def _netcdf_kind(path: Path) -> str:
    import h5py

    try:
        with h5py.File(path, "r") as h:
            a = h.attrs
            kind = _text(a.get("kind"))
            if kind in WORDS:
                return kind
            if _text(a.get("hbm_kind")) is not None:
                return POSTERIOR
            if "posterior" in h and "hbm_network" in h["posterior"].attrs:
                return POSTERIOR
            if _text(a.get("format")) == "grasp-hbm-dataset" or "rig" in a:
                return DATASET
            if "hbm_network" in a and "probs" in h:
                return PAPER_PREDICTIONS
    except (OSError, KeyError, ValueError):
        return "netcdf"
    return "netcdf"


def _json_kind(d) -> str:
    if not isinstance(d, dict):
        return "json"
    kind = d.get("kind")
    if kind in WORDS:
        return kind
    if "population" in d and "subjects" in d:
        return TRUTH
    if "edges" in d and "method" in d:
        return DISCRETISER
    if "priors" in d and "comparison" in d and "references" in d:
        return PAPER_METRICS
    if "trials" in d and isinstance(d.get("trials"), list):
        return DATASET  # a version-1 dataset.json index
    return "json"


def describe(kind: str | None) -> str:
    if kind in WORDS:
        return WORDS[kind]
    return {"netcdf": "a NetCDF file of no grasp-hbm kind", "json": "JSON of no grasp-hbm kind"}.get(
        kind, "not a grasp-hbm file (neither NetCDF-4 nor JSON)")


class KindError(ValueError):
    """A file of another kind than the one wanted."""


def require(path: str | Path, *wanted: str, option: str | None = None) -> str:
    """The kind of ``path`` if it is one of ``wanted``; else a :class:`KindError` naming the
    file, the option it was given to, the kind found and the one wanted."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{option + ' ' if option else ''}{path} does not exist")
    if path.is_dir():
        raise KindError(f"{option + ' ' if option else ''}{path} is a directory; it should be {describe(wanted[0])}")
    found = kind_of(path)
    if found in wanted:
        return found
    raise KindError(f"{option + ' ' if option else ''}{path} is {describe(found)}; it should be "
                    + " or ".join(describe(w) for w in wanted))


__all__ = ["kind_of", "require", "describe", "KindError", "WORDS", "DATASET", "FEATURES", "DISCRETISER",
           "POSTERIOR", "PREDICTIONS", "PAPER_PREDICTIONS", "METRICS", "PAPER_METRICS", "TRUTH"]
