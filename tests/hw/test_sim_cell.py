"""The simulated cell: tubes move with the arm, the camera sees them, renders are reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.hw import Arm, Camera, HardwareError
from cellsight.hw.base import RackPlacement, pose_from_xyzrpy, xyzrpy_from_pose
from cellsight.hw.sim import SIM_T_TCP_CAMERA


def test_protocols(make_cell, rack):
    _, cam, arm = make_cell(rack)
    assert isinstance(cam, Camera) and isinstance(arm, Arm)


def test_pick_place_updates_the_world_and_the_image(make_cell, rack):
    world, cam, arm = make_cell(rack)
    arm.move_to(cam.capture_pose())
    f0 = cam.capture()
    assert f0.depth_m.shape == (120, 160) and f0.T_world_camera is not None
    np.testing.assert_allclose(f0.T_world_camera, arm.pose() @ SIM_T_TCP_CAMERA)
    assert f0.meta["sim"]["occupancy"] == world.occupancy().astype(int).tolist()
    src, dst = world.state().occupied()[0], world.state().empty_slots()[0]
    t = arm.pick(src) + arm.place(dst)
    assert t > 2 * arm.gripper_s and world.occupancy()[dst] and not world.occupancy()[src] and world.moves == 1
    arm.move_to(cam.capture_pose())
    f1 = cam.capture()
    assert np.nanmean(np.abs(f1.depth_m - f0.depth_m)) > 0  # the moved tube shows


def test_replayed_world_renders_identically(make_cell, rack):
    w1, c1, a1 = make_cell(rack)
    src, dst = w1.state().occupied()[2], w1.state().empty_slots()[5]
    a1.pick(src)
    a1.place(dst)
    a1.move_to(c1.capture_pose())
    w2, c2, a2 = make_cell(rack, moves=[(src, dst)])
    a2.move_to(c2.capture_pose())
    d1, d2 = c1.capture().depth_m, c2.capture().depth_m
    assert np.array_equal(np.isnan(d1), np.isnan(d2)) and np.array_equal(d1[~np.isnan(d1)], d2[~np.isnan(d2)])


def test_arm_errors(make_cell, rack):
    world, _, arm = make_cell(rack, fail_at=1)
    occ, emp = world.state().occupied(), world.state().empty_slots()
    with pytest.raises(HardwareError, match="empty"):
        arm.pick(emp[0])  # call 0: closes on nothing
    with pytest.raises(HardwareError, match="holds nothing"):
        arm.place(emp[0])
    with pytest.raises(HardwareError, match="simulated arm fault"):
        arm.pick(occ[0])  # call 1
    assert world.occupancy()[occ[0]] and arm.holding() is False  # the fault came before the grip
    arm.pick(occ[0])
    with pytest.raises(HardwareError, match="already holds"):
        arm.pick(occ[1])
    with pytest.raises(HardwareError, match="already holds a tube"):
        arm.place(occ[1])
    with pytest.raises(HardwareError, match="below the safe height"):
        arm.move_to(np.eye(4))


def test_placement_and_pose_conversions(rack):
    T_base_rack = pose_from_xyzrpy([300, 20, 5], [0, 0, 90])
    pl = RackPlacement(rack, T_base_rack)
    approach, grasp = pl.pick_waypoints((0, 0))
    assert approach[2, 3] - grasp[2, 3] == pytest.approx(pl.approach_above_top_m - pl.grasp_above_top_m)
    np.testing.assert_allclose(grasp[:3, 2], [0, 0, -1], atol=1e-12)  # tool points down
    xyz, rpy = xyzrpy_from_pose(T_base_rack)
    np.testing.assert_allclose(xyz, [300, 20, 5], atol=1e-9)
    np.testing.assert_allclose(pose_from_xyzrpy(xyz, rpy), T_base_rack, atol=1e-12)
    with pytest.raises(Exception, match="outside the 5x10 rack"):
        pl.slot_tcp((5, 0), 0.1)
