"""Pixel -> 3-D for the monocular top camera: the HDD paper's k-nearest-neighbour regression from the RGB-D
camera's cloud projected into the monocular image, and exact back-projection when depth is registered to the image.

Improvement over the paper (``zbuffer=True``): before fitting, cloud points that are hidden from the monocular
camera (they project onto pixels where another point is nearer, e.g. a wall seen by the 45-degree camera behind a
rim seen from above) are dropped, so the regressor does not average front and back surfaces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import NoDataError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points, transform_points


@dataclass(frozen=True)
class PixelMapConfig:
    k: int = 4                      # neighbours (paper: a kNN regressor; k not given)
    zbuffer: bool = True            # drop points hidden from the monocular camera
    zbuffer_tol_m: float = 0.002    # a point more than this behind its 3x3 neighbourhood's nearest is hidden
    max_gap_px: float = 4.0         # farther than this from any fitted pixel -> no answer (NaN)


@dataclass
class PixelTo3D:
    """``map(uv)`` -> (N, 3) world points (NaN where unknown) for (N, 2) pixel coordinates of the monocular
    camera. ``method`` is "knn" (fitted regressor) or "exact" (registered depth)."""

    method: str
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray
    n_points: int
    _knn: object | None = field(default=None, repr=False)
    _nn: object | None = field(default=None, repr=False)
    _xyz: np.ndarray | None = field(default=None, repr=False)
    max_gap_px: float = 4.0

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if self.method == "exact":
            assert self._xyz is not None
            K = self.intrinsics
            iu = np.clip(np.round(uv[:, 0]).astype(int), 0, K.width - 1)
            iv = np.clip(np.round(uv[:, 1]).astype(int), 0, K.height - 1)
            p = self._xyz[iv, iu]
            return transform_points(self.T_world_camera, p)
        out = self._knn.predict(uv)  # type: ignore[union-attr]
        dist, _ = self._nn.kneighbors(uv, n_neighbors=1)  # type: ignore[union-attr]
        out[dist[:, 0] > self.max_gap_px] = np.nan
        return out


def visible_points(points_world: np.ndarray, K: CameraIntrinsics, T_world_camera: np.ndarray,
                   tol_m: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Project points into the camera; keep those in the image and not hidden behind a nearer point within a
    3x3 pixel neighbourhood. Returns (uv (M, 2), indices into ``points_world``)."""
    uv, z = project_points(transform_points(np.linalg.inv(T_world_camera), points_world), K)
    ok = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < K.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < K.height - 0.5)
    idx = np.flatnonzero(ok)
    iu, iv = np.round(uv[idx, 0]).astype(int), np.round(uv[idx, 1]).astype(int)
    zmin = np.full(K.shape, np.inf)
    np.minimum.at(zmin, (iv, iu), z[idx])
    zmin = ndimage.minimum_filter(zmin, size=3, mode="nearest")
    front = z[idx] <= zmin[iv, iu] + tol_m
    return uv[idx[front]], idx[front]


def fit_pixel_map(points_world: np.ndarray, K: CameraIntrinsics, T_world_camera: np.ndarray,
                  config: PixelMapConfig | None = None) -> PixelTo3D:
    """The paper's mapping: fit a kNN regressor (scikit-learn) from monocular pixels to the world points of the
    RGB-D cloud that project there. ``points_world`` (N, 3) metres."""
    from sklearn.neighbors import KNeighborsRegressor, NearestNeighbors

    config = config or PixelMapConfig()
    P = np.asarray(points_world, np.float64)
    P = P[np.all(np.isfinite(P), axis=1)]
    if config.zbuffer:
        uv, keep = visible_points(P, K, T_world_camera, config.zbuffer_tol_m)
    else:
        uv, keep = visible_points(P, K, T_world_camera, np.inf)
    if len(keep) < config.k:
        raise NoDataError("the RGB-D cloud does not project into the monocular image (check both cameras' poses)")
    knn = KNeighborsRegressor(n_neighbors=config.k, weights="distance").fit(uv, P[keep])
    nn = NearestNeighbors(n_neighbors=1).fit(uv)
    return PixelTo3D("knn", K, np.asarray(T_world_camera, float), len(keep), knn, nn, max_gap_px=config.max_gap_px)


def exact_pixel_map(frame: RGBDFrame) -> PixelTo3D:
    """Depth registered to the image: back-projection, no regression."""
    if not frame.has_depth or frame.T_world_camera is None:
        raise NoDataError("exact pixel mapping needs a depth frame with T_world_camera")
    return PixelTo3D("exact", frame.intrinsics, frame.T_world_camera, int(frame.valid_depth().sum()),
                     _xyz=frame.xyz())


def mapping_error_mm(mapping: PixelTo3D, depth_gt_m: np.ndarray, mask: np.ndarray | None = None,
                     n: int = 20000, seed: int = 0) -> dict[str, float]:
    """Error of ``mapping`` against the monocular camera's exact depth at up to ``n`` random pixels of ``mask``
    (default: every pixel with depth): mean / median / p95 in mm, and the fraction of pixels it answered."""
    from cellsight.core.geometry import backproject_depth

    K = mapping.intrinsics
    ok = np.isfinite(depth_gt_m) & (depth_gt_m > 0)
    if mask is not None:
        ok &= mask
    vv, uu = np.nonzero(ok)
    if len(vv) == 0:
        raise NoDataError("no pixel to evaluate the mapping on")
    pick = np.random.default_rng(seed).choice(len(vv), min(n, len(vv)), replace=False)
    vv, uu = vv[pick], uu[pick]
    gt = transform_points(mapping.T_world_camera, backproject_depth(depth_gt_m, K)[vv, uu])
    est = mapping(np.stack([uu, vv], 1).astype(float))
    answered = np.all(np.isfinite(est), axis=1)
    e = np.linalg.norm(est[answered] - gt[answered], axis=1) * 1000
    if len(e) == 0:
        return {"mean_mm": float("nan"), "median_mm": float("nan"), "p95_mm": float("nan"), "coverage": 0.0}
    return {"mean_mm": round(float(e.mean()), 3), "median_mm": round(float(np.median(e)), 3),
            "p95_mm": round(float(np.percentile(e, 95)), 3), "coverage": round(float(answered.mean()), 4)}
