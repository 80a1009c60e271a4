"""Rack localisation against the simulator's exact pose, and the frames that hold no rack."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.tuberack import LocalizeConfig, localize_rack
from cellsight.core.frame import RGBDFrame
from cellsight.core.transforms import make_transform


@pytest.mark.parametrize("i", range(4))
def test_pose_matches_truth(d405_scans, rack, pose_error, i):
    scan = d405_scans[i]
    pose = localize_rack(scan.frame, rack)
    assert pose.status == "ok" and pose.ok, pose.message
    dt, yaw, ang = pose_error(pose.T_camera_rack, scan.T_camera_rack)
    assert dt <= 1.5, f"translation off by {dt:.2f} mm"
    assert yaw <= 0.5, f"yaw off by {yaw:.3f} deg"
    assert ang <= 1.0, f"rotation off by {ang:.3f} deg"
    T = pose.T_camera_rack
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-6)
    q = pose.quality
    assert q["ecc"] > 0.6
    assert q["slots_in_view"] >= 0.99
    assert {"ecc", "plate_rms_mm", "slots_in_view"} <= set(q)


def test_pose_of_a_full_and_an_empty_rack(full_scan, empty_scan, rack, pose_error):
    for scan in (full_scan, empty_scan):
        pose = localize_rack(scan.frame, rack)
        assert pose.ok, (scan.name, pose.message)
        dt, yaw, _ = pose_error(pose.T_camera_rack, scan.T_camera_rack)
        assert dt <= 1.5 and yaw <= 0.5, (scan.name, dt, yaw)


def test_table_only_is_no_rack(table_only_frame, rack):
    pose = localize_rack(table_only_frame, rack)
    assert pose.status == "no_rack" and not pose.ok
    assert pose.message


def test_view_far_from_the_rack_is_no_rack(live, rack):
    view = live.trs.local_view(0, 0, make_transform(None, [0.5, 0.0, 0.0]))
    frame = live.render(view)
    assert np.isfinite(frame.depth_m).mean() > 0.5  # the table is there, only the rack is not
    pose = localize_rack(frame, rack)
    assert pose.status == "no_rack", pose.quality


def test_rgb_only_frame_is_no_rack(d405_scans, rack):
    f = d405_scans[0].frame
    pose = localize_rack(RGBDFrame(f.intrinsics, f.rgb), rack)
    assert pose.status == "no_rack" and pose.T_camera_rack is None and "depth" in pose.message


def test_frame_without_valid_depth_is_no_rack(d405_scans, rack):
    f = d405_scans[0].frame
    pose = localize_rack(RGBDFrame(f.intrinsics, f.rgb, np.full(f.shape, np.nan, np.float32)), rack)
    assert pose.status == "no_rack"


def test_strict_thresholds_turn_a_good_fit_into_no_rack(d405_scans, rack):
    pose = localize_rack(d405_scans[0].frame, rack, LocalizeConfig(min_ecc=0.999))
    assert pose.status == "no_rack" and "correlation" in pose.message
    assert pose.T_camera_rack is not None and pose.quality["ecc"] < 0.999




@pytest.mark.parametrize("dx", [0.25, -0.25, 0.22])
def test_rack_mostly_out_of_view(live, rack, dx):
    view = live.shifted_global(dx)
    true_in_view = live.true_slots_in_view(view)
    assert true_in_view < 0.6  # the scene really is mostly out of view
    pose = localize_rack(live.render(view), rack)
    assert pose.status in ("ok", "no_rack")
    if pose.T_camera_rack is not None:
        assert 0.0 <= pose.quality["slots_in_view"] <= 1.0
    if pose.ok:
        assert pose.quality["slots_in_view"] >= 0.6
    # Judged by the truth, not by the (possibly wrong) estimate: too little of the rack is visible.
    assert pose.status == "no_rack", (true_in_view, pose.quality)


@pytest.mark.parametrize("dx", [0.15, -0.15])
def test_partly_visible_rack_ok_pose_is_accurate(live, rack, pose_error, dx):
    view = live.shifted_global(dx)
    assert live.true_slots_in_view(view) >= 0.6
    pose = localize_rack(live.render(view), rack)
    T_true = np.linalg.inv(view.T_world_camera) @ live.trs.T_world_rack
    if pose.ok:  # an ok pose must be right; no_rack would be acceptable
        dt, yaw, _ = pose_error(pose.T_camera_rack, T_true)
        assert dt <= 3.0 and yaw <= 1.0, (dt, yaw, pose.quality)
