"""The steps of ``localize_rack`` one by one: exact geometry on constructed inputs, and the simulator's true pose."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cellsight.cells.tuberack.localize import (
    FootprintRect,
    LocalizeConfig,
    PlateRaster,
    _plate_template,
    align_plate,
    fit_plate_plane,
    footprint_rect,
    judge_pose,
    plate_axes,
    plate_coordinates,
    rack_transform,
    slots_in_view,
)
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.geometry import Plane, transform_points
from cellsight.core.transforms import make_transform


def _plane(normal, d: float) -> Plane:
    n = np.asarray(normal, float)
    return Plane(n / np.linalg.norm(n), d, np.arange(0), 0.0)


def test_plate_axes_are_an_orthonormal_frame_in_the_plane():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = rng.normal(size=3)
        n[2] = -abs(n[2]) - 0.5  # facing the camera, as fit_plane orients it
        plane = _plane(n, float(rng.uniform(0.1, 0.5)))
        ax = plate_axes(plane)
        B = np.stack([ax.e1, ax.e2, ax.normal], axis=1)
        np.testing.assert_allclose(B.T @ B, np.eye(3), atol=1e-12)
        assert np.linalg.det(B) == pytest.approx(1.0, abs=1e-12)  # right-handed: e2 = n x e1
        assert plane.distance(ax.origin[None])[0] == pytest.approx(0.0, abs=1e-12)
        # the origin is the plane's point nearest the camera, and e1 is the camera's x projected into the plane
        np.testing.assert_allclose(np.cross(ax.origin, ax.normal), 0.0, atol=1e-12)
        x_in_plane = np.array([1.0, 0, 0]) - plane.normal[0] * plane.normal
        np.testing.assert_allclose(ax.e1, x_in_plane / np.linalg.norm(x_in_plane), atol=1e-12)


def test_plate_coordinates_invert_the_in_plane_frame():
    rng = np.random.default_rng(0)
    ax = plate_axes(_plane([0.1, -0.2, -1.0], 0.3))
    a, b, h = rng.uniform(-0.1, 0.1, (3, 500))
    P = ax.origin + a[:, None] * ax.e1 + b[:, None] * ax.e2 + h[:, None] * ax.normal
    a2, b2, h2 = plate_coordinates(P.astype(np.float32), ax)
    for x, y in ((a, a2), (b, b2), (h, h2)):
        np.testing.assert_allclose(y, x, atol=1e-7)  # float32 input: ~1e-8 m of rounding
    assert a2.dtype == np.float64


@pytest.mark.parametrize("angle", [0.0, 17.0, -33.0, 80.0])
def test_footprint_rect_of_a_rotated_rectangle(angle):
    img = np.zeros((400, 400), np.uint8)
    box = cv2.boxPoints(((210.0, 190.0), (222.0, 118.0), angle))
    cv2.fillPoly(img, [np.round(box).astype(np.int32)], 1)
    img[30:40, 30:40] = 1  # a smaller blob elsewhere is ignored
    rect = footprint_rect(img.astype(np.float64))
    assert rect is not None
    assert np.hypot(rect.center[0] - 210, rect.center[1] - 190) < 1.0
    assert abs(rect.angle_deg - angle) < 1.0 and -90 <= rect.angle_deg <= 90
    assert abs(rect.sides[0] - 222) < 2.5 and abs(rect.sides[1] - 118) < 2.5
    assert footprint_rect(np.zeros((50, 50))) is None


def test_align_plate_recovers_a_known_shift_and_yaw(rack):
    """The observed raster is the template itself, rotated by 3 degrees and shifted by (4.5, -2.5) cells; started
    from the footprint rectangle's rough pose, ECC returns that warp, and ``rack_transform`` turns it into the
    rack frame exactly."""
    H = W = 331
    res = 0.001
    tmpl = _plate_template(rack, (H, W), (W / 2, H / 2), res)
    yaw, tx, ty = math.radians(3.0), 4.5, -2.5
    c, s = math.cos(yaw), math.sin(yaw)
    truth = np.array([[c, -s, tx + W / 2 - (c * W / 2 - s * H / 2)], [s, c, ty + H / 2 - (s * W / 2 + c * H / 2)]])
    obs = cv2.warpAffine(tmpl, truth, (W, H), flags=cv2.INTER_LINEAR)
    raster = PlateRaster(obs, np.ones((H, W), bool), np.zeros((H, W)), -0.165, -0.165, res)
    start = FootprintRect((W / 2 + tx + 1.0, H / 2 + ty - 1.0), 2.0, (222.0, 118.0))  # 1 cell and 1 degree off
    rho, warp = align_plate(raster, rack, start)
    assert rho > 0.95
    assert abs(math.degrees(math.atan2(warp[1, 0], warp[0, 0])) - 3.0) < 0.05
    np.testing.assert_allclose(warp @ [W / 2, H / 2, 1.0], [W / 2 + tx, H / 2 + ty], atol=0.1)
    # rack_transform: the template centre lands at (a0, b0) + warp(centre) * res, x axis at the warp's yaw
    ax = plate_axes(_plane([0.0, 0.0, -1.0], 0.25))  # plate 0.25 m in front of the camera, facing it
    T = rack_transform(truth.astype(np.float32), raster, ax, rack)
    centre_cells = truth @ np.array([W / 2, H / 2, 1.0])
    top_centre = transform_points(T, np.array([[0.0, 0.0, rack.top_height_mm / 1000]]))[0]
    expect = ax.origin + (-0.165 + centre_cells[0] * res) * ax.e1 + (-0.165 + centre_cells[1] * res) * ax.e2
    np.testing.assert_allclose(top_centre, expect, atol=1e-7)  # the warp in float32
    np.testing.assert_allclose(T[:3, 0], c * ax.e1 + s * ax.e2, atol=1e-6)
    np.testing.assert_allclose(T[:3, 2], ax.normal, atol=1e-12)


def test_fit_plate_plane_finds_the_true_top_plate(live, rack):
    view = live.trs.global_view()
    frame = live.render(view)
    T_true = np.linalg.inv(view.T_world_camera) @ live.trs.T_world_rack
    xyz = frame.xyz()[::2, ::2]
    plate = fit_plate_plane(xyz[np.isfinite(xyz[..., 2])], rack)
    # normal along the rack's z (toward the camera), and the true plate's corners on the plane
    assert 1.0 - abs(float(plate.normal @ T_true[:3, 2])) < 1e-5  # measured 7e-7 (0.07 degrees)
    sx, sy, top = rack.size_mm[0] / 2000, rack.size_mm[1] / 2000, rack.top_height_mm / 1000
    corners = transform_points(T_true, np.array([[x, y, top] for x in (-sx, sx) for y in (-sy, sy)]))
    assert np.abs(plate.distance(corners)).max() < 0.0005  # measured 0.17 mm


def test_slots_in_view_and_the_no_rack_rules(rack):
    K = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    top = rack.top_height_mm / 1000
    T = make_transform(None, [0.0, 0.0, 0.5 - top])  # slot centres 0.5 m straight ahead: all of them in view
    assert slots_in_view(T, rack, K) == 1.0
    # the image's right edge (u = W, excluded) through the rack's centre line: the columns with x < 0 stay in view
    shifted = make_transform(None, [(K.width - K.cx) * 0.5 / K.fx, 0.0, 0.5 - top])
    assert slots_in_view(shifted, rack, K) == 0.5
    behind = make_transform(None, [0.0, 0.0, -0.5])
    assert slots_in_view(behind, rack, K) == 0.0
    plate = _plane([0, 0, -1.0], 0.5)
    whole = FootprintRect((0.0, 0.0), 0.0, (222.0, 118.0))
    cfg = LocalizeConfig()
    assert judge_pose(T, 0.7, plate, 1.0, whole, rack, cfg).ok
    cut = judge_pose(T, 0.7, plate, 1.0, FootprintRect((0.0, 0.0), 0.0, (222.0, 100.0)), rack, cfg)
    assert cut.status == "no_rack" and "outline" in cut.message and cut.T_camera_rack is T
    assert "out of view" in judge_pose(T, 0.7, plate, 0.5, whole, rack, cfg).message
    weak = judge_pose(T, 0.3, plate, 1.0, whole, rack, cfg)
    assert weak.status == "no_rack" and "correlation" in weak.message and weak.quality["ecc"] == 0.3
