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
                 slots: list[tuple[int, int]] | None = None, config: CapConfig = CapConfig()) -> list[Cap]:
    """Caps of ``slots`` (default: every slot) seen in ``frame`` (needs depth and T_world_camera)."""
    if frame.depth_m is None or frame.T_world_camera is None:
        raise InputError("cap extraction needs a frame with depth and T_world_camera")
    xyz = frame.xyz()
    valid = np.isfinite(xyz[..., 2])
    vy, vx = np.nonzero(valid)
    T_rack_cam = invert(np.asarray(T_world_rack, float)) @ frame.T_world_camera
    P = transform_points(T_rack_cam, xyz[valid])
    cfg = config.occupancy
    if slots is not None:  # only the neighbourhood of the requested slots matters (and it is ~10x fewer points)
        S = np.array([rack.slot_xy(r, c) for r, c in slots]).reshape(-1, 2)
        near = np.zeros(len(P), bool)
        for s_xy in S:
            near |= np.hypot(P[:, 0] - s_xy[0], P[:, 1] - s_xy[1]) < 0.025
        P, vy, vx = P[near], vy[near], vx[near]
    caps = cap_candidates(P, rack, cfg)
    idx = None if slots is None else [r * rack.cols + c for r, c in slots]
    assigned = assign_caps(caps, rack, cfg, idx)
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
        # Diameter: radial extent of the top surface around that centre.
        radial = np.hypot(Q[:, 0] - p_rack[0], Q[:, 1] - p_rack[1])
        radius = float(np.percentile(radial, config.radial_percentile))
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
