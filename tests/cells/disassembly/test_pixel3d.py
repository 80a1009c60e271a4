"""Pixel -> 3-D for the monocular top camera: exact back-projection, the kNN map with and without the z-buffer."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.disassembly.pixel3d import (
    PixelMapConfig,
    exact_pixel_map,
    fit_pixel_map,
    mapping_error_mm,
    visible_points,
)
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.classes import SCREW_CLASS
from cellsight.core.errors import NoDataError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import transform_points


def depth_gt_m(scene) -> np.ndarray:
    d = scene.image("top", "depth_gt.png").astype(np.float64) * 1e-4
    d[d == 0] = np.nan
    return d


def drive_pixels(scene) -> np.ndarray:
    cls = scene.image("top", "classes.png")
    return (cls >= 1) & (cls <= SCREW_CLASS)


def cloud_world(scene) -> np.ndarray:
    f = scene.rgbd
    return transform_points(f.T_world_camera, f.xyz()[f.valid_depth()])


def test_exact_map_is_back_projection(bay_tilted):
    top, d = bay_tilted.top, depth_gt_m(bay_tilted)
    frame = RGBDFrame(top.intrinsics, top.rgb, d.astype(np.float32), top.T_world_camera)
    m = exact_pixel_map(frame)
    assert m.method == "exact" and m.n_points == int(np.isfinite(d).sum())
    rng = np.random.default_rng(0)
    vv, uu = np.nonzero(np.isfinite(d))
    pick = rng.choice(len(vv), 500, replace=False)
    v, u = vv[pick], uu[pick]
    K, T = top.intrinsics, top.T_world_camera
    z = d[v, u].astype(np.float32).astype(np.float64)
    pc = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    expected = pc @ T[:3, :3].T + T[:3, 3]
    assert np.abs(m(np.stack([u, v], 1).astype(float)) - expected).max() < 1e-6
    err = mapping_error_mm(m, d)
    assert err["coverage"] == 1.0 and err["mean_mm"] < 1e-3 and err["p95_mm"] < 1e-3
    with pytest.raises(NoDataError):
        exact_pixel_map(top)  # the monocular frame has no depth


@pytest.fixture(scope="module")
def knn_errors(bay_tilted, lid_off_flat):
    out = {}
    for scene in (bay_tilted, lid_off_flat):
        P = cloud_world(scene)
        K, T = scene.top.intrinsics, scene.top.T_world_camera
        for zb in (True, False):
            m = fit_pixel_map(P, K, T, PixelMapConfig(zbuffer=zb))
            out[scene.path.name, zb] = (m, mapping_error_mm(m, depth_gt_m(scene), drive_pixels(scene)))
    return out


@pytest.mark.parametrize("name", ["bay_tilted", "lid_off_flat"])
def test_knn_map_is_accurate_on_the_drive(knn_errors, name):
    m, e = knn_errors[name, True]
    assert m.method == "knn" and m.n_points > 10000
    assert e["median_mm"] < 1.0 and e["coverage"] >= 0.8, e


@pytest.mark.parametrize("name", ["bay_tilted", "lid_off_flat"])
def test_zbuffer_beats_plain_knn(knn_errors, name):
    (m_zb, zb), (m_all, plain) = knn_errors[name, True], knn_errors[name, False]
    assert m_zb.n_points < m_all.n_points  # hidden points were dropped
    assert zb["mean_mm"] <= plain["mean_mm"] and zb["p95_mm"] <= plain["p95_mm"], (zb, plain)


def test_tilted_table_zbuffer_gain_is_large(knn_errors):
    """Top-down on the tilted table the 45-degree camera sees the cavity walls behind the rim: without the
    z-buffer the regressor averages them in."""
    zb, plain = knn_errors["bay_tilted", True][1], knn_errors["bay_tilted", False][1]
    assert zb["mean_mm"] < 0.6 * plain["mean_mm"], (zb, plain)


def test_knn_answers_nan_far_from_the_cloud(bay_tilted):
    K, T = bay_tilted.top.intrinsics, bay_tilted.top.T_world_camera
    # Only the points that land in the image's left half.
    P = cloud_world(bay_tilted)
    uv, idx = visible_points(P, K, T, np.inf)
    m = fit_pixel_map(P[idx[uv[:, 0] < K.width / 2]], K, T, PixelMapConfig(max_gap_px=4.0))
    out = m(np.array([[K.width * 0.25, K.height / 2], [K.width - 1.0, K.height / 2]]))
    assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()


def test_visible_points_drops_a_hidden_point():
    K = CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    T = np.eye(4)  # camera at the origin looking down +z
    P = np.array([
        [0.0, 0.0, 1.0],      # 0: visible, in front
        [0.0, 0.0, 1.5],      # 1: same pixel, 0.5 m behind 0 -> hidden
        [0.0, 0.0, 1.001],    # 2: same pixel, within the 2 mm tolerance -> kept
        [0.3, 0.0, 1.0],      # 3: elsewhere in the image -> visible
        [0.0, 0.0, -1.0],     # 4: behind the camera
        [5.0, 0.0, 1.0],      # 5: outside the image
        [0.032, 0.0, 1.6],    # 6: a neighbouring pixel behind 0 (3 x 3 neighbourhood) -> hidden
    ])
    uv, idx = visible_points(P, K, T, tol_m=0.002)
    assert sorted(idx.tolist()) == [0, 2, 3]
    assert np.allclose(uv[idx.tolist().index(0)], [K.cx, K.cy])
    _, idx_all = visible_points(P, K, T, tol_m=np.inf)
    assert sorted(idx_all.tolist()) == [0, 1, 2, 3, 6]
    # The same points seen from 0.3 m to the side: 3 is straight ahead now, still visible.
    T2 = np.eye(4)
    T2[0, 3] = 0.3
    _, idx2 = visible_points(P, K, T2, tol_m=0.002)
    assert 3 in idx2.tolist() and 4 not in idx2.tolist()


def test_fit_fails_when_the_cloud_misses_the_image():
    K = CameraIntrinsics.from_fov(64, 48, 60.0)
    behind = np.random.default_rng(0).uniform(-1, 1, (100, 3)) - [0, 0, 3]
    with pytest.raises(NoDataError, match="project"):
        fit_pixel_map(behind, K, np.eye(4))
    with pytest.raises(NoDataError):
        mapping_error_mm(exact_pixel_map(RGBDFrame(K, None, np.ones(K.shape, np.float32), np.eye(4))),
                         np.full(K.shape, np.nan))
