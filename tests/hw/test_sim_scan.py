"""The simulated active scan: planned views cover every tube and take far less robot motion than raster."""

from __future__ import annotations

import json

import numpy as np

from cellsight.cells.tuberack.analyze import analyze_scan
from cellsight.cli.main import main
from cellsight.core.rack import RackModel
from cellsight.hw.sim_scan import simulated_scan
from cellsight.sim.scenes.tuberack import TubeRackConfig


def test_planned_scan_is_analysable_and_faster_than_raster(tmp_path):
    cfg = TubeRackConfig(tubes=(30, 30), types=(2, 3))
    planned = simulated_scan(tmp_path / "p", 21, 0, cfg, planner="planned")
    raster = simulated_scan(tmp_path / "r", 21, 0, cfg, planner="raster")
    assert planned["status"] == raster["status"] == "ok"
    assert planned["views"] < raster["views"] and planned["motion_s"] <= 0.5 * raster["motion_s"]
    assert len(list((tmp_path / "p" / "local").iterdir())) == planned["views"]
    res = analyze_scan(tmp_path / "p", RackModel.standard(), None)
    gt = np.array(json.loads((tmp_path / "p" / "gt.json").read_text())["occupancy"], bool)
    assert (np.array(res["occupancy"], bool) == gt).mean() >= 0.98
    assert res["caps_found"] >= 0.95 * gt.sum()  # every tube's cap is read from some planned view


def test_a_tube_hidden_from_the_global_view_is_found_in_a_local_view(tmp_path):
    """Scene (4242, 13): taller neighbours hide the short tube in slot (2, 9) from the global camera (found by
    searching 150 scenes). The global view leaves that slot empty but unobserved, a planned view checks it, and the
    analysis finds the tube's cap there."""
    from cellsight.cells.tuberack.pipeline import estimate_occupancy
    from cellsight.core.frame import load_frame

    rack = RackModel.standard()
    s = simulated_scan(tmp_path / "s", 4242, 13, TubeRackConfig(tubes=(30, 40), types=(1, 4)))
    gt = json.loads((tmp_path / "s" / "gt.json").read_text())
    assert gt["occupancy"][2][9]
    occ = estimate_occupancy(load_frame(tmp_path / "s" / "global"), rack)
    assert not occ.occupancy[2, 9] and occ.unobserved[2, 9]
    assert [2, 9] in [x for c in s["plan"]["checks"] for x in c]
    res = analyze_scan(tmp_path / "s", rack, None)
    slot = res["slots"][2 * rack.cols + 9]
    assert slot["occupied"] and slot["found_in_local_view"] and res["occupancy"][2][9] == 1
    err = np.linalg.norm(np.array(slot["cap_center_world_m"]) - np.array(gt["cap_center_world_m"][2][9]))
    assert err < 0.002
    assert np.array_equal(np.array(res["occupancy"], bool), np.array(gt["occupancy"], bool))


def test_cli_needs_sim(tmp_path, capsys):
    assert main(["tuberack", "scan", "--out", str(tmp_path / "s")]) == 2
    assert "--sim" in capsys.readouterr().err


def test_ground_truth_lives_only_in_gt_json(tmp_path):
    """A local view's meta.json is what a real robot's would be (its plan: covers, checks); the per-view ground
    truth is in gt.json's views, and analysing the scan never needs it."""
    s = simulated_scan(tmp_path / "s", 5, 0, TubeRackConfig(tubes=(6, 6), types=(1, 2)))
    local = sorted((tmp_path / "s" / "local").iterdir())
    assert s["views"] == len(local) > 0
    gt = json.loads((tmp_path / "s" / "gt.json").read_text())
    gt_keys = {"T_world_camera", "cap_center_px", "cap_visible"}
    for view in local:
        meta = json.loads((view / "meta.json").read_text())
        assert not gt_keys & set(meta), (view.name, sorted(meta))
        assert set(meta) == {"view", "sensor", "covers", "checks"}
        assert set(gt["views"][f"local/{view.name}"]) >= gt_keys
    res = analyze_scan(tmp_path / "s", RackModel.standard(), None)
    assert res["caps_found"] == int(np.sum(gt["occupancy"])) == 6
