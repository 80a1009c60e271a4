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

from cellsight.core.errors import ConfigError, InputError, read_float, read_floats, read_int
from cellsight.core.files import check_yaml_nesting, write_atomic

# Physical bounds of a rack. They keep a typo (22000 mm for 220 mm, rows: 5000) from reaching code that allocates
# per-slot arrays or renders the rack (a 22 m rack of 22 mm slots is a million slots and tens of GB): refused here,
# before anything is built from the model.
#: Slots along a side: the largest lab racks and plates have 8 x 12 (96) to 16 x 24 (384) wells; 64 leaves room.
MAX_SLOTS_PER_SIDE = 64
#: Any rack side and height (mm): a rack is a bench-top object that fits a robot cell's view; 2 m is generous.
MAX_RACK_SIZE_MM = 2000.0
#: Centre-to-centre slot pitch (mm): from below a 1536-well plate's 2.25 mm to far above any tube rack's ~30 mm.
PITCH_RANGE_MM = (2.0, 200.0)
#: A rack.yaml is a dozen lines; anything past 1 MiB is not one.
MAX_RACK_YAML_BYTES = 1 << 20


@dataclass(frozen=True)
class RackModel:
    """A rows x cols rack; lengths in millimetres as in rack.yaml (``pitch_mm`` = (along cols x, along rows y),
    ``size_mm`` = (length along cols, width along rows, height)). Sizes are checked against the physical bounds
    above (ConfigError)."""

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
        where = f"rack {self.name!r}"
        for f in ("rows", "cols"):
            read_int(getattr(self, f), f, where, 1, MAX_SLOTS_PER_SIDE)
        px, py = read_floats(self.pitch_mm, "pitch_mm", where, 2, *PITCH_RANGE_MM, unit=" mm")
        read_floats(self.size_mm, "size_mm", where, 3, 0.0, MAX_RACK_SIZE_MM, unit=" mm")
        for f in ("slot_diameter_mm", "top_height_mm", "base_height_mm"):
            read_float(getattr(self, f), f, where, 0.0, MAX_RACK_SIZE_MM, unit=" mm")
        if not 0 < self.slot_diameter_mm <= min(px, py):
            raise ConfigError(f"{where}: slot_diameter_mm must be positive and not exceed the pitch")
        if self.size_mm[0] < self.cols * px - 1e-6 or self.size_mm[1] < self.rows * py - 1e-6:
            raise ConfigError(f"{where}: size_mm {list(self.size_mm)} is smaller than the slot grid")
        if not 0 <= self.base_height_mm < self.top_height_mm:
            raise ConfigError(f"{where}: need 0 <= base_height_mm < top_height_mm")
        if self.top_height_mm > self.size_mm[2] + 1e-6:
            raise ConfigError(f"{where}: top_height_mm {self.top_height_mm:g} is above the rack's height "
                              f"size_mm[2] = {self.size_mm[2]:g}")

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "rack.yaml") -> RackModel:
        """Strictly typed fields: rows/cols integers (2.7 is refused, not truncated), lengths finite numbers in mm,
        ``pitch_mm`` 2 and ``size_mm`` 3 values; ConfigError "<source>: <field> ..."."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: expected a mapping of rack fields")
        missing = [k for k in ("rows", "cols", "pitch_mm", "slot_diameter_mm", "top_height_mm", "size_mm")
                   if k not in d]
        if missing:
            raise ConfigError(f"{source}: missing field(s) {', '.join(missing)}")
        name = d.get("name", "rack")
        if not isinstance(name, str | int | float) or isinstance(name, bool):
            raise ConfigError(f"{source}: name must be a string, got {type(name).__name__}")
        model = dict(
            name=str(name),
            rows=read_int(d["rows"], "rows", source, 1, MAX_SLOTS_PER_SIDE),
            cols=read_int(d["cols"], "cols", source, 1, MAX_SLOTS_PER_SIDE),
            pitch_mm=read_floats(d["pitch_mm"], "pitch_mm", source, 2, *PITCH_RANGE_MM, unit=" mm"),
            slot_diameter_mm=read_float(d["slot_diameter_mm"], "slot_diameter_mm", source, 0.0, MAX_RACK_SIZE_MM,
                                        unit=" mm"),
            top_height_mm=read_float(d["top_height_mm"], "top_height_mm", source, 0.0, MAX_RACK_SIZE_MM, unit=" mm"),
            size_mm=read_floats(d["size_mm"], "size_mm", source, 3, 0.0, MAX_RACK_SIZE_MM, unit=" mm"),
            base_height_mm=read_float(d.get("base_height_mm", 3.0), "base_height_mm", source, 0.0, MAX_RACK_SIZE_MM,
                                      unit=" mm"),
        )
        try:
            return cls(**model)  # type: ignore[arg-type]
        except ConfigError as e:
            raise ConfigError(f"{source}: {str(e).removeprefix(f'rack {str(name)!r}: ')}") from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> RackModel:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: no such rack file")
        if p.stat().st_size > MAX_RACK_YAML_BYTES:
            raise ConfigError(f"{p}: {p.stat().st_size} bytes is too large for a rack.yaml")
        try:
            text = p.read_bytes().decode("utf-8-sig")
            check_yaml_nesting(text, str(p))
            d = yaml.safe_load(text)
        except UnicodeDecodeError:
            raise ConfigError(f"{p}: not a text file (rack.yaml must be UTF-8 YAML)") from None
        except (yaml.YAMLError, RecursionError) as e:
            raise ConfigError(f"{p}: invalid YAML ({e.__class__.__name__})") from None
        except OSError as e:
            raise InputError(f"{p}: cannot read ({e.strerror})") from None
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
        return write_atomic(p, yaml.safe_dump(self.to_dict(), sort_keys=False))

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
