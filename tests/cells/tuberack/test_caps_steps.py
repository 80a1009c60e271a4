"""The steps of ``extract_caps`` on constructed point sets with exact answers, and the ``Caps`` result object."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cellsight.cells.tuberack.cap_result import Cap, Caps
from cellsight.cells.tuberack.caps import (
    CapConfig,
    cap_radius,
    cap_top_points,
    near_slots,
    top_surface,
)
from cellsight.cells.tuberack.features import NAMES, SCALE, cap_features, region_colours
from cellsight.core.errors import InputError
from cellsight.core.instances import Instances


def _disk(radius_m: float, step_m: float = 0.0001, center=(0.01, -0.02)) -> np.ndarray:
    """Grid points (N, 2) of a disk, symmetric about its centre."""
    k = int(radius_m / step_m)
    g = np.arange(-k, k + 1) * step_m
    xx, yy = np.meshgrid(g, g)
    inside = np.hypot(xx, yy) <= radius_m
    return np.column_stack([xx[inside], yy[inside]]) + center


def test_top_surface_of_a_tilted_flat_cap():
    xy = _disk(0.007, 0.00025) - (0.01, -0.02)
    t = math.radians(4.0)
    # the disk tilted by 4 degrees about the x axis, its centre at (0.01, -0.02, 0.08)
    Q = np.column_stack([xy[:, 0], xy[:, 1] * math.cos(t), xy[:, 1] * math.sin(t)]) + (0.01, -0.02, 0.08)
    top = top_surface(Q, CapConfig().highest_band_m)
    assert top.tilt_deg == pytest.approx(4.0, abs=1e-9)
    np.testing.assert_allclose(top.normal, [0.0, -math.sin(t), math.cos(t)], atol=1e-12)
    assert abs(top.relief_mm) < 1e-9  # a flat cap has no raised centre
    np.testing.assert_allclose(top.center_m[:2], [0.01, -0.02], atol=1e-12)  # all of it is "highest"
    assert top.center_m[2] == pytest.approx(np.percentile(Q[:, 2], 90), abs=1e-15)


def test_top_surface_of_a_raised_centre():
    """A ring 4-7 mm at 80 mm and a knob r < 2.5 mm 2 mm higher (16 % of the points, so the 90th percentile level
    lies on the knob): the centre is the knob's top, the relief its height above the ring."""
    xy = _disk(0.007, 0.0001, (0.0, 0.0))
    r = np.hypot(*xy.T)
    keep = (r < 0.0025) | (r >= 0.004)
    xy, r = xy[keep], r[keep]
    z = np.where(r < 0.0025, 0.082, 0.080)
    Q = np.column_stack([xy + (0.03, 0.01), z])
    top = top_surface(Q)
    assert top.tilt_deg == pytest.approx(0.0, abs=1e-6)
    assert top.relief_mm == pytest.approx(2.0, abs=1e-9)
    np.testing.assert_allclose(top.center_m, [0.03, 0.01, 0.082], atol=1e-12)


def test_cap_radius_of_a_disk_ignores_a_neighbours_edge():
    Q = np.column_stack([_disk(0.007), np.zeros(len(_disk(0.007)))])
    radius, keep = cap_radius(Q, np.array([0.01, -0.02]))
    # the 97th percentile of a uniform disk's radius is sqrt(0.97) R
    assert radius == pytest.approx(math.sqrt(0.97) * 0.007, abs=0.00005)
    assert keep.all()
    # a neighbour's edge cut into two 10-degree sectors (points out to 9.5 mm) does not widen the cap
    a = np.radians(np.linspace(1, 19, 300))
    edge = np.column_stack([0.01 + 0.0095 * np.cos(a), -0.02 + 0.0095 * np.sin(a), np.zeros(300)])
    radius2, keep2 = cap_radius(np.vstack([Q, edge]), np.array([0.01, -0.02]))
    assert radius2 == pytest.approx(radius, abs=0.00005)
    assert keep2[: len(Q)].all() and not keep2[len(Q):].any()


def test_near_slots_is_the_disk_around_each_slot_axis(rack):
    sx, sy = rack.slot_xy(2, 3)
    tx, ty = rack.slot_xy(0, 9)
    P = np.array([[sx + 0.0249, sy, 0.0], [sx, sy - 0.0251, 0.1], [tx - 0.01, ty + 0.01, 0.05], [0.0, 0.2, 0.0]])
    assert near_slots(P, rack, [(2, 3)]).tolist() == [True, False, False, False]
    assert near_slots(P, rack, [(0, 9), (2, 3)]).tolist() == [True, False, True, False]
    assert near_slots(P, rack, [(2, 3)], radius_m=0.03).tolist() == [True, True, False, False]
    assert not near_slots(P[:0], rack, [(2, 3)]).size


def test_cap_top_points_split_touching_caps_at_the_bisector():
    cfg = CapConfig()
    a, b = (0.0, 0.0, 0.08, 150.0), (0.016, 0.0, 0.08, 150.0)  # touching caps, 16 mm apart, same height
    xs = np.linspace(-0.015, 0.03, 451)  # 0.1 mm steps along the line through both centres
    P = np.column_stack([xs, np.zeros_like(xs), np.full_like(xs, 0.079)])
    sel = cap_top_points(P, a, [a, b], cfg)
    assert sel[xs < -cfg.search_radius_m + 1e-9].sum() == 0  # outside the search disk
    np.testing.assert_array_equal(sel, (xs > -cfg.search_radius_m) & (xs <= 0.008 + 1e-12))
    # the height window: from top_window_m below the cap's height to 3 mm above it
    z = np.array([0.08 - cfg.top_window_m - 1e-6, 0.08 - cfg.top_window_m + 1e-6, 0.0829, 0.0831])
    Pz = np.column_stack([np.zeros(4), np.zeros(4), z])
    assert cap_top_points(Pz, a, [a, b], cfg).tolist() == [False, True, True, False]


def _record(row: int, col: int, x0: int) -> Cap:
    return Cap(row, col, np.array([x0 + 5.0, 12.5]), np.array([0.01, 0.02, 0.3]), np.array([0.1, 0.2, 0.08]),
               13.123456, np.float64(48.987654), 1.5, (x0, 8, x0 + 11, 18), 77, 0.25)


def _two_caps() -> Caps:
    pix = [tuple(np.nonzero(np.pad(np.ones((10, 11), bool), ((8, 22), (x0, 40 - 11 - x0))))) for x0 in (2, 20)]
    return Caps.from_records([_record(1, 2, 2), _record(3, 4, 20)], pix, (40, 40))


def test_caps_is_a_view_over_instances():
    caps = _two_caps()
    assert len(caps) == 2 and isinstance(caps.instances, Instances)
    assert caps.masks.shape == (2, 40, 40) and caps.masks.dtype == bool
    assert caps.slots == [(1, 2), (3, 4)]
    np.testing.assert_array_equal(caps.boxes_xyxy, [[2, 8, 13, 18], [20, 8, 31, 18]])
    np.testing.assert_array_equal(caps.instances.boxes_xyxy, Instances.from_masks(caps.masks).boxes_xyxy)
    assert caps.diameter_mm.shape == (2,) and caps.center_world_m.shape == (2, 3)
    rec = caps[1]
    assert isinstance(rec, Cap) and (rec.row, rec.col, rec.box_xyxy, rec.n_points) == (3, 4, (20, 8, 31, 18), 77)
    assert rec.to_json() == _record(3, 4, 20).to_json()
    assert [c.col for c in caps] == [2, 4]
    sub = caps[[1]]
    assert isinstance(sub, Caps) and sub.slots == [(3, 4)] and sub.masks.shape == (1, 40, 40)
    assert caps[np.array([False, False])].masks.shape == (0, 40, 40)


def test_caps_json_round_trip_and_the_empty_case():
    caps = _two_caps()
    d = json.loads(json.dumps(caps.to_json()))
    assert d["data"]["diameter_mm"] == [13.12, 13.12] and d["data"]["slot"] == [[1, 2], [3, 4]]
    back = Caps.from_json(d)
    assert back.to_json() == d
    np.testing.assert_array_equal(back.masks, caps.masks)
    empty = Caps.empty((40, 40))
    assert len(empty) == 0 and empty.masks.shape == (0, 40, 40) and list(empty) == []
    assert empty.center_px.shape == (0, 2) and Caps.from_json(empty.to_json()).masks.shape == (0, 40, 40)
    with pytest.raises(InputError):
        Caps(Instances(caps.boxes_xyxy, data=caps.instances.data))  # no masks
    with pytest.raises(InputError):
        Caps(Instances(caps.boxes_xyxy, caps.masks))  # no per-cap fields


def test_cap_features_of_a_view_are_the_per_cap_vectors():
    caps = _two_caps()
    rgb = np.zeros((40, 40, 3), np.uint8)
    rgb[:, :20] = (200, 30, 30)
    rgb[:, 20:] = (30, 160, 40)
    F = cap_features(rgb, caps)
    assert F.shape == (2, len(NAMES)) and F.dtype == np.float32
    for i in range(2):
        colour = region_colours(rgb, caps.masks[i], caps.center_px[i])
        expect = np.concatenate([colour, [13.123456, 48.987654, 0.25]]).astype(np.float32) / SCALE
        np.testing.assert_array_equal(F[i], expect)
    assert F[0, 0] > 0 and F[1, 1] > 0  # red: hue 0 (+x); green: hue ~120 degrees (+y)
    other = caps[[1, 0]]
    np.testing.assert_array_equal(cap_features(rgb, caps, geometry=other)[:, :8], F[:, :8])
    with pytest.raises(InputError):
        cap_features(rgb, caps, geometry=caps[[0]])
    assert cap_features(rgb, Caps.empty((40, 40))).shape == (0, len(NAMES))
