"""The predicate document: layout, masks, top-image pixels, JSON round trip and scene loading."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cellsight.bench.disassembly_gaps import match_gaps
from cellsight.cells.disassembly.predicates import FORMAT, AnalyzeConfig, analyze, load_scene
from cellsight.core.errors import InputError
from cellsight.core.geometry import transform_points
from cellsight.core.rle import decode_mask


@pytest.fixture(scope="module")
def doc(bay_tilted) -> dict:
    return analyze(bay_tilted.rgbd, bay_tilted.top, AnalyzeConfig(parts_models=()))  # parts: test_parts.py


def test_document_layout(doc, bay_tilted):
    assert doc["format"] == FORMAT == "cellsight-hdd-predicates/1"
    assert doc["version"] == 1 and doc["status"] == "ok"
    assert doc["absent"] == ["parts"]
    assert doc["screws_image"] == "top" and isinstance(doc["screws"], list)
    H, W = bay_tilted.rgbd.shape
    assert doc["frames"]["rgbd"] == {"width": W, "height": H, "has_depth": True,
                                     "T_world_camera": np.round(bay_tilted.rgbd.T_world_camera, 9).tolist()}
    assert doc["frames"]["top"]["has_depth"] is False
    assert doc["pixel_map"]["method"] == "knn" and doc["pixel_map"]["points"] > 10000
    assert set(doc["surface"]) == {"height_m", "threshold_m", "plane_normal_camera", "plane_d_m"}
    assert doc["surface"]["height_m"] - doc["surface"]["threshold_m"] == pytest.approx(0.002, abs=1e-6)
    assert {"gaps", "pixel_map", "total"} <= set(doc["timing_ms"])
    assert json.loads(json.dumps(doc)) == doc  # plain JSON types only


def test_gaps_have_masks_world_and_top_pixels(doc, bay_tilted):
    gaps = doc["gaps"]
    assert [g["id"] for g in gaps] == list(range(len(gaps))) and len(gaps) >= 3
    H, W = bay_tilted.rgbd.shape
    top = bay_tilted.top
    for g in gaps:
        m = decode_mask(g["mask_rgbd"])
        assert m.shape == (H, W) and m.sum() == g["n_points"] > 0
        assert {"center_world_m", "bounds_world_m", "center_px_top"} <= set(g)
        u, v = g["center_px_top"]
        assert 0 <= u < top.intrinsics.width and 0 <= v < top.intrinsics.height
        # The top pixel is the world centre projected into the top camera.
        pc = transform_points(np.linalg.inv(top.T_world_camera), np.array([g["center_world_m"]]))[0]
        K = top.intrinsics
        assert np.allclose([u, v], [K.fx * pc[0] / pc[2] + K.cx, K.fy * pc[1] / pc[2] + K.cy], atol=0.05)
    # ... and it lands near the GT gap's centre seen from the top camera (a few pixels; ~0.7 mm per pixel).
    det = bay_tilted.to_drive_mm(np.array([g["center_camera_m"] for g in gaps]))
    matches, _, _ = match_gaps(det, bay_tilted.gt["gaps"], bay_tilted.gt["ignore_gaps"])
    assert len(matches) == len(bay_tilted.gt["gaps"])
    for i, j in matches:
        pc = transform_points(np.linalg.inv(top.T_world_camera), np.array([bay_tilted.gt["gaps"][j]["center_world_m"]]))
        gt_px = [K.fx * pc[0, 0] / pc[0, 2] + K.cx, K.fy * pc[0, 1] / pc[0, 2] + K.cy]
        assert np.hypot(*(np.array(gaps[i]["center_px_top"]) - gt_px)) < 10, (i, j)


def test_rgbd_only_has_no_top_fields(bay_tilted):
    d = analyze(bay_tilted.rgbd)
    assert set(d["frames"]) == {"rgbd"} and "pixel_map" not in d
    assert d["gaps"] and all("center_px_top" not in g and "mask_rgbd" in g for g in d["gaps"])


def test_load_scene(bay_tilted, tmp_path):
    rgbd, top = load_scene(bay_tilted.path)
    assert rgbd.has_depth and top is not None and not top.has_depth
    assert np.array_equal(rgbd.depth_m, bay_tilted.rgbd.depth_m, equal_nan=True)
    frame, none = load_scene(bay_tilted.path / "rgbd")  # a plain frame folder
    assert none is None and frame.has_depth
    no_top = tmp_path / "no_top"
    shutil.copytree(bay_tilted.path / "rgbd", no_top / "rgbd")
    assert load_scene(no_top)[1] is None
    with pytest.raises(InputError, match="no such scene"):
        load_scene(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="expected a scene folder"):
        load_scene(tmp_path / "empty")


def test_screws_are_lifted_to_the_world_near_their_ground_truth(lid_off_flat):
    """Screws found in the top image get world centres from the kNN pixel map, close to the GT head centres."""
    doc = analyze(lid_off_flat.rgbd, lid_off_flat.top)
    found = [s for s in doc["screws"] if "center_world_m" in s]
    gt = np.array([s["center_world_m"] for s in lid_off_flat.gt["screws"]
                   if lid_off_flat.gt["views"]["top"]["visible_px"].get(str(s["id"]), 0) > 20])
    assert len(gt) >= 1 and len(found) >= 1
    near = [np.linalg.norm(gt - np.array(s["center_world_m"]), axis=1).min() for s in found]
    # Every true detection is lifted to within 3 mm of its head (measured: < 0.3 mm); at most one detection on this
    # small 512 x 384 image is not a screw (measured: one, score 0.55, 34 mm from any head).
    hits = [d for d in near if d < 0.003]
    assert len(hits) >= min(len(gt), len(found) - 1) and max(hits) < 0.001, near
    assert all(2.0 < s["diameter_mm"] < 9.0 for s in found)
