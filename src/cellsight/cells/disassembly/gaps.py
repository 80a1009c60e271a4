"""Gap detection in a depth frame or point cloud: the HDD paper's Algorithm 1, one small function per step.

Paper: passthrough ROI -> sparse outlier removal -> Otsu threshold on depth -> DBSCAN -> convex hull with "volume
correction" (the cluster's boundary added again at the surface's median height) -> small-volume filter -> centres
as the mean of the extrema.

What we change (each measured by ``cellsight bench disassembly-gaps``, both switchable in ``GapConfig``):
- heights are measured from the support plane (fitted first), not along the optical axis, so a 45-degree view
  thresholds the same way as a top view;
- ``threshold="surface"``: gaps are what lies deeper than ``min_depth_m`` below the drive's surface level (the
  densest height above the Otsu split) instead of everything below Otsu's split, which invents gaps when the
  heights are not bimodal (lid on);
- ``volume="footprint"``: the gap's opening is the set of surface-level points whose camera ray enters the gap
  (exact for any view angle and any opening shape), and the volume is the depth below the surface integrated over
  that opening, with floor cells the camera cannot see filled from their nearest seen neighbour.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from cellsight.cells.disassembly.results import Gap, GapResult, Gaps, Recess
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import NoDataError, UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import fit_plane, project_points
from cellsight.pointcloud.cluster import CLUSTERERS, cluster_points
from cellsight.pointcloud.filters import passthrough, statistical_inliers, voxel_index

THRESHOLDS = ("surface", "otsu")
VOLUMES = ("footprint", "hull")


@dataclass(frozen=True)
class GapConfig:
    """Every parameter of the gap detector (metres unless named otherwise)."""

    roi_camera_m: tuple[float, float, float, float, float, float] | None = None  # paper's passthrough; None = auto
    object_min_height_m: float = 0.008   # auto ROI: this far above the support plane is the object
    plane_threshold_m: float = 0.0015    # RANSAC inlier distance for the support plane
    #: The support is the lowest extended plane: a plane this share of the points lie this far beneath is not it
    #: (10 mm: well past sensor noise and below any drive's lowest step; 5 %: an extended surface, not outliers).
    support_below_m: float = 0.010
    support_min_share: float = 0.05
    voxel_m: float = 0.001               # voxel grid for outlier removal and clustering
    #: Bounded cost. A frame with more valid pixels than ``max_points`` (1024 x 768) is read at the smallest integer
    #: pixel stride that brings it under, its gaps' masks mapped back to every pixel. A region of interest with more
    #: ``voxel_m`` voxels than ``max_voxels`` gets larger voxels (eps_m scaled alike) so that it has about that many:
    #: our 1024 x 768 drives have 40-41 k, so they keep the 1 mm grid; a 0.5 m bin at 1 mm has 150 k.
    max_points: int = 1024 * 768
    max_voxels: int = 60_000
    outlier_neighbors: int = 16          # statistical outlier removal (Open3D)
    outlier_std_ratio: float = 2.5
    threshold: str = "surface"           # "surface" (ours) or "otsu" (paper)
    min_depth_m: float = 0.002           # "surface": a gap is at least this far below the surface
    clusterer: str = "dbscan"            # "dbscan" (paper's choice) or "hdbscan"
    eps_m: float = 0.0025                # DBSCAN radius (2.5 voxels)
    cluster_space: str = "plane"         # "plane": cluster the gap points' footprint (ours); "3d": as the paper
    min_points: int = 8                  # DBSCAN core points / HDBSCAN min_samples (voxels)
    min_cluster_size: int = 15           # HDBSCAN
    volume: str = "footprint"            # "footprint" (ours) or "hull" (paper: convex hull + volume correction)
    raster_m: float = 0.0005             # footprint raster cell
    min_volume_cm3: float = 0.2          # paper's small-volume filter
    recesses: bool = False               # also report containers' interiors (``find_recesses``; opt-in: 0.1-0.3 s)
    recess_cell_m: float = 0.002         # height-map cell for recesses (at least 2 pixel footprints)
    recess_min_depth_m: float = 0.005    # a recess's rim stands at least this far above its floor
    recess_min_volume_cm3: float = 1.0   # and it holds at least this much

    def __post_init__(self) -> None:
        for name, v, ok in (("cluster space", self.cluster_space, ("plane", "3d")),
                            ("threshold", self.threshold, THRESHOLDS), ("clusterer", self.clusterer, CLUSTERERS),
                            ("volume", self.volume, VOLUMES)):
            if v not in ok:
                raise UsageError(f"unknown {name} {v!r}; choose one of {', '.join(ok)}")


# --- steps -------------------------------------------------------------------------------------------------------

def support_plane(points: np.ndarray, config: GapConfig) -> tuple[np.ndarray, float]:
    """The support (table, bin floor) as (unit normal toward the camera, d): height = n . p + d.

    The support carries everything, so it is the lowest extended plane, not necessarily the dominant one: the
    dominant plane (seeded RANSAC) is taken, then, while at least ``support_min_share`` of the points lie more than
    ``support_below_m`` beneath it (the top of a box in a bin, the table seen past a drive's edge on a wall...), the
    plane is refitted to those points and kept when it holds at least that share itself."""
    normal, d, _ = _plane_toward_camera(points, config)
    n = len(points)
    for _ in range(3):  # a bin on a table on a floor is as deep as scenes go
        below = points[points @ normal + d < -config.support_below_m]
        if len(below) < config.support_min_share * n:
            break
        n2, d2, inliers = _plane_toward_camera(below, config)
        if inliers < config.support_min_share * n:
            break
        normal, d = n2, d2
    return normal, d


def _plane_toward_camera(points: np.ndarray, config: GapConfig) -> tuple[np.ndarray, float, int]:
    plane = fit_plane(points, threshold=config.plane_threshold_m, iterations=300, max_points=15000)
    return plane.normal, plane.d, len(plane.inliers)


def auto_roi(height_img: np.ndarray, config: GapConfig) -> np.ndarray:
    """(H, W) bool: the largest blob standing above the support plane, holes filled (gaps inside it are lower
    than the blob's rim), eroded by 3 px so no table pixel at its edge leaks in."""
    obj = np.nan_to_num(height_img, nan=-1.0) > config.object_min_height_m
    obj = cv2.morphologyEx(obj.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(obj, connectivity=8)
    if n <= 1:
        return np.zeros(height_img.shape, bool)
    big = (lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(big)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    return cv2.erode(filled, np.ones((7, 7), np.uint8)).astype(bool)


def otsu_height(heights: np.ndarray) -> float:
    """Otsu's threshold (OpenCV) on heights quantised to 256 levels between their 0.5th and 99.5th percentiles."""
    lo, hi = np.percentile(heights, [0.5, 99.5])
    if hi - lo < 1e-6:
        return float(lo)
    q = np.clip((heights - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8).reshape(-1, 1)
    t, _ = cv2.threshold(q, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(lo + (t + 0.5) / 255 * (hi - lo))


def surface_level(heights: np.ndarray, min_share: float = 0.12, window_m: float = 0.0015,
                  bin_m: float = 0.00025) -> float:
    """The object's top surface: the highest height level (a ``window_m`` band) that holds at least ``min_share``
    of the points, as their median. Parts standing above the surface (a magnet, a hub) hold less; a large part
    lying lower (a platter in its cavity) may hold more but is not the highest."""
    h = np.asarray(heights, float)
    if len(h) == 0:
        raise NoDataError("no heights to find a surface in")
    edges = np.arange(h.min(), h.max() + 2 * bin_m, bin_m)
    hist, edges = np.histogram(h, edges)
    k = max(int(round(window_m / bin_m)), 1)
    mass = np.convolve(hist, np.ones(k), mode="valid")  # mass[i] = points in bins i .. i + k - 1
    ok = np.flatnonzero(mass >= min_share * len(h))
    if len(ok):  # the highest run of qualifying windows, at its densest window (not at its upper edge)
        run_start = ok[np.flatnonzero(np.diff(np.r_[-2, ok]) > 1)[-1]]
        run = np.arange(run_start, ok.max() + 1)
        i = int(run[np.argmax(mass[run])])
    else:
        i = int(np.argmax(mass))
    sel = h[(h >= edges[i]) & (h < edges[min(i + k, len(edges) - 1)])]
    return float(np.median(sel))


def rim_band(ab: np.ndarray, inner_m: float = 0.001, outer_m: float = 0.006, cell: float = 0.001) -> np.ndarray:
    """(N,) bool: points whose plane coordinates ``ab`` (N, 2) lie ``inner_m``..``outer_m`` inside the convex hull
    of all of them: the object's rim, which is the reference for its recesses (a part lying on top, or a big
    platter in its cavity, does not move it)."""
    pad = 2
    lo = ab.min(0) - pad * cell
    cells = np.floor((ab - lo) / cell).astype(np.int32)
    shape = cells.max(0) + 1 + pad
    img = np.zeros((int(shape[1]), int(shape[0])), np.uint8)
    cv2.fillConvexPoly(img, cv2.convexHull(cells), 1)
    dist = cv2.distanceTransform(img, cv2.DIST_L2, 5) * cell
    dd = dist[cells[:, 1], cells[:, 0]]
    return (dd > inner_m) & (dd <= outer_m)


def plane_axes(normal: np.ndarray) -> np.ndarray:
    """(2, 3) two unit vectors spanning the plane with normal ``normal``."""
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(normal, a)])


def hull_volume(points: np.ndarray, normal: np.ndarray, d: float, surface: float) -> float:
    """Paper: convex hull of the cluster plus its points moved up to the surface height (volume correction), m^3."""
    h = points @ normal + d
    lifted = points + np.outer(surface - h, normal)
    try:
        return float(ConvexHull(np.concatenate([points, lifted])).volume)
    except (QhullError, ValueError):
        return 0.0


def footprint_volume(points: np.ndarray, normal: np.ndarray, d: float, surface: float, config: GapConfig,
                     opening: np.ndarray | None = None, K: CameraIntrinsics | None = None, margin_m: float = 0.0
                     ) -> tuple[float, float, np.ndarray]:
    """Ours: (volume m^3, opening area m^2, (M, 3) camera-frame points of the opening at surface height).

    With an image (``opening`` (H, W) bool pixels whose rays pass more than ``margin_m`` below the surface into
    this gap, and ``K``) a surface-level raster cell belongs to the opening when its pixel is in ``opening``. Rays
    that hit the far wall less than ``margin_m`` down are missed, so the opening is then grown away from the camera
    by ``margin_m / tan(elevation)`` (zero for a square-on view). Without an image (a bare cloud) the opening is
    the convex hull of the points in the plane."""
    ax = plane_axes(normal)
    h = points @ normal + d
    ab = points @ ax.T
    c = config.raster_m
    margin = (surface - h.min()) * 1.5 + 0.002 if opening is not None else c
    lo = ab.min(0) - margin
    shape = np.ceil((ab.max(0) + margin - lo) / c).astype(int) + 1
    cells = np.floor((ab - lo) / c).astype(int)
    flat_idx = np.ravel_multi_index((cells[:, 0], cells[:, 1]), tuple(shape))
    n_in = np.bincount(flat_idx, minlength=int(np.prod(shape)))
    floor = np.bincount(flat_idx, weights=h, minlength=int(np.prod(shape))) / np.maximum(n_in, 1)
    low_h = np.full(int(np.prod(shape)), np.inf)
    np.minimum.at(low_h, flat_idx, h)
    # Mean height per cell (a minimum would bias deep with noise), but the lowest point where a cell mixes a
    # wall with the floor below it (a spread over 1 mm).
    floor = np.where(floor - low_h > 0.001, low_h, floor)
    floor = np.where(n_in > 0, floor, np.inf).reshape(tuple(shape))
    ga, gb = np.meshgrid(lo[0] + (np.arange(shape[0]) + 0.5) * c, lo[1] + (np.arange(shape[1]) + 0.5) * c,
                         indexing="ij")
    origin = -d * normal
    P = origin + ga[..., None] * ax[0] + gb[..., None] * ax[1] + surface * normal  # cell centres at surface level
    if opening is not None and K is not None:
        foot = _grow_far_edge(_seen_through(P, opening, K), -lo, d - surface, margin_m, c)
    else:
        hull = cv2.convexHull(np.unique(cells, axis=0).astype(np.int32))  # (x, y) = (a, b): img is (b, a)
        img = np.zeros(tuple(shape[::-1]), np.uint8)
        cv2.fillConvexPoly(img, hull, 1)
        foot = img.T.astype(bool) | np.isfinite(floor)
    seen = np.isfinite(floor)
    if not seen.any() or not foot.any():
        return 0.0, 0.0, np.zeros((0, 3))
    _, (ia, ib) = ndimage.distance_transform_edt(~seen, return_indices=True)
    filled = floor[ia, ib]
    depth = np.clip(surface - filled[foot], 0, None)
    return float(depth.sum() * c * c), float(foot.sum() * c * c), P[foot]


def _seen_through(P: np.ndarray, opening: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """(A, B) bool: raster cell centres ``P`` (A, B, 3), camera frame, whose nearest pixel is in ``opening``."""
    uv, z = project_points(P.reshape(-1, 3), K)
    with np.errstate(invalid="ignore"):  # NaN pixels (z <= 0) are cast, then dropped by ``ok``
        u = np.round(uv[:, 0]).astype(np.int64).reshape(P.shape[:-1])
        v = np.round(uv[:, 1]).astype(np.int64).reshape(P.shape[:-1])
    z = z.reshape(P.shape[:-1])
    ok = (z > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    foot = np.zeros(P.shape[:-1], bool)
    foot[ok] = opening[v[ok], u[ok]]
    return foot


def _grow_far_edge(foot: np.ndarray, cam_raster_m: np.ndarray, cam_height_m: float, margin_m: float,
                   cell: float) -> np.ndarray:
    """Grow a raster footprint away from the camera, whose foot point is at ``cam_raster_m`` in raster metres, by
    ``margin_m * r / cam_height_m`` (r: horizontal distance from the camera's foot point to the footprint)."""
    if margin_m <= 0 or not foot.any():
        return foot
    ia, ib = np.nonzero(foot)
    away = np.array([ia.mean(), ib.mean()]) * cell - cam_raster_m
    r = float(np.linalg.norm(away))
    steps = int(np.ceil(margin_m * r / max(cam_height_m, 1e-6) / cell))
    if steps == 0 or r == 0:
        return foot
    dirn = away / r
    out = foot.copy()
    for k in range(1, steps + 1):
        oa, ob = (int(round(v)) for v in dirn * k)
        src = foot[max(0, -oa):foot.shape[0] - max(0, oa), max(0, -ob):foot.shape[1] - max(0, ob)]
        out[max(0, oa):max(0, oa) + src.shape[0], max(0, ob):max(0, ob) + src.shape[1]] |= src
    return out


def top_footprint(ab: np.ndarray, top: np.ndarray, cell: float = 0.001, margin_cells: int = 3) -> np.ndarray:
    """(N,) bool: plane coordinates ``ab`` (N, 2) that fall inside the convex hull of the ``top`` points (the
    surface level), shrunk by ``margin_cells``."""
    if top.sum() < 3:
        return np.ones(len(ab), bool)
    pad = margin_cells + 1  # erosion leaves the image border alone: keep the hull away from it
    lo = ab.min(0) - pad * cell
    cells = np.floor((ab - lo) / cell).astype(np.int32)
    shape = cells.max(0) + 1 + pad
    img = np.zeros((int(shape[1]), int(shape[0])), np.uint8)
    cv2.fillConvexPoly(img, cv2.convexHull(cells[top]), 1)
    img = cv2.erode(img, np.ones((2 * margin_cells + 1,) * 2, np.uint8))
    return img[cells[:, 1], cells[:, 0]].astype(bool)


def in_hull_2d(ab: np.ndarray, hull_of: np.ndarray, cell: float = 0.0005) -> np.ndarray:
    """(N,) bool: points ``ab`` (N, 2) inside the convex hull of ``hull_of`` (M, 2), on a ``cell`` raster."""
    lo = np.minimum(ab.min(0), hull_of.min(0)) - cell
    shape = np.ceil((np.maximum(ab.max(0), hull_of.max(0)) - lo) / cell).astype(int) + 2
    img = np.zeros((int(shape[1]), int(shape[0])), np.uint8)
    cv2.fillConvexPoly(img, cv2.convexHull(np.floor((hull_of - lo) / cell).astype(np.int32)), 1)
    c = np.floor((ab - lo) / cell).astype(np.int64)
    return img[c[:, 1], c[:, 0]].astype(bool)


def merge_by_opening(labels: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Clusters seen through one connected below-surface image region are one gap: relabel (N,) ``labels`` so
    clusters sharing a ``region`` id (> 0) get one label (union-find over cluster-region pairs, SciPy)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ok = (labels >= 0) & (region > 0)
    if not ok.any():
        return labels
    nl, nr = int(labels.max()) + 1, int(region.max()) + 1
    g = coo_matrix((np.ones(ok.sum()), (labels[ok], nl + region[ok])), shape=(nl + nr, nl + nr))
    _, comp = connected_components(g, directed=False)
    out = labels.copy()
    out[labels >= 0] = comp[labels[labels >= 0]]
    return out


# --- pipeline steps -----------------------------------------------------------------------------------------------

def gap_cloud(frame: RGBDFrame | None, points: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The detector's input as (points (N, 3) camera frame m, ``valid`` (H, W) bool: the pixels the points come
    from, None for a bare cloud; a regular subsample for the support plane: every 4th pixel / 16th point, the same
    plane in a tenth of the time)."""
    if frame is not None:
        if not frame.has_depth:
            raise NoDataError("gap detection needs depth; this frame has only an image")
        xyz = frame.xyz()
        valid = np.isfinite(xyz[..., 2])
        if not valid.any():
            raise NoDataError("the depth frame has no valid pixel")
        return xyz[valid], valid, xyz[::4, ::4][valid[::4, ::4]]
    if points is None:
        raise UsageError("detect_gaps needs a depth frame or a point cloud")
    pts = np.asarray(points, np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 3:
        raise NoDataError("the point cloud has fewer than 3 finite points")
    return pts, None, pts[::16]


def cloud_roi(points: np.ndarray, heights: np.ndarray, normal: np.ndarray, config: GapConfig) -> np.ndarray:
    """(N,) bool for a bare cloud: the points whose plane coordinates fall inside the convex hull of the largest
    DBSCAN cluster (4 mm voxels) standing ``object_min_height_m`` above the support plane; all when none does."""
    above = heights > config.object_min_height_m
    cent, inv = voxel_index(points[above], 0.004)
    lab = cluster_points(cent, "dbscan", eps=0.0065, min_points=3)
    if not (lab >= 0).any():
        return np.ones(len(points), bool)
    best = np.bincount(lab[lab >= 0]).argmax()
    obj = points[above][lab[inv] == best]
    ax = plane_axes(normal)
    return in_hull_2d(points @ ax.T, obj @ ax.T)


def object_roi(points: np.ndarray, heights: np.ndarray, normal: np.ndarray, valid: np.ndarray | None,
               config: GapConfig) -> np.ndarray:
    """(N,) bool: the object's points. The paper's passthrough box when ``config.roi_camera_m`` is set, else
    ``auto_roi`` on the height image (all points when nothing stands above the plane), ``cloud_roi`` without one."""
    if config.roi_camera_m is not None:
        return passthrough(points, config.roi_camera_m)
    if valid is None:
        return cloud_roi(points, heights, normal, config)
    himg = np.full(valid.shape, np.nan, np.float32)
    himg[valid] = heights
    roi = auto_roi(himg, config)[valid]
    if not roi.any():  # nothing stands above the dominant plane: the object fills the view
        return np.ones(len(points), bool)
    return roi


def remove_outliers(points: np.ndarray, idx: np.ndarray, config: GapConfig
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, GapConfig]:
    """Statistical outlier removal on the voxel centroids of ``points[idx]`` (one vote per voxel keeps the kNN
    cheap), mapped back to the points. Beyond ``max_voxels`` voxels the voxel grows to bring them to about that
    many. Returns (kept indices into ``points``, their voxel (n,), voxel centroids (V, 3), kept voxels (V,) bool,
    ``config`` with the voxel used and ``eps_m`` scaled by as much)."""
    cent, inv = voxel_index(points[idx], config.voxel_m)
    if len(cent) > config.max_voxels:
        scale = math.sqrt(len(cent) / config.max_voxels)  # voxels of a surface fall with the voxel's area
        config = replace(config, voxel_m=config.voxel_m * scale, eps_m=config.eps_m * scale)
        cent, inv = voxel_index(points[idx], config.voxel_m)
    keep_vox = statistical_inliers(cent, config.outlier_neighbors, config.outlier_std_ratio)
    return idx[keep_vox[inv]], inv[keep_vox[inv]], cent, keep_vox, config


def surface_and_threshold(h: np.ndarray, ab: np.ndarray, config: GapConfig) -> tuple[float, float]:
    """(surface level, gap threshold) in heights above the support plane (m) of the kept points ``h`` (n,) with
    plane coordinates ``ab`` (n, 2). "surface": the level of the rim band (of all points when the band holds 50
    or fewer), threshold ``min_depth_m`` below it; "otsu" (paper): Otsu's split, surface = median above it."""
    if config.threshold == "surface":
        band = rim_band(ab)
        surface = surface_level(h[band], min_share=0.25) if band.sum() > 50 else surface_level(h)
        return surface, surface - config.min_depth_m
    split = otsu_height(h)
    return float(np.median(h[h > split])), split


def gap_voxels(h: np.ndarray, inside: np.ndarray, inv: np.ndarray, keep_vox: np.ndarray, thr: float
               ) -> np.ndarray:
    """Indices of the voxels that are gap candidates: mean height below ``thr``, kept by the outlier removal and
    mostly (> 50 % of their points) ``inside`` the top surface's footprint. ``inv`` (n,): each point's voxel."""
    n_vox = len(keep_vox)
    cnt = np.maximum(np.bincount(inv, minlength=n_vox), 1)
    vox_h = np.bincount(inv, weights=h, minlength=n_vox) / cnt
    vox_in = np.bincount(inv, weights=inside, minlength=n_vox) / cnt > 0.5
    return np.flatnonzero((vox_h < thr) & keep_vox & vox_in)


def cluster_footprint(ab: np.ndarray, config: GapConfig) -> np.ndarray:
    """Labels (M,) for points with plane coordinates ``ab`` (M, 2): their ``voxel_m`` footprint cells are
    clustered once each (walls stack many voxels on one cell), every point takes its cell's label."""
    ij = np.floor(ab / config.voxel_m).astype(np.int64).reshape(-1, 2)
    rel = ij - (ij.min(0) if len(ij) else 0)
    key = rel[:, 0] * (int(rel[:, 1].max()) + 1 if len(rel) else 1) + rel[:, 1]  # 1-D keys: a fast unique
    _, first, cell_of = np.unique(key, return_index=True, return_inverse=True)
    cells = ij[first]
    cell_labels = cluster_points((cells + 0.5) * config.voxel_m, config.clusterer, config.eps_m,
                                 max(2, config.min_points // 2), config.min_cluster_size)
    return cell_labels[cell_of.ravel()]


def cluster_voxels(cent: np.ndarray, normal: np.ndarray, config: GapConfig) -> np.ndarray:
    """Cluster labels (M,) of the gap voxel centroids ``cent`` (M, 3): in the plane (``cluster_footprint``, ours)
    or in 3-D (the paper); -1 = noise."""
    if config.cluster_space == "plane":
        return cluster_footprint(cent @ plane_axes(normal).T, config)
    return cluster_points(cent, config.clusterer, config.eps_m, config.min_points, config.min_cluster_size)


def point_labels(vox_labels: np.ndarray, gap_vox: np.ndarray, inv: np.ndarray, n_vox: int, low: np.ndarray
                 ) -> np.ndarray:
    """(n,) cluster label of each kept point: its voxel's (``vox_labels`` for the voxels ``gap_vox``), -1 for
    points in other voxels or not ``low`` themselves."""
    vox_label = np.full(n_vox, -1, np.int64)
    vox_label[gap_vox] = vox_labels
    out = vox_label[inv]
    out[~low] = -1
    return out


@dataclass(frozen=True)
class Openings:
    """Connected image regions of the pixels whose rays pass more than ``margin_m`` below the surface
    (``labels`` (H, W) int32, 0 = none), for the opening test of ``footprint_volume``; ``K`` their camera."""

    labels: np.ndarray
    margin_m: float
    K: CameraIntrinsics
    #: (R,) per region label: an upper bound of the raster area (m^2) its opening can take, grown edge included;
    #: None until ``bound_openings`` has run.
    area_bound_m2: np.ndarray | None = None

    def volume_bound_cm3(self, regions: np.ndarray, depth_m: float) -> float:
        """An upper bound of the footprint volume of a gap seen through ``regions`` whose floor lies at most
        ``depth_m`` below the surface (inf without bounds): no raster needed to drop a small cluster."""
        if self.area_bound_m2 is None:
            return math.inf
        regions = regions[(regions > 0) & (regions < len(self.area_bound_m2))]
        return float(self.area_bound_m2[regions].sum()) * max(depth_m, 0.0) * 1e6


def bound_openings(op: Openings, normal: np.ndarray, d: float, surface: float, cell: float) -> Openings:
    """``op`` with ``area_bound_m2``: per opening pixel, its footprint on the surface-level plane (the image square
    through the camera: a parallelogram of sides |dp/du|, |dp/dv|) dilated by a raster cell's half diagonal (a cell
    counts when its centre falls in it), plus the far-edge growth of ``_grow_far_edge`` (at most ``margin_m`` x the
    horizontal over vertical distance to the camera, plus a cell, times the pixel's width), summed per region."""
    v, u = np.nonzero(op.labels)
    n_reg = int(op.labels.max()) + 1
    if len(v) == 0:
        return replace(op, area_bound_m2=np.zeros(n_reg))
    K = op.K
    r = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(len(u))], 1)
    nr = r @ normal
    c = surface - d  # the surface plane: n . p = c
    with np.errstate(divide="ignore", invalid="ignore"):
        p = (c / nr)[:, None] * r
        side = [np.linalg.norm(c * (e[None] * nr[:, None] - r * (normal @ e)) / (nr**2)[:, None], axis=1) / f
                for e, f in ((np.array([1.0, 0.0, 0.0]), K.fx), (np.array([0.0, 1.0, 0.0]), K.fy))]
    L1, L2 = side
    hr = cell / math.sqrt(2)
    area = L1 * L2 + 2 * (L1 + L2) * hr + math.pi * hr * hr
    horiz = np.linalg.norm(p - np.outer(p @ normal, normal), axis=1)
    grow = op.margin_m * horiz / max(abs(d - surface), 1e-6) + 2 * cell
    per_px = 1.1 * area + grow * (L1 + L2 + cell)  # 10 %: the footprint is a perspective quad, not a parallelogram
    per_px = np.where(np.isfinite(per_px), per_px, np.inf)
    return replace(op, area_bound_m2=np.bincount(op.labels[v, u], weights=per_px, minlength=n_reg))


def below_surface(heights: np.ndarray, valid: np.ndarray, roi: np.ndarray, h_rest: np.ndarray, surface: float,
                  K: CameraIntrinsics) -> Openings:
    """The ``Openings`` of a depth frame: points of the ROI more than 3 noise sigmas (the robust spread of the
    non-gap heights ``h_rest`` about the surface; at least 0.6 mm) below the surface, closed over pixels without
    depth only (edge dropouts), never over measured surface pixels. ``heights`` (N,) of the valid pixels."""
    noise = 1.4826 * float(np.median(np.abs(h_rest - surface))) if len(h_rest) else 0.0
    margin = max(0.0006, 3 * noise)
    below = np.zeros(valid.shape, np.uint8)
    below[valid] = (heights < surface - margin) & roi
    below |= cv2.morphologyEx(below, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) & ~valid
    _, labels = cv2.connectedComponents(below, connectivity=8)
    return Openings(labels, margin, K)


def measure_gap(P: np.ndarray, normal: np.ndarray, d: float, surface: float, config: GapConfig,
                pix: np.ndarray | None = None, openings: Openings | None = None) -> Gap | None:
    """One cluster's points ``P`` (M, 3) as a ``Gap`` (None under ``min_volume_cm3``). With a depth frame:
    ``pix`` (M, 2) their pixels (v, u) and the frame's ``openings``; the gap's mask is its pixels, its opening the
    below-surface regions they touch. Bounds cover the points and the opening at surface level (hull: the points
    lifted to it)."""
    mask = opening = None
    if openings is not None and pix is not None:
        regions = np.unique(openings.labels[pix[:, 0], pix[:, 1]])
        if config.volume == "footprint" and openings.volume_bound_cm3(
                regions, surface - float((P @ normal).min() + d)) < config.min_volume_cm3:
            return None  # cannot reach the volume floor: not worth a raster
        mask = np.zeros(openings.labels.shape, bool)
        mask[pix[:, 0], pix[:, 1]] = True
        if config.volume == "footprint":
            opening = np.isin(openings.labels, regions[regions > 0])
    if config.volume == "hull":
        vol = hull_volume(P, normal, d, surface)
        rim = P + np.outer(surface - (P @ normal + d), normal)
        area = 0.0
    elif openings is not None:
        vol, area, rim = footprint_volume(P, normal, d, surface, config, opening, openings.K, openings.margin_m)
    else:
        vol, area, rim = footprint_volume(P, normal, d, surface, config)
    if vol * 1e6 < config.min_volume_cm3:
        return None
    allp = np.concatenate([P, rim]) if len(rim) else P
    lo, hi = allp.min(0), allp.max(0)
    depth = float(surface - (P @ normal + d).min())
    return Gap((lo + hi) / 2, np.stack([lo, hi]), vol * 1e6, area * 1e6, depth * 1000, len(P), mask)


def measure_gaps(P: np.ndarray, labels: np.ndarray, normal: np.ndarray, d: float, surface: float,
                 config: GapConfig, pix: np.ndarray | None = None, openings: Openings | None = None) -> Gaps:
    """Every cluster of at least ``min_points`` points (``labels`` (n,) of ``P`` (n, 3)) measured, the small
    ones dropped, largest volume first."""
    gaps: list[Gap] = []
    for k in np.unique(labels[labels >= 0]):
        sel = labels == k
        if sel.sum() < config.min_points:
            continue
        g = measure_gap(P[sel], normal, d, surface, config, None if pix is None else pix[sel], openings)
        if g is not None:
            gaps.append(g)
    gaps.sort(key=lambda g: -g.volume_cm3)
    return Gaps.from_records(gaps, None if openings is None else openings.labels.shape)


class _Laps:
    """Step timings in ms: ``lap(name)`` books the time since the previous lap."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        self.ms[name] = (time.perf_counter() - self.t0) * 1000 - sum(self.ms.values())

    def done(self) -> dict[str, float]:
        self.ms["total"] = (time.perf_counter() - self.t0) * 1000
        return {k: round(v, 2) for k, v in self.ms.items()}


# --- pipeline -----------------------------------------------------------------------------------------------------

def detect_gaps(frame: RGBDFrame | None = None, points: np.ndarray | None = None,
                config: GapConfig | None = None) -> GapResult:
    """Gaps (and, with ``config.recesses``, containers' interiors) in an organised depth frame (``frame``) or an
    unorganised camera-frame cloud (``points`` (N, 3) m). A frame with more than ``config.max_points`` valid
    pixels is read at a pixel stride (``decimate_frame``); masks come back at its full size."""
    config = config or GapConfig()
    if frame is not None and frame.depth_m is not None:
        small, k = decimate_frame(frame, config.max_points)
        if k > 1:
            res = _detect_gaps(small, None, config)
            valid = np.isfinite(frame.depth_m)
            res.gaps = upsample_gaps(res.gaps, k, valid)
            res.recesses = [replace(r, mask=upsample_mask(r.mask, k, valid)) for r in res.recesses]
            return res
    return _detect_gaps(frame, points, config)


def _detect_gaps(frame: RGBDFrame | None, points: np.ndarray | None, config: GapConfig) -> GapResult:
    laps = _Laps()
    pts, valid, sample = gap_cloud(frame, points)
    normal, d = support_plane(sample, config)
    laps.lap("plane")
    heights = pts @ normal + d
    roi = object_roi(pts, heights, normal, valid, config)
    idx = np.flatnonzero(roi)
    if len(idx) < 10:
        raise NoDataError("nothing in the region of interest (no object above the support plane)")
    laps.lap("roi")
    idx, inv, cent, keep_vox, config = remove_outliers(pts, idx, config)
    laps.lap("outliers")
    h = heights[idx]
    ab = pts[idx] @ plane_axes(normal).T  # plane coordinates of the kept points (rim band, top footprint)
    surface, thr = surface_and_threshold(h, ab, config)
    # Gap candidates must lie over the object's top surface in the plane (its visible outer walls do not).
    inside = top_footprint(ab, np.abs(h - surface) < config.min_depth_m)
    low = (h < thr) & inside
    gap_vox = gap_voxels(h, inside, inv, keep_vox, thr)
    labels = point_labels(cluster_voxels(cent[gap_vox], normal, config), gap_vox, inv, len(cent), low)
    laps.lap("threshold_cluster")
    pix = openings = None
    if frame is not None and valid is not None:
        openings = below_surface(heights, valid, roi, h[~low], surface, frame.intrinsics)
        openings = bound_openings(openings, normal, d, surface, config.raster_m)
        pix = np.argwhere(valid)[idx]  # (n, 2) v, u
        labels = merge_by_opening(labels, openings.labels[pix[:, 0], pix[:, 1]])
    gaps = measure_gaps(pts[idx], labels, normal, d, surface, config, pix, openings)
    laps.lap("volumes")
    recesses: list[Recess] = []
    if config.recesses:
        recesses = find_recesses(pts, heights, normal, d, config, valid, None if frame is None else frame.intrinsics)
        laps.lap("recesses")
    return GapResult(gaps, surface, thr, normal, d, int(len(idx)), laps.done(), recesses)


# --- bounded cost: pixel stride -----------------------------------------------------------------------------------

def decimate_frame(frame: RGBDFrame, max_points: int) -> tuple[RGBDFrame, int]:
    """(frame, 1) when it has at most ``max_points`` valid pixels, else (every k-th pixel in both directions with
    the intrinsics of that grid, k): the smallest stride that brings it under. Pixel (u, v) of the result is pixel
    (k u, k v) of ``frame``, the same 3-D point."""
    n = int(np.isfinite(frame.depth_m).sum()) if frame.depth_m is not None else 0
    k = max(1, math.ceil(math.sqrt(n / max(max_points, 1))))
    if k == 1:
        return frame, 1
    K = frame.intrinsics
    Kd = CameraIntrinsics(math.ceil(K.width / k), math.ceil(K.height / k), K.fx / k, K.fy / k, K.cx / k, K.cy / k,
                          K.distortion)
    depth = np.ascontiguousarray(frame.depth_m[::k, ::k])
    return RGBDFrame(Kd, None, depth, frame.T_world_camera, dict(frame.meta), frame.depth_scale), k


def upsample_gaps(gaps: Gaps, k: int, valid: np.ndarray) -> Gaps:
    """``gaps`` found on a stride-``k`` grid with their masks on the full grid: each pixel stands for its k x k
    block, kept where ``valid`` (H, W); ``n_points`` counts those pixels."""
    recs = []
    for g in gaps:
        m = upsample_mask(g.mask, k, valid)
        recs.append(replace(g, mask=m, n_points=int(0 if m is None else m.sum())))
    return Gaps.from_records(recs, valid.shape)


def upsample_mask(mask: np.ndarray | None, k: int, valid: np.ndarray) -> np.ndarray | None:
    """A stride-``k`` mask on the full (H, W) grid of ``valid``: each pixel stands for its k x k block."""
    if mask is None:
        return None
    H, W = valid.shape
    return np.repeat(np.repeat(mask, k, 0), k, 1)[:H, :W] & valid


# --- recesses -----------------------------------------------------------------------------------------------------

def height_raster(ab: np.ndarray, h: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The top surface seen along the support normal: (top (A, B) float64, the highest height per cell, NaN where
    no point falls, with a 2-cell empty pad; its origin ``lo`` (2,) in plane coordinates; each point's cell (N, 2))."""
    lo = ab.min(0) - 2 * cell
    cells = np.floor((ab - lo) / cell).astype(np.int64)
    shape = cells.max(0) + 3
    top = np.full(int(shape[0] * shape[1]), -np.inf)
    np.maximum.at(top, cells[:, 0] * shape[1] + cells[:, 1], h)
    top = top.reshape(int(shape[0]), int(shape[1]))
    top[np.isinf(top)] = np.nan
    return top, lo, cells


def fill_level(top: np.ndarray) -> np.ndarray:
    """(A, B) the level water poured on ``top`` (no NaN) would stand at, drained over the raster's border: for
    each cell the lowest, over paths to the border (4-connected), of the highest cell on the path. Exact: the
    minimax path runs along a minimum spanning tree (SciPy), whose maxima pointer jumping gathers."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, minimum_spanning_tree

    A, B = top.shape
    idx = np.arange(A * B).reshape(A, B)
    w = top - top.min() + 1.0  # the MST drops zero weights
    edges = [(idx[:, :-1], idx[:, 1:], np.maximum(w[:, :-1], w[:, 1:])),
             (idx[:-1], idx[1:], np.maximum(w[:-1], w[1:]))]
    border = np.zeros((A, B), bool)
    border[[0, -1]] = border[:, [0, -1]] = True
    root = A * B  # a virtual node outside the raster, joined to every border cell
    edges.append((idx[border], np.full(border.sum(), root), w[border]))
    i, j, ww = (np.concatenate([e[k].ravel() for e in edges]) for k in range(3))
    mst = minimum_spanning_tree(coo_matrix((ww, (i, j)), shape=(root + 1, root + 1)))
    mst = mst + mst.T
    order, pred = breadth_first_order(mst, root, directed=False)
    up = np.where(pred < 0, root, pred)
    level = np.zeros(root + 1)
    level[order[1:]] = np.asarray(mst[order[1:], up[order[1:]]]).ravel()  # the edge to the parent
    level[root] = 0.0
    anc = up.copy()
    for _ in range(int(np.ceil(np.log2(root + 2))) + 1):
        level = np.maximum(level, level[anc])
        anc = anc[anc]
    return level[:-1].reshape(A, B) + top.min() - 1.0


def recess_cell(points: np.ndarray, K: CameraIntrinsics | None, config: GapConfig) -> float:
    """The recess height map's cell: ``recess_cell_m``, or two pixel footprints at the median range when larger
    (no empty cells between the pixels of a plain surface)."""
    if K is None or len(points) == 0:
        return config.recess_cell_m
    return max(config.recess_cell_m, 2 * float(np.median(points[:, 2])) / min(K.fx, K.fy))


def closed_top(top: np.ndarray) -> np.ndarray:
    """``top`` with each cell no point fell in given the height of the nearest cell seen (SciPy's distance
    transform), as the footprint volume fills unseen floor: a wall that leaves the view or a shadow does not
    become a hole the water drains through, nor a wall of its own."""
    unseen = np.isnan(top)
    if not unseen.any() or unseen.all():
        return np.nan_to_num(top, nan=0.0)
    _, (ia, ib) = ndimage.distance_transform_edt(unseen, return_indices=True)
    return top[ia, ib]


def recess_floor(pts: np.ndarray, h: np.ndarray, config: GapConfig) -> tuple[np.ndarray, float] | None:
    """The floor plane (n toward the camera, d) of a recess from its points ``pts`` (M, 3) with support heights
    ``h``: RANSAC on those within 3 mm of its lowest level (2nd percentile), the support plane's own test; None
    with fewer than 10 such points."""
    low = pts[h <= np.percentile(h, 2) + 0.003]
    if len(low) < 10:
        return None
    plane = fit_plane(low, threshold=config.plane_threshold_m, iterations=300, max_points=15000)
    return plane.normal, float(plane.d)


def recess_sample(valid: np.ndarray | None, n: int, cell: float, footprint: float) -> np.ndarray:
    """Indices of the points the recess height map is built from: every k-th pixel in both directions, k the
    most that leaves two pixels per cell (all points of a bare cloud)."""
    k = max(1, int(cell / (2 * footprint))) if valid is not None and footprint > 0 else 1
    if k == 1:
        return np.arange(n)
    grid = np.zeros(valid.shape, bool)
    grid[::k, ::k] = True
    return np.flatnonzero(grid[valid])


def find_recesses(pts: np.ndarray, heights: np.ndarray, normal: np.ndarray, d: float, config: GapConfig,
                  valid: np.ndarray | None = None, K: CameraIntrinsics | None = None) -> list[Recess]:
    """Containers' interiors in a cloud ``pts`` (N, 3) camera frame with support heights ``heights`` (N,): the
    basins of the top surface seen along the support normal (``fill_level``: where water would stand), at least
    ``recess_min_depth_m`` deep. Each basin's outline is its convex hull within the cells the water cannot leave
    below the basin's level (objects standing in it and leaning on its rim are inside), its rim the level, its
    floor a plane fitted to its lowest points. ``valid`` (H, W): the pixels of ``pts``, for the masks."""
    if len(pts) < 10:
        return []
    ax = plane_axes(normal)
    cell = recess_cell(pts, K, config)
    fp = 0.0 if K is None else float(np.median(pts[::97, 2])) / min(K.fx, K.fy)
    sub = recess_sample(valid, len(pts), cell, fp)
    P, hs = pts[sub], heights[sub]
    top, lo, cells = height_raster(P @ ax.T, hs, cell)
    top_c = closed_top(top)
    level = fill_level(top_c)
    n_comp, comp = cv2.connectedComponents((level - top_c > config.recess_min_depth_m).astype(np.uint8), 8)
    flat_cell = cells[:, 0] * top.shape[1] + cells[:, 1]
    all_cells = None
    out = []
    min_cells = config.recess_min_volume_cm3 * 1e-6 / (cell * cell * max(float(np.ptp(top_c)), 1e-6))
    for k, sl in enumerate(ndimage.find_objects(comp), start=1):
        if sl is None:
            continue
        basin = comp[sl] == k
        # No basin smaller than this can hold the minimum volume, however deep: skip it unmeasured.
        if basin.sum() < max(min_cells, 10):
            continue
        lev = float(np.median(level[sl][basin]))
        ij = np.argwhere(basin) + [sl[0].start, sl[1].start]
        hull = np.zeros(top.shape[::-1], np.uint8)  # (x, y) = (a, b)
        cv2.fillConvexPoly(hull, cv2.convexHull(ij.astype(np.int32)), 1)
        outline = hull.T.astype(bool) & (level >= lev - 1e-9)
        r = measure_recess(outline, lev, top_c, lo, cell, P, hs, flat_cell, normal, d, ax, config)
        if r is None:
            continue
        if valid is not None:
            if all_cells is None:  # every pixel's cell, for the masks
                c = np.floor((pts @ ax.T - lo) / cell).astype(np.int64)
                all_cells = np.clip(c[:, 0], 0, top.shape[0] - 1) * top.shape[1] + np.clip(c[:, 1], 0,
                                                                                         top.shape[1] - 1)
            mask = np.zeros(valid.shape, bool)
            mask[valid] = outline.ravel()[all_cells]
            r = replace(r, mask=mask)
        out.append(r)
    return sorted(out, key=lambda r: -r.volume_cm3)


def measure_recess(outline: np.ndarray, lev: float, top: np.ndarray, lo: np.ndarray, cell: float, pts: np.ndarray,
                   heights: np.ndarray, flat_cell: np.ndarray, normal: np.ndarray, d: float, ax: np.ndarray,
                   config: GapConfig) -> Recess | None:
    """One basin's ``Recess`` (None when shallower than ``recess_min_depth_m`` or smaller than
    ``recess_min_volume_cm3``): ``outline`` (A, B) its cells, ``lev`` the water level (support heights)."""
    inside = outline.ravel()[flat_cell]
    if inside.sum() < 10:
        return None
    floor = recess_floor(pts[inside], heights[inside], config)
    if floor is None:
        return None
    fn, fd = floor
    ia, ib = np.nonzero(outline)
    origin = -d * normal
    base = origin + np.outer(lo[0] + (ia + 0.5) * cell, ax[0]) + np.outer(lo[1] + (ib + 0.5) * cell, ax[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        floor_h = -(base @ fn + fd) / float(fn @ normal)  # the floor plane along the support normal, per cell
    rim = lev - float(np.median(floor_h))
    vol = float(np.clip(lev - floor_h, 0, None).sum()) * cell * cell
    free = float(np.clip(lev - np.maximum(top[ia, ib], floor_h), 0, None).sum()) * cell * cell
    if rim < config.recess_min_depth_m or vol * 1e6 < config.recess_min_volume_cm3:
        return None
    contours, _ = cv2.findContours(outline.T.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    poly = cv2.approxPolyDP(max(contours, key=cv2.contourArea), 1.0, True).reshape(-1, 2)  # (a, b) cells
    ring = (origin + np.outer(lo[0] + (poly[:, 0] + 0.5) * cell, ax[0])
            + np.outer(lo[1] + (poly[:, 1] + 0.5) * cell, ax[1]) + lev * normal)
    return Recess(ring, rim * 1000, fn, fd, vol * 1e6, free * 1e6, float(outline.sum()) * cell * cell * 1e6)
