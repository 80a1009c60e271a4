"""View planning for the in-hand camera: cover every occupied slot with few local views, visited in a short order.

A view (camera looking straight down from the local height) *covers* a slot when the slot's axis is within
``cover_radius_m`` of the view centre, so the cap is seen at most ~12 deg off-axis and at full resolution. Candidate
centres lie on a half-pitch lattice (slot centres, edge midpoints and cell centres: a view between four slots covers
all four). Greedy set cover picks views, then the visiting order is a nearest-neighbour tour improved by 2-opt.
The baseline is the paper's: one view above every occupied slot, in raster order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cellsight.core.rack import RackModel


class PathTimer(Protocol):
    """What the planner needs of a robot's motion model (``cellsight.hw.motion.MotionModel`` is one): the time in
    seconds to visit ``points`` (x, y metres) in order from ``start``."""

    def path_time(self, points: Sequence[Sequence[float]], start: Sequence[float] | None = None) -> float: ...


@dataclass
class ViewPlan:
    centers_rack: np.ndarray  # (V, 2) view centres in the rack frame (x, y), metres
    covers: list[list[tuple[int, int]]]  # slots each view is responsible for
    motion_s: float
    order: str
    checks: list[list[tuple[int, int]]] = field(default_factory=list)  # unobserved slots each view looks at too

    def to_json(self) -> dict:
        return {"order": self.order, "views": len(self.centers_rack), "motion_s": round(self.motion_s, 3),
                "centers_rack_m": np.round(self.centers_rack, 5).tolist(),
                "covers": [[list(s) for s in c] for c in self.covers],
                "checks": [[list(s) for s in c] for c in self.checks]}


def raster_plan(rack: RackModel, occupancy: np.ndarray, model: PathTimer,
                start_xy: np.ndarray | None = None) -> ViewPlan:
    """The paper's baseline: one view above every occupied slot, row by row."""
    slots = [(int(r), int(c)) for r, c in zip(*np.nonzero(occupancy))]
    centers = np.array([rack.slot_xy(r, c) for r, c in slots]).reshape(-1, 2)
    return ViewPlan(centers, [[s] for s in slots], _time(centers, model, start_xy), "raster")


def plan_views(rack: RackModel, occupancy: np.ndarray, model: PathTimer, cover_radius_m: float = 0.022,
               start_xy: np.ndarray | None = None,
               unobserved: np.ndarray | None = None, check_weight: float = 0.5, check_radius_m: float = 0.032
               ) -> ViewPlan:
    """Few views that together cover every occupied slot, in a short visiting order.

    ``unobserved`` (rows, cols) bool: empty slots the global view could not see into (a short tube can hide there
    behind taller neighbours). They never add a view of their own, but each counts ``check_weight`` of an occupied
    slot when a view is chosen, so the views lean toward them. A view checks the ones within ``check_radius_m`` of
    its centre (its ``checks``): finding whether a cap is there at all needs less than measuring it, so the radius
    is wider than the cover radius (a pitch and a half: the next slot but one is still well inside the image)."""
    slots = [(int(r), int(c)) for r, c in zip(*np.nonzero(occupancy))]
    if not slots:
        return ViewPlan(np.zeros((0, 2)), [], 0.0, "planned")
    extra = [] if unobserved is None else [(int(r), int(c)) for r, c in zip(*np.nonzero(unobserved))
                                           if not occupancy[r, c]]
    S = np.array([rack.slot_xy(r, c) for r, c in slots + extra])
    n = len(slots)
    px, py = (p / 1000 for p in rack.pitch_mm)
    xs = np.arange(S[:n, 0].min() - px / 2, S[:n, 0].max() + px / 2 + 1e-9, px / 2)
    ys = np.arange(S[:n, 1].min() - py / 2, S[:n, 1].max() + py / 2 + 1e-9, py / 2)
    C = np.array([(x, y) for x in xs for y in ys])
    dist = np.linalg.norm(C[:, None, :] - S[None, :, :], axis=2)
    cover = np.concatenate([dist[:, :n] <= cover_radius_m, dist[:, n:] <= check_radius_m], axis=1)
    todo = np.ones(len(S), bool)
    weight = np.where(np.arange(len(S)) < n, 1.0, check_weight)
    chosen, covers, checks = [], [], []
    while todo[:n].any():
        gain = (cover & todo) @ weight
        gain[~(cover[:, :n] & todo[:n]).any(axis=1)] = 0.0  # a view must cover an occupied slot still to do
        best = int(np.argmax(gain))  # ties: the first candidate, deterministic
        sel = cover[best] & todo
        sel[n:] = False
        # Re-centre the view on the occupied slots it covers (keeps caps near the optical axis); it checks the
        # unobserved slots still within the check radius of that centre.
        centre = S[sel].mean(axis=0)
        sel[n:] = todo[n:] & (np.linalg.norm(S[n:] - centre, axis=1) <= check_radius_m)
        chosen.append(centre)
        covers.append([slots[i] for i in np.flatnonzero(sel[:n])])
        checks.append([extra[i] for i in np.flatnonzero(sel[n:])])
        todo &= ~sel
    centers = np.array(chosen)
    order = _tour(centers, start_xy)
    centers = centers[order]
    covers = [covers[i] for i in order]
    checks = [checks[i] for i in order]
    return ViewPlan(centers, covers, _time(centers, model, start_xy), "planned", checks)


def _time(centers: np.ndarray, model: PathTimer, start_xy: np.ndarray | None) -> float:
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
