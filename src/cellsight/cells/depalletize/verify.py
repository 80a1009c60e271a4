"""Verification of segmenter candidates against the product model, in 3-D: is this a camshaft at all?

A learned or classical segmenter proposes regions; a robot must act only on those whose points are a shaft of the
product (``product.py``). For each candidate, from its camera-frame points (metres):

1. axis: the principal direction of the points (PCA); its tilt out of the layer plane (perpendicular to ``up``)
   must stay within ``max_tilt_deg``;
2. cross-section: the points in the plane perpendicular to the axis, (across, up) coordinates, get a circle fit
   (algebraic least squares as the start, then the geometric fit with a robust loss, refit on the points near the
   circle; with a noisy sensor the algebraic fit alone shrinks the radius by a quarter). The band that counts a
   point as on the cylinder is the product's straightness tolerance, widened to 2.5 sigma of the sensor noise
   measured on the candidate's own depth (pixel-to-pixel differences, robust). The surface must bulge toward
   ``up`` (the centre below the points: a bin corner or a trough is concave), the radius must be the body's, the
   chord seen across the shaft at least ``min_arc_share`` of the diameter (a flat box top fits a huge circle or
   none), and the points must lie on that cylinder within ``straightness_mm`` RMS;
3. length: the extent along the axis no longer than the product (plus a tolerance).

Nothing here depends on colour or light. The result per candidate is ``(ok, reason, measurements)``; a candidate that
fails is listed with its reason and never enters the pick order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellsight.cells.depalletize.product import ProductModel

#: Points used per fit (fixed stride subsample: deterministic, and enough for a circle fit to 0.1 mm).
MAX_FIT_POINTS = 1500
#: The on-cylinder band is at least this many sigma of the measured depth noise (2.5: 99 % of a Gaussian's points).
NOISE_SIGMAS = 2.5


def depth_noise_m(depth_m: np.ndarray, mask: np.ndarray) -> float:
    """Sensor noise (sigma, m) on a region, model-free: the robust spread (1.4826 MAD) of the differences between
    horizontally adjacent valid pixels of ``mask``, over sqrt(2). A smooth surface's own slope adds little."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return 0.0
    win = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))  # the mask's box: cheap on big frames
    z = np.where(mask[win], depth_m[win], np.nan)
    d = (z[:, 1:] - z[:, :-1]).ravel()
    d = d[np.isfinite(d)]
    d = d[:: max(1, len(d) // 20000)]  # a robust spread needs no more
    if len(d) < 20:
        return 0.0
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))


def _geometric_circle(x: np.ndarray, y: np.ndarray, start: tuple[float, float, float], scale: float,
                      r_bounds: tuple[float, float], iterations: int = 12) -> tuple[float, float, float]:
    """Orthogonal-distance circle fit from ``start``: Gauss-Newton with Huber weights (width ``scale``), i.e.
    iteratively reweighted least squares, the radius kept within ``r_bounds`` (a short, noisy arc must not run off
    to a line); the centre is free."""
    cx, cy, r = (float(v) for v in start)
    r_lo, r_hi = r_bounds
    for _ in range(iterations):
        dx, dy = x - cx, y - cy
        d = np.maximum(np.hypot(dx, dy), 1e-12)
        res = d - r
        w = np.minimum(1.0, scale / np.maximum(np.abs(res), 1e-12))
        J = np.column_stack([-dx / d, -dy / d, -np.ones_like(d)])
        JW = J * w[:, None]
        try:
            step = np.linalg.solve(JW.T @ J, -(JW.T @ res))
        except np.linalg.LinAlgError:
            break
        cx, cy, r = cx + step[0], cy + step[1], min(max(r + step[2], r_lo), r_hi)
        if np.abs(step).max() < 1e-7:
            break
    return float(cx), float(cy), float(r)


@dataclass(frozen=True)
class ShaftFit:
    """What the fit measured: radius, visible length and chord (m), tilt (deg), RMS to the cylinder (mm)."""

    radius_m: float
    length_m: float
    chord_m: float
    tilt_deg: float
    rms_mm: float
    convex: bool
    points: int
    inlier_share: float  # of the points within the straightness tolerance of the fitted cylinder

    def to_json(self) -> dict[str, Any]:
        def r(x: float, nd: int) -> float | None:
            return round(float(x), nd) if math.isfinite(x) else None

        return {"radius_mm": r(1000 * self.radius_m, 2), "length_mm": r(1000 * self.length_m, 1),
                "chord_mm": r(1000 * self.chord_m, 1), "tilt_deg": r(self.tilt_deg, 2),
                "rms_mm": r(self.rms_mm, 2), "convex": self.convex, "points": self.points,
                "inlier_share": r(self.inlier_share, 3)}


def fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares circle (Kasa) through 2-D points: (cx, cy, r); NaNs when the points are (nearly) collinear."""
    A = np.column_stack([x, y, np.ones_like(x)])
    b = x * x + y * y
    sol, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    if rank < 3:
        return math.nan, math.nan, math.nan
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    if not np.isfinite(r2) or r2 <= 0:
        return math.nan, math.nan, math.nan
    return float(cx), float(cy), float(math.sqrt(r2))


def shaft_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (3,), unit principal axis (3,)) of (N, 3) points."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    return c, vt[0]


def measure_shaft(points: np.ndarray, up: np.ndarray, straightness_mm: float = 4.0, noise_m: float = 0.0,
                  radius_hint_m: float | None = None) -> ShaftFit:
    """Fit a cylinder to a candidate's (N, 3) camera-frame points; ``up`` (3,) points away from the layer;
    ``noise_m`` the sensor's depth noise there (``depth_noise_m``), which widens the on-cylinder band;
    ``radius_hint_m`` (the product's nominal radius) seeds the fit when the algebraic one is far off and bounds it
    to half to twice that (wide of any product's acceptance range, so a wrong radius is still measured as wrong)."""
    P = np.asarray(points)
    P = P[np.isfinite(P).all(axis=1)]
    n = len(P)
    if n > MAX_FIT_POINTS:
        P = P[:: int(math.ceil(n / MAX_FIT_POINTS))]
    P = P.astype(np.float64)
    nan = math.nan
    if n < 10:
        return ShaftFit(nan, nan, nan, nan, nan, False, n, 0.0)
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    c, a = shaft_axis(P)
    tilt = math.degrees(math.asin(min(1.0, abs(float(a @ up)))))
    e_up = up - (up @ a) * a
    if np.linalg.norm(e_up) < 1e-6:  # the axis points along up: no cross-section to fit
        return ShaftFit(nan, nan, nan, tilt, nan, False, n, 0.0)
    e_up /= np.linalg.norm(e_up)
    e_across = np.cross(a, e_up)
    Q = P - c
    t, x, y = Q @ a, Q @ e_across, Q @ e_up
    length = float(np.percentile(t, 99.5) - np.percentile(t, 0.5))
    chord = float(np.percentile(x, 97) - np.percentile(x, 3))
    cx, cy, r = fit_circle(x, y)
    band = max(straightness_mm / 1000, NOISE_SIGMAS * noise_m)
    r_ref = radius_hint_m if radius_hint_m else r
    if math.isfinite(r_ref) and r_ref < 1.0:  # else: no circle, or a flat surface's (metres of radius)
        bounds = (0.5 * r_ref, 2.0 * r_ref)
        if not (math.isfinite(r) and bounds[0] <= r <= bounds[1]):  # the top line, one radius below it
            cx, cy, r = float(np.median(x)), float(np.percentile(y, 95)) - r_ref, r_ref
        cx, cy, r = _geometric_circle(x, y, (cx, cy, r), band, bounds)
        # Refit on the points near the last circle, with a shrinking band: lobes, flange, tail and pixels of what
        # lies beside or below the shaft (silhouette bleed) drop out, the body's surface stays.
        for k in (4.0, 2.0, 1.0):
            keep = np.abs(np.hypot(x - cx, y - cy) - r) < k * band
            if keep.sum() < 10:
                break
            cx, cy, r = _geometric_circle(x[keep], y[keep], (cx, cy, r), band / 2, bounds)
    if not math.isfinite(r):
        return ShaftFit(nan, length, chord, tilt, nan, False, n, 0.0)
    res = np.abs(np.hypot(x - cx, y - cy) - r)
    on = res < band
    share = float(on.mean())
    rms = float(np.sqrt(np.mean(res[on] ** 2))) * 1000 if on.any() else nan
    convex = cy < float(np.median(y[on] if on.any() else y))  # centre on the far side of the surface from up
    return ShaftFit(r, length, chord, tilt, rms, convex, n, share)


def verify_shaft(points: np.ndarray, up: np.ndarray, product: ProductModel, noise_m: float = 0.0
                 ) -> tuple[bool, str, ShaftFit]:
    """(ok, reason, fit): the first product check the candidate fails, or (True, "", fit)."""
    t = product.tolerances
    fit = measure_shaft(points, up, t.straightness_mm, noise_m, product.nominal_radius_m)
    r_lo, r_hi = product.radius_range_m
    if fit.points < t.min_points:
        return False, f"not a {product.kind}: only {fit.points} 3-D points", fit
    if not math.isfinite(fit.tilt_deg) or fit.tilt_deg > t.max_tilt_deg:
        return False, f"not a {product.kind}: axis tilted {fit.tilt_deg:.0f} deg out of the layer", fit
    if not math.isfinite(fit.radius_m):
        return False, f"not a {product.kind}: flat, no cylinder fits its cross-section", fit
    if not fit.convex:
        return False, f"not a {product.kind}: concave cross-section", fit
    if not r_lo <= fit.radius_m <= r_hi:
        return False, (f"not a {product.kind}: radius {fit.radius_m * 1000:.0f} mm outside "
                       f"{r_lo * 1000:.0f}-{r_hi * 1000:.0f} mm"), fit
    if fit.chord_m < t.min_arc_share * 2 * fit.radius_m:
        return False, f"not a {product.kind}: {fit.chord_m * 1000:.0f} mm seen across, too narrow for its radius", fit
    if fit.inlier_share < t.min_inlier_share:
        return False, (f"not a {product.kind}: only {100 * fit.inlier_share:.0f} % of its points on a straight "
                       f"cylinder"), fit
    if fit.length_m > product.max_visible_length_m:
        return False, (f"not a {product.kind}: {fit.length_m * 1000:.0f} mm long, the product is at most "
                       f"{product.length_mm[1]:.0f} mm"), fit
    return True, "", fit
