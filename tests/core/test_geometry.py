"""Back-projection, projection, point transforms, RANSAC planes and PCA boxes against exact math."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError, NoDataError
from cellsight.core.geometry import (
    backproject_depth,
    backproject_pixels,
    depth_to_points,
    fit_plane,
    pca_oriented_box,
    project_points,
    transform_points,
    undistort_pixels,
)
from cellsight.core.transforms import invert, make_transform

K = CameraIntrinsics(64, 48, 60.0, 62.0, 31.2, 24.7)


def _depth(rng):
    d = rng.uniform(0.3, 3.0, K.shape).astype(np.float32)
    d[rng.random(K.shape) < 0.1] = np.nan
    d[rng.random(K.shape) < 0.05] = 0.0
    d[rng.random(K.shape) < 0.02] = -1.0
    return d


def test_backproject_matches_pinhole_formula():
    d = _depth(np.random.default_rng(0))
    xyz = backproject_depth(d, K)
    assert xyz.shape == (48, 64, 3) and xyz.dtype == np.float32
    valid = np.isfinite(d) & (d > 0)
    np.testing.assert_array_equal(np.isfinite(xyz).all(axis=2), valid)
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    np.testing.assert_allclose(xyz[..., 0][valid], ((u - K.cx) / K.fx * d)[valid], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(xyz[..., 1][valid], ((v - K.cy) / K.fy * d)[valid], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(xyz[..., 2][valid], d[valid])


def test_project_backproject_is_identity_on_valid_pixels():
    d = _depth(np.random.default_rng(1))
    xyz = backproject_depth(d, K)
    valid = np.isfinite(xyz[..., 2])
    uv, z = project_points(xyz[valid], K)
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(uv, np.column_stack([u, v]), atol=1e-3)
    np.testing.assert_allclose(z, d[valid], rtol=1e-6)


def test_project_points_behind_camera_is_nan():
    uv, z = project_points(np.array([[0.1, 0.2, 1.0], [0.1, 0.2, 0.0], [0.1, 0.2, -1.0]]), K)
    np.testing.assert_allclose(uv[0], [K.fx * 0.1 + K.cx, K.fy * 0.2 + K.cy])
    assert np.isnan(uv[1:]).all() and z.tolist() == [1.0, 0.0, -1.0]


def test_depth_to_points_counts_valid_pixels():
    d = _depth(np.random.default_rng(2))
    valid = np.isfinite(d) & (d > 0)
    pts = depth_to_points(d, K)
    assert pts.shape == (valid.sum(), 3) and np.isfinite(pts).all()
    mask = np.zeros(K.shape, np.uint8)
    mask[10:30, 5:40] = 1
    assert len(depth_to_points(d, K, mask)) == (valid & mask.astype(bool)).sum()


def test_backproject_shape_mismatch():
    with pytest.raises(InputError, match="depth is 63x48 but the camera is 64x48"):
        backproject_depth(np.ones((48, 63), np.float32), K)


def test_transform_points_and_inverse():
    rng = np.random.default_rng(3)
    T = make_transform(Rotation.random(rng=rng).as_matrix(), rng.uniform(-2, 2, 3))
    P = rng.normal(size=(100, 3))
    Q = transform_points(T, P)
    np.testing.assert_allclose(Q, (T @ np.column_stack([P, np.ones(100)]).T).T[:, :3], atol=1e-12)
    np.testing.assert_allclose(transform_points(invert(T), Q), P, atol=1e-12)


def _plane_cloud(rng, n, d, n_pts=4000, outlier_frac=0.2, sigma=0.001):
    n = n / np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ab = rng.uniform(-0.4, 0.4, (n_pts, 2))
    P = -d * n + ab[:, :1] * e1 + ab[:, 1:] * e2 + rng.normal(0, sigma, (n_pts, 1)) * n
    k = int(outlier_frac * n_pts)
    P[:k] += np.outer(rng.uniform(0.01, 0.3, k) * rng.choice([-1, 1], k), n)  # well off the plane
    return P, k


@pytest.mark.parametrize("normal, d", [([0, 0, -1.0], 0.8), ([0.2, -0.5, -1.0], 1.2), ([0.3, 0.1, 1.0], -0.6)])
def test_fit_plane_recovers_noisy_plane(normal, d):
    rng = np.random.default_rng(0)
    P, k = _plane_cloud(rng, np.asarray(normal, float), d)
    plane = fit_plane(P)
    true_n = np.asarray(normal, float) / np.linalg.norm(normal)
    if d < 0:  # the fit orients the normal toward the origin (d > 0)
        true_n, d = -true_n, -d
    angle = np.degrees(np.arccos(np.clip(plane.normal @ true_n, -1, 1)))
    assert angle < 1.0
    assert abs(plane.d - d) < 0.002
    assert plane.d > 0 and plane.distance(np.zeros((1, 3)))[0] > 0
    assert np.linalg.norm(plane.normal) == pytest.approx(1.0)
    assert set(plane.inliers.tolist()).isdisjoint(range(k))  # outliers are >= 10 mm off
    assert len(plane.inliers) > 0.85 * (len(P) - k)
    assert plane.rms < 0.0015


def test_fit_plane_needs_three_finite_points():
    with pytest.raises(NoDataError, match="at least 3 finite points, got 2"):
        fit_plane(np.array([[0, 0, 1.0], [1, 0, 1.0], [np.nan, 0, 1.0]]))


def _rect_mask(center, length, width, angle_deg, shape=(200, 240)):
    """Filled rectangle whose pixel-centre span is (length - 1) x (width - 1), so its area is length x width."""
    a = np.radians(angle_deg)
    ax, bx = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    hl, hw = (length - 1) / 2, (width - 1) / 2
    corners = [np.asarray(center) + sa * hl * ax + sb * hw * bx for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [np.round(np.array(corners) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


@pytest.mark.parametrize("angle", [30.0, -60.0, 0.0, 90.0, 12.5, -89.0])
def test_pca_box_of_rotated_rectangle(angle):
    center, L, W = (120.3, 99.6), 120.0, 40.0
    box = pca_oriented_box(_rect_mask(center, L, W, angle))
    assert -90 < box.angle_deg <= 90
    diff = (box.angle_deg - angle + 90) % 180 - 90
    assert abs(diff) < 1.5
    assert abs(box.length - L) <= 2 and abs(box.width - W) <= 2
    np.testing.assert_allclose(box.center, center, atol=1.0)
    rad = np.radians(box.angle_deg)
    np.testing.assert_allclose(box.axis, [np.cos(rad), np.sin(rad)], atol=1e-12)
    c = box.corners
    np.testing.assert_allclose(c.mean(axis=0), box.center, atol=1e-9)
    assert np.linalg.norm(c[1] - c[0]) == pytest.approx(box.length)
    assert np.linalg.norm(c[2] - c[1]) == pytest.approx(box.width)


def test_pca_box_axis_aligned_is_exact():
    mask = np.zeros((30, 60), bool)
    mask[10:20, 5:45] = True
    box = pca_oriented_box(mask)
    assert (box.length, box.width, box.angle_deg) == (40.0, 10.0, 0.0)
    np.testing.assert_allclose(box.center, [24.5, 14.5])
    np.testing.assert_allclose(box.corners, [[4.5, 9.5], [44.5, 9.5], [44.5, 19.5], [4.5, 19.5]], atol=1e-9)


def test_pca_box_degenerate_masks():
    with pytest.raises(NoDataError, match="empty mask"):
        pca_oriented_box(np.zeros((5, 5), bool))
    one = np.zeros((5, 5), bool)
    one[2, 3] = True
    box = pca_oriented_box(one)
    assert (box.length, box.width) == (1.0, 1.0)
    np.testing.assert_array_equal(box.center, [3, 2])


# Lens distortion: one geometry path that honours camera.json's OpenCV coefficients.

DIST = (-0.12, 0.05, 0.001, -0.0008, 0.01)
KD = CameraIntrinsics(64, 48, 50.0, 52.0, 31.2, 24.1, DIST)


def test_project_points_follows_opencv_distortion():
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-0.3, 0.3, 40), rng.uniform(-0.2, 0.2, 40), rng.uniform(0.5, 1.5, 40)])
    uv, z = project_points(P, KD)
    ref, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), KD.matrix, np.array(DIST))
    assert np.allclose(uv, ref.reshape(-1, 2), atol=1e-9) and np.array_equal(z, P[:, 2])
    plain, _ = project_points(P, CameraIntrinsics(64, 48, 50.0, 52.0, 31.2, 24.1))
    assert np.abs(plain - uv).max() > 0.5  # the coefficients above move points by pixels: not ignored
    uv_b, _ = project_points(np.array([[0.1, 0.1, -1.0], [0.0, 0.0, 1.0]]), KD)
    assert np.isnan(uv_b[0]).all() and np.allclose(uv_b[1], [KD.cx, KD.cy])


def test_backproject_pixels_inverts_project_points_with_distortion():
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-0.3, 0.3, 30), rng.uniform(-0.2, 0.2, 30), rng.uniform(0.5, 1.5, 30)])
    uv, z = project_points(P, KD)
    assert np.allclose(backproject_pixels(uv, z, KD), P, atol=1e-7)
    K0 = CameraIntrinsics(64, 48, 50.0, 52.0, 31.2, 24.1)
    uv0, z0 = project_points(P, K0)
    assert np.allclose(backproject_pixels(uv0, z0, K0), P, atol=1e-12)
    assert np.allclose(undistort_pixels([[K0.cx + 50.0, K0.cy]], K0), [[1.0, 0.0]])
    assert backproject_pixels(np.zeros((0, 2)), np.zeros(0), KD).shape == (0, 3)


def test_backproject_depth_with_distortion_reprojects_to_its_pixel():
    depth = np.full(KD.shape, 0.8, np.float32)
    depth[0, 0] = np.nan
    xyz = backproject_depth(depth, KD)
    assert np.isnan(xyz[0, 0]).all()
    vv, uu = np.mgrid[0:KD.height, 0:KD.width]
    ok = np.isfinite(xyz[..., 2])
    uv, _ = project_points(xyz[ok].astype(np.float64), KD)
    assert np.abs(uv - np.column_stack([uu[ok], vv[ok]])).max() < 1e-3  # float32 rays
    zero = CameraIntrinsics(64, 48, 50.0, 52.0, 31.2, 24.1, (0.0,) * 5)  # all-zero coefficients: the pinhole path
    assert not zero.distorted and KD.distorted
    pinhole = CameraIntrinsics(64, 48, 50.0, 52.0, 31.2, 24.1)
    assert np.array_equal(backproject_depth(depth, zero), backproject_depth(depth, pinhole), equal_nan=True)
