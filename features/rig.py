"""Rigs: a study's sensors declared as data.

A :class:`Rig` names the streams a trial of the study has and, for each, its channels (in column
order), unit, named channel groups (hand regions of a pressure array, fingers of a glove) and
how missing values are treated. Every check on a recording (:func:`features.data.trial`), every
CSV header (:func:`features.data.from_csv`) and every feature's channel selection
(:mod:`features.spec`) reads the rig; another sensor layout is another declaration, not code.

Shipped: :func:`paper_rig` -- the paper's Tekscan Grip (360 cells in 15 regions), 22-sensor
CyberGlove, stereo-camera hand position and the optional ``power`` label stream. A rig
serialises with ``to_dict`` / ``from_dict`` (plain data, as in a study file's ``[rig]`` table).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Sequence

import numpy as np

#: How a sensor's missing values are treated: ``"error"`` -- any NaN/Inf is an error;
#: ``"rows"`` -- a whole row of NaN is a lost sample (e.g. lost tracking), a partial one an error.
MISSING = ("error", "rows")


@dataclass(frozen=True)
class Sensor:
    """One stream of a trial.

    Attributes:
        name: stream name (an identifier: ``tactile``, ``flex``, ...).
        channels: channel names in column order.
        unit: unit of the values, for reports.
        groups: ``(group, channel names)`` pairs -- regions, fingers -- that features can select.
        missing: one of :data:`MISSING`.
        min_value, max_value: physical range; a value outside it is an error (``None``: none).
        required: every trial must have this stream (``False`` for optional label streams).
        doc: what the stream is.
    """

    name: str
    channels: tuple[str, ...]
    unit: str = ""
    groups: tuple[tuple[str, tuple[str, ...]], ...] = ()
    missing: str = "error"
    min_value: float | None = None
    max_value: float | None = None
    required: bool = True
    doc: str = ""

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(str(c) for c in self.channels))
        groups = self.groups.items() if isinstance(self.groups, Mapping) else self.groups
        object.__setattr__(self, "groups", tuple((str(g), tuple(str(c) for c in cs)) for g, cs in groups))
        where = f"sensor {self.name!r}"
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"{where}: name must be an identifier")
        if not self.channels:
            raise ValueError(f"{where}: declares no channels")
        dup = sorted({c for c in self.channels if self.channels.count(c) > 1})
        if dup:
            raise ValueError(f"{where}: duplicate channel names {dup}")
        if self.missing not in MISSING:
            raise ValueError(f"{where}: missing must be one of {MISSING}, got {self.missing!r}")
        names = [g for g, _ in self.groups]
        if len(set(names)) != len(names):
            raise ValueError(f"{where}: duplicate group names")
        known = set(self.channels)
        for g, cs in self.groups:
            if not cs:
                raise ValueError(f"{where}: group {g!r} has no channels")
            if g in known:
                raise ValueError(f"{where}: group {g!r} has the name of a channel")
            unknown = [c for c in cs if c not in known]
            if unknown:
                raise ValueError(f"{where}: group {g!r} names unknown channel(s) {unknown[:3]}")
        if self.min_value is not None and self.max_value is not None and not self.min_value < self.max_value:
            raise ValueError(f"{where}: min_value {self.min_value} is not below max_value {self.max_value}")

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    def select(self, names: Sequence[str] | str | None) -> np.ndarray:
        """Column indices of ``names``: channel names and/or group names (expanded in group
        order); ``None`` or ``"all"`` selects every channel.

        Raises:
            ValueError: a name that is neither a channel nor a group, listing both.
        """
        if names is None or names == "all":
            return np.arange(self.n_channels)
        if isinstance(names, str):
            names = (names,)
        groups = dict(self.groups)
        out = []
        for n in names:
            if n in groups:
                out += [self.channels.index(c) for c in groups[n]]
            elif n in self.channels:
                out.append(self.channels.index(n))
            else:
                shown = list(self.channels) if self.n_channels <= 12 else \
                    [*self.channels[:3], "...", self.channels[-1]]
                raise ValueError(f"sensor {self.name!r}: no channel or group {n!r}; "
                                 f"groups: {list(groups)}, channels: {shown}")
        return np.asarray(out, dtype=int)

    def to_dict(self) -> dict:
        d = {"channels": list(self.channels), "unit": self.unit, "missing": self.missing,
             "required": self.required, "doc": self.doc}
        if self.groups:
            d["groups"] = {g: list(cs) for g, cs in self.groups}
        for k in ("min_value", "max_value"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return d

    @classmethod
    def from_dict(cls, name: str, d: Mapping) -> "Sensor":
        """From plain data; ``channels`` may be a list of names or a count ``n`` (names
        ``c0 .. c{n-1}``)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"sensor {name!r}: expected a table of settings, got {type(d).__name__}")
        known = {"channels", "unit", "groups", "missing", "min_value", "max_value", "required", "doc"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"sensor {name!r}: unknown setting(s) {unknown}; known: {sorted(known)}")
        if "channels" not in d:
            raise ValueError(f"sensor {name!r}: needs 'channels' (a list of names or a count)")
        ch = d["channels"]
        if isinstance(ch, bool) or not isinstance(ch, (int, list, tuple)):
            raise ValueError(f"sensor {name!r}: 'channels' must be a list of names or a count, got {ch!r}")
        if isinstance(ch, int):
            if ch < 1:
                raise ValueError(f"sensor {name!r}: 'channels' count must be >= 1, got {ch}")
            ch = [f"c{i}" for i in range(ch)]
        return cls(name, tuple(ch), str(d.get("unit", "")), d.get("groups", ()), d.get("missing", "error"),
                   d.get("min_value"), d.get("max_value"), bool(d.get("required", True)), str(d.get("doc", "")))


@dataclass(frozen=True)
class Rig:
    """The sensors of a study, by stream name."""

    sensors: tuple[Sensor, ...]
    name: str = "rig"

    def __post_init__(self):
        object.__setattr__(self, "sensors", tuple(self.sensors))
        names = [s.name for s in self.sensors]
        if not names:
            raise ValueError(f"rig {self.name!r}: declares no sensors")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"rig {self.name!r}: duplicate sensor names {dup}")

    @property
    def streams(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)

    def __contains__(self, name) -> bool:
        return name in self.streams

    def __getitem__(self, name: str) -> Sensor:
        for s in self.sensors:
            if s.name == name:
                return s
        raise KeyError(f"rig {self.name!r} has no stream {name!r}; its streams are {self.streams}")

    def to_dict(self) -> dict:
        return {"name": self.name, "sensors": {s.name: s.to_dict() for s in self.sensors}}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Rig":
        if not isinstance(d, Mapping) or not isinstance(d.get("sensors"), Mapping):
            raise ValueError("rig: expected a table with 'sensors' (stream name -> settings)")
        return cls(tuple(Sensor.from_dict(n, s) for n, s in d["sensors"].items()), str(d.get("name", "rig")))


# ------------------------------------------------------------------------------------------------
# The paper's rig


def paper_rig() -> Rig:
    """Tekscan Grip (cells ``c0..c359``, groups = the 15 regions of
    :func:`features.layouts.tekscan_grip`), CyberGlove (22 joints, groups = fingers), camera hand
    position (``x, y, z``; lost tracking = a NaN row) and the optional ``power`` label."""
    from features.layouts import cyberglove_22, tekscan_grip

    return rig_from_layouts(tekscan_grip(), cyberglove_22(), name="paper")


@lru_cache(maxsize=16)
def rig_from_layouts(tactile_layout, glove_layout, name: str = "paper") -> Rig:
    """The paper's four streams with the given Tekscan and glove layouts."""
    tl, gl = tactile_layout, glove_layout
    cells = tuple(f"c{i}" for i in range(tl.n_cells))
    regions = tuple((r, tuple(cells[c] for c in tl.cells(r))) for r in tl.regions)
    return Rig((
        Sensor("tactile", cells, "kPa", regions, min_value=0.0, doc=f"pressure array ({tl.name})"),
        Sensor("glove", tuple(gl.joints), "degrees", tuple((f, tuple(js)) for f, js in gl.finger_joints),
               doc=f"data-glove joint angles ({gl.name})"),
        Sensor("position", ("x", "y", "z"), "m", missing="rows", doc="hand position (stereo camera)"),
        Sensor("power", ("power",), "code", required=False, doc="label of the applied power level"),
    ), name)


def layouts_of(rig: Rig):
    """``(TactileLayout, GloveLayout)`` of a rig made by :func:`rig_from_layouts` (for the
    paper's renderer), or ``None`` for either stream the rig lacks."""
    from features.layouts import GloveLayout, TactileLayout

    tl = gl = None
    if "tactile" in rig and rig["tactile"].groups:
        s = rig["tactile"]
        region_of = np.zeros(s.n_channels, int)
        for i, (_, cs) in enumerate(s.groups):
            region_of[[s.channels.index(c) for c in cs]] = i
        tl = TactileLayout(tuple(g for g, _ in s.groups), tuple(region_of.tolist()), (), s.name)
    if "glove" in rig and rig["glove"].groups:
        s = rig["glove"]
        gl = GloveLayout(s.channels, s.groups, (), s.name)
    return tl, gl


__all__ = ["Sensor", "Rig", "paper_rig", "rig_from_layouts", "layouts_of", "MISSING"]
