"""Grasp points of camshafts from instance masks and depth (the depalletizing paper's post-processing, in 3-D).

Per instance: erosion then opening of the mask; the oriented box from the covariance (PCA) of its pixels gives the
image angle (the paper's). In 3-D, camera frame, with ``up`` the gravity-up direction (from the hand-eye transform
when known, else the camera's -z): the horizontal axis direction ``e`` from the PCA of the points projected on the
horizontal plane, ``w = up x e``. Cross-sections of ``slice_m`` give the axis line: the mid-point of each body slice
across ``w`` (the silhouette of a cylinder is symmetric about its axis whatever the viewing angle; lobe, flange and
tail slices, wider or narrower than the body, are left out), and the axis height from the body points through the
circle of nominal radius ``radius_m`` (median, robust to lobes). The grasp point is the centre of the full
tail-to-head extent on the top of the body: ``axis(s_c) + radius_m * up``. With a known ``part_length_m`` a shaft
whose one end is hidden (image border, occluder) is completed from its visible end.

Covered test: points in a ring around the mask that lie above the shaft's top by ``cover_height_mm`` and over its
footprint (within ``cover_reach_m`` of the axis, horizontally) mean a neighbour rests on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.geometry import pca_oriented_box, project_points


@dataclass(frozen=True)
class GraspConfig:
    """Defaults fit the paper's camshafts (section diameter 42-45 mm) seen from ~0.8 m."""

    erode_mm: float = 2.0  # paper: erosion then opening of the predicted mask
    open_mm: float = 4.0
    radius_m: float = 0.022  # nominal body radius (the magnet lands on the body's top line)
    part_length_m: float | None = None  # known product length: completes shafts with a hidden end
    slice_m: float = 0.02  # cross-section length (lobes are 16 mm wide)
    body_width_tol: float = 0.12  # slices within this share of the median width are body slices
    ring_mm: float = 15.0  # covered test: ring around the mask
    cover_height_mm: float = 15.0  # a point this far above the shaft's top (own flange: +10 mm) is another part
    cover_reach_m: float = 0.034  # body radius + lobe lift + margin; a same-layer neighbour's axis is 75 mm away
    cover_min_points: int = 15
    min_visible_share: float = 0.6  # of the known length, to be pickable
    min_score: float = 0.5
    max_points: int = 6000  # points per instance used for the fits (subsampled with a fixed stride)


@dataclass
class GraspEstimate:
    """One instance. Camera frame (OpenCV), metres. ``axis_camera`` unit vector toward the head end (when the head
    is recognised by its wider flange; else an arbitrary sign); ``top_height_m`` along ``up`` from the camera."""

    center_px: np.ndarray
    angle_deg: float
    grasp_camera_m: np.ndarray
    axis_camera: np.ndarray
    top_height_m: float
    visible_length_m: float
    full_length_m: float
    covered: bool
    head_found: bool
    ok: bool = True
    reason: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _kernel(mm: float, px_per_m: float) -> np.ndarray:
    k = max(1, int(round(mm / 1000 * px_per_m)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def _robust_line(x: np.ndarray, y: np.ndarray, tol: float) -> tuple[float, float]:
    """y ~ a + b x by least squares, refitted once without residuals above ``tol``; a constant if x is short."""
    if len(x) < 3 or np.ptp(x) < 1e-3:
        return float(np.median(y)), 0.0
    b, a = np.polyfit(x, y, 1)
    keep = np.abs(y - (a + b * x)) < tol
    if keep.sum() >= 3 and np.ptp(x[keep]) > 1e-3:
        b, a = np.polyfit(x[keep], y[keep], 1)
    return float(a), float(b)


def up_from_handeye(T_robot_camera: np.ndarray | None) -> np.ndarray:
    """Gravity-up in the camera frame: the robot base's +z seen from the camera, else the camera's -z."""
    if T_robot_camera is None:
        return np.array([0.0, 0.0, -1.0])
    u = np.asarray(T_robot_camera, float)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return u / np.linalg.norm(u)


@dataclass(frozen=True)
class CrossSections:
    """Slices of ``slice_m`` along the axis direction: per point its slice ``b_idx`` (N,), and per slice (ascending
    index, only slices holding points) the extent across the axis ``tmin``/``tmax``, the mean position along it
    ``smid``, ``width = tmax - tmin`` and ``ok`` (at least 5 points)."""

    b_idx: np.ndarray
    tmin: np.ndarray
    tmax: np.ndarray
    smid: np.ndarray
    width: np.ndarray
    ok: np.ndarray


@dataclass(frozen=True)
class AxisLine:
    """The shaft's axis in the camera frame: across ``w`` at ``ta + tb * s`` and along ``u`` at ``ha + hb * s`` for
    the position ``s`` along ``e`` (metres); ``r`` the body radius."""

    e: np.ndarray
    w: np.ndarray
    u: np.ndarray
    ta: float
    tb: float
    ha: float
    hb: float
    r: float

    def top_height(self, sv: float) -> float:
        """Height along ``u`` of the body's top line at ``sv``."""
        return self.ha + self.hb * sv + self.r

    def top(self, sv: float) -> np.ndarray:
        """(3,) camera-frame point on the body's top line at ``sv``."""
        return sv * self.e + (self.ta + self.tb * sv) * self.w + (self.ha + self.hb * sv + self.r) * self.u

    def flipped(self) -> AxisLine:
        """The same line parametrised toward the other end (s -> -s)."""
        return AxisLine(-self.e, -self.w, self.u, -self.ta, self.tb, self.ha, -self.hb, self.r)


def _failed(reason: str, angle: float = float("nan")) -> GraspEstimate:
    return GraspEstimate(np.full(2, np.nan), angle, np.full(3, np.nan), np.full(3, np.nan), float("nan"),
                         0.0, 0.0, False, False, False, reason=reason)


def _crop(xyz: np.ndarray, mask: np.ndarray, K: CameraIntrinsics, c: GraspConfig, box_xyxy: np.ndarray | None
          ) -> tuple[np.ndarray, np.ndarray]:
    """The box of the mask padded by the covered test's ring: (xyz crop (h, w, 3), mask crop (h, w) uint8)."""
    H, W = mask.shape[0], mask.shape[1]
    if box_xyxy is None:
        vs, us = np.nonzero(mask)
        box_xyxy = np.array([us.min(), vs.min(), us.max() + 1, vs.max() + 1])
    bx0, by0, bx1, by1 = (int(v) for v in box_xyxy)
    pad = int(c.ring_mm / 1000 * K.fx / 0.3) + 2  # ring width at the nearest plausible depth (0.3 m)
    y0, y1, x0, x1 = max(by0 - pad, 0), min(by1 + pad, H), max(bx0 - pad, 0), min(bx1 + pad, W)
    return xyz[y0:y1, x0:x1], mask[y0:y1, x0:x1].astype(np.uint8)


def _clean_mask(m: np.ndarray, px_per_m: float, c: GraspConfig) -> np.ndarray:
    """The paper's erosion then opening of a (h, w) uint8 mask, kernels sized in millimetres at ``px_per_m``."""
    return cv2.morphologyEx(cv2.erode(m, _kernel(c.erode_mm, px_per_m)), cv2.MORPH_OPEN, _kernel(c.open_mm, px_per_m))


def horizontal_axes(P: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, e, w): unit ``up``, the major direction ``e`` of the (N, 3) points projected on the plane normal to it
    (PCA; arbitrary sign) and ``w = u x e``."""
    u = np.asarray(up, float) / np.linalg.norm(up)
    Ph = P - np.outer(P @ u, u)
    evals, evecs = np.linalg.eigh(np.cov((Ph - Ph.mean(0)).T))
    e = evecs[:, 2]
    e = e - (e @ u) * u
    e /= np.linalg.norm(e)
    return u, e, np.cross(u, e)


def cross_sections(s: np.ndarray, t: np.ndarray, slice_m: float) -> CrossSections:
    """Cross-sections of points at ``s`` along the axis and ``t`` across it, ``slice_m`` long from ``s.min()``."""
    b_idx = np.floor((s - s.min()) / slice_m).astype(np.int64)
    order = np.argsort(b_idx, kind="stable")
    bs, ts, ss = b_idx[order], t[order], s[order]
    starts = np.flatnonzero(np.r_[True, bs[1:] != bs[:-1]])
    tmin, tmax = np.minimum.reduceat(ts, starts), np.maximum.reduceat(ts, starts)
    counts = np.diff(np.r_[starts, len(bs)])
    smid = np.add.reduceat(ss, starts) / counts
    return CrossSections(b_idx, tmin, tmax, smid, tmax - tmin, counts >= 5)


def fit_axis(s: np.ndarray, t: np.ndarray, h: np.ndarray, sec: CrossSections, r: float, body_width_tol: float
             ) -> tuple[float, float, float, float, float]:
    """(ta, tb, ha, hb, median body width): the axis across (``t ~ ta + tb s``, mid-points of the body slices) and
    its height (``h ~ ha + hb s``, body points lowered onto the axis through the circle of radius ``r``)."""
    ok_bins, width = sec.ok, sec.width
    wmed = float(np.median(width[ok_bins]))
    body = ok_bins & (np.abs(width - wmed) < body_width_tol * wmed)
    if body.sum() < 2:
        body = ok_bins
    ta, tb = _robust_line(sec.smid[body], (sec.tmin[body] + sec.tmax[body]) / 2, 0.002)
    dt = t - (ta + tb * s)
    in_body = body[np.searchsorted(np.unique(sec.b_idx), sec.b_idx)] & (np.abs(dt) < 0.7 * r)
    if in_body.sum() < 10:
        in_body = np.abs(dt) < 0.7 * r
    hc = h[in_body] - np.sqrt(np.maximum(r * r - dt[in_body] ** 2, 0.0))
    ha, hb = _robust_line(s[in_body], hc, 0.002)
    return ta, tb, ha, hb, wmed


def _visible_extent(P_all: np.ndarray, m: np.ndarray, e: np.ndarray, max_points: int) -> tuple[float, float]:
    """(s_lo, s_hi) along ``e`` of every visible pixel of the uncleaned mask (0.2 / 99.8 percentiles)."""
    Pr = P_all[m.astype(bool)]
    Pr = Pr[np.isfinite(Pr[:, 2])][:: max(1, len(Pr) // (4 * max_points))].astype(np.float64)
    sr = Pr @ e
    return float(np.percentile(sr, 0.2)), float(np.percentile(sr, 99.8))


def head_at_low_end(sec: CrossSections, wmed: float) -> tuple[bool, bool]:
    """(head found, head at the low-s end): the head is the end whose slices are wider (the T flange)."""
    ends = np.flatnonzero(sec.ok)
    w_lo, w_hi = float(sec.width[ends[:2]].max()), float(sec.width[ends[-2:]].max())
    head_found = max(w_lo, w_hi) > 1.2 * wmed and abs(w_lo - w_hi) > 0.2 * wmed
    return head_found, head_found and w_lo > w_hi


def _grasp_centre(xyz: np.ndarray, K: CameraIntrinsics, axis: AxisLine, s_lo: float, s_hi: float, vis_len: float,
                  L: float | None) -> tuple[float, float]:
    """(s of the grasp point, full length): the middle of the visible extent ``s_lo..s_hi`` (``vis_len`` long), or,
    with a known length ``L`` and exactly one end really ending in view, ``L / 2`` from that end."""
    s_c, full = (s_lo + s_hi) / 2, vis_len
    if L is not None and vis_len < 0.97 * L:
        real = [_is_real_end(xyz, K, axis.top(sv + sign * 0.015), axis.top_height(sv), axis.u) for sv, sign in
                ((s_lo, -1), (s_hi, 1))]
        if real[0] and not real[1]:
            s_c, full = s_lo + L / 2, L
        elif real[1] and not real[0]:
            s_c, full = s_hi - L / 2, L
    return s_c, full


def estimate_grasp(xyz: np.ndarray, mask: np.ndarray, K: CameraIntrinsics, up: np.ndarray,
                   config: GraspConfig = GraspConfig(), box_xyxy: np.ndarray | None = None) -> GraspEstimate:
    """Grasp of one shaft: ``xyz`` (H, W, 3) camera-frame points (NaN = none), ``mask`` (H, W) bool visible
    pixels, ``up`` (3,) unit gravity-up in the camera frame; ``box_xyxy`` (4,) the mask's box, if known."""
    c = config
    P_all, m = _crop(xyz, mask, K, c, box_xyxy)
    zc = float(np.nanmedian(P_all[..., 2][m.astype(bool)][::16]))
    px_per_m = K.fx / zc if np.isfinite(zc) else K.fx
    mc = _clean_mask(m, px_per_m, c)
    if mc.sum() < 50:
        return _failed("mask too small after erosion and opening")
    angle = pca_oriented_box(mc[::2, ::2]).angle_deg  # square pixels: subsampling keeps the angle
    P = P_all[mc.astype(bool)]
    P = P[np.isfinite(P[:, 2])]
    if len(P) < 50:
        return _failed("too few depth points on the part", angle)
    P = P[:: max(1, len(P) // c.max_points)].astype(np.float64)
    u, e, w = horizontal_axes(P, up)
    s, t, h = P @ e, P @ w, P @ u
    sec = cross_sections(s, t, c.slice_m)  # body slices have the median width
    if sec.ok.sum() < 2:
        return _failed("part too short for an axis fit", angle)
    ta, tb, ha, hb, wmed = fit_axis(s, t, h, sec, c.radius_m, c.body_width_tol)
    axis = AxisLine(e, w, u, ta, tb, ha, hb, c.radius_m)
    s_lo, s_hi = _visible_extent(P_all, m, e, c.max_points)  # the erosion shortened the cleaned mask
    vis_len = s_hi - s_lo
    head_found, flip = head_at_low_end(sec, wmed)
    if flip:
        axis, s_lo, s_hi = axis.flipped(), -s_hi, -s_lo
    s_c, full = _grasp_centre(xyz, K, axis, s_lo, s_hi, vis_len, c.part_length_m)
    g = axis.top(s_c)
    uv = project_points(g, K)[0][0]
    top_h = axis.top_height(s_c)
    covered = _covered(P_all, m, px_per_m, axis.e, axis.w, u, (axis.ta, axis.tb), top_h, (s_lo, s_hi), c)
    border = _cut_by_border(mask, angle)
    est = GraspEstimate(uv, angle, g, axis.e, float(top_h), float(vis_len), float(full), covered, head_found)
    est.extra = {"axis_tilt_deg": float(np.degrees(np.arctan(axis.hb))), "body_width_m": wmed, "cut_by_border": border}
    return est


def _is_real_end(xyz: np.ndarray, K: CameraIntrinsics, p: np.ndarray, top_h: float, u: np.ndarray) -> bool:
    """Is the shaft really ending before ``p`` (camera frame, just beyond a visible end on its top line)? Yes when
    the pixel there shows a surface clearly lower than the shaft's top; no when it is outside the image (or behind
    the camera), has no depth or shows something as high (an occluder)."""
    uv = project_points(p, K)[0][0]
    if not np.isfinite(uv).all():
        return False
    iu, iv = int(round(uv[0])), int(round(uv[1]))
    if not (2 <= iu < K.width - 2 and 2 <= iv < K.height - 2):
        return False
    q = xyz[iv - 2:iv + 3, iu - 2:iu + 3].reshape(-1, 3)
    q = q[np.isfinite(q[:, 2])]
    return len(q) > 0 and float(np.median(q @ u)) < top_h - 0.02


def _covered(P_all: np.ndarray, m: np.ndarray, px_per_m: float, e: np.ndarray, w: np.ndarray, u: np.ndarray,
             t_line: tuple[float, float], top_h: float, s_range: tuple[float, float], c: GraspConfig) -> bool:
    k = max(1, int(round(2 * c.ring_mm / 1000 * px_per_m)))
    ring = cv2.dilate(m, np.ones((k, k), np.uint8)).astype(bool) & ~m.astype(bool)
    Q = P_all[ring]
    Q = Q[np.isfinite(Q[:, 2])].astype(np.float64)
    if len(Q) == 0:
        return False
    s, t, h = Q @ e, Q @ w, Q @ u
    over = np.abs(t - (t_line[0] + t_line[1] * s)) < c.cover_reach_m
    over &= (s > s_range[0] - 0.01) & (s < s_range[1] + 0.01)
    return int(np.count_nonzero(over & (h > top_h + c.cover_height_mm / 1000))) >= c.cover_min_points


def _cut_by_border(mask: np.ndarray, angle_deg: float) -> bool:
    """The mask touches an image border running along the shaft: its width (and axis) is not fully seen."""
    along_x = abs(angle_deg) < 45
    return bool(mask[0].any() or mask[-1].any()) if along_x else bool(mask[:, 0].any() or mask[:, -1].any())
