"""Occupancy on racks other than the standard 5 x 10 (issue 23, item 3): the geometric method and the learned slot
model on simulated 2 x 4, 4 x 6 and 8 x 12 racks (the shipped rack_*.yaml files: pitches 20-24 mm), scored per slot
against gt.json; the whole-frame model (a 5 x 10 head) is refused for them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cellsight.cells.tuberack import estimate_occupancy
from cellsight.cells.tuberack.pipeline import FRAME_MODEL_GRID, check_frame_design, learned_available
from cellsight.core.errors import UsageError
from cellsight.core.frame import RGBDFrame, load_frame
from cellsight.core.rack import RackModel
from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan

SEED = 4343
GRIDS = {"rack_2x4": 3, "rack_4x6": 3, "rack_8x12": 2}  # rack -> scans
requires_slots = pytest.mark.skipif(not learned_available("slots"), reason="no shipped slot model")


@pytest.fixture(scope="module")
def racks_scans(tmp_path_factory) -> dict[str, list[Path]]:
    """A few global-view scans per rack, 0..all slots filled (scene i of seed 4343)."""
    root = tmp_path_factory.mktemp("any_rack")
    out = {}
    for name, n in GRIDS.items():
        rack = RackModel.standard(name)
        cfg = TubeRackConfig(tubes=(rack.rows * rack.cols // 3, rack.rows * rack.cols))
        out[name] = [write_tuberack_scan(root / f"{name}_{i}", SEED, i, cfg, rack) for i in range(n)]
    return out


def _score(scans: list[Path], method: str) -> tuple[int, int, list]:
    wrong = total = 0
    poses = []
    for s in scans:
        gt = json.loads((s / "gt.json").read_text())
        rack = RackModel.from_yaml(s / "rack.yaml")
        res = estimate_occupancy(load_frame(s / "global"), rack, method)
        assert res.status == "ok" and res.method == method and res.occupancy.shape == rack.shape, res.message
        occ = np.array(gt["occupancy"], bool)
        assert occ.shape == (gt["rows"], gt["cols"]) == rack.shape
        wrong += int((res.occupancy != occ).sum())
        total += occ.size
        T_true = np.linalg.inv(np.array(gt["views"]["global"]["T_world_camera"])) @ np.array(gt["T_world_rack"])
        poses.append((res.pose.T_camera_rack, T_true))
    return wrong, total, poses


@pytest.mark.parametrize("method", ["geometric", pytest.param("learned", marks=requires_slots)])
@pytest.mark.parametrize("name", list(GRIDS))
def test_occupancy_per_slot_on_other_grids(racks_scans, name, method, pose_error):
    wrong, total, poses = _score(racks_scans[name], method)
    # 2x4 / 4x6: no slot wrong at all; 8x12 (192 slots): at most one.
    assert 1 - wrong / total >= 0.995, (name, method, wrong, total)
    for T_est, T_true in poses:
        dt, yaw, _ = pose_error(T_est, T_true)
        assert dt < 3.0 and yaw < 0.5, (name, dt, yaw)


def test_whole_frame_model_only_fits_its_own_grid(racks_scans):
    check_frame_design(RackModel.standard())  # 5 x 10: fine
    assert RackModel.standard().shape == FRAME_MODEL_GRID
    s = racks_scans["rack_2x4"][0]
    rack = RackModel.from_yaml(s / "rack.yaml")
    frame = load_frame(s / "global")
    with pytest.raises(UsageError, match="5 x 10.*2 x 4"):
        estimate_occupancy(frame, rack, "frame")
    # RGB-only frames go to the whole-frame model: refused before any depth model is needed or loaded.
    with pytest.raises(UsageError, match="2 x 4"):
        estimate_occupancy(RGBDFrame(frame.intrinsics, frame.rgb), rack, "learned", depth_model="/nonexistent")
    with pytest.raises(UsageError, match="2 x 4"):
        estimate_occupancy(RGBDFrame(frame.intrinsics, frame.rgb), rack, "auto")


def test_transposed_grid_is_not_the_whole_frame_models_grid():
    r = RackModel.standard().to_dict()
    r.update(rows=10, cols=5, pitch_mm=[21.0, 20.5], size_mm=[118.0, 222.0, 56.0], name="rack_10x5")
    with pytest.raises(UsageError, match="10 x 5"):
        check_frame_design(RackModel.from_dict(r))
