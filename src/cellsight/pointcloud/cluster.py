"""Clustering: DBSCAN, as in the HDD paper (SciPy k-d tree, sklearn's labels), and HDBSCAN (scikit-learn), which it
also tried."""

from __future__ import annotations

import numpy as np

from cellsight.core.errors import UsageError

CLUSTERERS = ("dbscan", "hdbscan")


def dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """(N,) int64 labels, -1 = noise: scikit-learn's DBSCAN labels exactly (core: at least ``min_points`` points,
    itself included, within ``eps``; clusters numbered in the order of their lowest-index core point; a border point
    joins the lowest-numbered cluster among its core neighbours), on SciPy's C++ k-d tree pairs instead of
    scikit-learn, whose import costs seconds on a process's first call."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)
    n = len(p)
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(p).query_pairs(eps, output_type="ndarray").reshape(-1, 2)
    count = 1 + np.bincount(pairs.ravel(), minlength=n)
    core = count >= min_points
    labels = np.full(n, -1, np.int64)
    if not core.any():
        return labels
    cc = pairs[core[pairs[:, 0]] & core[pairs[:, 1]]]
    g = coo_matrix((np.ones(len(cc)), (cc[:, 0], cc[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    core_idx = np.flatnonzero(core)
    # Renumber the components by their lowest core index (sklearn's order of discovery).
    first = np.full(n, n, np.int64)
    np.minimum.at(first, comp[core_idx], core_idx)
    order = np.argsort(first, kind="stable")
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    labels[core_idx] = rank[comp[core_idx]]
    # Border points: the lowest cluster number among their core neighbours.
    border = np.full(n, np.iinfo(np.int64).max)
    for a, b in ((0, 1), (1, 0)):
        sel = core[pairs[:, a]] & ~core[pairs[:, b]]
        np.minimum.at(border, pairs[sel, b], labels[pairs[sel, a]])
    nb = (~core) & (border < np.iinfo(np.int64).max)
    labels[nb] = border[nb]
    return labels


def cluster_points(points: np.ndarray, method: str = "dbscan", eps: float = 0.0025, min_points: int = 8,
                   min_cluster_size: int = 15) -> np.ndarray:
    """(N,) int labels, -1 = noise. ``eps`` (metres) and ``min_points`` drive DBSCAN; ``min_cluster_size`` HDBSCAN."""
    p = np.asarray(points, np.float64)
    if method not in CLUSTERERS:
        raise UsageError(f"unknown clusterer {method!r}; choose one of {', '.join(CLUSTERERS)}")
    if len(p) == 0:
        return np.zeros(0, np.int64)
    if method == "dbscan":
        return dbscan(p, eps, min_points)
    from sklearn.cluster import HDBSCAN

    if len(p) < max(min_cluster_size, 2):
        return np.full(len(p), -1, np.int64)
    model = HDBSCAN(min_cluster_size=min_cluster_size, min_samples=min_points, copy=True)
    return model.fit_predict(p).astype(np.int64)
