"""View planning for the in-hand camera: cover every occupied slot with few local views, visited in a short order.

A view (camera looking straight down from the local height) *covers* a slot when the slot's axis is within
``cover_radius_m`` of the view centre, so the cap is seen at most ~12 deg off-axis and at full resolution. Candidate
centres lie on a half-pitch lattice (slot centres, edge midpoints and cell centres: a view between four slots covers
all four). Greedy set cover picks views, then the visiting order is a nearest-neighbour tour improved by 2-opt.
The baseline is the paper's: one view above every occupied slot, in raster order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellsight.core.rack import RackModel
from cellsight.sim.robot import MotionModel


@dataclass
class ViewPlan:
    centers_rack: np.ndarray  # (V, 2) view centres in the rack frame (x, y), metres
    covers: list[list[tuple[int, int]]]  # slots each view is responsible for
    motion_s: float
    order: str

    def to_json(self) -> dict:
        return {"order": self.order, "views": len(self.centers_rack), "motion_s": round(self.motion_s, 3),
                "centers_rack_m": np.round(self.centers_rack, 5).tolist(),
                "covers": [[list(s) for s in c] for c in self.covers]}


def raster_plan(rack: RackModel, occupancy: np.ndarray, model: MotionModel = MotionModel(),
                start_xy: np.ndarray | None = None) -> ViewPlan:
    """The paper's baseline: one view above every occupied slot, row by row."""
    slots = [(int(r), int(c)) for r, c in zip(*np.nonzero(occupancy))]
    centers = np.array([rack.slot_xy(r, c) for r, c in slots]).reshape(-1, 2)
    return ViewPlan(centers, [[s] for s in slots], _time(centers, model, start_xy), "raster")


def plan_views(rack: RackModel, occupancy: np.ndarray, cover_radius_m: float = 0.022,
               model: MotionModel = MotionModel(), start_xy: np.ndarray | None = None) -> ViewPlan:
    """Few views that together cover every occupied slot, in a short visiting order."""
    slots = [(int(r), int(c)) for r, c in zip(*np.nonzero(occupancy))]
    if not slots:
        return ViewPlan(np.zeros((0, 2)), [], 0.0, "planned")
    S = np.array([rack.slot_xy(r, c) for r, c in slots])
    px, py = (p / 1000 for p in rack.pitch_mm)
    xs = np.arange(S[:, 0].min() - px / 2, S[:, 0].max() + px / 2 + 1e-9, px / 2)
    ys = np.arange(S[:, 1].min() - py / 2, S[:, 1].max() + py / 2 + 1e-9, py / 2)
    C = np.array([(x, y) for x in xs for y in ys])
    cover = np.linalg.norm(C[:, None, :] - S[None, :, :], axis=2) <= cover_radius_m
    todo = np.ones(len(S), bool)
    chosen, covers = [], []
    while todo.any():
        gain = (cover & todo).sum(axis=1)
        best = int(np.argmax(gain))  # ties: the first candidate, deterministic
        sel = cover[best] & todo
        # Re-centre the view on what it covers (keeps caps near the optical axis).
        centre = S[sel].mean(axis=0)
        chosen.append(centre)
        covers.append([slots[i] for i in np.flatnonzero(sel)])
        todo &= ~sel
    centers = np.array(chosen)
    order = _tour(centers, start_xy)
    centers = centers[order]
    covers = [covers[i] for i in order]
    return ViewPlan(centers, covers, _time(centers, model, start_xy), "planned")


def _time(centers: np.ndarray, model: MotionModel, start_xy: np.ndarray | None) -> float:
    start = None if start_xy is None else np.asarray(start_xy, float)
    return model.path_time(list(centers), start)


def _tour(P: np.ndarray, start: np.ndarray | None) -> list[int]:
    """Nearest-neighbour order from ``start`` (or the first point), then 2-opt on the open path."""
    n = len(P)
    if n <= 2:
        return list(range(n))
    cur = np.asarray(start, float) if start is not None else P[0]
    left = list(range(n))
    order = []
    while left:
        j = min(left, key=lambda k: float(np.linalg.norm(P[k] - cur)))
        order.append(j)
        left.remove(j)
        cur = P[j]
    pts = ([np.asarray(start, float)] if start is not None else []) + [P[i] for i in order]
    off = 1 if start is not None else 0

    def length(seq: list[np.ndarray]) -> float:
        return sum(float(np.linalg.norm(b - a)) for a, b in zip(seq[:-1], seq[1:]))

    improved = True
    while improved:
        improved = False
        for i in range(off, len(pts) - 1):
            for k in range(i + 1, len(pts)):
                cand = pts[:i] + pts[i:k + 1][::-1] + pts[k + 1:]
                if length(cand) < length(pts) - 1e-12:
                    pts = cand
                    order = order[: i - off] + order[i - off:k + 1 - off][::-1] + order[k + 1 - off:]
                    improved = True
    return order
