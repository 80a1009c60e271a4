"""The gap pipeline's steps one by one (``detect_gaps`` composes them), each against exact maths."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.disassembly.gaps import (
    GapConfig,
    Openings,
    below_surface,
    cluster_footprint,
    footprint_volume,
    gap_cloud,
    gap_voxels,
    measure_gap,
    measure_gaps,
    object_roi,
    otsu_height,
    point_labels,
    surface_and_threshold,
)
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import NoDataError, UsageError
from cellsight.core.frame import RGBDFrame


def test_gap_cloud_of_a_frame_and_of_a_cloud():
    K = CameraIntrinsics.from_fov(16, 12, 50.0)
    depth = np.full(K.shape, 0.5, np.float32)
    depth[3, 5] = np.nan
    pts, valid, sample = gap_cloud(RGBDFrame(K, None, depth), None)
    xyz = RGBDFrame(K, None, depth).xyz()
    assert valid.sum() == 16 * 12 - 1 and not valid[3, 5]
    assert np.array_equal(pts, xyz[valid]) and len(sample) == 4 * 3  # every 4th pixel: 4 x 3 of them
    cloud = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]] + [[0.01 * i, 0.0, 1.0] for i in range(1, 40)])
    pts, valid, sample = gap_cloud(None, cloud)
    assert valid is None and len(pts) == 40 and pts.dtype == np.float64
    assert np.array_equal(sample, pts[::16]) and len(sample) == 3
    with pytest.raises(UsageError, match="depth frame or a point cloud"):
        gap_cloud(None, None)
    with pytest.raises(NoDataError, match="fewer than 3"):
        gap_cloud(None, cloud[:3])


def test_object_roi_with_a_passthrough_box():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, (500, 3))
    box = (-0.05, 0.05, -0.02, 0.03, -0.1, 0.0)
    roi = object_roi(pts, pts[:, 2], np.array([0.0, 0.0, 1.0]), None, GapConfig(roi_camera_m=box))
    want = ((pts[:, 0] >= box[0]) & (pts[:, 0] <= box[1]) & (pts[:, 1] >= box[2]) & (pts[:, 1] <= box[3])
            & (pts[:, 2] >= box[4]) & (pts[:, 2] <= box[5]))
    assert np.array_equal(roi, want) and 0 < roi.sum() < len(pts)


def test_surface_and_threshold_in_both_modes():
    rng = np.random.default_rng(0)
    h = np.concatenate([rng.normal(0.008, 0.001, 3000), rng.normal(0.022, 0.0001, 7000)])
    ab = rng.uniform(-0.05, 0.05, (len(h), 2))
    split = otsu_height(h)
    surface, thr = surface_and_threshold(h, ab, GapConfig(threshold="otsu"))
    assert thr == split and surface == float(np.median(h[h > split]))
    surface, thr = surface_and_threshold(h, ab, GapConfig(min_depth_m=0.003))
    assert surface == pytest.approx(0.022, abs=1e-4) and thr == surface - 0.003


def test_gap_voxels_by_mean_height_outliers_and_footprint_share():
    # voxel:       0 (low, inside)  1 (mean too high) 2 (1/3 inside)  3 (outlier) 5 (half inside) 6 (2/3 inside)
    inv = np.array([0, 0, 1, 1, 2, 2, 2, 3, 5, 5, 6, 6, 6])
    h = np.array([0.001, 0.003, 0.004, 0.008, 0.001, 0.001, 0.001, 0.0, 0.002, 0.002, 0.002, 0.002, 0.002])
    inside = np.array([1, 1, 1, 1, 1, 0, 0, 1, 1, 0, 1, 1, 0], bool)
    keep = np.array([True, True, True, False, True, True, True])  # voxel 4 holds no point
    assert gap_voxels(h, inside, inv, keep, 0.005).tolist() == [0, 6]
    assert gap_voxels(h, inside, inv, keep, 0.0015).tolist() == []  # voxel 0's mean is 2 mm


def test_point_labels_follow_the_voxels_and_the_low_test():
    inv = np.array([0, 0, 1, 2, 2, 3])
    low = np.array([True, False, True, True, True, True])
    out = point_labels(np.array([7, -1, 4]), np.array([0, 2, 3]), inv, 4, low)
    assert out.tolist() == [7, -1, -1, -1, -1, 4]  # voxel 1 is no gap voxel, voxel 2 is DBSCAN noise


def test_cluster_footprint_clusters_cells_not_points():
    """Two 10 x 10 mm patches 20 mm apart, one with 50 points stacked on each cell (a wall seen edge-on), and a
    lone cell: two clusters, every point labelled by its patch, the lone cell noise."""
    cfg = GapConfig()
    g = (np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2) + 0.5) * cfg.voxel_m
    wall = np.repeat(g, 50, axis=0)
    ab = np.concatenate([g, wall + [0.03, 0.0], [[0.015, 0.05]]])
    labels = cluster_footprint(ab, cfg)
    a, b = labels[:100], labels[100:-1]
    assert len(set(a)) == 1 and len(set(b)) == 1 and a[0] >= 0 and b[0] >= 0 and a[0] != b[0]
    assert labels[-1] == -1
    assert cluster_footprint(np.zeros((0, 2)), cfg).shape == (0,)


def test_below_surface_openings_and_margin():
    K = CameraIntrinsics.from_fov(20, 10, 50.0)
    H, W = K.shape
    valid = np.ones((H, W), bool)
    valid[4, 4] = False  # a dropout inside the first pit: closed over
    valid[0, 19] = False  # a dropout on the surface: stays out
    heights_img = np.full((H, W), 0.020)
    heights_img[2:7, 2:7] = 0.015
    heights_img[3:6, 12:15] = 0.0195  # 0.5 mm down: under the 0.6 mm floor of the margin
    roi = np.ones(valid.sum(), bool)
    op = below_surface(heights_img[valid], valid, roi, np.full(50, 0.020), 0.020, K)
    assert isinstance(op, Openings) and op.margin_m == 0.0006 and op.K is K
    pit = np.zeros((H, W), bool)
    pit[2:7, 2:7] = True
    assert np.array_equal(op.labels > 0, pit) and len(np.unique(op.labels[pit])) == 1
    # Noisy surface: the margin is 3 robust sigmas (1.4826 x the median absolute deviation about the surface).
    rest = 0.020 + np.array([-6, -2, 0, 2, 4]) * 1e-4
    op = below_surface(heights_img[valid], valid, roi, rest, 0.020, K)
    assert op.margin_m == pytest.approx(3 * 1.4826 * 2e-4, rel=1e-9)
    assert np.array_equal(op.labels > 0, pit)
    # Points outside the region of interest never open a gap.
    none = below_surface(heights_img[valid], valid, np.zeros_like(roi), rest, 0.020, K)
    assert not none.labels.any()


def _pocket(a=0.03, b=0.02, depth=2.0**-7, surface=0.025, c=2.0**-11):
    """Floor points of an a x b pocket ``depth`` below the surface, one per raster cell (dyadic coordinates)."""
    g = np.stack(np.meshgrid((np.arange(round(a / c)) + 0.5) * c, (np.arange(round(b / c)) + 0.5) * c),
                 -1).reshape(-1, 2)
    return np.column_stack([g, np.full(len(g), surface - depth)])


def test_measure_gap_of_a_box_pocket():
    """Floor of 61 x 41 raster cells, one point each, ``depth`` below the surface; no image (cloud path)."""
    c, depth, surface = 2.0**-11, 2.0**-7, 0.025
    cfg = GapConfig(raster_m=c)
    P = _pocket()
    n = np.array([0.0, 0.0, 1.0])
    g = measure_gap(P, n, 0.0, surface, cfg)
    cells = 61 * 41  # round(0.03 / c) x round(0.02 / c)
    assert g.volume_cm3 == pytest.approx(cells * c * c * depth * 1e6, rel=1e-9)
    assert g.area_mm2 == pytest.approx(cells * c * c * 1e6, rel=1e-12)
    assert g.depth_mm == pytest.approx(depth * 1000, rel=1e-12) and g.n_points == len(P) and g.mask is None
    # Bounds: the floor points and the opening (raster cell centres at surface level) together.
    _, _, rim = footprint_volume(P, n, 0.0, surface, cfg)
    allp = np.concatenate([P, rim])
    assert np.array_equal(g.bounds_camera_m, np.stack([allp.min(0), allp.max(0)]))
    assert g.bounds_camera_m[0, 2] == surface - depth and g.bounds_camera_m[1, 2] == surface
    assert np.array_equal(g.center_camera_m, g.bounds_camera_m.mean(0))
    # The paper's hull + volume correction: the floor and the floor lifted to the surface, between the outer points.
    gh = measure_gap(P, n, 0.0, surface, GapConfig(volume="hull"))
    assert gh.volume_cm3 == pytest.approx(60 * 40 * c * c * depth * 1e6, rel=1e-9) and gh.area_mm2 == 0.0
    assert np.allclose(gh.bounds_camera_m, [[0.5 * c, 0.5 * c, surface - depth], [60.5 * c, 40.5 * c, surface]],
                       rtol=0, atol=1e-15)
    # Under the volume floor: no gap.
    assert measure_gap(P, n, 0.0, surface, GapConfig(raster_m=c, min_volume_cm3=g.volume_cm3 * 1.01)) is None


def test_measure_gaps_sorts_by_volume_and_drops_small_clusters():
    c, surface = 2.0**-11, 0.025
    cfg = GapConfig(raster_m=c)
    small, big = _pocket(0.01, 0.01), _pocket(0.03, 0.02) + [0.05, 0.0, 0.0]
    tiny = np.array([[0.2, 0.2, 0.02]] * 3)  # 3 points: fewer than min_points
    P = np.concatenate([small, big, tiny])
    labels = np.r_[np.zeros(len(small), int), np.ones(len(big), int), np.full(3, 2)]
    gaps = measure_gaps(P, labels, np.array([0.0, 0.0, 1.0]), 0.0, surface, cfg)
    assert len(gaps) == 2 and gaps.masks is None
    assert gaps.n_points.tolist() == [len(big), len(small)] and gaps.volumes_cm3[0] > gaps.volumes_cm3[1]
    assert np.all(np.isnan(gaps.instances.boxes_xyxy))  # a bare cloud has no pixels
    assert len(measure_gaps(P, np.full(len(P), -1), np.array([0.0, 0.0, 1.0]), 0.0, surface, cfg)) == 0
