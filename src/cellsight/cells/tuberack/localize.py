"""Rack localisation from one depth frame: top-plate plane (RANSAC), then the in-plane pose (x, y, yaw) by aligning a
template of the plate (solid top with round holes) to the observed plate evidence with OpenCV's ECC (Euclidean).

The plate evidence is rasterised in the plate's own plane (orthographic, ``grid_mm`` per cell), so perspective and
camera tilt are removed before the 2-D alignment. The steps, each a function of its own: ``fit_plate_plane`` (table
then plate plane), ``plate_axes`` (an orthonormal frame in that plane), ``rasterize_plate`` (plate evidence and the
rack's footprint on the in-plane grid), ``footprint_rect`` (the initial pose: minimum-area rectangle of the
footprint), ``align_plate`` (ECC of the plate template from that start), ``rack_transform`` (the warp back to
``T_camera_rack``), ``slots_in_view`` and ``judge_pose`` (the quality record and the no-rack rules).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import NoDataError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import Plane, affine_points, fit_plane, project_points, transform_points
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
    # ... which for a small rack (a 2 x 4 holder has a third of a 5 x 10's plate) can be fewer than 300 samples:
    # then a third of that share of its expected plate samples suffices (``plate_points_needed``), never < 60.
    min_plate_share: float = 0.05
    min_plate_points_floor: int = 60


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


@dataclass(frozen=True)
class PlateAxes:
    """An orthonormal frame in the plate plane (camera frame, metres): ``origin`` the plane's point nearest the
    camera, ``e1`` the camera's x axis projected into the plane, ``e2 = normal x e1``, ``normal`` toward the camera."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray


@dataclass
class PlateRaster:
    """Camera points rasterised on the in-plane grid (``res_m`` per cell; cell (row, col) = (b, a) from
    (``b0``, ``a0``)): ``obs`` (H, W) float32 share of plate points per cell (gaps filled from their neighbourhood),
    ``seen`` (H, W) bool cells with evidence, ``footprint`` (H, W) count of points not far below the plate."""

    obs: np.ndarray
    seen: np.ndarray
    footprint: np.ndarray
    a0: float
    b0: float
    res_m: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.obs.shape


@dataclass(frozen=True)
class FramePoints:
    """A depth frame's camera-frame points, computed once and shared by the localisation and the occupancy stage:
    ``xyz`` (H, W, 3) float32 (NaN = no depth), ``valid`` (H, W) bool, ``points`` (N, 3) float32 = ``xyz[valid]``
    (row-major pixel order)."""

    xyz: np.ndarray
    valid: np.ndarray
    points: np.ndarray


def frame_points(frame: RGBDFrame) -> FramePoints:
    """``FramePoints`` of a frame with depth (InputError without)."""
    xyz = frame.xyz()
    valid = np.isfinite(xyz[..., 2])
    return FramePoints(xyz, valid, xyz[valid])


@dataclass(frozen=True)
class FootprintRect:
    """Minimum-area rectangle of the footprint in raster cells: centre (x = column, y = row), yaw of its long side
    from the raster's +x in degrees within +-90, and its (long, short) sides in cells."""

    center: tuple[float, float]
    angle_deg: float
    sides: tuple[float, float]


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


def plate_points_needed(rack: RackModel, distance_m: float, fx: float, config: LocalizeConfig = LocalizeConfig()
                        ) -> int:
    """Plate points (of the ``config.stride``-subsampled cloud) that make the plate plane: ``min_plate_points``, or
    ``min_plate_share`` of the samples the plate's solid area (footprint less the holes) gives at ``distance_m``
    from a camera of focal length ``fx`` px when that is fewer (a small rack), but at least
    ``min_plate_points_floor``. The standard 5 x 10 rack gives ~7 500 samples from 0.27 m: 300 is the rule there."""
    holes_mm2 = rack.rows * rack.cols * math.pi * (rack.slot_diameter_mm / 2) ** 2
    solid_mm2 = max(rack.size_mm[0] * rack.size_mm[1] - holes_mm2, 0.0)
    sample_mm2 = (1000 * distance_m * config.stride / fx) ** 2
    share = config.min_plate_share * solid_mm2 / max(sample_mm2, 1e-12)
    return int(max(config.min_plate_points_floor, min(config.min_plate_points, share)))


def fit_plate_plane(pts: np.ndarray, rack: RackModel, config: LocalizeConfig = LocalizeConfig(),
                    min_points: int | None = None) -> Plane:
    """The rack's top plate in (N, 3) camera points: a first RANSAC plane (the table, or the plate itself when the
    table is out of view), then a plane through the points ``rack.top_height_mm`` above it when there are at least
    ``min_points`` of them (default ``config.min_plate_points``; see ``plate_points_needed``). Raises
    NoDataError."""
    top = rack.top_height_mm / 1000
    need = config.min_plate_points if min_points is None else min_points
    plane1 = fit_plane(pts, config.plane_threshold_m, config.plane_iterations, max_points=config.plane_max_points)
    cand = np.abs(plane1.distance(pts) - top) < config.top_tolerance_m
    if cand.sum() >= need:
        plate_pts = pts[cand]  # plane1 is the table, the plate floats top_height above it
    else:
        plate_pts = pts[plane1.inliers]  # plane1 may be the plate itself (table out of view)
    return fit_plane(plate_pts, config.plane_threshold_m, config.plane_iterations, max_points=config.plane_max_points)


def plate_axes(plane: Plane) -> PlateAxes:
    """The in-plane frame of ``plane`` (see ``PlateAxes``); its normal must not be parallel to the camera's x."""
    n = plane.normal
    o = -plane.d * n
    e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    e1 /= np.linalg.norm(e1)
    return PlateAxes(o, e1, np.cross(n, e1), n)


def plate_coordinates(points: np.ndarray, axes: PlateAxes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) camera points -> in-plane coordinates a, b and height h above the plane (N,) each, float64."""
    E = np.stack([axes.e1, axes.e2, axes.normal])
    abh = affine_points(points, np.hstack([E, -(E @ axes.origin)[:, None]]))  # (p - o) . e, one pass
    a, b, h = np.ascontiguousarray(abh.T)
    return a, b, h


def rasterize_plate(a: np.ndarray, b: np.ndarray, h: np.ndarray, on_plate: np.ndarray, rack: RackModel,
                    config: LocalizeConfig = LocalizeConfig()) -> PlateRaster:
    """Grid the in-plane coordinates (``plate_coordinates``) around the plate points' median: plate evidence per
    cell (``on_plate``: |h| small) and the rack's footprint (h > -``footprint_depth_m``)."""
    res = config.grid_mm / 1000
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
    foot = np.bincount(flat, weights=(h[inside] > -config.footprint_depth_m), minlength=W * H).reshape(H, W)
    return PlateRaster(obs, filled, foot, a0, b0, res)


def footprint_rect(footprint: np.ndarray) -> FootprintRect | None:
    """Minimum-area rectangle of the largest connected footprint region (closed over 9 cells), long side as the
    rack's x axis; None when there is no footprint.

    The footprint is plate, rim and tubes: everything not far below the plate, so neither the table nor the well
    floors. Tubes are in it at their true 3-D position, so tall tubes do not bite into it as they do into the plate.
    """
    mask = (footprint > 0).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    ncomp, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if ncomp < 2:
        return None
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    ys, xs = np.nonzero(lab == big)
    (rcx, rcy), (rw, rh), ang = cv2.minAreaRect(np.stack([xs, ys], 1).astype(np.float32))
    if rw < rh:
        ang += 90.0
    ang = (ang + 90.0) % 180.0 - 90.0  # long side within +-90 deg of the plate's e1 axis
    return FootprintRect((rcx, rcy), ang, (max(rw, rh), min(rw, rh)))


def align_plate(raster: PlateRaster, rack: RackModel, start: FootprintRect) -> tuple[float, np.ndarray]:
    """ECC (Euclidean) of the plate template, centred in the raster, onto ``raster.obs`` from the pose ``start``:
    (correlation, 2x3 float32 warp template -> raster). Raises cv2.error when it does not converge."""
    H, W = raster.shape
    tmpl = _plate_template(rack, (H, W), (W / 2, H / 2), raster.res_m)
    th = math.radians(start.angle_deg)
    c, s = math.cos(th), math.sin(th)
    rcx, rcy = start.center
    warp = np.array([[c, -s, rcx - (c * W / 2 - s * H / 2)], [s, c, rcy - (s * W / 2 + c * H / 2)]], np.float32)
    # ECC's mask marks the valid cells of the observed raster: unobserved cells (no depth) are ignored.
    obs_mask = cv2.dilate(raster.seen.astype(np.uint8), np.ones((3, 3), np.uint8))
    rho, warp = cv2.findTransformECC(tmpl, raster.obs, warp, cv2.MOTION_EUCLIDEAN,
                                     (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6), obs_mask, 5)
    return float(rho), warp


def rack_transform(warp: np.ndarray, raster: PlateRaster, axes: PlateAxes, rack: RackModel) -> np.ndarray:
    """``T_camera_rack`` (4x4) from the template's warp: the template centre is the rack centre on the plate, its
    x axis the rack's, and the rack frame's origin lies ``top_height_mm`` below the plate (on the table)."""
    H, W = raster.shape
    yaw = math.atan2(float(warp[1, 0]), float(warp[0, 0]))
    centre = warp @ np.array([W / 2, H / 2, 1.0])
    ca, cb = raster.a0 + centre[0] * raster.res_m, raster.b0 + centre[1] * raster.res_m
    x_r = math.cos(yaw) * axes.e1 + math.sin(yaw) * axes.e2
    y_r = np.cross(axes.normal, x_r)
    origin = axes.origin + ca * axes.e1 + cb * axes.e2 - rack.top_height_mm / 1000 * axes.normal
    return make_transform(np.stack([x_r, y_r, axes.normal], axis=1), origin)


def slots_in_view(T_camera_rack: np.ndarray, rack: RackModel, K: CameraIntrinsics) -> float:
    """Share of the rack's slot centres in front of the camera that project inside the image."""
    uv, z = project_points(transform_points(T_camera_rack, rack.slot_centers().reshape(-1, 3)), K)
    return float(np.mean((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)))


def judge_pose(T: np.ndarray, rho: float, plate: Plane, in_view: float, rect: FootprintRect, rack: RackModel,
               config: LocalizeConfig = LocalizeConfig()) -> RackPose:
    """The fitted pose with its quality record, or "no_rack" (pose and quality kept) when the footprint is cut
    short, too few slots are in view or the grid correlation is low."""
    expected = (rack.size_mm[0] / config.grid_mm, rack.size_mm[1] / config.grid_mm)
    measured = rect.sides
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


def localize_rack(frame: RGBDFrame, rack: RackModel, config: LocalizeConfig = LocalizeConfig(),
                  points: FramePoints | None = None) -> RackPose:
    """Find the rack's top plate and its pose in ``frame`` (needs depth). Never raises for "no rack here".
    ``points``: the frame's ``frame_points`` when the caller has them already (the occupancy stage shares them)."""
    if frame.depth_m is None:
        return RackPose("no_rack", "frame has no depth; geometric localisation needs depth")
    fp = points if points is not None else frame_points(frame)
    xyz, valid = fp.xyz, fp.valid
    pts = xyz[:: config.stride, :: config.stride][valid[:: config.stride, :: config.stride]]
    if len(pts) < config.min_plate_points:
        return RackPose("no_rack", f"only {len(pts)} valid depth points")
    try:
        need = plate_points_needed(rack, float(np.median(pts[:, 2])), frame.intrinsics.fx, config)
        plate = fit_plate_plane(pts, rack, config, need)
    except NoDataError as e:
        return RackPose("no_rack", str(e))
    axes = plate_axes(plate)
    # Rasterise every valid point in plate coordinates: plate evidence = |h| small.
    a, b, h = plate_coordinates(fp.points, axes)
    on_plate = np.abs(h) < config.top_tolerance_m
    if on_plate.sum() < config.min_plate_points:
        return RackPose("no_rack", f"top plate too small ({int(on_plate.sum())} points)")
    raster = rasterize_plate(a, b, h, on_plate, rack, config)
    rect = footprint_rect(raster.footprint)
    if rect is None:
        return RackPose("no_rack", "no plate region found")
    try:
        rho, warp = align_plate(raster, rack, rect)
    except cv2.error:
        return RackPose("no_rack", "grid alignment did not converge")
    T = rack_transform(warp, raster, axes, rack)
    return judge_pose(T, rho, plate, slots_in_view(T, rack, frame.intrinsics), rect, rack, config)
