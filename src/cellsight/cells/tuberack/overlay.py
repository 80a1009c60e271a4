"""Overlay of an occupancy result on the frame: fitted slot grid, occupied/empty marks, cap centres."""

from __future__ import annotations

import cv2
import numpy as np

from cellsight.cells.tuberack.occupancy import OccupancyResult
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points, transform_points
from cellsight.core.rack import RackModel


def _background(frame: RGBDFrame) -> np.ndarray:
    if frame.rgb is not None:
        return cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
    d = frame.depth_m
    v = np.isfinite(d)
    g = np.zeros(d.shape, np.uint8)
    if v.any():
        lo, hi = np.percentile(d[v], [1, 99])
        g[v] = (255 * (1 - np.clip((d[v] - lo) / max(hi - lo, 1e-6), 0, 1))).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


def draw_occupancy(frame: RGBDFrame, rack: RackModel, result: OccupancyResult) -> np.ndarray:
    """BGR image: rack outline and slot circles (green = occupied, grey = empty), cap centres as red dots."""
    img = _background(frame)
    K = frame.intrinsics
    if result.pose is None or result.pose.T_camera_rack is None:
        _label(img, f"{result.status}: {result.message}"[:80])
        return img
    T = result.pose.T_camera_rack
    sx, sy, top = rack.size_mm[0] / 2000, rack.size_mm[1] / 2000, rack.top_height_mm / 1000
    corners = np.array([[-sx, -sy, top], [sx, -sy, top], [sx, sy, top], [-sx, sy, top]])
    uv, _ = project_points(transform_points(T, corners), K)
    cv2.polylines(img, [np.round(uv).astype(np.int32)], True, (255, 200, 0), 2, cv2.LINE_AA)
    centres = rack.slot_centers().reshape(-1, 3)
    ring = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    r = rack.slot_diameter_mm / 2000
    for s, c in zip(result.slots, centres):
        pts = c + np.stack([r * np.cos(ring), r * np.sin(ring), np.zeros_like(ring)], 1)
        uvc, _ = project_points(transform_points(T, pts), K)
        color = (60, 220, 60) if s.occupied else (160, 160, 160)
        cv2.polylines(img, [np.round(uvc).astype(np.int32)], True, color, 2 if s.occupied else 1, cv2.LINE_AA)
        if s.cap_center_px is not None:
            cv2.circle(img, tuple(np.round(s.cap_center_px).astype(int)), 3, (0, 0, 255), -1, cv2.LINE_AA)
    n = int(result.occupancy.sum())
    _label(img, f"{n}/{result.occupancy.size} occupied ({result.method})")
    return img


def _label(img: np.ndarray, text: str) -> None:
    for color, thick in (((0, 0, 0), 4), ((255, 255, 255), 1)):  # outlined: readable on any background
        cv2.putText(img, text, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, color, thick, cv2.LINE_AA)
