"""Cap extraction in local views against the simulator's ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.cells.tuberack import localize_rack
from cellsight.cells.tuberack.caps import extract_caps
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame, load_frame
from cellsight.core.rack import RackModel
from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("caps")
    cfg = TubeRackConfig(tubes=(12, 16), types=(3, 4))
    return [write_tuberack_scan(root / f"s{i}", 777, i, cfg, local_views=True) for i in range(2)]


def _pose(scan, rack):
    g = load_frame(scan / "global")
    pose = localize_rack(g, rack)
    assert pose.ok
    return g.T_world_camera @ pose.T_camera_rack


def test_caps_match_ground_truth(scans):
    rack = RackModel.standard()
    found = total = 0
    centre_err, diam_err, height_err = [], [], []
    for scan in scans:
        gt = json.loads((scan / "gt.json").read_text())
        T_wr = _pose(scan, rack)
        for view in sorted((scan / "local").iterdir()):
            r, c = map(int, view.name[1:].split("_c"))
            caps = extract_caps(load_frame(view), rack, T_wr, [(r, c)])
            total += 1
            if not caps:
                continue
            cap = caps[0]
            assert (cap.row, cap.col) == (r, c)
            e = 1000 * np.linalg.norm(cap.center_world_m - np.array(gt["cap_center_world_m"][r][c]))
            found += e < 2.0
            centre_err.append(e)
            diam_err.append(cap.diameter_mm - gt["cap_diameter_mm"][r][c])
            height_err.append(cap.height_above_rack_mm - (1000 * gt["cap_center_world_m"][r][c][2] - 52.0))
            assert caps.masks[0].any() and caps.masks.shape == (1, *load_frame(view).shape)
            x0, y0, x1, y1 = cap.box_xyxy
            assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480
            u, v = cap.center_px
            assert x0 - 5 <= u <= x1 + 5 and y0 - 5 <= v <= y1 + 5
    # Measured 28/28 here (26/28 before the plateau closing for dark caps, whose stereo depth is sparse; 106/107 on
    # another set). A broken extractor finds far fewer.
    assert found / total >= 0.9, (found, total)
    assert np.median(centre_err) < 1.0
    assert np.percentile(np.abs(diam_err), 90) < 1.5  # measured: -0.9 .. -0.4 mm
    assert np.percentile(np.abs(height_err), 90) < 1.5


def test_a_neighbour_cap_is_not_taken_for_an_empty_slot(scans):
    rack = RackModel.standard()
    scan = scans[0]
    gt = json.loads((scan / "gt.json").read_text())
    occ = np.array(gt["occupancy"], bool)
    T_wr = _pose(scan, rack)
    # A local view above an occupied slot also sees its neighbours: ask for an empty neighbour.
    for view in sorted((scan / "local").iterdir()):
        r, c = map(int, view.name[1:].split("_c"))
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < 5 and 0 <= cc < 10 and not occ[rr, cc]:
                caps = extract_caps(load_frame(view), rack, T_wr, [(rr, cc)])
                assert len(caps) == 0 and caps.masks.shape == (0, *load_frame(view).shape)
                return
    pytest.skip("no empty neighbour in this scan")


def test_checked_slots_get_a_cap_only_where_a_tube_stands(scans):
    """A local view also checks the neighbours of its slot (as if the global view had not seen into them): empty
    ones get no cap, occupied ones get their own cap, and the view's own slot keeps its cap."""
    rack = RackModel.standard()
    false = hits = asked = own = 0
    for scan in scans:
        gt = json.loads((scan / "gt.json").read_text())
        occ = np.array(gt["occupancy"], bool)
        T_wr = _pose(scan, rack)
        for view in sorted((scan / "local").iterdir()):
            r, c = map(int, view.name[1:].split("_c"))
            nbs = [(r + dr, c + dc) for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0))
                   if 0 <= r + dr < 5 and 0 <= c + dc < 10]
            caps = {(k.row, k.col): k for k in extract_caps(load_frame(view), rack, T_wr, [(r, c)], check=nbs)}
            own += (r, c) in caps
            for nb in nbs:
                if not occ[nb]:
                    false += nb in caps
                    continue
                asked += 1
                if nb in caps:
                    truth = np.array(gt["cap_center_world_m"][nb[0]][nb[1]])
                    hits += 1000 * np.linalg.norm(caps[nb].center_world_m - truth) < 2.0
    assert false == 0
    # measured: 22 / 22 neighbours, 28 / 28 own caps; a neighbour at the image edge can be cut off
    assert asked and hits >= 0.8 * asked, (hits, asked)
    assert own >= 26


def test_frames_without_depth_or_pose_are_rejected(scans):
    f = load_frame(scans[0] / "global")
    with pytest.raises(InputError):
        extract_caps(RGBDFrame(f.intrinsics, f.rgb), RackModel.standard(), np.eye(4))
    with pytest.raises(InputError):
        extract_caps(RGBDFrame(f.intrinsics, f.rgb, f.depth_m), RackModel.standard(), np.eye(4))


def _disk_scene(occluder_dx_px: float):
    """A cap disk (radius 7 mm = 23.3 px at 0.3 mm per pixel) 20 mm above the floor, and a taller disk (an occluding
    neighbour's cap) ``occluder_dx_px`` to its right; returns depth, the cap's visible pixels and their points."""
    H, W, mm = 120, 160, 0.3
    yy, xx = np.mgrid[0:H, 0:W]
    cx, cy = 70.0, 60.0
    r = 7.0 / mm
    depth = np.full((H, W), 0.15, np.float32)
    cap = np.hypot(xx - cx, yy - cy) <= r
    occ = np.hypot(xx - cx - occluder_dx_px, yy - cy) <= r
    depth[cap] = 0.13
    depth[occ] = 0.11
    vis = cap & ~occ
    ys, xs = np.nonzero(vis)
    Q = np.stack([xs * mm / 1000, ys * mm / 1000, np.full(len(xs), 0.02)], 1)
    return depth, ys, xs, Q, np.array([cx, cy]) * mm / 1000


def test_rim_circle_ignores_the_edge_of_an_occluding_neighbour():
    from cellsight.cells.tuberack.caps import rim_circle

    depth, ys, xs, Q, centre = _disk_scene(occluder_dx_px=30)  # hides the right ~30 % of the cap
    circle = rim_circle(depth, ys, xs, Q)
    assert circle is not None
    assert np.hypot(*(circle[:2] - centre)) < 0.0002 and abs(circle[2] - 0.007) < 0.0003
    assert np.hypot(*(Q[:, :2].mean(0) - centre)) > 0.001  # the centroid is pulled > 1 mm away
    depth, ys, xs, Q, _ = _disk_scene(occluder_dx_px=18)  # more than half hidden: too little rim to trust
    assert rim_circle(depth, ys, xs, Q) is None
