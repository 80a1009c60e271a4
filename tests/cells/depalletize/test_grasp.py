"""Grasp planning: PCA box math, grasp points against simulator ground truth, covered shafts, hidden ends,
pick order and the hand-eye loader."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cellsight.calib.points import calibrate_points
from cellsight.cells.depalletize import GraspConfig, PlanConfig, load_handeye, plan_frame
from cellsight.cells.depalletize.grasp import up_from_handeye
from cellsight.core.errors import ConfigError, InputError
from cellsight.core.geometry import pca_oriented_box
from cellsight.core.transforms import make_transform, rotation_about
from cellsight.sim.capture import capture
from cellsight.sim.render import Renderer
from cellsight.sim.scene import View
from cellsight.sim.scenes.pallet import PalletConfig, make_pallet_scene, sensor_rng
from cellsight.sim.sensors import get_sensor

SEED = 7200


def test_pca_box_of_a_rotated_rectangle():
    img = np.zeros((400, 400), np.uint8)
    rect = ((200.0, 180.0), (240.0, 40.0), 30.0)  # centre, (length, width), angle toward +v
    cv2.fillPoly(img, [np.round(cv2.boxPoints(rect)).astype(np.int32)], 1)
    box = pca_oriented_box(img.astype(bool))
    assert box.angle_deg == pytest.approx(30.0, abs=0.3)
    np.testing.assert_allclose(box.center, [200, 180], atol=0.6)
    assert box.length == pytest.approx(241, abs=3) and box.width == pytest.approx(41, abs=3)


def test_up_from_handeye():
    np.testing.assert_allclose(up_from_handeye(None), [0, 0, -1])
    T = make_transform(np.diag([1.0, -1.0, -1.0]), [0.5, 0, 1.5])  # camera looking straight down
    np.testing.assert_allclose(up_from_handeye(T), [0, 0, -1], atol=1e-12)


def shot(ps, view, k=0):
    return capture(Renderer(ps.build_scene()), view, get_sensor("fm811"), ps.config.render, sensor_rng(ps, k))


def true_part(cap, mask) -> int:
    vals, cnt = np.unique(cap.instance_ids[mask], return_counts=True)
    return int(vals[np.argmax(cnt)])


@pytest.fixture(scope="module")
def planned():
    """Three half-resolution pallets (FM811 noise), both stations, planned with the true hand-eye transform."""
    out = []
    for i, lc in enumerate(("short", "medium", "long")):
        ps = make_pallet_scene(SEED, i, PalletConfig(image_scale=0.5, top_remaining=(3, 12), length_class=lc))
        cfg = PlanConfig(grasp=GraspConfig(part_length_m=ps.spec.length_m, radius_m=ps.spec.radius_m))
        for st in (0, 1):
            v = ps.view(st)
            cap = shot(ps, v, st)
            out.append((ps, v, cap, plan_frame(cap.frame, cfg, ps.T_robot_camera(v))))
    return out


def test_grasp_points_match_ground_truth(planned):
    errs = []
    for ps, v, cap, plan in planned:
        T = ps.T_robot_camera(v)
        for iid in plan.pick_order:
            k = plan.index(iid)
            pid = true_part(cap, plan.instances.masks[k])
            truth = np.linalg.inv(v.T_world_camera) @ np.append(ps.grasp_world(pid), 1)
            errs.append(1000 * np.linalg.norm(plan.grasps[k].grasp_camera_m - truth[:3]))
            np.testing.assert_allclose(plan.grasp_robot_m[k], T[:3, :3] @ plan.grasps[k].grasp_camera_m + T[:3, 3])
    assert len(errs) >= 30
    assert np.mean(errs) < 2.5 and np.max(errs) < 6.0, (np.mean(errs), np.max(errs))


def test_pick_order_starts_with_uncovered_top_layer_parts(planned):
    for ps, v, cap, plan in planned:
        # The top layer as this frame sees it whole (shafts cut by the image border are left to the other station).
        whole = [true_part(cap, plan.instances.masks[k]) for k, g in enumerate(plan.grasps)
                 if not g.extra.get("cut_by_border")]
        top = max(ps.parts[p].layer for p in whole if p in ps.parts)
        assert plan.pick_order, "every frame shows a pickable shaft"
        heights = [plan.grasps[plan.index(i)].top_height_m for i in plan.pick_order]
        assert heights[0] >= max(heights) - 0.03
        for iid in plan.pick_order:
            pid = true_part(cap, plan.instances.masks[plan.index(iid)])
            assert not ps.covered(pid)
        first = true_part(cap, plan.instances.masks[plan.index(plan.pick_order[0])])
        assert ps.parts[first].layer == top


def test_covered_shafts_are_rejected():
    """Top rows 4 and 6 removed expose the shafts below; top row 5 slid 35 mm toward row 4 half covers lower row 4
    (a magnet there would drag it) while lower row 6 lies free."""
    ps = make_pallet_scene(SEED, 9, PalletConfig(layers=(2, 2), top_remaining=(16, 16), image_scale=0.5))
    first_top = 3 + 16
    ps.remove(first_top + 4)
    ps.remove(first_top + 6)
    ps.parts[first_top + 5].T_world_part[1, 3] -= 0.035
    low4, low6 = 3 + 4, 3 + 6
    assert ps.covered(low4) and not ps.covered(low6)
    v = ps.view(0)
    cap = shot(ps, v)
    cfg = PlanConfig(grasp=GraspConfig(part_length_m=ps.spec.length_m))
    plan = plan_frame(cap.frame, cfg, ps.T_robot_camera(v))
    by_part = {true_part(cap, plan.instances.masks[k]): iid for k, iid in enumerate(plan.ids)}
    assert low4 in by_part and low6 in by_part, "both exposed shafts are segmented"
    assert plan.grasps[plan.index(by_part[low4])].covered and by_part[low4] not in plan.pick_order
    assert not plan.grasps[plan.index(by_part[low6])].covered and by_part[low6] in plan.pick_order
    for iid in plan.pick_order:  # nothing covered is ever offered
        assert not ps.covered(true_part(cap, plan.instances.masks[plan.index(iid)]))


def test_hidden_end_is_completed_from_the_known_length():
    ps = make_pallet_scene(SEED, 3, PalletConfig(layers=(1, 1), top_remaining=(16, 16), image_scale=0.5))
    v0 = ps.view(0)
    # Shift the camera along the shafts so their far ends leave the image.
    T = v0.T_world_camera.copy()
    T[0, 3] += 0.5 * ps.spec.length_m - 0.12
    v = View("shifted", v0.intrinsics, T)
    cap = shot(ps, v)
    T_rc = ps.T_robot_camera(v)
    errs = {}
    for L in (None, ps.spec.length_m):
        plan = plan_frame(cap.frame, PlanConfig(grasp=GraspConfig(part_length_m=L, min_visible_share=0.3)), T_rc)
        e = []
        for k in range(len(plan.ids)):
            pid = true_part(cap, plan.instances.masks[k])
            if pid in ps.parts and plan.grasps[k].ok and not plan.grasps[k].extra["cut_by_border"]:
                truth = np.linalg.inv(v.T_world_camera) @ np.append(ps.grasp_world(pid), 1)
                e.append(1000 * np.linalg.norm(plan.grasps[k].grasp_camera_m - truth[:3]))
        errs[L] = np.array(e)
    assert len(errs[None]) >= 5
    assert np.median(errs[None]) > 30  # the visible piece's centre is far off
    assert np.max(errs[ps.spec.length_m]) < 8.0


def test_load_handeye(tmp_path):
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.5, 0.5, (8, 3))
    T = make_transform(rotation_about("z", 0.3), [0.1, 0.2, 0.3])
    fit = calibrate_points(P, P @ T[:3, :3].T + T[:3, 3])
    path = tmp_path / "T.json"
    path.write_text(json.dumps(fit.to_json()))
    np.testing.assert_allclose(load_handeye(path), T, atol=1e-9)
    with pytest.raises(InputError, match="no such hand-eye"):
        load_handeye(tmp_path / "missing.json")
    for text, msg in (("{", "not valid JSON"), ('{"x": 1}', "no T_robot_camera"),
                      ('{"T_robot_camera": [[1, 0], [0, 1]]}', "4x4"),
                      ('{"T_robot_camera": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}', "proper rotation")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            load_handeye(path)


@pytest.mark.parametrize("overlap_mm", [3.0, 6.0])
def test_covered_when_a_neighbour_overlaps_only_slightly(overlap_mm):
    """Top row 5 slid toward the exposed lower row 4 until their footprints (lobes included) overlap by only a few
    mm: a magnet on lower row 4 would still drag row 5, so it is covered; lower row 6 stays free."""
    ps = make_pallet_scene(SEED, 9, PalletConfig(layers=(2, 2), top_remaining=(16, 16), image_scale=0.5))
    first_top, low4, low6 = 3 + 16, 3 + 4, 3 + 6
    ps.remove(first_top + 4)
    ps.remove(first_top + 6)
    reach = 2 * (ps.spec.radius_m + ps.spec.lobe_lift_m)  # axis distance at which the footprints touch
    gap = abs(ps.parts[first_top + 5].T_world_part[1, 3] - ps.parts[low4].T_world_part[1, 3])
    ps.parts[first_top + 5].T_world_part[1, 3] -= gap - (reach - overlap_mm / 1000)
    assert ps.covered(low4) and not ps.covered(low6)
    v = ps.view(0)
    cap = shot(ps, v)
    plan = plan_frame(cap.frame, PlanConfig(grasp=GraspConfig(part_length_m=ps.spec.length_m)), ps.T_robot_camera(v))
    by_part = {true_part(cap, plan.instances.masks[k]): iid for k, iid in enumerate(plan.ids)}
    assert low4 in by_part and low6 in by_part, "both exposed shafts are segmented"
    assert plan.grasps[plan.index(by_part[low4])].covered and by_part[low4] not in plan.pick_order
    assert by_part[low6] in plan.pick_order
