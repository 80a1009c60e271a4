"""Tube-rack geometry from ``rack.yaml``.

Rack frame: origin at the centre of the rack's footprint on the table, x along the long side (col grows with x),
y along the short side with row 0 at +y, z up. Seen from a camera above with image u along +x, row grows with image v
and col with image u, so row 0 / col 0 is the slot nearest the image's top-left corner.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cellsight.core.errors import ConfigError, InputError


@dataclass(frozen=True)
class RackModel:
    """A rows x cols rack; lengths in millimetres as in rack.yaml (``pitch_mm`` = (along cols x, along rows y))."""

    name: str
    rows: int
    cols: int
    pitch_mm: tuple[float, float]
    slot_diameter_mm: float
    top_height_mm: float
    size_mm: tuple[float, float, float]
    #: Floor of the slots (wells) above the table; the tubes stand on it. Not in the minimal schema: default 3 mm.
    base_height_mm: float = 3.0

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ConfigError(f"rack {self.name}: rows and cols must be >= 1")
        px, py = self.pitch_mm
        if min(px, py) <= 0 or self.slot_diameter_mm <= 0 or self.slot_diameter_mm > min(px, py):
            raise ConfigError(f"rack {self.name}: slot_diameter_mm must be positive and not exceed the pitch")
        if self.size_mm[0] < self.cols * px - 1e-6 or self.size_mm[1] < self.rows * py - 1e-6:
            raise ConfigError(f"rack {self.name}: size_mm {list(self.size_mm)} is smaller than the slot grid")
        if not 0 <= self.base_height_mm < self.top_height_mm:
            raise ConfigError(f"rack {self.name}: need 0 <= base_height_mm < top_height_mm")

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "rack.yaml") -> RackModel:
        try:
            return cls(
                name=str(d.get("name", "rack")),
                rows=int(d["rows"]),
                cols=int(d["cols"]),
                pitch_mm=tuple(float(x) for x in d["pitch_mm"]),  # type: ignore[arg-type]
                slot_diameter_mm=float(d["slot_diameter_mm"]),
                top_height_mm=float(d["top_height_mm"]),
                size_mm=tuple(float(x) for x in d["size_mm"]),  # type: ignore[arg-type]
                base_height_mm=float(d.get("base_height_mm", 3.0)),
            )
        except KeyError as e:
            raise ConfigError(f"{source}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{source}: invalid value ({e})") from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> RackModel:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: no such rack file")
        try:
            d = yaml.safe_load(p.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"{p}: invalid YAML ({e.__class__.__name__})") from None
        if not isinstance(d, dict):
            raise ConfigError(f"{p}: expected a mapping")
        return cls.from_dict(d, str(p))

    @classmethod
    def standard(cls, name: str = "rack_5x10") -> RackModel:
        """A rack shipped with cellsight (``cellsight/sim/racks/<name>.yaml``)."""
        p = Path(__file__).resolve().parent.parent / "sim" / "racks" / f"{name}.yaml"
        if not p.exists():
            raise ConfigError(f"unknown standard rack {name!r}")
        return cls.from_yaml(p)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["pitch_mm"], d["size_mm"] = list(self.pitch_mm), list(self.size_mm)
        return d

    def to_yaml(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        p.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        return p

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def well_depth_m(self) -> float:
        return (self.top_height_mm - self.base_height_mm) / 1000.0

    def slot_xy(self, row: int | np.ndarray, col: int | np.ndarray) -> np.ndarray:
        """Slot centre(s) (..., 2) in the rack frame, metres."""
        px, py = (p / 1000.0 for p in self.pitch_mm)
        x = (np.asarray(col, float) - (self.cols - 1) / 2) * px
        y = ((self.rows - 1) / 2 - np.asarray(row, float)) * py
        return np.stack([x, y], axis=-1)

    def slot_centers(self) -> np.ndarray:
        """(rows, cols, 3) slot centres on the top-plate surface, rack frame, metres."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        xy = self.slot_xy(r, c)
        return np.concatenate([xy, np.full((*xy.shape[:2], 1), self.top_height_mm / 1000.0)], axis=-1)

    def max_tilt_deg(self, tube_diameter_mm: float) -> float:
        """Largest lean of a tube of this diameter standing in a slot: the tube touches the well wall at the floor on
        one side and at the top plate on the other, i.e. H tan(t) + d / cos(t) = D (H well depth, D slot diameter)."""
        D, d, H = self.slot_diameter_mm, tube_diameter_mm, self.top_height_mm - self.base_height_mm
        if d >= D:
            return 0.0
        lo, hi = 0.0, math.radians(45)
        for _ in range(60):
            mid = (lo + hi) / 2
            if H * math.tan(mid) + d / math.cos(mid) <= D:
                lo = mid
            else:
                hi = mid
        return math.degrees(lo)
