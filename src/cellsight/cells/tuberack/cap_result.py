"""The caps extracted in one view as one result object: ``Caps``, a thin view over ``core.Instances`` (masks,
boxes and the per-cap fields as parallel arrays), and ``Cap``, the light per-cap record ``caps[i]`` gives."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, overload

import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.instances import Instances


@dataclass
class Cap:
    """One extracted cap, a light record of ``Caps`` (``caps[i]``); its mask stays in ``Caps.masks``. Lengths in
    the names' units; ``center_px`` (2,) pixels, ``center_camera_m`` / ``center_world_m`` (3,) metres."""

    row: int
    col: int
    center_px: np.ndarray
    center_camera_m: np.ndarray
    center_world_m: np.ndarray
    diameter_mm: float
    height_above_rack_mm: float
    tilt_deg: float
    box_xyxy: tuple[int, int, int, int]
    n_points: int
    relief_mm: float = 0.0  # highest surface above the median top surface (a raised centre)

    def to_json(self) -> dict[str, Any]:
        return {"row": self.row, "col": self.col, "center_px": np.round(self.center_px, 2).tolist(),
                "center_camera_m": np.round(self.center_camera_m, 5).tolist(),
                "center_world_m": np.round(self.center_world_m, 5).tolist(),
                "diameter_mm": round(self.diameter_mm, 2), "height_above_rack_mm": round(self.height_above_rack_mm, 2),
                "tilt_deg": round(self.tilt_deg, 2), "box_xyxy": list(self.box_xyxy), "n_points": self.n_points,
                "relief_mm": round(self.relief_mm, 2)}


#: Per-cap fields of ``Caps`` kept in ``Instances.data``: name -> (shape of one entry, dtype, JSON decimals).
CAP_FIELDS: dict[str, tuple[tuple[int, ...], type, int | None]] = {
    "slot": ((2,), np.int64, None),  # (row, col)
    "center_px": ((2,), np.float64, 2),
    "center_camera_m": ((3,), np.float64, 5),
    "center_world_m": ((3,), np.float64, 5),
    "diameter_mm": ((), np.float64, 2),
    "height_above_rack_mm": ((), np.float64, 2),
    "tilt_deg": ((), np.float64, 2),
    "relief_mm": ((), np.float64, 2),
    "n_points": ((), np.int64, None),
}


def _cap_field(name: str, doc: str) -> property:
    return property(lambda self: self.instances.data[name], doc=doc)


@dataclass
class Caps:
    """The caps extracted in one view: a thin view over ``core.Instances`` with N caps, ``masks`` (N, H, W) bool
    over the view's image (the cap's top-surface pixels), ``boxes_xyxy`` (N, 4) float32 pixels (pixel-edge), and
    the per-cap fields of ``CAP_FIELDS`` as parallel arrays in ``instances.data`` (read them as attributes:
    ``caps.diameter_mm`` (N,), ``caps.center_world_m`` (N, 3), ...).

    ``caps[i]`` (an integer) is the light record ``Cap`` of cap i; a slice, index or boolean array gives a new
    ``Caps``; iterating yields the records. ``to_json()`` / ``from_json()`` at the edge (masks as COCO RLE)."""

    instances: Instances

    def __post_init__(self) -> None:
        inst = self.instances
        if inst.masks is None:
            raise InputError("Caps: the instances need masks (N, H, W)")
        missing = set(CAP_FIELDS) - set(inst.data)
        if missing:
            raise InputError(f"Caps: instances.data lacks {sorted(missing)}")
        for name, (shape, dtype, _) in CAP_FIELDS.items():
            inst.data[name] = np.asarray(inst.data[name], dtype).reshape((len(inst), *shape))

    @classmethod
    def empty(cls, shape: tuple[int, int]) -> Caps:
        """No caps in a view of ``shape`` (H, W)."""
        return cls.from_records([], [], shape)

    @classmethod
    def from_records(cls, records: list[Cap], pixels: list[tuple[np.ndarray, np.ndarray]], shape: tuple[int, int]
                     ) -> Caps:
        """Caps from records and each cap's pixels (ys, xs) in a view of ``shape`` (H, W)."""
        masks = np.zeros((len(records), *shape), bool)
        for m, (ys, xs) in zip(masks, pixels):
            m[ys, xs] = True
        data = {name: np.array([getattr(c, name) if name != "slot" else (c.row, c.col) for c in records], dtype
                               ).reshape((len(records), *shp)) for name, (shp, dtype, _) in CAP_FIELDS.items()}
        boxes = np.array([c.box_xyxy for c in records], np.float32).reshape(-1, 4)
        return cls(Instances(boxes, masks=masks, data=data))

    def __len__(self) -> int:
        return len(self.instances)

    def __iter__(self) -> Iterator[Cap]:
        return (self[i] for i in range(len(self)))

    @overload
    def __getitem__(self, index: int | np.integer) -> Cap: ...

    @overload
    def __getitem__(self, index: slice | np.ndarray | list[int]) -> Caps: ...

    def __getitem__(self, index: int | np.integer | slice | np.ndarray | list[int]) -> Cap | Caps:
        if not isinstance(index, int | np.integer):
            return Caps(self.instances[index])
        d = self.instances.data
        i = int(index)
        r, c = (int(v) for v in d["slot"][i])
        # Types as extraction made them: the height is a NumPy float (analyze.py rounds it with NumPy's rule).
        return Cap(r, c, d["center_px"][i], d["center_camera_m"][i], d["center_world_m"][i],
                   float(d["diameter_mm"][i]), d["height_above_rack_mm"][i], float(d["tilt_deg"][i]),
                   tuple(int(v) for v in self.instances.boxes_xyxy[i]), int(d["n_points"][i]), float(d["relief_mm"][i]))

    @property
    def masks(self) -> np.ndarray:
        """(N, H, W) bool: each cap's top-surface pixels."""
        return self.instances.masks

    @property
    def boxes_xyxy(self) -> np.ndarray:
        return self.instances.boxes_xyxy

    @property
    def slots(self) -> list[tuple[int, int]]:
        """(row, col) of each cap."""
        return [(int(r), int(c)) for r, c in self.instances.data["slot"]]

    center_px = _cap_field("center_px", "(N, 2) float64 pixels: the top centre projected into the view.")
    center_camera_m = _cap_field("center_camera_m", "(N, 3) float64 metres, camera frame.")
    center_world_m = _cap_field("center_world_m", "(N, 3) float64 metres, world frame.")
    diameter_mm = _cap_field("diameter_mm", "(N,) float64.")
    height_above_rack_mm = _cap_field("height_above_rack_mm", "(N,) float64: top centre above the top plate.")
    tilt_deg = _cap_field("tilt_deg", "(N,) float64: top surface normal from the rack's z axis.")
    relief_mm = _cap_field("relief_mm", "(N,) float64: highest surface above the median top surface.")
    n_points = _cap_field("n_points", "(N,) int64: top-surface points within the measured radius.")

    def to_json(self) -> dict[str, Any]:
        """``Instances.to_json`` with the per-cap fields rounded as in ``Cap.to_json``."""
        out = self.instances.to_json()
        for name, (_, _, decimals) in CAP_FIELDS.items():
            v = self.instances.data[name]
            out["data"][name] = (v if decimals is None else np.round(v, decimals)).tolist()
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Caps:
        return cls(Instances.from_json(d))
