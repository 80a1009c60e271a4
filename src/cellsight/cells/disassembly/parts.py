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

from cellsight.cells.disassembly.results import Parts
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import transform_points
from cellsight.core.instances import Instances
from cellsight.models.runtime import cached_model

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


def part_centers(masks: np.ndarray, frame: RGBDFrame, pixel_map: Any = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per mask (N, H, W): centroid (N, 2) px, area (N,) px, and the 3-D centre in the frame's camera and in the
    world (N, 3) each, NaN where unknown: the median of the mask's points from the frame's depth, else of at most
    ``MAX_LIFT_PX`` of its pixels lifted by ``pixel_map`` (world only)."""
    n = len(masks)
    centers_px, areas = np.zeros((n, 2)), np.zeros(n, np.int64)
    cam, world = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    xyz = frame.xyz() if frame.has_depth else None
    for k, m in enumerate(masks):
        vs, us = np.nonzero(m)
        centers_px[k], areas[k] = (us.mean(), vs.mean()), len(us)
        if xyz is not None:
            pc = _median_point(xyz[vs, us])
            if pc is not None:
                cam[k] = pc
                if frame.T_world_camera is not None:
                    world[k] = transform_points(frame.T_world_camera, pc[None])[0]
        elif pixel_map is not None:
            step = max(1, len(us) // MAX_LIFT_PX)
            pw = _median_point(pixel_map(np.column_stack([us[::step], vs[::step]]).astype(np.float64)))
            if pw is not None:
                world[k] = pw
    return centers_px, areas, cam, world


def detect_parts(model: PartsModel, frame: RGBDFrame, image: str, pixel_map: Any = None) -> Parts:
    """Parts in ``frame`` (named ``image`` in the document: "top" | "rgbd"), empty masks dropped: class ids are
    the taxonomy's (1-12, core.classes.PART_CLASSES), masks at the frame's resolution, 3-D centres where known:
    ``centers_camera_m`` (the frame's camera; RGB-D frame only), ``centers_world_m`` (needs the frame's
    T_world_camera, or the pixel map for the top frame). ``to_json()`` gives the predicate dicts."""
    inst = model.segmenter.segment(frame)
    if inst.masks is None:
        if len(inst):
            raise InputError(f"{model.folder}: the parts model gave instances without masks")
        inst = Instances.empty(*frame.intrinsics.shape)
    assert inst.masks is not None
    return _to_parts(inst, frame, image, pixel_map)


def _to_parts(inst: Instances, frame: RGBDFrame, image: str, pixel_map: Any = None) -> Parts:
    """Model instances (class ids 0-11, masks at the frame's resolution) -> Parts, empty masks dropped."""
    from cellsight.core.classes import PART_CLASSES

    ids = np.array(sorted(PART_CLASSES), np.int64)
    assert inst.masks is not None
    inst = inst[inst.masks.any(axis=(1, 2))]
    centers_px, areas, cam, world = part_centers(inst.masks, frame, pixel_map)
    data = {"centers_px": centers_px, "areas_px": areas, "centers_camera_m": cam, "centers_world_m": world}
    return Parts(Instances(inst.boxes_xyxy, inst.masks, inst.scores, ids[inst.class_ids], data), image)


def pad_to_aspect(rgb: np.ndarray, aspect: float) -> tuple[np.ndarray, tuple[int, int]]:
    """``rgb`` centred on a canvas of width / height ``aspect`` filled with the median colour of its border (the
    background, in a photo of a drive), and the (x, y) offset of the photo in it. The model then sees the drive
    undistorted: it was trained on 4:3 frames, which ``prepare`` resizes without padding."""
    h, w = rgb.shape[:2]
    W, H = (max(w, round(h * aspect)), h) if w / h < aspect else (w, max(h, round(w / aspect)))
    if (W, H) == (w, h):
        return rgb, (0, 0)
    edge = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]])
    canvas = np.empty((H, W, 3), np.uint8)
    canvas[:] = np.median(edge, axis=0).astype(np.uint8)
    x0, y0 = (W - w) // 2, (H - h) // 2
    canvas[y0:y0 + h, x0:x0 + w] = rgb
    return canvas, (x0, y0)


def detect_parts_image(model: PartsModel, rgb: np.ndarray, image: str = "photo") -> Parts:
    """Parts in a plain (H, W, 3) uint8 RGB image of any size (rgb models only): padded to the model's aspect ratio
    (``pad_to_aspect``), resized to its input as for a frame, masks decoded at the photo's resolution and cut back
    to it. No 3-D centres (no camera)."""
    from cellsight.core.camera import CameraIntrinsics

    if model.variant != "rgb":
        raise InputError(f"{model.folder}: a {model.variant} parts model needs depth; a plain photo has none "
                         "(use an rgb model, e.g. the shipped parts_rgb)")
    h, w = rgb.shape[:2]
    iw, ih = model.segmenter.config.input_size
    canvas, (x0, y0) = pad_to_aspect(rgb, iw / ih)
    big = RGBDFrame(CameraIntrinsics.from_fov(canvas.shape[1], canvas.shape[0], 50.0), rgb=canvas)
    inst = model.segmenter.segment(big)
    if inst.masks is None or not len(inst):
        inst = Instances.empty(h, w)
    else:
        boxes = inst.boxes_xyxy - np.array([x0, y0, x0, y0], np.float32)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        inst = Instances(boxes, masks=inst.masks[:, y0:y0 + h, x0:x0 + w], scores=inst.scores,
                         class_ids=inst.class_ids)
    return _to_parts(inst, RGBDFrame(CameraIntrinsics.from_fov(w, h, 50.0), rgb=rgb), image)


def cached_parts_model(folder: str | Path) -> PartsModel:
    """``load_parts_model`` once per folder and process (analyzing many scenes reuses the ONNX session)."""
    return cached_model("parts", str(Path(folder).resolve()), lambda: load_parts_model(folder))
