"""Cap extraction in a local (in-hand) view, depth first.

The view's points are mapped into the rack frame with the rack pose found in the global view and the view's own
``T_world_camera``. Cap tops are found and assigned to slots exactly as in the occupancy stage (height-map plateaus,
Hungarian assignment within the tilt reach, so a tube leaning in from a neighbouring slot is not taken for this
slot's cap). Per cap: its top surface (points within ``top_window_m`` below the highest plateau: the knob and the
top of a raised cap both count), diameter from the radial extent of that surface, centre (pixels, camera, world),
height above the rack's top plate, tilt from the surface's normal, the image mask and a crop box.

The steps, each a function of its own: ``view_points`` (the view in the rack frame), ``near_slots``,
``occupancy.cap_candidates``, ``assign_to_slots``, then per cap ``cap_top_points``, ``measure_cap`` (``top_surface``,
``rim_circle``, ``cap_radius``) and ``cap_record``. The result is one ``Caps`` per view (``cap_result.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from cellsight.cells.tuberack.cap_result import Cap, Caps
from cellsight.cells.tuberack.occupancy import OccupancyConfig, assign_caps, cap_candidates
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points, transform_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert


@dataclass(frozen=True)
class CapConfig:
    top_window_m: float = 0.0035  # knob (<= 2.5 mm) + noise: the cap's top surface lies within this below its max
    search_radius_m: float = 0.013  # largest cap radius (9.2 mm) + lean of the top surface + margin
    radial_percentile: float = 97.0
    highest_band_m: float = 0.0012  # the highest surface: within this of its 90th-percentile level (noise ~0.3 mm)
    check_cost_m: float = 0.01  # extra assignment cost of a slot only checked (see ``extract_caps``)
    rim_window_px: int = 6  # a rim pixel with a nearer surface (an occluder) within this many pixels is not rim
    rim_occluder_m: float = 0.003  # ... nearer to the camera by at least this
    rim_min_points: int = 20
    rim_max_gap_deg: float = 180.0  # the rim seen must leave no angular gap wider than this around the centre
    rim_radius_m: tuple[float, float] = (0.0055, 0.0105)  # plausible cap radii
    rim_max_rms_m: float = 0.0006
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)


def view_points(frame: RGBDFrame, T_world_rack: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The view's valid depth pixels in the rack frame: points (N, 3), their pixel rows and columns (N,) and
    ``T_rack_camera``."""
    xyz = frame.xyz()
    valid = np.isfinite(xyz[..., 2])
    vy, vx = np.nonzero(valid)
    T_rack_cam = invert(np.asarray(T_world_rack, float)) @ frame.T_world_camera
    return transform_points(T_rack_cam, xyz[valid]), vy, vx, T_rack_cam


def near_slots(P: np.ndarray, rack: RackModel, slots: list[tuple[int, int]], radius_m: float = 0.025) -> np.ndarray:
    """(N,) bool: rack-frame points within ``radius_m`` (horizontally) of the axis of one of ``slots``."""
    S = np.array([rack.slot_xy(r, c) for r, c in sorted(slots)]).reshape(-1, 2)
    near = np.zeros(len(P), bool)
    for s_xy in S:
        near |= np.hypot(P[:, 0] - s_xy[0], P[:, 1] - s_xy[1]) < radius_m
    return near


def assign_to_slots(caps: list[tuple[float, float, float, float]], rack: RackModel, config: CapConfig,
                    slots: list[tuple[int, int]] | None, check: list[tuple[int, int]] = (),
                    occupied: list[tuple[int, int]] = ()) -> dict[int, tuple[float, float, float, float]]:
    """Cap candidates -> {slot index: cap} (``occupancy.assign_caps``) among ``slots`` (None: every slot),
    ``check`` (at ``config.check_cost_m`` extra cost) and the rival ``occupied`` slots; only the caps of ``slots``
    and ``check`` are returned."""
    if slots is None:
        return assign_caps(caps, rack, config.occupancy, None, None)
    wanted = set(slots) | set(check)
    rivals = [tuple(s) for s in occupied if tuple(s) not in wanted]
    cand = list(slots) + list(check) + rivals
    idx = [r * rack.cols + c for r, c in cand]
    extra = np.array([config.check_cost_m if s in check else 0.0 for s in cand])
    assigned = assign_caps(caps, rack, config.occupancy, idx, extra)
    return {j: v for j, v in assigned.items() if divmod(j, rack.cols) in wanted}


def cap_top_points(P: np.ndarray, cap: tuple[float, float, float, float],
                   caps: list[tuple[float, float, float, float]], config: CapConfig = CapConfig()) -> np.ndarray:
    """(N,) bool: the rack-frame points of ``cap``'s top surface: within ``search_radius_m`` of its centre, from
    ``top_window_m`` below to 3 mm above its height, and not closer to another cap candidate of ``caps`` (a
    touching neighbour's cap at the same height)."""
    cx, cy, hz, _area = cap
    d = np.hypot(P[:, 0] - cx, P[:, 1] - cy)
    sel = (d < config.search_radius_m) & (P[:, 2] > hz - config.top_window_m) & (P[:, 2] < hz + 0.003)
    for ox, oy, _oh, _oa in caps:
        if (ox, oy) != (cx, cy):
            sel &= d <= np.hypot(P[:, 0] - ox, P[:, 1] - oy)
    return sel


@dataclass(frozen=True)
class TopSurface:
    """A cap's top surface (rack frame): unit ``normal`` (z >= 0), ``tilt_deg`` from the rack's z axis,
    ``center_m`` (3,) the centroid of its highest part at that part's 90th-percentile height, ``relief_mm``."""

    normal: np.ndarray
    tilt_deg: float
    center_m: np.ndarray
    relief_mm: float


def top_surface(Q: np.ndarray, highest_band_m: float = CapConfig.highest_band_m) -> TopSurface:
    """Plane (SVD) through the top-surface points ``Q`` (N, 3) and the centre of its highest part.

    The centre is the centroid of the points within ``highest_band_m`` of the 90th-percentile level measured along
    the surface normal, so a tilted cap is not biased toward its upper side; on a raised cap that part is the knob
    (the top of the cap). ``relief_mm``: that level above the median of the surface."""
    n = np.linalg.svd(Q - Q.mean(0), full_matrices=False)[2][2]
    n = n if n[2] > 0 else -n
    tilt = math.degrees(math.acos(min(1.0, float(n[2]))))
    h = (Q - Q.mean(0)) @ n
    level = float(np.percentile(h, 90))
    highest = Q[h > level - highest_band_m]
    p = highest.mean(axis=0)
    p[2] = float(np.percentile(highest[:, 2], 90))
    return TopSurface(n, tilt, p, 1000 * (level - float(np.median(h))))


def cap_radius(Q: np.ndarray, center_xy: np.ndarray, percentile: float = CapConfig.radial_percentile
               ) -> tuple[float, np.ndarray]:
    """The cap's radius (m) around ``center_xy`` and the (N,) bool points of ``Q`` within it (+ 1 mm).

    The radius is the median over 10-degree sectors of each sector's ``percentile`` radial extent, so the edge of a
    same-height neighbour cut into the search disk (a few sectors) does not widen the cap."""
    dx, dy = Q[:, 0] - center_xy[0], Q[:, 1] - center_xy[1]
    radial = np.hypot(dx, dy)
    radius = sector_radius(radial, np.arctan2(dy, dx), percentile)
    return radius, radial <= radius + 0.001


@dataclass(frozen=True)
class CapMeasure:
    """One cap measured in the rack frame: top centre (3,), radius and tilt, relief, and its pixels (ys, xs)."""

    center_rack_m: np.ndarray
    radius_m: float
    tilt_deg: float
    relief_mm: float
    ys: np.ndarray
    xs: np.ndarray


def measure_cap(Q: np.ndarray, ys: np.ndarray, xs: np.ndarray, depth_m: np.ndarray, config: CapConfig = CapConfig()
                ) -> CapMeasure:
    """Centre, radius and tilt of a cap from its top-surface points ``Q`` (N, 3, rack frame) seen at pixels
    ``ys``, ``xs`` of the view's ``depth_m``. A taller neighbour can hide part of the cap: then the surface's
    centroid is pulled away from it, and the circle through the cap's own (unoccluded) rim (``rim_circle``) is the
    better centre. The returned pixels are those within the measured radius."""
    top = top_surface(Q, config.highest_band_m)
    p_rack = top.center_m.copy()
    rim = rim_circle(depth_m, ys, xs, Q, config)
    if rim is not None:
        p_rack[:2] = rim[:2]
    radius, keep = cap_radius(Q, p_rack, config.radial_percentile)
    return CapMeasure(p_rack, radius, top.tilt_deg, top.relief_mm, ys[keep], xs[keep])


def cap_record(m: CapMeasure, slot: tuple[int, int], frame: RGBDFrame, T_world_rack: np.ndarray,
               T_cam_rack: np.ndarray, rack: RackModel) -> Cap:
    """The ``Cap`` record of a measured cap: its centre in the camera, the image and the world."""
    p_cam = transform_points(T_cam_rack, m.center_rack_m[None])[0]
    uv, _ = project_points(p_cam[None], frame.intrinsics)
    box = (int(m.xs.min()), int(m.ys.min()), int(m.xs.max()) + 1, int(m.ys.max()) + 1)
    p_world = transform_points(np.asarray(T_world_rack, float), m.center_rack_m[None])[0]
    return Cap(slot[0], slot[1], uv[0], p_cam, p_world, 2000 * m.radius_m,
               1000 * (m.center_rack_m[2] - rack.top_height_mm / 1000), m.tilt_deg, box, int(len(m.ys)), m.relief_mm)


def extract_caps(frame: RGBDFrame, rack: RackModel, T_world_rack: np.ndarray,
                 slots: list[tuple[int, int]] | None = None, config: CapConfig = CapConfig(),
                 check: list[tuple[int, int]] = (), occupied: list[tuple[int, int]] = ()) -> Caps:
    """Caps of ``slots`` (default: every slot) seen in ``frame`` (needs depth and T_world_camera), in slot order.

    ``check``: further slots whose occupancy the global view could not decide (``OccupancyResult.unobserved``).
    They take part in the assignment at ``config.check_cost_m`` extra cost, so a cap goes to one of them only when
    no occupied slot can take it (a neighbour's leaning cap stays with its neighbour); a cap is returned for each
    one that gets a cap. ``occupied``: other slots known to be occupied (measured in other views): they compete
    for caps in the assignment but are not returned."""
    if frame.depth_m is None or frame.T_world_camera is None:
        raise InputError("cap extraction needs a frame with depth and T_world_camera")
    P, vy, vx, T_rack_cam = view_points(frame, T_world_rack)
    if slots is not None:
        slots = [tuple(s) for s in slots]
        check = [tuple(s) for s in check if tuple(s) not in slots]
        # only the neighbourhood of the requested slots matters (and it is ~10x fewer points)
        near = near_slots(P, rack, list(set(slots) | set(check)))
        P, vy, vx = P[near], vy[near], vx[near]
    caps = cap_candidates(P, rack, config.occupancy)
    assigned = assign_to_slots(caps, rack, config, slots, check, occupied)
    T_cam_rack = invert(T_rack_cam)
    records, pixels = [], []
    for j, cap in sorted(assigned.items()):
        sel = cap_top_points(P, cap, caps, config)
        if sel.sum() < 10:
            continue
        m = measure_cap(P[sel], vy[sel], vx[sel], frame.depth_m, config)
        records.append(cap_record(m, divmod(j, rack.cols), frame, T_world_rack, T_cam_rack, rack))
        pixels.append((m.ys, m.xs))
    return Caps.from_records(records, pixels, frame.shape)


def sector_radius(radial: np.ndarray, angle: np.ndarray, percentile: float = 97.0, sectors: int = 36) -> float:
    """Median over angular sectors (with points) of the sector's ``percentile`` radial distance."""
    k = np.minimum(((angle + np.pi) / (2 * np.pi) * sectors).astype(np.int64), sectors - 1)
    order = np.argsort(k, kind="stable")
    bounds = np.searchsorted(k[order], np.arange(sectors + 1))
    ext = [np.percentile(radial[order[a:b]], percentile) for a, b in zip(bounds[:-1], bounds[1:]) if b - a >= 3]
    return float(np.median(ext)) if ext else float(np.percentile(radial, percentile))


def rim_circle(depth: np.ndarray, ys: np.ndarray, xs: np.ndarray, Q: np.ndarray, config: CapConfig = CapConfig()
               ) -> np.ndarray | None:
    """The circle (x, y, r in the rack frame) through the unoccluded rim of a cap's top surface, or None.

    ``ys``, ``xs``: the image pixels of the top-surface points ``Q`` (rack frame). The surface's outer contour in
    the image (holes closed) is its rim, except where a nearer surface lies within ``rim_window_px`` (a taller
    neighbour hides the cap there: that edge is the occluder's, not the cap's). A least-squares circle (Kasa fit,
    refitted once without points more than 1 mm off) through the rim points' rack-frame x, y is returned when
    enough rim is seen around it (no gap wider than ``rim_max_gap_deg``), its radius is a cap's and it fits well."""
    if len(ys) < config.rim_min_points:
        return None
    w = config.rim_window_px
    H, W = depth.shape
    y0, y1 = max(int(ys.min()) - w - 2, 0), min(int(ys.max()) + w + 3, H)
    x0, x1 = max(int(xs.min()) - w - 2, 0), min(int(xs.max()) + w + 3, W)
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    m[ys - y0, xs - x0] = 1
    index = np.full(m.shape, -1, np.int64)
    index[ys - y0, xs - x0] = np.arange(len(ys))
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    cont = max(contours, key=len)[:, 0, :]  # (N, 2) x, y in the crop
    d = depth[y0:y1, x0:x1].astype(np.float32)
    outside = np.where((closed == 0) & np.isfinite(d) & (d > 0), d, np.float32(np.inf))
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * w + 1, 2 * w + 1))
    nearest = cv2.erode(outside, k)  # the nearest outside surface within the window
    cx, cy = cont[:, 0], cont[:, 1]
    j = index[cy, cx]
    gx, gy = cx + x0, cy + y0
    ok = (j >= 0) & (gx >= w) & (gx < W - w) & (gy >= w) & (gy < H - w)
    ok[ok] &= nearest[cy[ok], cx[ok]] >= d[cy[ok], cx[ok]] - config.rim_occluder_m
    pts = Q[j[ok], :2]
    if len(pts) < config.rim_min_points:
        return None
    circle = None
    for _ in range(2):
        A = np.column_stack([pts, np.ones(len(pts))])
        sol, *_ = np.linalg.lstsq(A, (pts ** 2).sum(1), rcond=None)
        c = sol[:2] / 2
        r2 = sol[2] + c @ c
        if r2 <= 0:
            return None
        circle = np.array([c[0], c[1], math.sqrt(r2)])
        res = np.hypot(*(pts - c).T) - circle[2]
        inl = np.abs(res) < 0.001
        if inl.all() or inl.sum() < config.rim_min_points:
            break
        pts = pts[inl]
    res = np.hypot(*(pts - circle[:2]).T) - circle[2]
    ang = np.sort(np.degrees(np.arctan2(pts[:, 1] - circle[1], pts[:, 0] - circle[0])))
    gap = float(np.max(np.diff(np.concatenate([ang, ang[:1] + 360.0]))))
    lo, hi = config.rim_radius_m
    rms = float(np.sqrt(np.mean(res ** 2)))
    if gap > config.rim_max_gap_deg or not lo <= circle[2] <= hi or rms > config.rim_max_rms_m:
        return None
    return circle
