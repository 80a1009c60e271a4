"""Slot occupancy from one depth frame, geometric method.

All valid points are mapped into the rack frame (z = height above the table) with the localised pose. Above the top
plate they form an orthographic height map; cap tops are its plateaus (pixels within a few mm of the local maximum).
Caps are assigned to slots by an optimal assignment (Hungarian, SciPy) whose feasible pairs respect the tilt
geometry: a cap at height h above the slot floor can sit at most (D - d_min)/2 + h·tan(t_max) from its slot axis,
so a cap displaced toward a neighbour still belongs to its own slot. A slot without a cap but with tube evidence
inside its well (a cap hidden by a taller neighbour) still counts as occupied, with lower confidence.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from cellsight.cells.tuberack.localize import LocalizeConfig, RackPose, frame_points, localize_rack
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points, transform_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert


@dataclass(frozen=True)
class OccupancyConfig:
    grid_mm: float = 0.5  # height-map cell
    min_height_m: float = 0.004  # a point this far above the plate is tube evidence (3 sigma of D405 noise)
    rim_band_mm: float = 3.0  # ignore this band along the rack's outer edge (its rim stands above the plate)
    cap_plateau_m: float = 0.0025  # cap-top pixels lie within this of the local maximum
    plateau_radius_mm: float = 4.0
    fill_holes_mm: float = 1.0  # closing radius of the plateau mask (sparse depth on dark caps)
    min_cap_area_mm2: float = 12.0  # smallest visible cap-top patch kept as a cap
    split_distance_mm: float = 12.0  # touching caps: distance-transform peaks at least this far apart
    split_min_radius_mm: float = 3.0  # a peak must be this deep inside the plateau (caps are >= 14 mm wide)
    same_cap_mm: float = 9.0  # a lower plateau this close to a higher one ...
    same_cap_drop_m: float = 0.004  # ... and less than this below it is part of the same cap
    min_tube_diameter_mm: float = 12.0  # thinnest tube the rack is used with (sets the largest lean)
    assign_margin_mm: float = 1.5
    cap_margin_m: float = 0.0015  # a cap's points lie within its plateau's equivalent radius plus this
    # ... and that radius is at least the thinnest tube's cap's (a 12 mm tube has a 14 mm cap): a plateau can keep
    # much less than the cap (only the knob of a raised cap, a top half hidden), and the rest of that cap, leaning
    # into a neighbour's well, is no evidence of a tube there (at a 19.5 mm pitch it reached 8 mm into the well)
    min_cap_diameter_mm: float = 14.0
    cap_skirt_m: float = 0.02  # ... and at most this far below its top (cap height + perspective on its side)
    well_evidence_mm2: float = 6.0  # tube surface seen inside the well when the cap itself is hidden
    empty_well_mm2: float = 40.0  # floor of an empty well seen at least this much -> confidently empty
    unobserved_floor_mm2: float = 10.0  # an empty slot whose floor was seen less than this is unobserved
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)


@dataclass
class SlotResult:
    row: int
    col: int
    occupied: bool
    confidence: float
    cap_center_rack_m: np.ndarray | None = None
    cap_center_camera_m: np.ndarray | None = None
    cap_center_px: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"row": self.row, "col": self.col, "occupied": self.occupied,
                             "confidence": round(float(self.confidence), 4)}
        if self.cap_center_px is not None:
            d["cap_center_px"] = [round(float(x), 2) for x in self.cap_center_px]
            d["cap_center_camera_m"] = [round(float(x), 5) for x in self.cap_center_camera_m]
        return d


@dataclass
class OccupancyResult:
    """``status`` "ok" | "no_rack" | "degenerate" | "error" (see ``pipeline``); ``occupancy`` (rows, cols) bool;
    ``slots`` row-major."""

    status: str
    rows: int
    cols: int
    occupancy: np.ndarray
    slots: list[SlotResult]
    pose: RackPose | None = None
    method: str = "geometric"
    message: str = ""
    timing_ms: dict[str, float] = field(default_factory=dict)
    #: (rows, cols) surface seen above the plate that no cap explains / floor seen in the well, mm^2 (geometric)
    tube_evidence_mm2: np.ndarray | None = None
    floor_evidence_mm2: np.ndarray | None = None
    #: (rows, cols) empty slots whose well floor this view hardly saw (taller neighbours hide it): a short tube
    #: there can be hidden too, so the active loop looks at them from above (geometric method only)
    unobserved: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "message": self.message,
            "method": self.method,
            "rows": self.rows,
            "cols": self.cols,
            "occupancy": self.occupancy.astype(int).tolist(),
            "slots": [s.to_json() for s in self.slots],
            "rack_pose_camera": None if self.pose is None or self.pose.T_camera_rack is None
            else np.round(self.pose.T_camera_rack, 6).tolist(),
            "fit_quality": {} if self.pose is None else self.pose.quality,
            "timing_ms": {k: round(v, 2) for k, v in self.timing_ms.items()},
        }


def max_cap_offset_m(rack: RackModel, height_above_floor_m: float, min_tube_diameter_mm: float) -> float:
    """Largest horizontal distance of a point on a tube's axis at this height from its slot's axis."""
    t = math.radians(rack.max_tilt_deg(min_tube_diameter_mm))
    return (rack.slot_diameter_mm - min_tube_diameter_mm) / 2000 + max(height_above_floor_m, 0.0) * math.tan(t)


def empty_result(rack: RackModel, status: str, message: str, pose: RackPose | None = None) -> OccupancyResult:
    slots = [SlotResult(r, c, False, 0.0) for r in range(rack.rows) for c in range(rack.cols)]
    return OccupancyResult(status, rack.rows, rack.cols, np.zeros(rack.shape, bool), slots, pose, message=message,
                           timing_ms={"localize": 0.0, "occupancy": 0.0})


def occupancy_geometric(frame: RGBDFrame, rack: RackModel, config: OccupancyConfig = OccupancyConfig(),
                        pose: RackPose | None = None) -> OccupancyResult:
    """Localise the rack (unless ``pose`` is given) and decide every slot from depth."""
    t0 = time.perf_counter()
    fp = frame_points(frame) if frame.depth_m is not None else None  # shared with the localisation
    pose = pose or localize_rack(frame, rack, config.localize, fp)
    t1 = time.perf_counter()
    if not pose.ok:
        res = empty_result(rack, "no_rack", pose.message, pose)
        res.timing_ms = {"localize": 1000 * (t1 - t0), "occupancy": 0.0}
        return res
    T_cr = pose.T_camera_rack
    fp = fp or frame_points(frame)
    P = transform_points(invert(T_cr), fp.points)  # rack frame, z up from the table
    top = rack.top_height_mm / 1000
    R_slot = rack.slot_diameter_mm / 2000
    sx, sy = rack.size_mm[0] / 2000, rack.size_mm[1] / 2000
    # Every point the evidence below counts lies over the rack's footprint: keep only those (less work, same sets)
    P = P[(np.abs(P[:, 0]) < sx) & (np.abs(P[:, 1]) < sy)]
    above = above_plate(P, rack, config)
    below = P[:, 2] < top - 0.006
    caps = cap_candidates(P, rack, config, above)
    slot_xy = rack.slot_xy(*np.meshgrid(np.arange(rack.rows), np.arange(rack.cols), indexing="ij")).reshape(-1, 2)
    n_slots = len(slot_xy)
    assigned = assign_caps(caps, rack, config)

    # Evidence inside each well: tube surface above the plate near the axis, or the floor of an empty well.
    def counts(mask: np.ndarray, radius: float) -> np.ndarray:
        pts = P[mask, :2]
        if len(pts) == 0:
            return np.zeros(n_slots)
        col = np.clip(np.rint((pts[:, 0] / (rack.pitch_mm[0] / 1000)) + (rack.cols - 1) / 2), 0, rack.cols - 1)
        row = np.clip(np.rint((rack.rows - 1) / 2 - pts[:, 1] / (rack.pitch_mm[1] / 1000)), 0, rack.rows - 1)
        j = (row * rack.cols + col).astype(np.int64)
        near = np.linalg.norm(pts - slot_xy[j], axis=1) < radius
        return np.bincount(j[near], minlength=n_slots).astype(float)

    # Point density in mm^2: a pixel covers (z / f)^2 at its depth.
    z_med = float(np.median(fp.points[:, 2]))
    px_mm2 = (1000 * z_med / frame.intrinsics.fx) ** 2
    # Tube evidence: surface above the plate within the well's circle that no assigned cap explains (a leaning
    # neighbour's cap can overhang this slot; its points lie within that cap's radius and just below its top).
    unexplained = above.copy()
    if assigned:
        A = np.array(list(assigned.values()))
        r_eq = np.maximum(np.sqrt(A[:, 3] / math.pi), config.min_cap_diameter_mm / 2) / 1000 + config.cap_margin_m
        ai = np.flatnonzero(above)
        dist, k = cKDTree(A[:, :2]).query(P[ai, :2])
        unexplained[ai[(dist < r_eq[k]) & (P[ai, 2] > A[k, 2] - config.cap_skirt_m)]] = False
    tube_ev = counts(unexplained, R_slot) * px_mm2
    floor_ev = counts(below & (P[:, 2] < top - 0.02), R_slot - 0.001) * px_mm2

    occ = np.zeros(n_slots, bool)
    slots: list[SlotResult] = []
    # Cap centres in the camera and the image, all at once (row k of each: the k-th assigned slot)
    order = {j: k for k, j in enumerate(assigned)}
    cap_rack = np.array([cap[:3] for cap in assigned.values()]).reshape(-1, 3)
    cap_cam = transform_points(T_cr, cap_rack)
    cap_uv, _ = project_points(cap_cam, frame.intrinsics)
    for j in range(n_slots):
        r, c = divmod(j, rack.cols)
        if j in assigned:
            k = order[j]
            conf = 1.0 - 0.5 * math.exp(-assigned[j][3] / 30.0)
            slots.append(SlotResult(r, c, True, conf, cap_rack[k], cap_cam[k], cap_uv[k]))
            occ[j] = True
        elif tube_ev[j] >= config.well_evidence_mm2 and floor_ev[j] < config.empty_well_mm2:
            slots.append(SlotResult(r, c, True, 0.6))
            occ[j] = True
        else:
            seen = floor_ev[j] / config.empty_well_mm2
            slots.append(SlotResult(r, c, False, float(min(0.99, 0.5 + 0.5 * min(seen, 1.0)))))
    t2 = time.perf_counter()
    return OccupancyResult("ok", rack.rows, rack.cols, occ.reshape(rack.shape), slots, pose,
                           timing_ms={"localize": 1000 * (t1 - t0), "occupancy": 1000 * (t2 - t1)},
                           tube_evidence_mm2=tube_ev.reshape(rack.shape),
                           floor_evidence_mm2=floor_ev.reshape(rack.shape),
                           unobserved=(~occ & (floor_ev < config.unobserved_floor_mm2)).reshape(rack.shape))


def _split_plateaus(plateau: np.ndarray, hmap: np.ndarray, config: OccupancyConfig
                    ) -> list[tuple[float, float, float, float]]:
    """Cap candidates (x_px, y_px, height_m, area_mm2) from the plateau mask. Touching caps of equal height merge
    into one plateau; they are split at the peaks of its distance transform (one peak per cap disc, peaks at least
    ``split_distance_mm`` apart), each pixel going to its nearest peak."""
    g = config.grid_mm
    cell_mm2 = g * g
    n, lab = cv2.connectedComponents(plateau, connectivity=8)
    dist = cv2.distanceTransform(plateau, cv2.DIST_L2, 5)
    rk = max(1, round(config.split_distance_mm / 2 / g))
    peaks = (dist >= cv2.dilate(dist, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rk + 1, 2 * rk + 1))))
    peaks &= dist >= config.split_min_radius_mm / g
    ys, xs = np.nonzero(plateau)
    # Pixels grouped by component, each group in row-major order (a stable sort): one pass, not one per component.
    by_lab = np.argsort(lab[ys, xs], kind="stable")
    ys, xs = ys[by_lab], xs[by_lab]
    starts = np.searchsorted(lab[ys, xs], np.arange(1, n + 1))
    # A component with less measured area than one cap yields no cap however it splits: skip it
    n_real = np.bincount(lab[ys, xs][hmap[ys, xs] > 0], minlength=n)
    py, px = np.nonzero(peaks)
    plab = lab[py, px]
    out = []
    for k in np.flatnonzero(n_real[1:] * cell_mm2 >= config.min_cap_area_mm2) + 1:
        cy, cx = ys[starts[k - 1]:starts[k]], xs[starts[k - 1]:starts[k]]
        pk = np.flatnonzero(plab == k)
        if len(pk) <= 1:
            groups = [np.ones(len(cx), bool)]
        else:
            # Merge peak pixels of one flat maximum, then give each plateau pixel to its nearest peak.
            keep: list[tuple[int, int]] = []  # integer cells: compare squared distances exactly
            for c in zip(px[pk].tolist(), py[pk].tolist()):
                if all((c[0] - q[0]) ** 2 + (c[1] - q[1]) ** 2 > 4 * rk * rk for q in keep):
                    keep.append(c)
            if len(keep) == 1:
                groups = [np.ones(len(cx), bool)]
            else:
                _, nearest = cKDTree(np.array(keep, float)).query(np.stack([cx, cy], 1))
                groups = [nearest == i for i in range(len(keep))]
        for gsel in groups:
            h = hmap[cy[gsel], cx[gsel]]
            real = h > 0  # closing may have added cells without a measurement
            area = real.sum() * cell_mm2
            if area < config.min_cap_area_mm2:
                continue
            out.append((float(cx[gsel][real].mean()), float(cy[gsel][real].mean()), _median(h[real]), area))
    return out


def _median(values: np.ndarray) -> float:
    """``np.median`` of a small NaN-free 1-D array, bit for bit (the mean of the two middle values when even),
    without its per-call overhead (it is called once per cap)."""
    s = np.sort(values)
    m = len(s) // 2
    return float(s[m] if len(s) % 2 else np.mean(s[m - 1:m + 1]))


def above_plate(P: np.ndarray, rack: RackModel, config: OccupancyConfig) -> np.ndarray:
    """Rack-frame points above the plate that can belong to a tube: over the slot grid (the rim along the outer edge,
    a few mm above the plate, is kept out) and at least ``min_height_m`` above the plate."""
    sx, sy = rack.size_mm[0] / 2000, rack.size_mm[1] / 2000
    band = config.rim_band_mm / 1000
    in_grid = (np.abs(P[:, 0]) < sx - band) & (np.abs(P[:, 1]) < sy - band)
    return in_grid & (P[:, 2] > rack.top_height_mm / 1000 + config.min_height_m)


def cap_candidates(P: np.ndarray, rack: RackModel, config: OccupancyConfig, above: np.ndarray | None = None
                   ) -> list[tuple[float, float, float, float]]:
    """Cap tops (x, y, height, area_mm2) in the rack frame from rack-frame points (N, 3): plateaus of the
    orthographic height map of the points above the plate, touching caps split (see ``_split_plateaus``)."""
    if above is None:
        above = above_plate(P, rack, config)
    sx, sy = rack.size_mm[0] / 2000, rack.size_mm[1] / 2000
    res_m = config.grid_mm / 1000
    W, H = int(2 * sx / res_m) + 1, int(2 * sy / res_m) + 1
    Q = P[above]
    ix = np.clip(((Q[:, 0] + sx) / res_m).astype(np.int64), 0, W - 1)
    iy = np.clip(((Q[:, 1] + sy) / res_m).astype(np.int64), 0, H - 1)
    # Orthographic height map: the maximum per cell (every height here is > 0, the empty cells' value)
    hmap = np.zeros(H * W, np.float64)
    np.maximum.at(hmap, iy * W + ix, Q[:, 2])
    hmap = hmap.reshape(H, W).astype(np.float32)
    rpx = max(1, round(config.plateau_radius_mm / config.grid_mm))
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rpx + 1, 2 * rpx + 1))
    hmax = cv2.dilate(hmap, disk)
    plateau = ((hmap > 0) & (hmap >= hmax - config.cap_plateau_m)).astype(np.uint8)
    # Close holes up to ~2 x fill_holes_mm: a near-black cap returns depth at only ~15-40 % of its pixels, and
    # without closing its plateau is a scatter of cells that cannot be split from a touching neighbour's cap.
    rf = max(1, round(config.fill_holes_mm / config.grid_mm))
    fill = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rf + 1, 2 * rf + 1))
    plateau = cv2.morphologyEx(plateau, cv2.MORPH_CLOSE, fill)
    caps = [((cx * res_m - sx), (cy * res_m - sy), hz, area) for cx, cy, hz, area in
            _split_plateaus(plateau, hmap, config)]
    return _drop_lower_parts(caps, config)


def _drop_lower_parts(caps: list[tuple[float, float, float, float]], config: OccupancyConfig
                      ) -> list[tuple[float, float, float, float]]:
    """Drop plateaus that are part of a higher cap: within ``same_cap_mm`` of it and less than ``same_cap_drop_m``
    below (the ring of a raised-centre cap, seen beside its knob). Two caps' centres are at least a cap diameter
    apart, so real neighbours are never dropped."""
    if not caps:
        return []
    C = np.array(caps)
    near = config.same_cap_mm / 1000
    # Pairs that can be a part and its cap, by a slightly loose bound; the exact test below decides.
    dh = C[None, :, 2] - C[:, None, 2]
    loose = (np.abs(C[None, :, :2] - C[:, None, :2]).max(axis=2) < near * 1.001) & (dh > 0)
    keep = []
    for i, (x, y, h, a) in enumerate(caps):
        part = any(math.hypot(x - caps[j][0], y - caps[j][1]) < near and 0 < caps[j][2] - h < config.same_cap_drop_m
                   for j in np.flatnonzero(loose[i]))
        if not part:
            keep.append((x, y, h, a))
    return keep


def assign_caps(caps: list[tuple[float, float, float, float]], rack: RackModel, config: OccupancyConfig,
                slots: list[int] | None = None, extra_cost_m: np.ndarray | None = None
                ) -> dict[int, tuple[float, float, float, float]]:
    """Optimal cap -> slot assignment (Hungarian) over the feasible pairs only: within the tilt reach of the slot
    axis at the cap's height. ``slots`` restricts the candidates (row-major indices). ``extra_cost_m`` (one per
    candidate slot) is added to the distance: a slot whose occupancy is only suspected takes a cap only when no
    slot known to be occupied can. Returns {slot index: cap}."""
    if not caps:
        return {}
    all_xy = rack.slot_xy(*np.meshgrid(np.arange(rack.rows), np.arange(rack.cols), indexing="ij")).reshape(-1, 2)
    idx = np.arange(len(all_xy)) if slots is None else np.asarray(slots, np.int64)
    C = np.array(caps)
    d = np.linalg.norm(C[:, None, :2] - all_xy[idx][None], axis=2)
    floor = rack.base_height_mm / 1000
    # max_cap_offset_m for every cap at once (the lean angle is a bisection: solve it once)
    tan_t = math.tan(math.radians(rack.max_tilt_deg(config.min_tube_diameter_mm)))
    reach = (rack.slot_diameter_mm - config.min_tube_diameter_mm) / 2000 + np.maximum(C[:, 2] - floor, 0.0) * tan_t
    feasible = d <= reach[:, None] + config.assign_margin_mm / 1000
    cost = d if extra_cost_m is None else d + np.asarray(extra_cost_m, float)[None]
    ri, ci = linear_sum_assignment(np.where(feasible, cost, 1e3))
    return {int(idx[j]): tuple(C[i]) for i, j in zip(ri, ci) if feasible[i, j]}
