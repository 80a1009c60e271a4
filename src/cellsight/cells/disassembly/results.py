"""The disassembly cell's results: screws, gaps and parts, each a thin typed view over one ``core.Instances``.

Every view holds an ``Instances`` (``boxes_xyxy``, ``masks``, ``scores``, ``class_ids``) whose ``data`` carries the
per-instance fields under the names of its accessors (``centers_px``, ``volumes_cm3``, ...). Indexing with a slice or
an index / boolean array returns a new view; ``to_json()`` writes the cell's JSON (screws.json, gaps.json and the
``screws`` / ``gaps`` / ``parts`` lists of predicates.json).

>>> s = Screws.from_circles(np.array([[10.0, 20.0]]), np.array([4.0]), np.array([0.9]))
>>> s.boxes_xyxy.tolist(), len(s)
([[6.0, 16.0, 14.0, 24.0]], 1)
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, TypeVar

import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.instances import Instances

V = TypeVar("V", bound="InstancesView")


def _r(values: Any, nd: int) -> list[float]:
    return [round(float(v), nd) for v in values]


@dataclass
class InstancesView:
    """Base of the typed views: ``instances`` plus the ``data`` fields a subclass requires (``FIELDS``: name ->
    shape of one instance's entry) or allows (``OPTIONAL``)."""

    instances: Instances
    FIELDS: ClassVar[dict[str, tuple[int, ...]]] = {}
    OPTIONAL: ClassVar[dict[str, tuple[int, ...]]] = {}

    def __post_init__(self) -> None:
        data = self.instances.data
        for name, shape in {**self.FIELDS, **self.OPTIONAL}.items():
            if name not in data:
                if name in self.FIELDS:
                    raise InputError(f"{type(self).__name__}: instances.data has no {name!r}")
                continue
            if np.shape(data[name])[1:] != shape:
                raise InputError(f"{type(self).__name__}: data[{name!r}] entries have shape "
                                 f"{np.shape(data[name])[1:]}, expected {shape}")

    def __len__(self) -> int:
        return len(self.instances)

    def select(self: V, index: slice | np.ndarray | list[int]) -> V:
        """The instances at a slice, an index array or a boolean array, as the same view."""
        return replace(self, instances=self.instances[index])

    def _optional(self, name: str) -> np.ndarray | None:
        return self.instances.data.get(name)


# --- screws ------------------------------------------------------------------------------------------------------

@dataclass
class Screws(InstancesView):
    """Screw heads: ``centers_px`` (N, 2) float32 px, ``radii_px`` (N,) float32 px, ``scores`` (N,) and the boxes of
    the circles; when a scale is known also ``centers_camera_m`` (N, 3) camera frame m and ``diameters_mm`` (N,)
    (NaN where the depth is unknown)."""

    FIELDS: ClassVar[dict[str, tuple[int, ...]]] = {"centers_px": (2,), "radii_px": ()}
    OPTIONAL: ClassVar[dict[str, tuple[int, ...]]] = {"centers_camera_m": (3,), "diameters_mm": ()}

    @classmethod
    def from_circles(cls, centers_px: np.ndarray, radii_px: np.ndarray, scores: np.ndarray,
                     centers_camera_m: np.ndarray | None = None, diameters_mm: np.ndarray | None = None) -> Screws:
        """Screws from circles; the box of each is its bounding square (float32, as the centres and radii)."""
        c = np.asarray(centers_px, np.float32).reshape(-1, 2)
        r = np.asarray(radii_px, np.float32).reshape(-1)
        data: dict[str, np.ndarray] = {"centers_px": c, "radii_px": r}
        if centers_camera_m is not None:
            data["centers_camera_m"] = np.asarray(centers_camera_m, np.float64).reshape(-1, 3)
            data["diameters_mm"] = np.asarray(diameters_mm, np.float64).reshape(-1)
        boxes = np.concatenate([c - r[:, None], c + r[:, None]], 1).astype(np.float32)
        return cls(Instances(boxes, scores=np.asarray(scores, np.float32).reshape(-1), data=data))

    @property
    def centers_px(self) -> np.ndarray:
        return self.instances.data["centers_px"]

    @property
    def radii_px(self) -> np.ndarray:
        return self.instances.data["radii_px"]

    @property
    def scores(self) -> np.ndarray:
        assert self.instances.scores is not None
        return self.instances.scores

    @property
    def boxes_xyxy(self) -> np.ndarray:
        return self.instances.boxes_xyxy

    @property
    def centers_camera_m(self) -> np.ndarray | None:
        return self._optional("centers_camera_m")

    @property
    def diameters_mm(self) -> np.ndarray | None:
        return self._optional("diameters_mm")

    def with_3d(self, centers_camera_m: np.ndarray, diameters_mm: np.ndarray) -> Screws:
        """The same screws with 3-D centres (N, 3) camera frame m and head diameters (N,) mm (NaN: unknown)."""
        data = {**self.instances.data, "centers_camera_m": np.asarray(centers_camera_m, np.float64).reshape(-1, 3),
                "diameters_mm": np.asarray(diameters_mm, np.float64).reshape(-1)}
        return replace(self, instances=replace(self.instances, data=data))

    def to_json(self) -> list[dict[str, Any]]:
        """screws.json's ``screws`` list: centre, radius, score and box; 3-D centre and diameter where known."""
        out = []
        cam, dia = self.centers_camera_m, self.diameters_mm
        for i in range(len(self)):
            d: dict[str, Any] = {"center_px": _r(self.centers_px[i], 2), "radius_px": round(float(self.radii_px[i]), 2),
                                 "score": round(float(self.scores[i]), 4), "box_xyxy": _r(self.boxes_xyxy[i], 2)}
            if cam is not None and dia is not None and np.all(np.isfinite(cam[i])):
                d["center_camera_m"] = _r(cam[i], 6)
                d["diameter_mm"] = round(float(dia[i]), 2)
            out.append(d)
        return out


# --- gaps --------------------------------------------------------------------------------------------------------

@dataclass
class Gap:
    """One gap: centre and axis-aligned bounds in the camera frame (m), volume (cm^3), opening area (mm^2), depth
    below the surface (mm) and the image pixels of its points (organised input only)."""

    center_camera_m: np.ndarray
    bounds_camera_m: np.ndarray
    volume_cm3: float
    area_mm2: float
    depth_mm: float
    n_points: int
    mask: np.ndarray | None = field(default=None, repr=False)

    def to_json(self, T_world_camera: np.ndarray | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "center_camera_m": _r(self.center_camera_m, 6),
            "volume_cm3": round(self.volume_cm3, 4),
            "bounds_camera_m": [_r(b, 6) for b in self.bounds_camera_m],
            "area_mm2": round(self.area_mm2, 2), "depth_mm": round(self.depth_mm, 2), "n_points": self.n_points,
        }
        if T_world_camera is not None:
            R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
            lo, hi = self.bounds_camera_m
            c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]) @ R.T + t
            d["center_world_m"] = _r(R @ self.center_camera_m + t, 6)
            d["bounds_world_m"] = [_r(c.min(0), 6), _r(c.max(0), 6)]
        return d


@dataclass
class Gaps(InstancesView):
    """Gaps as parallel arrays: ``centers_camera_m`` (N, 3), ``bounds_camera_m`` (N, 2, 3) (min, max corner),
    ``volumes_cm3``, ``areas_mm2``, ``depths_mm`` (N,) float64, ``n_points`` (N,) int64; ``masks`` (N, H, W) for a
    depth frame (boxes from them), None for a bare cloud (boxes NaN: no pixels). ``gaps[i]`` and iteration give
    ``Gap`` records."""

    FIELDS: ClassVar[dict[str, tuple[int, ...]]] = {
        "centers_camera_m": (3,), "bounds_camera_m": (2, 3), "volumes_cm3": (), "areas_mm2": (), "depths_mm": (),
        "n_points": ()}

    @classmethod
    def from_records(cls, gaps: list[Gap], image_shape: tuple[int, int] | None = None) -> Gaps:
        """Stack ``Gap`` records; ``image_shape`` (H, W) when they come from a depth frame (each has a mask)."""
        n = len(gaps)
        data = {"centers_camera_m": np.array([g.center_camera_m for g in gaps], np.float64).reshape(n, 3),
                "bounds_camera_m": np.array([g.bounds_camera_m for g in gaps], np.float64).reshape(n, 2, 3),
                "volumes_cm3": np.array([g.volume_cm3 for g in gaps], np.float64),
                "areas_mm2": np.array([g.area_mm2 for g in gaps], np.float64),
                "depths_mm": np.array([g.depth_mm for g in gaps], np.float64),
                "n_points": np.array([g.n_points for g in gaps], np.int64)}
        if image_shape is None:
            return cls(Instances(np.full((n, 4), np.nan, np.float32), data=data))
        masks = np.zeros((n, *image_shape), bool)
        for i, g in enumerate(gaps):
            if g.mask is None:
                raise InputError("Gaps.from_records: a gap without a mask in a depth frame's gaps")
            masks[i] = g.mask
        return cls(Instances.from_masks(masks, data=data))

    @property
    def centers_camera_m(self) -> np.ndarray:
        return self.instances.data["centers_camera_m"]

    @property
    def bounds_camera_m(self) -> np.ndarray:
        return self.instances.data["bounds_camera_m"]

    @property
    def volumes_cm3(self) -> np.ndarray:
        return self.instances.data["volumes_cm3"]

    @property
    def areas_mm2(self) -> np.ndarray:
        return self.instances.data["areas_mm2"]

    @property
    def depths_mm(self) -> np.ndarray:
        return self.instances.data["depths_mm"]

    @property
    def n_points(self) -> np.ndarray:
        return self.instances.data["n_points"]

    @property
    def masks(self) -> np.ndarray | None:
        return self.instances.masks

    def record(self, i: int) -> Gap:
        """Gap ``i`` as a ``Gap`` record (its mask a view into ``masks``)."""
        masks = self.masks
        return Gap(self.centers_camera_m[i], self.bounds_camera_m[i], float(self.volumes_cm3[i]),
                   float(self.areas_mm2[i]), float(self.depths_mm[i]), int(self.n_points[i]),
                   None if masks is None else masks[i])

    def __getitem__(self, index: int | slice | np.ndarray | list[int]) -> Any:
        """An int gives a ``Gap`` record; a slice or an index / boolean array gives ``Gaps``."""
        if isinstance(index, int | np.integer):
            i = int(index)
            if not -len(self) <= i < len(self):
                raise IndexError(f"gap {i} of {len(self)}")
            return self.record(i % len(self))
        return self.select(index)

    def __iter__(self) -> Iterator[Gap]:
        return (self.record(i) for i in range(len(self)))

    def to_json(self, T_world_camera: np.ndarray | None = None) -> list[dict[str, Any]]:
        """gaps.json's ``gaps`` list (world centre and bounds too when ``T_world_camera`` is given)."""
        return [g.to_json(T_world_camera) for g in self]


@dataclass
class GapResult:
    """``detect_gaps``' output: the gaps (largest volume first), the surface level and threshold (heights above
    the support plane n . p + d = 0, camera frame, m), the number of points in the region of interest, step
    timings (ms)."""

    gaps: Gaps
    surface_height_m: float
    threshold_height_m: float
    plane_normal: np.ndarray
    plane_d: float
    roi_points: int
    timing_ms: dict[str, float]
    recesses: list[Recess] = field(default_factory=list)

    def to_json(self, T_world_camera: np.ndarray | None = None) -> dict[str, Any]:
        """gaps.json: status, gaps, surface height, support plane, recesses (largest first) and step timings."""
        return {"status": "ok", "gaps": self.gaps.to_json(T_world_camera),
                "surface_height_m": round(self.surface_height_m, 6),
                "support_plane": {"normal_camera": _r(self.plane_normal, 6), "offset_m": round(float(self.plane_d), 6)},
                "recesses": [r.to_json(T_world_camera) for r in self.recesses], "timing_ms": self.timing_ms}


@dataclass
class Recess:
    """A container's interior: a raised rim enclosing a lower floor (a bin, a drive's cavity). ``outline_camera_m``
    (K, 3) the outline at the rim's level, camera frame; ``rim_height_mm`` the rim's level above the floor;
    ``floor_normal_camera`` (3,) / ``floor_offset_m`` the floor plane n . p + d = 0 (n toward the camera);
    ``volume_cm3`` the space between the floor and the rim's level inside the outline (the empty container);
    ``free_volume_cm3`` that space less what is seen occupied from above (an object's unseen underside counts as
    occupied); ``area_mm2`` the outline's area; ``mask`` (H, W) bool its pixels (depth frames only)."""

    outline_camera_m: np.ndarray
    rim_height_mm: float
    floor_normal_camera: np.ndarray
    floor_offset_m: float
    volume_cm3: float
    free_volume_cm3: float
    area_mm2: float
    mask: np.ndarray | None = field(default=None, repr=False)

    def to_json(self, T_world_camera: np.ndarray | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "volume_cm3": round(self.volume_cm3, 2), "free_volume_cm3": round(self.free_volume_cm3, 2),
            "rim_height_mm": round(self.rim_height_mm, 2), "area_mm2": round(self.area_mm2, 1),
            "floor_plane": {"normal_camera": _r(self.floor_normal_camera, 6),
                            "offset_m": round(self.floor_offset_m, 6)},
            "outline_camera_m": [_r(p, 5) for p in self.outline_camera_m],
        }
        if self.mask is not None:
            ys, xs = np.nonzero(self.mask)
            d["box_xyxy"] = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1] if len(xs) else None
        if T_world_camera is not None:
            R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
            d["outline_world_m"] = [_r(R @ p + t, 5) for p in self.outline_camera_m]
        return d


# --- parts -------------------------------------------------------------------------------------------------------

@dataclass
class Parts(InstancesView):
    """Part instances found in one image (``image``: "top" | "rgbd"): ``masks`` (N, H, W), ``boxes_xyxy``,
    ``scores``, ``class_ids`` (taxonomy ids 1-12, ``core.classes.PART_CLASSES``), ``centers_px`` (N, 2) (mask
    centroid), ``areas_px`` (N,), and ``centers_camera_m`` / ``centers_world_m`` (N, 3), NaN where not known."""

    image: str = "rgbd"
    FIELDS: ClassVar[dict[str, tuple[int, ...]]] = {"centers_px": (2,), "areas_px": (), "centers_camera_m": (3,),
                                                    "centers_world_m": (3,)}

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.instances.masks is None:
            raise InputError("Parts: instances need masks")

    @property
    def masks(self) -> np.ndarray:
        assert self.instances.masks is not None
        return self.instances.masks

    @property
    def class_ids(self) -> np.ndarray:
        assert self.instances.class_ids is not None
        return self.instances.class_ids

    @property
    def class_names(self) -> list[str]:
        from cellsight.core.classes import PART_CLASSES

        return [PART_CLASSES[int(c)] for c in self.class_ids]

    @property
    def centers_px(self) -> np.ndarray:
        return self.instances.data["centers_px"]

    @property
    def areas_px(self) -> np.ndarray:
        return self.instances.data["areas_px"]

    @property
    def centers_camera_m(self) -> np.ndarray:
        return self.instances.data["centers_camera_m"]

    @property
    def centers_world_m(self) -> np.ndarray:
        return self.instances.data["centers_world_m"]

    def to_json(self) -> list[dict[str, Any]]:
        """The ``parts`` entries of predicates.json (without their ``id``): class, class_id, score, image, box,
        centre px, area px, the 3-D centres that are known, mask as COCO RLE."""
        from cellsight.core.rle import encode_mask

        inst, out = self.instances, []
        assert inst.scores is not None
        for k, name in enumerate(self.class_names):
            d: dict[str, Any] = {"class": name, "class_id": int(self.class_ids[k]),
                                 "score": round(float(inst.scores[k]), 4), "image": self.image,
                                 "box_xyxy": _r(inst.boxes_xyxy[k], 2), "center_px": _r(self.centers_px[k], 2),
                                 "area_px": int(self.areas_px[k])}
            for key, arr in (("center_camera_m", self.centers_camera_m), ("center_world_m", self.centers_world_m)):
                if np.all(np.isfinite(arr[k])):
                    d[key] = _r(arr[k], 6)
            d["mask"] = encode_mask(self.masks[k])
            out.append(d)
        return out
