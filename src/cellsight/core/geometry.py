"""Camera geometry on NumPy arrays: back-projection, projection, planes and PCA boxes.

Conventions: OpenCV camera frame (x right, y down, z forward), pixel (u, v) centres at integer coordinates,
depth is z-depth in metres (float32, NaN = no measurement).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError, NoDataError


def _pixel_rays(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ray coordinates x = X/Z, y = Y/Z of every pixel: (W,) and (H,) for a pinhole camera, (H, W) each
    when ``K`` has lens distortion (the pixel grid undistorted with OpenCV's model)."""
    if K.distorted:
        return _distorted_rays(K)
    u = (np.arange(K.width, dtype=np.float32) - np.float32(K.cx)) / np.float32(K.fx)
    v = (np.arange(K.height, dtype=np.float32) - np.float32(K.cy)) / np.float32(K.fy)
    return u, v


@lru_cache(maxsize=4)
def _distorted_rays(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    uu, vv = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    xy = undistort_pixels(np.column_stack([uu.ravel(), vv.ravel()]), K)
    x, y = (c.reshape(K.height, K.width).astype(np.float32) for c in xy.T)
    x.flags.writeable = y.flags.writeable = False
    return x, y


def undistort_pixels(uv: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) float64 normalised image coordinates (X/Z, Y/Z), lens distortion removed (OpenCV's
    model, iterated to 1e-9); without distortion simply ((u - cx) / fx, (v - cy) / fy)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if not K.distorted or len(uv) == 0:
        return np.column_stack([(uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy])
    # OpenCV's default is 5 fixed iterations, visibly short of convergence toward the corners: iterate to 1e-9.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2), K.matrix, np.asarray(K.distortion, np.float64), None, None,
                              None, crit)
    return out.reshape(-1, 2)


def backproject_pixels(uv: np.ndarray, z: np.ndarray | float, K: CameraIntrinsics) -> np.ndarray:
    """(N, 2) pixels with depth ``z`` (metres along the optical axis, scalar or (N,)) -> (N, 3) camera-frame
    points; honours lens distortion. The inverse of ``project_points``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    z = np.broadcast_to(np.asarray(z, dtype=np.float64), (len(uv),))
    if not K.distorted:
        return np.column_stack([(uv[:, 0] - K.cx) * z / K.fx, (uv[:, 1] - K.cy) * z / K.fy, z])
    xy = undistort_pixels(uv, K)
    return np.column_stack([xy[:, 0] * z, xy[:, 1] * z, z])


def backproject_depth(depth_m: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """XYZ map (H, W, 3) float32 in the camera frame; NaN where depth is NaN or <= 0."""
    if depth_m.shape != K.shape:
        raise InputError(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but the camera is {K.width}x{K.height}")
    z = np.where(depth_m > 0, depth_m, np.nan).astype(np.float32)
    u, v = _pixel_rays(K)
    if u.ndim == 2:  # distorted: one ray per pixel
        return np.stack([z * u, z * v, z], axis=-1)
    return np.stack([z * u[None, :], z * v[:, None], z], axis=-1)


def depth_to_points(depth_m: np.ndarray, K: CameraIntrinsics, mask: np.ndarray | None = None) -> np.ndarray:
    """Valid pixels (optionally within ``mask``) as (N, 3) float32 points in the camera frame."""
    xyz = backproject_depth(depth_m, K)
    valid = np.isfinite(xyz[..., 2])
    if mask is not None:
        valid &= mask.astype(bool)
    return xyz[valid]


def xyz_map(depth_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) float32 camera-frame XYZ (metres, OpenCV frame) aligned with the image pixels.

    Invalid depth (NaN or <= 0) gives (0, 0, 0); a real point always has Z > 0, so ``xyz[..., 2] > 0`` is the
    validity mask.
    """
    xyz = backproject_depth(depth_m, intrinsics)
    return np.nan_to_num(xyz, nan=0.0, posinf=0.0, neginf=0.0)


def project_points(points: np.ndarray, K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points: returns uv (N, 2) float64 pixels and z (N,); z <= 0 gives NaN uv.

    Lens distortion in ``K`` is applied with OpenCV's model (``cv2.projectPoints``)."""
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    z = P[:, 2]
    if K.distorted and len(P):
        front = z > 0
        uv = np.full((len(P), 2), np.nan)
        if front.any():
            img, _ = cv2.projectPoints(P[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K.matrix,
                                       np.asarray(K.distortion, np.float64))
            uv[front] = img.reshape(-1, 2)
        return uv, z
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K.fx * P[:, 0] / z + K.cx, K.fy * P[:, 1] / z + K.cy], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


#: From this many points on, affine maps run in OpenCV (``cv2.transform``, double precision, one pass, no BLAS
#: threads): NumPy's (N, 3) @ (3, 3) goes through multi-threaded BLAS, 5-10x slower for N ~ 1e5 on a busy 2-core
#: machine. Both agree to an ulp.
_CV_AFFINE_MIN_POINTS = 4096


def affine_points(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (N, k) float64 ``points @ M[:, :3].T + M[:, 3]`` for a (k, 4) matrix, k in 1..4 (e.g. a
    rigid transform's top rows, or stacked plane equations ``[n, d]`` giving signed distances)."""
    P = np.asarray(points, dtype=np.float64)
    M = np.asarray(M, dtype=np.float64)
    if P.ndim != 2 or len(P) < _CV_AFFINE_MIN_POINTS:
        return P @ M[:, :3].T + M[:, 3]
    out = cv2.transform(np.ascontiguousarray(P).reshape(-1, 1, 3), M)
    return out.reshape(len(P), len(M))


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a."""
    P = np.asarray(points_b, dtype=float)
    if P.ndim == 2 and P.shape[1] == 3:
        return affine_points(P, np.asarray(T_a_b, dtype=np.float64)[:3])
    return P @ T_a_b[:3, :3].T + T_a_b[:3, 3]


@dataclass(frozen=True)
class Plane:
    """Plane n . p + d = 0 with unit normal ``normal``; ``inliers`` indexes the points that support it."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray
    rms: float

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points to the plane, positive on the normal's side."""
        P = np.asarray(points, dtype=float)
        if P.ndim == 2 and P.shape[1] == 3:
            return _plane_distance(P, self.normal, self.d)
        return P @ self.normal + self.d


def _plane_distance(P: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Signed distances (N,) of (N, 3) float64 points to the plane n . p + d = 0."""
    return affine_points(P, np.append(n, d)[None])[:, 0]


def _ransac_scores(sub: np.ndarray, nrm: np.ndarray, d_h: np.ndarray, threshold: float) -> np.ndarray:
    """Inlier count of each hypothesis plane ``nrm[k] . p + d_h[k] = 0`` among the (M, 3) points ``sub``.

    Element-wise on (64, M) blocks (bounded memory, rows contiguous): a (M, 3) @ (3, K) product goes through
    multi-threaded BLAS, which on a busy 2-core machine costs more than the arithmetic."""
    subT = np.ascontiguousarray(sub.T)
    scores = np.zeros(len(nrm), np.int64)
    for start in range(0, len(nrm), 64):
        nc, dc = nrm[start:start + 64], d_h[start:start + 64]
        dist = nc[:, 0:1] * subT[0]
        dist += nc[:, 1:2] * subT[1]
        dist += nc[:, 2:3] * subT[2]
        dist += dc[:, None]
        scores[start:start + 64] = np.count_nonzero(np.abs(dist, out=dist) <= threshold, axis=1)
    return scores


def fit_plane(
    points: np.ndarray, threshold: float = 0.002, iterations: int = 500, seed: int = 0, refine: bool = True,
    max_points: int | None = 20000,
) -> Plane:
    """RANSAC plane through (N, 3) points, refined by least squares (SVD) on its inliers.

    ``threshold`` is the inlier distance in the points' units. The normal is oriented toward the origin (the camera)
    so that heights above the plane are positive for a camera-frame cloud. Hypotheses are scored on a seeded random
    subset of at most ``max_points`` points; the refinement and the returned inliers use all of them. Deterministic
    for a given seed (Open3D's ``segment_plane`` is multi-threaded and is not, which our tests and benchmarks need).
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(P).all(axis=1)
    if not finite.all():
        P = P[finite]
    if len(P) < 3:
        raise NoDataError(f"plane fit needs at least 3 finite points, got {len(P)}")
    rng = np.random.default_rng(seed)
    sub = P if max_points is None or len(P) <= max_points else P[rng.choice(len(P), max_points, replace=False)]
    tri = sub[rng.integers(0, len(sub), (iterations, 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-12
    if not ok.any():
        raise NoDataError("plane fit: all sampled points are collinear")
    nrm, tri = nrm[ok] / length[ok, None], tri[ok]
    d_h = -np.einsum("ij,ij->i", nrm, tri[:, 0])
    best = int(np.argmax(_ransac_scores(sub, nrm, d_h, threshold)))
    n, d = nrm[best], float(d_h[best])
    dist = _plane_distance(P, n, d)
    idx = np.flatnonzero(np.abs(dist) <= threshold)
    if refine and len(idx) >= 3:
        Q = P[idx]
        c = Q.mean(axis=0)
        X = Q - c
        # The normal is the scatter matrix's eigenvector of least eigenvalue (= the last right singular vector of
        # X, without the (N, 3) U factor an SVD of X computes).
        _, V = np.linalg.eigh(cv2.mulTransposed(X, True))  # X^T X without BLAS threads
        n = V[:, 0]
        d = -float(n @ c)
        dist = _plane_distance(P, n, d)
        idx = np.flatnonzero(np.abs(dist) <= threshold)
    if d < 0:  # origin on the positive side
        n, d, dist = -n, -d, -dist
    rms = float(np.sqrt(np.mean(dist[idx] ** 2))) if len(idx) else float("nan")
    return Plane(n, d, idx, rms)


@dataclass(frozen=True)
class OrientedBox:
    """PCA box of a 2-D pixel set: centre (u, v), ``length`` >= ``width`` in pixels along the major/minor axes,
    ``angle_deg`` of the major axis from the +u axis (image right), in (-90, 90], positive toward +v (down)."""

    center: np.ndarray
    length: float
    width: float
    angle_deg: float
    axis: np.ndarray

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) corners in pixels, counter-clockwise in the image starting at -major -minor."""
        a = self.axis
        b = np.array([-a[1], a[0]])
        hl, hw = self.length / 2, self.width / 2
        return np.array([self.center + sa * hl * a + sb * hw * b for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def pca_oriented_box(mask: np.ndarray) -> OrientedBox:
    """Oriented box of a boolean mask from the covariance of its pixel coordinates.

    The extent along each principal axis is the full span of the pixels (plus one pixel, pixels being unit squares).
    """
    vs, us = np.nonzero(np.asarray(mask, dtype=bool))
    if len(us) == 0:
        raise NoDataError("PCA box of an empty mask")
    pts = np.stack([us, vs], axis=1).astype(float)
    c = pts.mean(axis=0)
    if len(pts) < 2:
        return OrientedBox(c, 1.0, 1.0, 0.0, np.array([1.0, 0.0]))
    evals, evecs = np.linalg.eigh(np.cov((pts - c).T))
    a = evecs[:, 1]
    if a[0] < 0 or (a[0] == 0 and a[1] < 0):
        a = -a
    angle = float(np.degrees(np.arctan2(a[1], a[0])))
    if angle <= -90:
        angle += 180
    b = np.array([-a[1], a[0]])
    pa, pb = (pts - c) @ a, (pts - c) @ b
    mid = c + a * (pa.max() + pa.min()) / 2 + b * (pb.max() + pb.min()) / 2
    return OrientedBox(mid, float(np.ptp(pa) + 1), float(np.ptp(pb) + 1), angle, a)
