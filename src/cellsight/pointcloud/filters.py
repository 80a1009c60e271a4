"""Point-cloud filters: passthrough boxes, voxel grids and statistical outlier removal (Open3D's statistic)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cellsight.core.errors import InputError, NoDataError


def passthrough(points: np.ndarray, box: Sequence[float]) -> np.ndarray:
    """(N,) bool: points inside the axis-aligned ``box`` = (xmin, xmax, ymin, ymax, zmin, zmax) in their frame."""
    b = np.asarray(box, float)
    if b.shape != (6,) or np.any(b[1::2] <= b[0::2]):
        raise InputError(f"ROI must be xmin,xmax,ymin,ymax,zmin,zmax with each min < max, got {list(b)}")
    p = np.asarray(points)
    return np.all((p >= b[0::2]) & (p <= b[1::2]), axis=1)


def voxel_index(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Group (N, 3) points into cubic voxels of ``size``: (M, 3) voxel centroids and the (N,) voxel of each point."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    key = np.floor((p - p.min(0)) / size).astype(np.int64)
    span = key.max(0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    cent = np.zeros((len(counts), 3))
    np.add.at(cent, inverse, p)
    return cent / counts[:, None], inverse


def statistical_inliers(points: np.ndarray, neighbors: int = 16, std_ratio: float = 2.5) -> np.ndarray:
    """(N,) bool: statistical outlier removal, the statistic of Open3D's ``remove_statistical_outlier``: a point is
    kept when the mean distance to its ``neighbors`` nearest points (itself included, as Open3D's kNN returns it)
    is above 0 and below the mean of those distances plus ``std_ratio`` standard deviations (Bessel-corrected).

    SciPy's C++ k-d tree (two threads), not Open3D: the same answer without Open3D's import (seconds on the first
    call of a process; tests/pointcloud checks the two agree)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)
    keep = np.zeros(len(p), bool)
    if len(p) <= neighbors:
        keep[:] = True
        return keep
    dist, _ = cKDTree(p).query(p, k=neighbors, workers=2)
    avg = dist.reshape(len(p), -1).mean(1)
    pos = avg > 0  # Open3D leaves points with a zero mean out of the sums, but not out of the count
    mean = avg[pos].sum() / len(p)
    std = np.sqrt(np.sum((avg[pos] - mean) ** 2) / (len(p) - 1))
    return pos & (avg < mean + std_ratio * std)


def read_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY / PCD / XYZ file (Open3D), non-finite points dropped."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such point-cloud file")
    if p.suffix.lower() not in (".ply", ".pcd", ".xyz", ".pts"):
        raise InputError(f"{p}: expected a .ply, .pcd, .xyz or .pts point cloud")
    pts = np.asarray(o3d.io.read_point_cloud(str(p)).points)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise NoDataError(f"{p}: no points could be read")
    return pts
