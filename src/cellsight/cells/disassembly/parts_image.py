"""``cellsight disassembly parts``: the drive's parts in one image (a plain photo, a frame folder or a scene folder's
top view), with the drive's outline and the pixel scale, as one document (parts.json)::

    {"status": "ok" | "no_drive", "source": "photo" | "frame" | "scene", "image": {"width", "height"},
     "scale_px_per_mm": float | null, "scale_source": "depth" | "camera_pose" | "drive_outline" | null,
     "drive": {"found", "reason", "corners_px", "center_px", "length_px", "width_px", "angle_deg", "aspect", "fill",
               "form_factor", "form_factors_fitting", "scale_px_per_mm"},
     "parts": [{"id", "class", "class_id", "score", "image", "box_xyxy", "center_px", "area_px", "mask": COCO RLE,
                "center_camera_m" (frames with depth), "center_world_m" (posed frames with depth)}],
     "model": {"folder", "variant", "input_size"}, "timing_ms": {...}}

The part dicts are predicates.json's (``Parts.to_json``). The scale comes from the frame's depth
(median) when it has depth, else from the drive's outline (``localize.py``; it measures at the drive's top), else
from the camera's pose (its distance to the work surface, world z = 0). ``status`` is "no_drive" when no scale is
known: no drive outline was found (the reason is in ``drive``) and the image has no camera; the parts model's
detections are still listed (a drive cut by the frame edge has parts but no outline; an
image without a drive normally gives none).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.cells.disassembly.localize import DriveOutline, LocalizeConfig, locate_drive
from cellsight.cells.disassembly.parts import (
    PartsModel,
    cached_parts_model,
    detect_parts,
    detect_parts_image,
    find_parts_models,
)
from cellsight.cells.disassembly.photo import camera_scale
from cellsight.cells.disassembly.results import Parts
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame, load_frame


@dataclass
class ImageParts:
    """``find_image_parts``' result: the document, the image (H, W, 3) uint8 RGB, the parts and the outline."""

    doc: dict[str, Any]
    rgb: np.ndarray
    parts: Parts
    drive: DriveOutline


def default_parts_model() -> PartsModel:
    """The shipped rgb parts model; InputError when it is not installed."""
    for folder in find_parts_models():
        pm = cached_parts_model(folder)
        if pm.variant == "rgb":
            return pm
    raise InputError("no shipped rgb parts model in cellsight/models/parts_rgb (train one with `cellsight train "
                     "parts --variant rgb`, pass --model DIR)")


def _load_input(path: Path, model: PartsModel) -> tuple[RGBDFrame, str, str]:
    """(frame, image name for the parts, source kind) of a frame folder, a .npz or a scene folder (its top view for
    an rgb model, the RGB-D frame for an rgbxyz model or when there is no top view)."""
    if not path.exists():
        raise InputError(f"{path}: no such photo, frame folder or scene folder")
    if path.is_dir() and (path / "rgbd").is_dir():
        top = path / "top"
        if model.image == "top" and top.is_dir():
            return load_frame(top, check_depth=False), "top", "scene"
        return load_frame(path / "rgbd"), "rgbd", "scene"
    if path.is_dir() and not (path / "camera.json").is_file():
        raise InputError(f"{path}: expected a photo (PNG/JPEG), a frame folder (camera.json) or a scene folder "
                         "(rgbd/, top/)")
    f = load_frame(path)
    return f, ("rgbd" if model.image == "rgbd" else "top"), "frame"


def find_image_parts(source: np.ndarray | Path, model: str | Path | None = None,
                     localize: LocalizeConfig | None = None) -> ImageParts:
    """Parts, outline and scale of a plain RGB image (H, W, 3) uint8 or of the frame / scene folder at ``source``.
    ``model``: a parts model folder (default: the shipped rgb model)."""
    t0 = time.perf_counter()
    pm = cached_parts_model(model) if model is not None else default_parts_model()
    tm: dict[str, float] = {}
    if isinstance(source, np.ndarray):
        rgb, kind = source, "photo"
        t1 = time.perf_counter()
        parts = detect_parts_image(pm, rgb, "photo")
        scale, scale_source = None, None
    else:
        frame, image, kind = _load_input(Path(source), pm)
        if frame.rgb is None:
            raise InputError(f"{source}: the frame has no rgb.png; parts are found in the colour image")
        rgb = frame.rgb
        t1 = time.perf_counter()
        parts = detect_parts(pm, frame, image)
        scale, scale_source = camera_scale(frame)
    tm["parts"] = round((time.perf_counter() - t1) * 1000, 2)
    t1 = time.perf_counter()
    drive = locate_drive(rgb, localize)
    tm["localize"] = round((time.perf_counter() - t1) * 1000, 2)
    if scale_source != "depth" and drive.found:  # the outline measures at the drive's top, the pose at the table
        scale, scale_source = drive.scale_px_per_mm, "drive_outline"
    doc: dict[str, Any] = {
        "status": "ok" if scale is not None else "no_drive", "source": kind,
        "image": {"width": int(rgb.shape[1]), "height": int(rgb.shape[0])},
        "scale_px_per_mm": None if scale is None else round(float(scale), 5), "scale_source": scale_source,
        "drive": drive.to_json(), "parts": [{"id": k, **d} for k, d in enumerate(parts.to_json())],
        "model": {"folder": str(pm.folder), "variant": pm.variant,
                  "input_size": list(pm.segmenter.config.input_size)}}
    tm["total"] = round((time.perf_counter() - t0) * 1000, 2)
    doc["timing_ms"] = tm
    return ImageParts(doc, rgb, parts, drive)


_PALETTE = [(230, 60, 60), (60, 200, 90), (70, 110, 240), (240, 200, 40), (200, 80, 220), (40, 210, 220),
            (250, 140, 40), (150, 90, 40), (120, 200, 250), (250, 120, 180), (160, 160, 160), (90, 60, 200)]


def parts_overlay(res: ImageParts) -> np.ndarray:
    """(H, W, 3) uint8 RGB: each part tinted by class, outlined and labelled; the drive's outline in white."""
    img = res.rgb.copy()
    for m, cid, name, sc in zip(res.parts.masks, res.parts.class_ids, res.parts.class_names,
                                res.parts.instances.scores if res.parts.instances.scores is not None else []):
        c = np.array(_PALETTE[(int(cid) - 1) % len(_PALETTE)])
        img[m] = (0.5 * img[m] + 0.5 * c).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, tuple(int(v) for v in c), 2)
        vs, us = np.nonzero(m)
        cv2.putText(img, f"{name} {sc:.2f}", (int(us.mean()) - 30, int(vs.mean())), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    if res.drive.found and res.drive.corners_px is not None:
        cv2.polylines(img, [np.round(res.drive.corners_px).astype(np.int32).reshape(-1, 1, 2)], True,
                      (255, 255, 255), 2, cv2.LINE_AA)
    return img
