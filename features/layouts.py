"""Sensor layouts as data: which tactile cells form which hand region, which glove joints belong
to which finger. Replace them for other hardware; everything downstream reads only these tables.

The defaults follow the paper's setup (section 4.2): a Tekscan Grip system of 360 cells in 15
regions -- two thumb regions, three per finger (distal, middle, proximal) and the palm -- and a
22-sensor CyberGlove, of whose joints the thumb contributes two and every other finger three to
that finger's flexure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FINGERS = ("thumb", "index", "middle", "ring", "little")


@dataclass(frozen=True)
class TactileLayout:
    """Map of tactile cells to hand regions.

    Attributes:
        regions: region names, in order.
        cell_region: ``cell_region[c]`` is the index into ``regions`` of cell ``c``.
        force_variables: network force variable -> region name (F1, F2, F3 = the index finger's
            distal, middle, proximal regions).
    """

    regions: tuple[str, ...]
    cell_region: tuple[int, ...]
    force_variables: tuple[tuple[str, str], ...]
    name: str = "tactile"

    def __post_init__(self):
        object.__setattr__(self, "regions", tuple(self.regions))
        object.__setattr__(self, "cell_region", tuple(int(r) for r in self.cell_region))
        object.__setattr__(self, "force_variables", tuple((str(a), str(b)) for a, b in self.force_variables))
        if len(set(self.regions)) != len(self.regions):
            raise ValueError(f"layout {self.name!r}: duplicate region names")
        bad = [c for c, r in enumerate(self.cell_region) if not 0 <= r < len(self.regions)]
        if bad:
            raise ValueError(f"layout {self.name!r}: cell {bad[0]} maps to region index "
                             f"{self.cell_region[bad[0]]}, not in 0..{len(self.regions) - 1}")
        empty = [r for i, r in enumerate(self.regions) if i not in set(self.cell_region)]
        if empty:
            raise ValueError(f"layout {self.name!r}: region {empty[0]!r} has no cells")
        for var, region in self.force_variables:
            if region not in self.regions:
                raise ValueError(f"layout {self.name!r}: force variable {var!r} names unknown region {region!r}")

    @property
    def n_cells(self) -> int:
        return len(self.cell_region)

    def cells(self, region: str) -> np.ndarray:
        """Indices of the cells of ``region``."""
        if region not in self.regions:
            raise ValueError(f"layout {self.name!r}: unknown region {region!r}; regions are {self.regions}")
        i = self.regions.index(region)
        return np.flatnonzero(np.asarray(self.cell_region) == i)

    def region_of(self, variable: str) -> str:
        return dict(self.force_variables)[variable]

    def to_dict(self) -> dict:
        return {"name": self.name, "regions": list(self.regions), "cell_region": list(self.cell_region),
                "force_variables": {a: b for a, b in self.force_variables}}

    @classmethod
    def from_dict(cls, d: dict) -> "TactileLayout":
        return cls(tuple(d["regions"]), tuple(d["cell_region"]), tuple(d["force_variables"].items()),
                   d.get("name", "tactile"))


@dataclass(frozen=True)
class GloveLayout:
    """Map of data-glove joint sensors to fingers.

    Attributes:
        joints: sensor names in column order.
        finger_joints: finger -> names of the joints whose mean flexion is that finger's flexure.
        flexure_variables: network flexure variable -> finger (X = index).
    """

    joints: tuple[str, ...]
    finger_joints: tuple[tuple[str, tuple[str, ...]], ...]
    flexure_variables: tuple[tuple[str, str], ...]
    name: str = "glove"

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))
        object.__setattr__(self, "finger_joints",
                           tuple((str(f), tuple(js)) for f, js in self.finger_joints))
        object.__setattr__(self, "flexure_variables", tuple((str(a), str(b)) for a, b in self.flexure_variables))
        if len(set(self.joints)) != len(self.joints):
            raise ValueError(f"layout {self.name!r}: duplicate joint names")
        for finger, js in self.finger_joints:
            if not js:
                raise ValueError(f"layout {self.name!r}: finger {finger!r} has no joints")
            for j in js:
                if j not in self.joints:
                    raise ValueError(f"layout {self.name!r}: finger {finger!r} names unknown joint {j!r}")
        fingers = dict(self.finger_joints)
        for var, finger in self.flexure_variables:
            if finger not in fingers:
                raise ValueError(f"layout {self.name!r}: flexure variable {var!r} names unknown finger {finger!r}")

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def columns(self, finger: str) -> np.ndarray:
        fingers = dict(self.finger_joints)
        if finger not in fingers:
            raise ValueError(f"layout {self.name!r}: unknown finger {finger!r}")
        return np.array([self.joints.index(j) for j in fingers[finger]])

    def to_dict(self) -> dict:
        return {"name": self.name, "joints": list(self.joints),
                "finger_joints": {f: list(js) for f, js in self.finger_joints},
                "flexure_variables": {a: b for a, b in self.flexure_variables}}

    @classmethod
    def from_dict(cls, d: dict) -> "GloveLayout":
        return cls(tuple(d["joints"]), tuple((f, tuple(js)) for f, js in d["finger_joints"].items()),
                   tuple(d["flexure_variables"].items()), d.get("name", "glove"))


def tekscan_grip() -> TactileLayout:
    """Default Tekscan Grip map: 360 cells, 15 regions, cells numbered region by region.

    Fingertips (distal) have 24 cells, middle and proximal phalanges 20, the thumb's two regions
    24 each, the palm the remaining 56.
    """
    regions, sizes = [], []
    regions += ["thumb_distal", "thumb_proximal"]
    sizes += [24, 24]
    for finger in FINGERS[1:]:
        regions += [f"{finger}_distal", f"{finger}_middle", f"{finger}_proximal"]
        sizes += [24, 20, 20]
    regions.append("palm")
    sizes.append(360 - sum(sizes))
    cell_region = np.repeat(np.arange(len(regions)), sizes)
    force = (("F1", "index_distal"), ("F2", "index_middle"), ("F3", "index_proximal"))
    return TactileLayout(tuple(regions), tuple(cell_region.tolist()), force, "tekscan_grip_360")


def cyberglove_22() -> GloveLayout:
    """Default CyberGlove 22-sensor map; thumb flexure from MCP and IP, others MCP, PIP, DIP."""
    joints = ["thumb_rotation", "thumb_mcp", "thumb_ip", "thumb_abduction",
              "index_mcp", "index_pip", "index_dip",
              "middle_mcp", "middle_pip", "middle_dip", "middle_index_abduction",
              "ring_mcp", "ring_pip", "ring_dip", "ring_middle_abduction",
              "little_mcp", "little_pip", "little_dip", "little_ring_abduction",
              "palm_arch", "wrist_flexion", "wrist_abduction"]
    fingers = [("thumb", ("thumb_mcp", "thumb_ip"))]
    fingers += [(f, (f"{f}_mcp", f"{f}_pip", f"{f}_dip")) for f in FINGERS[1:]]
    return GloveLayout(tuple(joints), tuple(fingers), (("X", "index"),), "cyberglove_22")
