"""``cellsight disassembly screws`` (and the vision server's ``/v1/disassembly/screws``): screw heads in one image as
one document (screws.json)::

    {"status": "ok" | "no_drive", "screws": [Screws.to_json() records (+ "diameter_mm" from the outline's scale)],
     "image_size": [width, height],
     "scale_px_per_mm", "scale_source", "drive"}   (the last three only when the scale came from the drive's outline)

The scale comes from the frame's depth, else a camera distance (``z_m``: given, or from the camera's pose), else
the drive's outline in the image (``localize.py``). With none of these ``status`` is "no_drive" and the sizes are
in pixels only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from cellsight.cells.disassembly.localize import LocalizeConfig, locate_drive
from cellsight.cells.disassembly.results import Screws
from cellsight.cells.disassembly.screws import detect_screws
from cellsight.core.camera import CameraIntrinsics


@dataclass
class ImageScrews:
    """``find_image_screws``' result: the document and the detections."""

    doc: dict[str, Any]
    screws: Screws


def find_image_screws(rgb: np.ndarray, K: CameraIntrinsics | None = None, depth_m: np.ndarray | None = None,
                      z_m: float | None = None, sources: str = "all",
                      localize: LocalizeConfig | None = None) -> ImageScrews:
    """Screws in ``rgb`` (H, W, 3) uint8, scaled by ``depth_m``, else ``z_m``, else the drive's outline."""
    extra: dict[str, Any] = {}
    px_per_mm = None
    if depth_m is None and z_m is None:  # no scale from the camera: the drive's outline, when it is in view
        drive = locate_drive(rgb, localize or LocalizeConfig())
        px_per_mm = drive.scale_px_per_mm
        extra = {"scale_px_per_mm": None if px_per_mm is None else round(px_per_mm, 5),
                 "scale_source": "drive_outline" if drive.found else None, "drive": drive.to_json()}
    det = detect_screws(rgb, K, depth_m=depth_m, z_m=z_m, sources=sources, px_per_mm=px_per_mm)
    records = det.to_json()
    if px_per_mm is not None:
        for d, r in zip(records, det.radii_px):
            d["diameter_mm"] = round(float(2 * r / px_per_mm), 2)
    status = "no_drive" if extra and px_per_mm is None else "ok"
    doc = {"status": status, "screws": records, "image_size": [rgb.shape[1], rgb.shape[0]], **extra}
    return ImageScrews(doc, det)


def screws_overlay(rgb: np.ndarray, screws: Screws) -> np.ndarray:
    """``rgb`` with each screw's circle and score drawn."""
    img = np.ascontiguousarray(rgb).copy()
    for (u, v), r, sc in zip(screws.centers_px, screws.radii_px, screws.scores):
        cv2.circle(img, (int(round(u)), int(round(v))), int(round(r)), (40, 230, 60), 2, cv2.LINE_AA)
        cv2.putText(img, f"{sc:.2f}", (int(u + r), int(v - r)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 230, 60), 1)
    return img
