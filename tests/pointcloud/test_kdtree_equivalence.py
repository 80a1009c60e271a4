"""The SciPy k-d tree stages give exactly the answers of the libraries they replace in the gaps path."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.pointcloud.cluster import dbscan
from cellsight.pointcloud.filters import statistical_inliers


@pytest.mark.parametrize("seed", range(6))
def test_dbscan_labels_are_sklearns(seed):
    from sklearn.cluster import DBSCAN

    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 0.05, (int(rng.integers(50, 3000)), 3)) * [1, 1, seed % 2]
    if seed % 3 == 0:  # a grid, as the footprint cells are
        p = np.round(p / 0.001) * 0.001 + 0.0005
    eps, mp = float(rng.uniform(0.001, 0.004)), int(rng.integers(2, 12))
    assert np.array_equal(dbscan(p, eps, mp), DBSCAN(eps=eps, min_samples=mp).fit_predict(p))
    assert dbscan(np.zeros((0, 3)), eps, mp).shape == (0,)


@pytest.mark.parametrize("seed", range(4))
def test_statistical_inliers_are_open3ds(seed):
    import open3d as o3d

    rng = np.random.default_rng(seed)
    p = np.concatenate([rng.normal(0, 0.01, (2000, 3)), rng.uniform(-0.2, 0.2, (40, 3))])
    _, idx = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).remove_statistical_outlier(16, 2.0)
    ref = np.zeros(len(p), bool)
    ref[np.asarray(idx, np.int64)] = True
    assert np.array_equal(statistical_inliers(p, 16, 2.0), ref)
