"""Verification of segmenter candidates against the product model, in 3-D: is this a camshaft at all?

A learned or classical segmenter proposes regions; a robot must act only on those whose points are a shaft of the
product (``product.py``). For each candidate, from its camera-frame points (metres):

1. axis: the principal direction of the points (PCA); its tilt out of the layer plane (perpendicular to ``up``)
   must stay within ``max_tilt_deg``;
2. cross-section: the points in the plane perpendicular to the axis, (across, up) coordinates, get a circle fit
   (algebraic least squares, refit on the points within 3 straightness tolerances). The surface must bulge toward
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
MAX_FIT_POINTS = 4000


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


def measure_shaft(points: np.ndarray, up: np.ndarray, straightness_mm: float = 4.0) -> ShaftFit:
    """Fit a cylinder to a candidate's (N, 3) camera-frame points; ``up`` (3,) points away from the layer."""
    P = np.asarray(points, np.float64)
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) > MAX_FIT_POINTS:
        P = P[:: int(math.ceil(len(P) / MAX_FIT_POINTS))]
    n = len(P)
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
    # Refit on the points near the last circle, with a shrinking band: lobes, flange, tail and pixels of what lies
    # beside or below the shaft (silhouette bleed) drop out, the body's surface stays.
    band = straightness_mm / 1000
    for k in (4.0, 2.0, 1.0):
        if not math.isfinite(r):
            break
        keep = np.abs(np.hypot(x - cx, y - cy) - r) < k * band
        if keep.sum() < 10:
            break
        cx, cy, r = fit_circle(x[keep], y[keep])
    if not math.isfinite(r):
        return ShaftFit(nan, length, chord, tilt, nan, False, n, 0.0)
    res = np.abs(np.hypot(x - cx, y - cy) - r)
    on = res < band
    share = float(on.mean())
    rms = float(np.sqrt(np.mean(res[on] ** 2))) * 1000 if on.any() else nan
    convex = cy < float(np.median(y[on] if on.any() else y))  # centre on the far side of the surface from up
    return ShaftFit(r, length, chord, tilt, rms, convex, n, share)


def verify_shaft(points: np.ndarray, up: np.ndarray, product: ProductModel) -> tuple[bool, str, ShaftFit]:
    """(ok, reason, fit): the first product check the candidate fails, or (True, "", fit)."""
    t = product.tolerances
    fit = measure_shaft(points, up, t.straightness_mm)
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
        return False, (f"not a {product.kind}: only {100 * fit.inlier_share:.0f} % of its points within "
                       f"{t.straightness_mm:g} mm of a straight cylinder"), fit
    if fit.length_m > product.max_visible_length_m:
        return False, (f"not a {product.kind}: {fit.length_m * 1000:.0f} mm long, the product is at most "
                       f"{product.length_mm[1]:.0f} mm"), fit
    return True, "", fit
