"""Hard-drive part instances for the predicates: a parts model (MaskNet trained by ``cellsight train parts``) run on
the top frame (``rgb`` variant) or the 45-degree RGB-D frame (``rgbxyz`` variant), each part lifted to 3-D.

A parts model folder holds ``masknet.onnx`` + ``masknet.json`` whose classes are the 12 part classes (preset
``hdd-parts``). Shipped ones live in ``cellsight/models/parts_rgb`` and ``parts_rgbxyz``; ``find_parts_models()``
lists those present.

3-D centres: the median of the part's mask pixels in 3-D, from the frame's own depth (RGB-D frame) or through the
pixel -> 3-D map (top frame, at most ``MAX_LIFT_PX`` mask pixels sampled evenly). The median of the pixels, not the
pixel at the 2-D centroid: the centroid of an annulus (platter, clamp) lies in its hole. On the top frame only the
mask pixels the RGB-D camera also sees are lifted, so a large part partly hidden from it (the base's walls and floor)
gets the centre of its seen portion (tests: small parts within 3 mm of the exact depth's, the base within 30 mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import transform_points
from cellsight.core.rle import encode_mask

MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
SHIPPED_VARIANTS = ("rgb", "rgbxyz")
MAX_LIFT_PX = 400  # mask pixels lifted through the kNN pixel map per part (its cost is per query)


@dataclass
class PartsModel:
    """A loaded parts model: ``variant`` ("rgb" | "rgbxyz"), the frame it expects ("top" | "rgbd")."""

    folder: Path
    variant: str
    segmenter: Any

    @property
    def image(self) -> str:
        return "rgbd" if self.variant == "rgbxyz" else "top"


def load_parts_model(folder: str | Path) -> PartsModel:
    """Load a parts model folder; InputError (one line) when it is missing or not a 12-class parts model."""
    from cellsight.core.classes import HDD_PARTS
    from cellsight.segment.masknet.infer import MaskNetSegmenter

    p = Path(folder)
    if not p.is_dir():
        raise InputError(f"{p}: no such parts model folder (train one with `cellsight train parts --out DIR`)")
    if not (p / "masknet.json").is_file() or not (p / "masknet.onnx").is_file():
        raise InputError(f"{p}: not a parts model folder (expected masknet.onnx and masknet.json from "
                         "`cellsight train parts`)")
    seg = MaskNetSegmenter(p)
    if tuple(seg.config.class_names) != HDD_PARTS.names:
        raise InputError(f"{p}: a MaskNet model for {', '.join(seg.config.class_names)}, not the 12 HDD part "
                         "classes (train it with `cellsight train parts`)")
    return PartsModel(p, seg.config.modalities, seg)


def find_parts_models() -> list[Path]:
    """Shipped parts model folders present in ``cellsight/models`` (rgb first)."""
    folders = [MODELS_DIR / f"parts_{v}" for v in SHIPPED_VARIANTS]
    return [f for f in folders if (f / "masknet.onnx").is_file()]


def _median_point(points: np.ndarray) -> np.ndarray | None:
    ok = np.all(np.isfinite(points), axis=1)
    return np.median(points[ok], axis=0) if ok.any() else None


def _r(v: np.ndarray, nd: int = 6) -> list[float]:
    return [round(float(x), nd) for x in v]


def detect_parts(model: PartsModel, frame: RGBDFrame, image: str, pixel_map: Any = None) -> list[dict[str, Any]]:
    """Parts in ``frame`` (named ``image`` in the document: "top" | "rgbd") as predicate dicts:
    ``class`` (name), ``class_id`` (taxonomy id 1-12, core.classes.PART_CLASSES), ``score``, ``image``,
    ``box_xyxy`` (px), ``center_px`` (mask centroid, px), ``area_px``, ``mask`` (COCO RLE at the frame's
    resolution) and, when 3-D is known, ``center_camera_m`` (the frame's camera; RGB-D frame only) and
    ``center_world_m`` (needs the frame's T_world_camera, or the pixel map for the top frame)."""
    from cellsight.core.classes import PART_CLASSES

    ids = sorted(PART_CLASSES)
    inst = model.segmenter.segment(frame)
    xyz = frame.xyz() if frame.has_depth else None
    out = []
    for k in range(len(inst)):
        m = inst.masks[k]
        vs, us = np.nonzero(m)
        if not len(us):
            continue
        c = int(inst.class_ids[k])
        d: dict[str, Any] = {"class": PART_CLASSES[ids[c]], "class_id": ids[c],
                             "score": round(float(inst.scores[k]), 4), "image": image,
                             "box_xyxy": _r(inst.boxes_xyxy[k], 2),
                             "center_px": [round(float(us.mean()), 2), round(float(vs.mean()), 2)],
                             "area_px": int(len(us))}
        if xyz is not None:
            pc = _median_point(xyz[vs, us])
            if pc is not None:
                d["center_camera_m"] = _r(pc)
                if frame.T_world_camera is not None:
                    d["center_world_m"] = _r(transform_points(frame.T_world_camera, pc[None])[0])
        elif pixel_map is not None:
            step = max(1, len(us) // MAX_LIFT_PX)
            pw = _median_point(pixel_map(np.column_stack([us[::step], vs[::step]]).astype(np.float64)))
            if pw is not None:
                d["center_world_m"] = _r(pw)
        d["mask"] = encode_mask(m)
        out.append(d)
    return out


_LOADED: dict[str, PartsModel] = {}


def cached_parts_model(folder: str | Path) -> PartsModel:
    """``load_parts_model`` once per folder and process (analyzing many scenes reuses the ONNX session)."""
    key = str(Path(folder).resolve())
    if key not in _LOADED:
        _LOADED[key] = load_parts_model(folder)
    return _LOADED[key]
