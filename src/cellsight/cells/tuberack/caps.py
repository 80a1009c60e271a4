"""Cap extraction in a local (in-hand) view, depth first.

The view's points are mapped into the rack frame with the rack pose found in the global view and the view's own
``T_world_camera``. Cap tops are found and assigned to slots exactly as in the occupancy stage (height-map plateaus,
Hungarian assignment within the tilt reach, so a tube leaning in from a neighbouring slot is not taken for this
slot's cap). Per cap: its top surface (points within ``top_window_m`` below the highest plateau: the knob and the
top of a raised cap both count), diameter from the radial extent of that surface, centre (pixels, camera, world),
height above the rack's top plate, tilt from the surface's normal, the image mask and a crop box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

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


@dataclass
class Cap:
    """One extracted cap. Lengths in the names' units; ``mask`` (H, W) bool over the view's image."""

    row: int
    col: int
    center_px: np.ndarray
    center_camera_m: np.ndarray
    center_world_m: np.ndarray
    diameter_mm: float
    height_above_rack_mm: float
    tilt_deg: float
    mask: np.ndarray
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


def extract_caps(frame: RGBDFrame, rack: RackModel, T_world_rack: np.ndarray,
                 slots: list[tuple[int, int]] | None = None, config: CapConfig = CapConfig(),
                 check: list[tuple[int, int]] = (), occupied: list[tuple[int, int]] = ()) -> list[Cap]:
    """Caps of ``slots`` (default: every slot) seen in ``frame`` (needs depth and T_world_camera).

    ``check``: further slots whose occupancy the global view could not decide (``OccupancyResult.unobserved``).
    They take part in the assignment at ``config.check_cost_m`` extra cost, so a cap goes to one of them only when
    no occupied slot can take it (a neighbour's leaning cap stays with its neighbour); a cap is returned for each
    one that gets a cap. ``occupied``: other slots known to be occupied (measured in other views): they compete
    for caps in the assignment but are not returned."""
    if frame.depth_m is None or frame.T_world_camera is None:
        raise InputError("cap extraction needs a frame with depth and T_world_camera")
    xyz = frame.xyz()
    valid = np.isfinite(xyz[..., 2])
    vy, vx = np.nonzero(valid)
    T_rack_cam = invert(np.asarray(T_world_rack, float)) @ frame.T_world_camera
    P = transform_points(T_rack_cam, xyz[valid])
    cfg = config.occupancy
    wanted = None
    if slots is not None:
        slots = [tuple(s) for s in slots]
        check = [tuple(s) for s in check if tuple(s) not in slots]
        wanted = set(slots) | set(check)
        # only the neighbourhood of the requested slots matters (and it is ~10x fewer points)
        S = np.array([rack.slot_xy(r, c) for r, c in sorted(wanted)]).reshape(-1, 2)
        near = np.zeros(len(P), bool)
        for s_xy in S:
            near |= np.hypot(P[:, 0] - s_xy[0], P[:, 1] - s_xy[1]) < 0.025
        P, vy, vx = P[near], vy[near], vx[near]
    caps = cap_candidates(P, rack, cfg)
    idx = extra = None
    if slots is not None:
        rivals = [tuple(s) for s in occupied if tuple(s) not in wanted]
        cand = slots + check + rivals
        idx = [r * rack.cols + c for r, c in cand]
        extra = np.array([config.check_cost_m if s in check else 0.0 for s in cand])
    assigned = assign_caps(caps, rack, cfg, idx, extra)
    if wanted is not None:
        assigned = {j: v for j, v in assigned.items() if divmod(j, rack.cols) in wanted}
    T_cam_rack = invert(T_rack_cam)
    top = rack.top_height_mm / 1000
    out = []
    for j, (cx, cy, hz, _area) in sorted(assigned.items()):
        r, c = divmod(j, rack.cols)
        d = np.hypot(P[:, 0] - cx, P[:, 1] - cy)
        sel = (d < config.search_radius_m) & (P[:, 2] > hz - config.top_window_m) & (P[:, 2] < hz + 0.003)
        # A touching neighbour's cap at the same height: points closer to another cap candidate are its.
        for ox, oy, _oh, _oa in caps:
            if (ox, oy) != (cx, cy):
                sel &= d <= np.hypot(P[:, 0] - ox, P[:, 1] - oy)
        if sel.sum() < 10:
            continue
        Q = P[sel]
        n = np.linalg.svd(Q - Q.mean(0), full_matrices=False)[2][2]
        n = n if n[2] > 0 else -n
        tilt = math.degrees(math.acos(min(1.0, float(n[2]))))
        # The cap's top centre: the centroid of its highest surface, measured along the surface normal so a tilted
        # cap is not biased toward its upper side; on a raised cap that surface is the knob (the top of the cap).
        h = (Q - Q.mean(0)) @ n
        level = float(np.percentile(h, 90))
        highest = Q[h > level - config.highest_band_m]
        p_rack = highest.mean(axis=0)
        p_rack[2] = float(np.percentile(highest[:, 2], 90))
        # A taller neighbour can hide part of the cap: then the centroid is pulled away from it, and the circle
        # through the cap's own (unoccluded) rim is the better centre.
        rim = rim_circle(frame.depth_m, vy[sel], vx[sel], Q, config)
        if rim is not None:
            p_rack[:2] = rim[:2]
        # Diameter: radial extent of the top surface around that centre, the median over 10-degree sectors of each
        # sector's extent, so the edge of a same-height neighbour cut into the search disk (a few sectors) does not
        # widen the cap.
        dx, dy = Q[:, 0] - p_rack[0], Q[:, 1] - p_rack[1]
        radial = np.hypot(dx, dy)
        radius = sector_radius(radial, np.arctan2(dy, dx), config.radial_percentile)
        keep = radial <= radius + 0.001
        Q = Q[keep]
        p_cam = transform_points(T_cam_rack, p_rack[None])[0]
        uv, _ = project_points(p_cam[None], frame.intrinsics)
        mask = np.zeros(frame.shape, bool)
        ii = np.flatnonzero(sel)[keep]
        mask[vy[ii], vx[ii]] = True
        ys, xs = vy[ii], vx[ii]
        box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
        relief = 1000 * (level - float(np.median(h)))
        out.append(Cap(r, c, uv[0], p_cam, transform_points(np.asarray(T_world_rack, float), p_rack[None])[0],
                       2000 * radius, 1000 * (p_rack[2] - top), tilt, mask, box, int(len(Q)), relief))
    return out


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
