"""Rigid 4x4 transforms: inverse, compose, quaternions, validation and look_at."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError
from cellsight.core.geometry import project_points, transform_points
from cellsight.core.transforms import (
    check_transform,
    compose,
    from_xyz_quat,
    invert,
    look_at,
    make_transform,
    rotation_about,
    to_xyz_quat,
)


def _random_transforms(n=20):
    rng = np.random.default_rng(0)
    Rs = Rotation.random(n, rng=rng).as_matrix()
    return [make_transform(R, rng.uniform(-3, 3, 3)) for R in Rs]


def test_invert_is_exact_inverse():
    for T in _random_transforms():
        np.testing.assert_allclose(invert(invert(T)), T, atol=1e-12)
        np.testing.assert_allclose(invert(T), np.linalg.inv(T), atol=1e-12)
        np.testing.assert_allclose(compose(T, invert(T)), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(compose(invert(T), T), np.eye(4), atol=1e-12)


def test_compose_order():
    A, B, C = _random_transforms(3)
    np.testing.assert_allclose(compose(A, B, C), A @ B @ C, atol=1e-12)
    np.testing.assert_array_equal(compose(), np.eye(4))
    p = np.array([[0.1, -0.2, 0.3]])
    np.testing.assert_allclose(transform_points(compose(A, B), p), transform_points(A, transform_points(B, p)))


def test_xyz_quat_round_trip():
    for T in _random_transforms():
        xyz, q = to_xyz_quat(T)
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_array_equal(xyz, T[:3, 3])
        np.testing.assert_allclose(from_xyz_quat(xyz, q), T, atol=1e-12)
        np.testing.assert_allclose(from_xyz_quat(xyz, -q), T, atol=1e-12)
        np.testing.assert_allclose(from_xyz_quat(xyz, 3 * q), T, atol=1e-12)  # normalised


def test_quaternion_order_is_xyzw():
    s = np.sqrt(0.5)
    T = from_xyz_quat([1, 2, 3], [0, 0, s, s])  # +90 deg about z
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(to_xyz_quat(np.eye(4))[1], [0, 0, 0, 1])


@pytest.mark.parametrize("q", [[0, 0, 0, 0], [0, 0, 1], [np.nan, 0, 0, 1]])
def test_bad_quaternion(q):
    with pytest.raises(InputError, match="quaternion must be 4 finite numbers"):
        from_xyz_quat([0, 0, 0], q)


def test_rotation_about():
    np.testing.assert_allclose(rotation_about("z", np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotation_about("x", np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotation_about([0, 0, 5.0], 0.7), rotation_about("z", 0.7), atol=1e-12)


def test_check_transform_accepts_rigid():
    T = _random_transforms(1)[0]
    out = check_transform(T.tolist())
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(out, T)
    R = T.copy()
    R[:3, :3] += 1e-6  # within the file tolerance
    check_transform(R)


def _bad(kind):
    T = np.eye(4)
    if kind == "scaled":
        T[:3, :3] *= 2
    elif kind == "reflection":
        T[0, 0] = -1
    elif kind == "shear":
        T[0, 1] = 0.3
    elif kind == "nan":
        T[0, 3] = np.nan
    elif kind == "inf":
        T[1, 1] = np.inf
    elif kind == "last_row":
        T[3] = [0, 0, 1, 1]
    elif kind == "shape":
        T = T[:3]
    elif kind == "text":
        T = [["a"] * 4] * 4
    return T


@pytest.mark.parametrize("kind, message", [
    ("scaled", "not a proper rotation"), ("reflection", "not a proper rotation"), ("shear", "not a proper rotation"),
    ("nan", "NaN or infinite"), ("inf", "NaN or infinite"), ("last_row", r"last row must be \[0, 0, 0, 1\]"),
    ("shape", r"must be 4x4, got shape \(3, 4\)"), ("text", "4x4 matrix of numbers"),
])
def test_check_transform_rejects(kind, message):
    with pytest.raises(InputError, match=f"^pose .*{message}"):
        check_transform(_bad(kind), "pose")


def test_look_at_points_camera_z_at_target():
    rng = np.random.default_rng(0)
    K = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    for _ in range(10):
        eye, target = rng.uniform(-2, 2, 3), rng.uniform(-0.2, 0.2, 3)
        up = np.array([0.0, 0.0, 1.0])
        T = look_at(eye, target, up)
        check_transform(T)
        z = (target - eye) / np.linalg.norm(target - eye)
        np.testing.assert_allclose(T[:3, 2], z, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], eye)
        p_cam = transform_points(invert(T), target[None])[0]
        np.testing.assert_allclose(p_cam, [0, 0, np.linalg.norm(target - eye)], atol=1e-12)
        uv, _ = project_points(p_cam[None], K)
        np.testing.assert_allclose(uv[0], [K.cx, K.cy], atol=1e-9)
        assert -T[:3, 1] @ up > 0  # image up (-y) along 'up'
        assert abs(T[:3, 0] @ up) < 1e-12  # image x horizontal


def test_look_at_up_parallel_to_view():
    with pytest.raises(InputError, match="parallel"):
        look_at([0, 0, 1], [0, 0, 0], up=[0, 0, 1])


@pytest.mark.parametrize("xyz, q, message", [
    ([0, 0], [0, 0, 0, 1], "xyz must be 3 finite numbers"),
    ([0, 0, np.nan], [0, 0, 0, 1], "xyz must be 3 finite numbers"),
    ([0, 0, "a"], [0, 0, 0, 1], "lists of numbers"),
    ([0, 0, 0], [0, 0, 1], "quaternion must be 4 finite numbers"),
])
def test_from_xyz_quat_rejects_malformed_input(xyz, q, message):
    with pytest.raises(InputError, match=message):
        from_xyz_quat(xyz, q)
