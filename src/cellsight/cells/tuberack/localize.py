"""Rack localisation from one depth frame: top-plate plane (RANSAC), then the in-plane pose (x, y, yaw) by aligning a
template of the plate (solid top with round holes) to the observed plate evidence with OpenCV's ECC (Euclidean).

The plate evidence is rasterised in the plate's own plane (orthographic, ``grid_mm`` per cell), so perspective and
camera tilt are removed before the 2-D alignment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import NoDataError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import fit_plane, project_points, transform_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import make_transform


@dataclass(frozen=True)
class LocalizeConfig:
    """Settings of ``localize_rack`` (lengths in metres unless suffixed)."""

    stride: int = 2  # pixel subsampling for the plane search
    plane_threshold_m: float = 0.002  # RANSAC inlier distance (D405 sigma is ~1.3 mm at 0.3 m)
    plane_iterations: int = 200
    plane_max_points: int = 5000  # RANSAC subset; the refinement uses every point
    top_tolerance_m: float = 0.004  # plate points: within this of the top height above the table plane
    grid_mm: float = 1.0  # raster cell in the plate plane (a D405 pixel spans ~0.7 mm at 0.27 m)
    min_ecc: float = 0.45  # below this correlation the template does not match: no rack
    min_slots_in_view: float = 0.6  # fraction of slot centres that must project inside the image
    min_outline_ratio: float = 0.92  # measured footprint / rack size, each side; shorter = clipped: no pose
    footprint_depth_m: float = 0.02  # points less than this below the plate belong to the rack's footprint
    min_plate_points: int = 300  # a black rack under passive stereo keeps only ~15 % of its plate pixels


@dataclass
class RackPose:
    """``status`` is "ok" or "no_rack"; ``T_camera_rack`` maps rack-frame points (see core/rack.py) to the camera."""

    status: str
    message: str = ""
    T_camera_rack: np.ndarray | None = None
    quality: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _plate_template(rack: RackModel, shape: tuple[int, int], center_px: tuple[float, float], res_m: float
                    ) -> np.ndarray:
    """Float32 image: 1 on the solid top plate, 0 in holes and outside, rack centred at ``center_px`` (x, y)."""
    img = np.zeros(shape, np.float32)
    sx, sy = rack.size_mm[0] / 1000 / res_m, rack.size_mm[1] / 1000 / res_m
    cx, cy = center_px
    cv2.rectangle(img, (round(cx - sx / 2), round(cy - sy / 2)), (round(cx + sx / 2), round(cy + sy / 2)), 1.0, -1)
    r = rack.slot_diameter_mm / 2000 / res_m
    rows, cols = np.meshgrid(np.arange(rack.rows), np.arange(rack.cols), indexing="ij")
    xy = rack.slot_xy(rows, cols).reshape(-1, 2) / res_m
    for x, y in xy:
        # Raster rows grow with +b (the plate's y axis), so rack +y maps to +row.
        cv2.circle(img, (round(cx + x), round(cy + y)), round(r), 0.0, -1)
    return img


def localize_rack(frame: RGBDFrame, rack: RackModel, config: LocalizeConfig = LocalizeConfig()) -> RackPose:
    """Find the rack's top plate and its pose in ``frame`` (needs depth). Never raises for "no rack here"."""
    if frame.depth_m is None:
        return RackPose("no_rack", "frame has no depth; geometric localisation needs depth")
    K = frame.intrinsics
    xyz = frame.xyz()
    valid = np.isfinite(xyz[..., 2])
    pts = xyz[:: config.stride, :: config.stride][valid[:: config.stride, :: config.stride]]
    if len(pts) < config.min_plate_points:
        return RackPose("no_rack", f"only {len(pts)} valid depth points")
    top = rack.top_height_mm / 1000
    try:
        plane1 = fit_plane(pts, config.plane_threshold_m, config.plane_iterations, max_points=config.plane_max_points)
    except NoDataError as e:
        return RackPose("no_rack", str(e))
    h1 = plane1.distance(pts)
    cand = np.abs(h1 - top) < config.top_tolerance_m
    if cand.sum() >= config.min_plate_points:
        plate_pts = pts[cand]  # plane1 is the table, the plate floats top_height above it
    else:
        plate_pts = pts[plane1.inliers]  # plane1 may be the plate itself (table out of view)
    try:
        plate = fit_plane(plate_pts, config.plane_threshold_m, config.plane_iterations,
                          max_points=config.plane_max_points)
    except NoDataError as e:
        return RackPose("no_rack", str(e))
    n = plate.normal
    o = -plate.d * n
    e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)

    # Rasterise every valid point in plate coordinates: plate evidence = |h| small.
    P = xyz[valid].astype(np.float64) - o
    a, b, h = P @ e1, P @ e2, P @ n
    res = config.grid_mm / 1000
    on_plate = np.abs(h) < config.top_tolerance_m
    if on_plate.sum() < config.min_plate_points:
        return RackPose("no_rack", f"top plate too small ({int(on_plate.sum())} points)")
    diag = math.hypot(rack.size_mm[0], rack.size_mm[1]) / 1000
    half = 0.65 * diag  # raster covers the rack at any yaw around the plate points' median, plus a margin
    a0, b0 = np.median(a[on_plate]) - half, np.median(b[on_plate]) - half
    W = H = int(2 * half / res) + 1
    ia, ib = ((a - a0) / res).astype(np.int64), ((b - b0) / res).astype(np.int64)
    inside = (ia >= 0) & (ia < W) & (ib >= 0) & (ib < H)
    flat = ib[inside] * W + ia[inside]
    cnt = np.bincount(flat, minlength=W * H).reshape(H, W).astype(np.float32)
    plate_cnt = np.bincount(flat, weights=on_plate[inside], minlength=W * H).reshape(H, W).astype(np.float32)
    seen = cnt > 0
    obs = np.where(seen, plate_cnt / np.maximum(cnt, 1), 0.0).astype(np.float32)
    # Fill unobserved cells from their neighbourhood so small gaps do not look like holes.
    blur_obs, blur_seen = cv2.blur(obs, (5, 5)), cv2.blur(seen.astype(np.float32), (5, 5))
    filled = blur_seen > 0
    obs = np.where(seen, obs, np.where(filled, blur_obs / np.maximum(blur_seen, 1e-6), 0)).astype(np.float32)
    seen = filled

    # Initial pose: minimum-area rectangle of the rack's footprint (plate, rim and tubes: everything not far below
    # the plate, so neither the table nor the well floors), long side taken as the rack's x axis. Tubes are in the
    # footprint at their true 3-D position, so tall tubes do not bite into it as they do into the plate.
    foot = np.bincount(flat, weights=(h[inside] > -config.footprint_depth_m), minlength=W * H).reshape(H, W)
    mask = (foot > 0).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    ncomp, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if ncomp < 2:
        return RackPose("no_rack", "no plate region found")
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    ys, xs = np.nonzero(lab == big)
    (rcx, rcy), (rw, rh), ang = cv2.minAreaRect(np.stack([xs, ys], 1).astype(np.float32))
    if rw < rh:
        ang += 90.0
    ang = (ang + 90.0) % 180.0 - 90.0  # long side within +-90 deg of the plate's e1 axis
    expected = (rack.size_mm[0] / config.grid_mm, rack.size_mm[1] / config.grid_mm)
    measured = (max(rw, rh), min(rw, rh))

    tmpl = _plate_template(rack, (H, W), (W / 2, H / 2), res)
    th = math.radians(ang)
    c, s = math.cos(th), math.sin(th)
    warp = np.array([[c, -s, rcx - (c * W / 2 - s * H / 2)], [s, c, rcy - (s * W / 2 + c * H / 2)]], np.float32)
    # ECC's mask marks the valid cells of the observed raster: unobserved cells (no depth) are ignored.
    obs_mask = cv2.dilate(seen.astype(np.uint8), np.ones((3, 3), np.uint8))
    try:
        rho, warp = cv2.findTransformECC(tmpl, obs, warp, cv2.MOTION_EUCLIDEAN,
                                         (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6), obs_mask, 5)
    except cv2.error:
        return RackPose("no_rack", "grid alignment did not converge")
    yaw = math.atan2(float(warp[1, 0]), float(warp[0, 0]))
    centre = warp @ np.array([W / 2, H / 2, 1.0])
    ca, cb = a0 + centre[0] * res, b0 + centre[1] * res
    x_r = math.cos(yaw) * e1 + math.sin(yaw) * e2
    y_r = np.cross(n, x_r)
    origin = o + ca * e1 + cb * e2 - top * n
    T = make_transform(np.stack([x_r, y_r, n], axis=1), origin)

    # How much of the rack is in view: slot centres projected into the image.
    uv, z = project_points(transform_points(T, rack.slot_centers().reshape(-1, 3)), K)
    in_view = float(np.mean((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)))
    quality = {
        "ecc": round(float(rho), 4),
        "plate_rms_mm": round(1000 * plate.rms, 3),
        "slots_in_view": round(in_view, 3),
        "outline_mm": [round(m * config.grid_mm, 1) for m in measured],
        "expected_outline_mm": [round(e * config.grid_mm, 1) for e in expected],
    }
    short = min(m / e for m, e in zip(measured, expected))
    if short < config.min_outline_ratio:
        # The footprint is cut short (rack at the image border or largely hidden): the grid could lock on a
        # whole-pitch shift, so no pose is better than a wrong one.
        return RackPose("no_rack", f"rack partly out of view or hidden (outline {quality['outline_mm']} mm of "
                        f"{quality['expected_outline_mm']} mm)", T, quality)
    if in_view < config.min_slots_in_view:
        return RackPose("no_rack", f"rack mostly out of view ({100 * in_view:.0f} % of slots visible)", T, quality)
    if rho < config.min_ecc:
        return RackPose("no_rack", f"no rack-like plate found (grid correlation {rho:.2f})", T, quality)
    return RackPose("ok", "", T, quality)

