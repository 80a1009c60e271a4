"""Evaluation on real frames (never used for training or tuning): Photoneo PhoXi bin-picking depth from gqcnn.

Checks the foundation's chain on real sensor noise and holes: frame construction and validation, back-projection,
the camera-to-world transform and the plane fit. Skipped when ../shared/realdata is absent.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.core.frame import RGBDFrame, load_frame, save_frame
from cellsight.core.geometry import fit_plane, transform_points
from cellsight.core.stats import frame_summary
from cellsight.io.autolab import load_intr, load_tf

ROOT = Path(__file__).resolve().parents[3] / "shared" / "realdata" / "bin_clutter_phoxi_gqcnn"
pytestmark = pytest.mark.skipif(not ROOT.is_dir(), reason="real data not present")


def _frame(i: int, sub: str = "dex-net_4.0") -> RGBDFrame:
    K = load_intr(ROOT / "phoxi.intr")
    frm, to, T_world_phoxi = load_tf(ROOT / "phoxi_to_world.tf")
    assert (frm, to) == ("phoxi", "world")
    d = np.load(ROOT / sub / f"depth_{i}.npy")[..., 0].astype(np.float32)
    d[d <= 0] = np.nan
    rgb = cv2.cvtColor(cv2.imread(str(ROOT / sub / f"color_{i}.png")), cv2.COLOR_BGR2RGB)
    rgb = cv2.resize(rgb, (K.width, K.height), interpolation=cv2.INTER_AREA)  # colour is 2x the depth size
    return RGBDFrame(K, rgb, d, T_world_phoxi, {"source": "gqcnn phoxi"}, 0.0001)


@pytest.mark.parametrize("sub", ["dex-net_4.0", "fcgqcnn"])
@pytest.mark.parametrize("i", range(5))
def test_real_bin_frames_through_the_foundation(sub, i, tmp_path):
    f = _frame(i, sub)
    s = frame_summary(f)
    assert 0.5 < s["depth"]["valid_fraction"] < 0.9
    assert 0.6 < s["depth"]["median_m"] < 0.9
    g = load_frame(save_frame(f, tmp_path / "fr"))  # round trip through frame folder v1
    assert np.nanmax(np.abs(g.depth_m - f.depth_m)) <= 0.5e-4 + 1e-7
    # In the world frame (z up) the lowest points are the support surface: it must come out level and near z = 0.
    # This exercises the intrinsics, back-projection, the camera-to-world transform and the RANSAC fit on real
    # structured-light noise and holes (the heap covers most of the bin, so it is not the dominant plane).
    pts = transform_points(f.T_world_camera, f.xyz()[f.valid_depth()])
    low = pts[pts[:, 2] < np.percentile(pts[:, 2], 15)]
    plane = fit_plane(low, threshold=0.004, iterations=300)
    tilt = np.degrees(np.arccos(abs(plane.normal[2])))
    assert tilt < 1.0, tilt  # measured 0.08-0.21 deg
    assert abs(plane.d) < 0.02 and len(plane.inliers) > 0.8 * len(low)
    assert plane.rms < 0.002  # measured 0.56-0.82 mm


@pytest.mark.parametrize("segmenter", ["depth", "masknet"])
@pytest.mark.parametrize("sub", ["dex-net_4.0", "fcgqcnn"])
@pytest.mark.parametrize("i", range(5))
def test_no_camshaft_is_planned_in_a_real_bin_of_household_objects(segmenter, sub, i):
    """Issue 24: a bin of household objects holds no camshaft; whatever the segmenter proposes, the 3-D product check
    refuses it and the frame comes back as no_parts with an empty pick order (the robot acts on nothing)."""
    from cellsight.cells.depalletize import PlanConfig, plan_frame

    f = _frame(i, sub)
    plan = plan_frame(f, PlanConfig(segmenter=segmenter), f.T_world_camera)  # world z up, as a robot base
    assert plan.pick_order == [] and plan.status == "no_parts"
    assert all(g.reason.startswith("not a camshaft") for g in plan.grasps)
    doc = plan.to_json()
    assert doc["status"] == "no_parts" and all(not d["product_check"]["ok"] for d in doc["instances"])


@pytest.mark.parametrize("sub", ["dex-net_4.0", "fcgqcnn"])
@pytest.mark.parametrize("i", range(5))
def test_gaps_support_plane_is_the_bin_floor(sub, i):
    """Issue 24: the support is the lowest extended plane (the bin floor), not the top of a box in the heap; within
    2 degrees of level (world z up, phoxi_to_world.tf) on every real frame."""
    from cellsight.cells.disassembly.gaps import GapConfig, gap_cloud, support_plane

    f = _frame(i, sub)
    _, _, sample = gap_cloud(f, None)
    normal, d = support_plane(sample, GapConfig())
    up = f.T_world_camera[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(min(1.0, abs(float(normal @ up))))) < 2.0
    world = transform_points(f.T_world_camera, f.xyz()[f.valid_depth()])
    on = np.abs(f.xyz()[f.valid_depth()] @ normal + d) < 0.003
    assert abs(np.median(world[on, 2])) < 0.02  # at the bin floor's level, not a box top's
