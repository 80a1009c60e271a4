"""Slot occupancy (geometric method) against gt.json: decisions, cap centres, leaning tubes, the JSON result and
the method dispatch of ``estimate_occupancy``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cellsight.cells.tuberack import METHODS, estimate_occupancy, occupancy_geometric
from cellsight.cells.tuberack.occupancy import max_cap_offset_m
from cellsight.core.errors import UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points
from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene

SEED_BOUND = 99  # scenes built (not rendered) for the reach bound

# ---------------------------------------------------------------------------------------------------- decisions


def test_matches_gt_on_d405_scenes(d405_scans):
    exact, right, total = 0, 0, 0
    for scan in d405_scans:
        res = scan.geometric
        assert res.status == "ok", (scan.name, res.message)
        assert res.occupancy.shape == scan.occupancy.shape and res.occupancy.dtype == bool
        exact += bool(np.array_equal(res.occupancy, scan.occupancy))
        right += int((res.occupancy == scan.occupancy).sum())
        total += scan.occupancy.size
    assert exact >= 5, f"only {exact}/{len(d405_scans)} scenes exact"
    assert right / total >= 0.99


def test_slots_agree_with_the_occupancy_grid(d405_scans, rack):
    res = d405_scans[0].geometric
    assert (res.rows, res.cols) == rack.shape and len(res.slots) == rack.rows * rack.cols
    assert [(s.row, s.col) for s in res.slots] == [(r, c) for r in range(rack.rows) for c in range(rack.cols)]
    for s in res.slots:
        assert s.occupied == bool(res.occupancy[s.row, s.col])
        assert 0.0 <= s.confidence <= 1.0
        if s.cap_center_px is not None:
            assert s.occupied  # a cap is only reported for an occupied slot


def test_empty_rack_is_all_empty(empty_scan):
    assert not empty_scan.occupancy.any()
    res = empty_scan.geometric
    assert res.status == "ok", res.message
    assert not res.occupancy.any()
    assert all(not s.occupied and s.cap_center_px is None for s in res.slots)


def test_full_rack_is_all_occupied(full_scan):
    assert full_scan.occupancy.all()
    res = full_scan.geometric
    assert res.status == "ok", res.message
    assert res.occupancy.all(), np.argwhere(~res.occupancy).tolist()


def test_ideal_sensor_scenes_are_exact(ideal_scans):
    for scan in ideal_scans:
        res = scan.geometric
        assert res.status == "ok" and np.array_equal(res.occupancy, scan.occupancy), scan.name


# ---------------------------------------------------------------------------------------------------- cap centres


def _caps(scans):
    """(scan, slot) for every occupied slot (per gt) where a cap was detected."""
    return [(scan, s) for scan in scans for s in scan.geometric.slots
            if s.cap_center_px is not None and scan.occupancy[s.row, s.col]]


def test_caps_are_found_for_most_occupied_slots(d405_scans):
    n_occ = sum(int(s.occupancy.sum()) for s in d405_scans)
    assert len(_caps(d405_scans)) >= 0.9 * n_occ


def test_cap_center_px_close_to_gt(d405_scans, full_scan):
    caps = _caps([*d405_scans, full_scan])
    assert len(caps) > 100
    err = [np.linalg.norm(s.cap_center_px - scan.cap_center_px(s.row, s.col)) for scan, s in caps]
    assert np.median(err) <= 4.0, np.median(err)
    assert np.mean(np.array(err) <= 8.0) >= 0.9


def test_cap_center_camera_close_to_gt(d405_scans, full_scan):
    caps = _caps([*d405_scans, full_scan])
    err = [1000 * np.linalg.norm(s.cap_center_camera_m - scan.cap_center_camera(s.row, s.col)) for scan, s in caps]
    assert np.median(err) <= 3.0, np.median(err)
    assert np.mean(np.array(err) <= 6.0) >= 0.9


def test_cap_centres_are_consistent_and_above_the_plate(d405_scans, full_scan, rack):
    for scan, s in _caps([*d405_scans, full_scan]):
        T = scan.geometric.pose.T_camera_rack
        # Rack, camera and pixel coordinates describe the same point.
        assert np.allclose(T[:3, :3] @ s.cap_center_rack_m + T[:3, 3], s.cap_center_camera_m, atol=1e-9)
        uv, _ = project_points(s.cap_center_camera_m[None], scan.frame.intrinsics)
        assert np.allclose(uv[0], s.cap_center_px, atol=1e-6)
        # Its height is the cap top's, not a value diluted by empty height-map cells.
        assert s.cap_center_rack_m[2] > rack.top_height_mm / 1000 + 0.005, (scan.name, s.row, s.col)


def test_cap_heights_close_to_gt(d405_scans, full_scan):
    caps = _caps([*d405_scans, full_scan])
    dz = np.array([1000 * abs(s.cap_center_rack_m[2] - scan.cap_center_rack(s.row, s.col)[2]) for scan, s in caps])
    assert np.median(dz) <= 2.0 and np.mean(dz <= 5.0) >= 0.95, (np.median(dz), np.sort(dz)[-5:])

# ---------------------------------------------------------------------------------------------------- leaning tubes


def _lean_cases(scans, rack):
    """(scan, (r, c), neighbour) for tubes tilted > 4 deg whose cap is > 3 mm off the slot centre, toward a slot."""
    out = []
    for scan in scans:
        gt = scan.gt
        for r in range(rack.rows):
            for c in range(rack.cols):
                tilt = gt["tube_tilt_deg"][r][c]
                if tilt is None or tilt <= 4:
                    continue
                d = scan.cap_center_rack(r, c)[:2] - rack.slot_xy(r, c)
                if np.linalg.norm(d) <= 0.003:
                    continue
                # Row grows with -y, col with +x (core/rack.py).
                nb = (r, c + int(np.sign(d[0]))) if abs(d[0]) >= abs(d[1]) else (r - int(np.sign(d[1])), c)
                if 0 <= nb[0] < rack.rows and 0 <= nb[1] < rack.cols:
                    out.append((scan, (r, c), nb))
    return out


def test_leaning_tube_keeps_its_slot_and_spares_its_neighbour(d405_scans, ideal_scans, rack):
    cases = _lean_cases([*d405_scans, *ideal_scans], rack)
    toward_empty = [x for x in cases if not x[0].occupancy[x[2]]]
    toward_full = [x for x in cases if x[0].occupancy[x[2]]]
    assert len(toward_empty) >= 3 and len(toward_full) >= 3  # both hard cases are exercised
    wrong = []
    for scan, slot, nb in cases:
        occ = scan.geometric.occupancy
        if not occ[slot] or occ[nb] != scan.occupancy[nb]:
            wrong.append((scan.name, slot, nb, bool(occ[slot]), bool(occ[nb])))
    assert not wrong, wrong


def test_leaning_cap_is_assigned_to_its_own_slot(ideal_scans, rack):
    """The reported cap centre of a leaning tube is its own (displaced) cap, not the neighbour's."""
    n = 0
    for scan, (r, c), _ in _lean_cases(ideal_scans, rack):
        s = scan.geometric.slots[r * rack.cols + c]
        if s.cap_center_rack_m is None:
            continue
        n += 1
        own = np.linalg.norm(s.cap_center_rack_m[:2] - scan.cap_center_rack(r, c)[:2])
        others = [np.linalg.norm(s.cap_center_rack_m[:2] - scan.cap_center_rack(rr, cc)[:2])
                  for rr in range(rack.rows) for cc in range(rack.cols)
                  if scan.occupancy[rr, cc] and (rr, cc) != (r, c)]
        assert own < 0.005 and own < min(others), (scan.name, r, c, own)
    assert n >= 5


# ---------------------------------------------------------------------------------------------------- reach


def test_max_cap_offset_at_the_floor_and_growing(rack):
    D = rack.slot_diameter_mm
    for d in (12.0, 13.0, 16.0):
        floor = (D - d) / 2000
        assert max_cap_offset_m(rack, 0.0, d) == pytest.approx(floor, abs=1e-12)
        assert max_cap_offset_m(rack, -0.01, d) == pytest.approx(floor, abs=1e-12)  # below the floor: clamped
        hs = np.linspace(0.0, 0.12, 25)
        r = np.array([max_cap_offset_m(rack, h, d) for h in hs])
        assert np.all(np.diff(r) > 0)
        t = math.radians(rack.max_tilt_deg(d))
        assert r[-1] == pytest.approx(floor + 0.12 * math.tan(t), rel=1e-9)
    # Thinner tubes lean further.
    assert max_cap_offset_m(rack, 0.08, 12.0) > max_cap_offset_m(rack, 0.08, 16.0)
    assert max_cap_offset_m(rack, 0.08, D) == pytest.approx(0.0)


def test_max_cap_offset_bounds_every_simulated_cap(rack):
    cfg = TubeRackConfig(sensor="ideal", tubes=(50, 50), types=(4, 4), lean_probability=1.0)
    base = rack.base_height_mm / 1000
    for i in range(4):
        for t in make_tuberack_scene(SEED_BOUND, i, cfg).tubes:
            off = np.linalg.norm(t.cap_center_rack[:2] - rack.slot_xy(t.row, t.col))
            assert off <= max_cap_offset_m(rack, t.cap_center_rack[2] - base, t.type.diameter_mm) + 1e-9



# ---------------------------------------------------------------------------------------------------- JSON

# docs/tuberack.md, "Result JSON"
TOP_KEYS = {"status", "message", "method", "rows", "cols", "occupancy", "slots", "rack_pose_camera", "fit_quality",
            "timing_ms"}


def _check_json(d: dict, res, rack) -> None:
    assert set(d) == TOP_KEYS
    assert d["status"] == res.status and isinstance(d["message"], str)
    assert (d["rows"], d["cols"]) == rack.shape
    assert np.array_equal(np.array(d["occupancy"]), res.occupancy.astype(int))
    assert all(v in (0, 1) and type(v) is int for row in d["occupancy"] for v in row)
    # Every result times both stages (0 for a stage that did not run), as docs/tuberack.md documents.
    stages = {"localize", "occupancy"}
    assert set(d["timing_ms"]) == stages and all(v >= 0 for v in d["timing_ms"].values())
    assert len(d["slots"]) == rack.rows * rack.cols
    for sj, s in zip(d["slots"], res.slots):
        keys = {"row", "col", "occupied", "confidence"}
        if s.cap_center_px is not None:
            keys |= {"cap_center_px", "cap_center_camera_m"}
            assert len(sj["cap_center_px"]) == 2 and len(sj["cap_center_camera_m"]) == 3
            assert np.allclose(sj["cap_center_camera_m"], s.cap_center_camera_m, atol=1e-5)
        assert set(sj) == keys
        assert (sj["row"], sj["col"], sj["occupied"]) == (s.row, s.col, s.occupied)
        assert type(sj["occupied"]) is bool and 0 <= sj["confidence"] <= 1
    back = json.loads(json.dumps(d))
    assert back == d


def test_to_json_layout_and_round_trip(d405_scans, rack):
    res = d405_scans[0].geometric
    d = res.to_json()
    _check_json(d, res, rack)
    assert d["status"] == "ok" and d["method"] == "geometric"
    assert np.allclose(d["rack_pose_camera"], res.pose.T_camera_rack, atol=1e-6)
    occ = [s for s in d["slots"] if s["occupied"]]
    assert occ and all("cap_center_px" in s for s in occ)  # every tube of this scene shows its cap
    assert all("cap_center_px" not in s for s in d["slots"] if not s["occupied"])


def test_to_json_of_no_rack_and_error_results(table_only_frame, d405_scans, rack):
    res = estimate_occupancy(table_only_frame, rack, "geometric")
    assert res.status == "no_rack" and not res.occupancy.any() and res.message
    _check_json(res.to_json(), res, rack)
    f = d405_scans[0].frame
    err = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb), rack, "auto")
    d = err.to_json()
    _check_json(d, err, rack)
    assert d["rack_pose_camera"] is None


# ---------------------------------------------------------------------------------------------------- methods


def test_unknown_method_is_a_usage_error(d405_scans, rack):
    assert set(METHODS) == {"geometric", "learned", "frame", "auto"}
    with pytest.raises(UsageError, match="nope"):
        estimate_occupancy(d405_scans[0].frame, rack, method="nope")


def test_learned_method_reports_itself_with_the_rack_pose(d405_scans, rack):
    res = estimate_occupancy(d405_scans[0].frame, rack, method="learned")
    assert res.method == "learned" and res.occupancy.shape == rack.shape
    geo = estimate_occupancy(d405_scans[0].frame, rack, method="geometric")
    # the slot model runs on the same localisation (tests/cells/tuberack/test_learned.py tests its accuracy)
    assert res.status == "ok" and np.allclose(res.pose.T_camera_rack, geo.pose.T_camera_rack)
    assert all(s.cap_center_px is None for s in res.slots)


def test_auto_without_depth_needs_depth_anything(d405_scans, rack, monkeypatch):
    monkeypatch.delenv("CELLSIGHT_DEPTH_ANYTHING", raising=False)
    f = d405_scans[0].frame
    res = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb), rack, method="auto")
    assert res.status == "error" and "Depth Anything" in res.message


def test_geometric_without_depth_is_an_error(d405_scans, rack):
    f = d405_scans[0].frame
    res = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb), rack, method="geometric")
    assert res.status == "error" and "depth" in res.message
    sparse = f.depth_m.copy()
    sparse[:, 40:] = np.nan  # ~6 % valid
    res = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb, sparse), rack, method="geometric")
    assert res.status == "error" and "depth" in res.message


def test_auto_with_depth_is_geometric(d405_scans, rack):
    scan = d405_scans[1]
    res = estimate_occupancy(scan.frame, rack)  # default method: auto
    assert res.status == "ok" and res.method == "geometric"
    assert np.array_equal(res.occupancy, scan.geometric.occupancy)


def test_given_pose_skips_localisation(d405_scans, rack):
    scan = d405_scans[2]
    res = occupancy_geometric(scan.frame, rack, pose=scan.geometric.pose)
    assert res.pose is scan.geometric.pose and np.array_equal(res.occupancy, scan.geometric.occupancy)


def test_a_raised_caps_ring_is_part_of_its_cap_but_neighbours_are_not():
    from cellsight.cells.tuberack.occupancy import OccupancyConfig, _drop_lower_parts

    cfg = OccupancyConfig()
    knob = (0.0, 0.0, 0.0828, 39.5)
    ring = (0.0, -0.0062, 0.0807, 12.0)  # 6 mm beside the knob, 2 mm lower: the same cap
    neighbour = (0.0205, 0.0, 0.0828, 120.0)  # the next slot, same height
    short_tube = (0.0, 0.0065, 0.0650, 30.0)  # close in x-y but 18 mm lower: a shorter tube's cap
    kept = _drop_lower_parts([knob, ring, neighbour, short_tube], cfg)
    assert kept == [knob, neighbour, short_tube]
