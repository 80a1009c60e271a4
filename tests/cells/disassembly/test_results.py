"""The cell's result views over core.Instances: screws, gaps, parts; their JSON and the screw back-projection."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.disassembly.parts import PartsModel, detect_parts
from cellsight.cells.disassembly.results import Gap, Gaps, Parts, Screws
from cellsight.cells.disassembly.screws import lift_screws
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points
from cellsight.core.instances import Instances
from cellsight.core.rle import decode_mask


def test_screws_json_and_selection():
    s = Screws.from_circles(np.array([[10.0, 20.0], [30.5, 40.25]]), np.array([4.0, 2.5]), np.array([0.9, 0.61234]))
    assert len(s) == 2 and s.centers_px.dtype == np.float32 and s.centers_camera_m is None
    assert s.boxes_xyxy.tolist() == [[6.0, 16.0, 14.0, 24.0], [28.0, 37.75, 33.0, 42.75]]
    assert s.to_json() == [
        {"center_px": [10.0, 20.0], "radius_px": 4.0, "score": 0.9, "box_xyxy": [6.0, 16.0, 14.0, 24.0]},
        {"center_px": [30.5, 40.25], "radius_px": 2.5, "score": 0.6123, "box_xyxy": [28.0, 37.75, 33.0, 42.75]}]
    one = s.select(np.array([False, True]))
    assert isinstance(one, Screws) and one.to_json() == s.to_json()[1:]
    lifted = s.with_3d(np.array([[0.01, 0.02, 0.3], [np.nan, np.nan, np.nan]]), np.array([5.0, np.nan]))
    j = lifted.to_json()
    assert j[0]["center_camera_m"] == [0.01, 0.02, 0.3] and j[0]["diameter_mm"] == 5.0
    assert "center_camera_m" not in j[1] and "diameter_mm" not in j[1]  # no depth at the second centre
    assert Screws.from_circles(np.zeros((0, 2)), np.zeros(0), np.zeros(0)).to_json() == []
    with pytest.raises(InputError, match="radii_px"):
        Screws(Instances(np.zeros((1, 4)), data={"centers_px": np.zeros((1, 2))}))
    with pytest.raises(InputError, match="entries"):
        Screws.from_circles(np.zeros((2, 2)), np.zeros(2), np.zeros(3))


def test_lift_screws_back_projects_the_centre_at_its_pixel_depth():
    K = CameraIntrinsics(64, 48, 80.0, 82.0, 31.5, 23.5)
    depth = np.full(K.shape, 0.3, np.float32)
    depth[:, 40:] = 0.25
    depth[10, 10] = np.nan
    s = Screws.from_circles(np.array([[20.3, 30.6], [50.2, 5.4], [10.0, 10.0]]), np.array([3.0, 4.0, 2.0]),
                            np.ones(3))
    out = lift_screws(s, depth, K)
    z = np.array([np.float32(0.3), 0.25, np.nan])  # the depth image's float32 values
    assert np.array_equal(out.centers_camera_m[:, 2], z, equal_nan=True)
    uv, _ = project_points(out.centers_camera_m[:2], K)
    assert np.allclose(uv, s.centers_px[:2], rtol=0, atol=1e-9)  # project(backproject(uv)) = uv
    assert np.allclose(out.diameters_mm[:2], 2 * s.radii_px[:2] * z[:2] / 81.0 * 1000)
    assert "center_camera_m" not in out.to_json()[2]
    assert np.array_equal(out.boxes_xyxy, s.boxes_xyxy) and np.array_equal(out.scores, s.scores)


def _gap(k: int, mask: np.ndarray | None) -> Gap:
    lo = np.array([0.01 * k, 0.0, 0.3])
    hi = lo + [0.02, 0.01, 0.005]
    return Gap((lo + hi) / 2, np.stack([lo, hi]), 1.5 * k, 100.0 * k, 5.0, 10 * k, mask)


def test_gaps_stack_records_and_give_them_back():
    masks = np.zeros((2, 6, 8), bool)
    masks[0, 1:3, 2:5] = True
    masks[1, 4, 0] = True
    recs = [_gap(2, masks[0]), _gap(1, masks[1])]
    gaps = Gaps.from_records(recs, (6, 8))
    assert len(gaps) == 2 and gaps.masks.shape == (2, 6, 8)
    assert gaps.instances.boxes_xyxy.tolist() == [[2, 1, 5, 3], [0, 4, 1, 5]]
    assert gaps.volumes_cm3.tolist() == [3.0, 1.5] and gaps.n_points.tolist() == [20, 10]
    assert gaps.bounds_camera_m.shape == (2, 2, 3) and gaps.centers_camera_m.shape == (2, 3)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert gaps.to_json(T) == [r.to_json(T) for r in recs] and gaps.to_json() == [r.to_json() for r in recs]
    g = gaps[1]
    assert isinstance(g, Gap) and g.volume_cm3 == 1.5 and np.array_equal(g.mask, masks[1])
    assert gaps[-1].n_points == 10 and [x.n_points for x in gaps] == [20, 10]
    assert isinstance(gaps[:1], Gaps) and gaps[:1].to_json() == gaps.to_json()[:1]
    with pytest.raises(IndexError):
        gaps[2]
    cloud = Gaps.from_records([_gap(1, None)])
    assert cloud.masks is None and np.isnan(cloud.instances.boxes_xyxy).all() and cloud[0].mask is None
    empty = Gaps.from_records([], (6, 8))
    assert len(empty) == 0 and empty.masks.shape == (0, 6, 8) and empty.to_json() == [] and not empty
    with pytest.raises(InputError, match="without a mask"):
        Gaps.from_records([_gap(1, None)], (6, 8))


class _Segmenter:
    """Fixed predictions in the model's 12 classes (index 0 = taxonomy id 1), one of them with an empty mask."""

    def __init__(self, masks: np.ndarray, class_ids: list[int]):
        self.masks, self.class_ids = masks, class_ids

    def segment(self, frame):
        n = len(self.masks)
        return Instances(np.tile([1.0, 2.0, 3.0, 4.0], (n, 1)), self.masks, np.linspace(0.9, 0.5, n),
                         np.array(self.class_ids))


def test_detect_parts_gives_parts_whose_json_is_the_predicates_entries():
    from cellsight.core.classes import PART_CLASSES

    K = CameraIntrinsics(16, 12, 20.0, 20.0, 7.5, 5.5)
    depth = np.full(K.shape, 0.4, np.float32)
    depth[0, :] = np.nan
    T = np.eye(4)
    T[2, 3] = 1.0
    frame = RGBDFrame(K, None, depth, T)
    masks = np.zeros((3, 12, 16), bool)
    masks[0, 2:4, 3:7] = True
    masks[2, 0, :] = True  # only pixels without depth: no 3-D centre
    parts = detect_parts(PartsModel(None, "rgbxyz", _Segmenter(masks, [0, 4, 11])), frame, "rgbd")
    assert isinstance(parts, Parts) and len(parts) == 2 and parts.image == "rgbd"  # the empty mask is dropped
    ids = sorted(PART_CLASSES)
    assert parts.class_ids.tolist() == [ids[0], ids[11]] and parts.class_names == [PART_CLASSES[ids[0]],
                                                                                     PART_CLASSES[ids[11]]]
    assert parts.areas_px.tolist() == [8, 16] and parts.centers_px[0].tolist() == [4.5, 2.5]
    want = np.array([(4.5 - 7.5) * 0.4 / 20, (2.5 - 5.5) * 0.4 / 20, 0.4])
    assert np.allclose(parts.centers_camera_m[0], want, atol=1e-7) and np.isnan(parts.centers_camera_m[1]).all()
    j = parts.to_json()
    assert list(j[0]) == ["class", "class_id", "score", "image", "box_xyxy", "center_px", "area_px",
                          "center_camera_m", "center_world_m", "mask"]
    assert list(j[1]) == ["class", "class_id", "score", "image", "box_xyxy", "center_px", "area_px", "mask"]
    assert j[0]["class_id"] == ids[0] and j[0]["score"] == 0.9 and j[1]["score"] == 0.5
    assert j[0]["center_world_m"] == [round(float(v), 6) for v in parts.centers_camera_m[0] + [0, 0, 1.0]]
    assert np.array_equal(decode_mask(j[1]["mask"]), masks[2])
    none = detect_parts(PartsModel(None, "rgbxyz", _Segmenter(np.zeros((0, 12, 16), bool), [])), frame, "rgbd")
    assert len(none) == 0 and none.to_json() == []
