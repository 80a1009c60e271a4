"""Drive localisation in a plain photo: the drive's outline -> its orientation and the pixel scale.

A hard drive seen from above is a rectangle of a known size: 3.5" drives are 147 x 101.6 mm, 2.5" drives
100 x 69.85 mm. Its outline gives the pixel scale (px per mm) and the orientation without a camera model or depth.
The measurement is geometric (the outline's minimum-area rectangle), not photometric: what has to be found is the
drive's silhouette against the background, and only the silhouette's shape is measured.

Steps (``locate_drive``):

1. Work on a copy scaled to ``LocalizeConfig.work_side`` px (long side), smoothed by a median filter so that a
   textured background (wood, cloth, mats) becomes locally uniform.
2. Background model from the image border (the drive is assumed not to fill it): k-means colours of the border
   strip in CIELAB, lightness weighted down (``lightness_weight``). A pixel is foreground when its distance to the
   nearest border colour is beyond the border pixels' own spread (a high percentile of their distances, times a
   margin). Shadows are taken out: a pixel whose RGB is a darker multiple of a background colour (``shadow_k``)
   at nearly its chromaticity (``shadow_angles``, widest first) is background. The mask with the shadows is tried
   last (a dark drive on a lighter background of its own hue looks like a shadow).
3. Morphological closing (``close_frac``, small then large), the largest connected component, its holes filled
   (platters and pockets can look like the background), its convex hull -> ``cv2.minAreaRect``.
4. Checks, each with a reason when it fails: the rectangle's area fraction of the image, how well the silhouette
   fills its rectangle (``min_fill``; a drive is a rectangle, a cable or a hand is not), whether the rectangle is
   cut by the image border, and the aspect ratio against the form factors (``aspect_tol``).
5. Refinement: each side moved to the strongest colour edge across it (``refine_band``), a line fitted per side
   with outlier trimming, the corners the lines' intersections; the aspect ratio is checked again.

The first mask and closing whose outline passes every check gives the result.

The two form factors differ by 1 % in aspect ratio (1.447 vs 1.432), less than the measurement's spread, so the
aspect ratio cannot tell them apart: ``form_factor="auto"`` accepts an outline that fits either, lists those
within ``aspect_tol`` (``form_factors_fitting``) and takes ``prefer`` (3.5", the cell's drive). Pass
``form_factor="2.5"`` for a 2.5" drive. The scale is the mean of the long side / length and the short side /
width, in pixels of the input image per mm.

Measured on simulated top views (flat table) and on synthetic rectangles on textured backgrounds
(``tests/cells/disassembly/test_localize.py``): see docs/disassembly.md, *Drive localisation*.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import InputError, UsageError

#: Outer size (length, width) in mm of the drive form factors (SFF-8301 3.5", SFF-8201 2.5").
FORM_FACTORS_MM: dict[str, tuple[float, float]] = {"3.5": (147.0, 101.6), "2.5": (100.0, 69.85)}


@dataclass(frozen=True)
class LocalizeConfig:
    """Settings of ``locate_drive`` (pixels of the working copy unless named otherwise)."""

    form_factor: str = "auto"      # "auto" | "3.5" | "2.5"
    prefer: str = "3.5"            # picked under "auto" when several form factors fit (they differ by 1 %)
    work_side: int = 640           # long side of the working copy (px): 1 px there is ~0.5 % of a drive's length
    median_px: int = 5             # median filter of the working copy (odd): evens out background texture
    border_frac: float = 0.03      # width of the border strip that models the background (fraction of the side)
    k_colors: int = 4              # background colours (k-means of the border strip)
    lightness_weight: float = 0.5  # weight of L* against a*, b* (shadows and vignetting change L* most)
    border_percentile: float = 99.0  # the border pixels' own distance spread ...
    margin: float = 1.5            # ... times this is the foreground threshold
    min_threshold: float = 6.0     # CIELAB units: never closer to the background than this counts as foreground
    min_area_frac: float = 0.03    # the drive's rectangle covers at least this fraction of the image ...
    max_area_frac: float = 0.98    # ... and at most this
    min_fill: float = 0.85         # silhouette area / rectangle area (a drive fills its outline)
    edge_margin_px: float = 1.0    # a rectangle corner closer than this to the image edge is cut by the frame
    aspect_tol: float = 0.04       # |measured / nominal - 1| accepted; measured on good outlines: within 3.5 %
    close_frac: tuple[float, ...] = (0.006, 0.02)  # closing radii tried (fraction of the long side): the larger
    #                                 one joins a speckled silhouette (a drive close to the background's colour)
    shadow_k: tuple[float, float] = (0.3, 1.0)  # a shadow: the background colour times this (same chromaticity)
    shadow_angles: tuple[float, ...] = (0.1, 0.03)  # rad: a shadow's chromaticity angle to the background colour,
    #                                 at most this (or the border's own spread); tried widest first: lit surfaces
    #                                 add white highlights, so shadows are more saturated than the lit background
    seed: int = 0                  # k-means initialisation
    refine: bool = True            # move each side to the strongest colour edge near it (step 5)
    refine_side: int = 1600        # long side of the image the edges are searched in (px; bounds the cost)
    refine_band: float = 0.012     # search +- this fraction of the rectangle's long side across each side
    refine_samples: int = 48       # profiles per side (over its middle 80 %)

    def __post_init__(self) -> None:
        if self.form_factor not in ("auto", *FORM_FACTORS_MM):
            raise UsageError(f"form factor must be auto, {' or '.join(FORM_FACTORS_MM)}, got {self.form_factor!r}")
        if self.prefer not in FORM_FACTORS_MM:
            raise UsageError(f"preferred form factor must be one of {', '.join(FORM_FACTORS_MM)}, got {self.prefer!r}")


@dataclass
class DriveOutline:
    """``locate_drive``'s result, in pixels of the input image. ``found`` False: ``reason`` says why, and the
    geometry fields are what was measured (or None). ``angle_deg``: direction of the long side, image x towards
    image y (clockwise on screen), in (-90, 90]. ``corners_px`` (4, 2) float, in order around the rectangle."""

    found: bool
    reason: str
    corners_px: np.ndarray | None = None
    center_px: tuple[float, float] | None = None
    length_px: float | None = None
    width_px: float | None = None
    angle_deg: float | None = None
    aspect: float | None = None
    fill: float | None = None
    form_factor: str | None = None
    form_factors_fitting: tuple[str, ...] = ()
    scale_px_per_mm: float | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"found": self.found, "reason": self.reason}
        if self.corners_px is not None:
            d["corners_px"] = np.round(self.corners_px, 2).tolist()
        for k in ("center_px",):
            v = getattr(self, k)
            if v is not None:
                d[k] = [round(float(x), 2) for x in v]
        for k in ("length_px", "width_px", "angle_deg", "aspect", "fill"):
            v = getattr(self, k)
            if v is not None:
                d[k] = round(float(v), 4)
        d["form_factor"] = self.form_factor
        d["form_factors_fitting"] = list(self.form_factors_fitting)
        d["scale_px_per_mm"] = None if self.scale_px_per_mm is None else round(float(self.scale_px_per_mm), 5)
        return d


def _working_copy(rgb: np.ndarray, config: LocalizeConfig) -> tuple[np.ndarray, float]:
    """The smoothed working copy as float32 RGB in [0, 1] (h, w, 3) and its scale (work px per input px)."""
    h, w = rgb.shape[:2]
    s = min(1.0, config.work_side / max(h, w))
    small = cv2.resize(rgb, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 \
        else rgb
    small = cv2.medianBlur(small, config.median_px)
    return small.astype(np.float32) / 255.0, small.shape[1] / w


def _border(shape: tuple[int, int], frac: float) -> np.ndarray:
    h, w = shape
    b = max(2, round(frac * min(h, w)))
    m = np.zeros((h, w), bool)
    m[:b], m[-b:], m[:, :b], m[:, -b:] = True, True, True, True
    return m


def _spread(values: np.ndarray, config: LocalizeConfig, floor: float) -> float:
    return max(floor, config.margin * float(np.percentile(values, config.border_percentile)))


def foreground_masks(rgb: np.ndarray, config: LocalizeConfig) -> list[np.ndarray]:
    """(h, w) bool masks from the float RGB working copy, in the order they are tried: pixels unlike every
    background colour of the border strip (CIELAB distance) without the background's shadows (pixels whose RGB is a
    darker multiple ``shadow_k`` of a background colour, within each of ``shadow_angles``), then with them."""
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab)
    lab[..., 0] *= config.lightness_weight
    border = _border(lab.shape[:2], config.border_frac)
    idx = np.flatnonzero(border.reshape(-1))
    if len(idx) > 4000:
        idx = np.random.default_rng(config.seed).choice(idx, 4000, replace=False)
    samples = lab.reshape(-1, 3)[idx]
    k = max(1, min(config.k_colors, len(np.unique(np.round(samples, 1), axis=0))))
    cv2.setRNGSeed(config.seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.05)
    _, labels, centres = cv2.kmeans(samples.astype(np.float32), k, None, crit, 3, cv2.KMEANS_PP_CENTERS)
    flat = lab.reshape(-1, 3)
    dist = np.full(len(flat), np.inf, np.float32)
    for c in centres:
        d = flat - c
        np.minimum(dist, np.einsum("ij,ij->i", d, d), out=dist)
    dist = np.sqrt(dist).reshape(lab.shape[:2])
    fg = dist > _spread(dist[border], config, config.min_threshold)
    px = rgb.reshape(-1, 3)
    crgb = np.array([px[idx][labels.ravel() == j].mean(0) for j in range(k)], np.float32)
    pnorm = np.linalg.norm(px, axis=1) + np.float32(1e-4)
    cos_b = np.max((px[idx] @ crgb.T) / (pnorm[idx, None] * np.linalg.norm(crgb, axis=1)[None] + 1e-4), axis=1)
    spread = np.arccos(np.clip(cos_b, -1, 1))
    out = []
    for floor in config.shadow_angles:
        cos_tol, (lo, hi) = np.float32(np.cos(_spread(spread, config, floor))), config.shadow_k
        shadow = np.zeros(len(px), bool)
        for c in crgb:  # p = k c with k < 1: same chromaticity, darker
            dot = px @ c
            cc = float(c @ c) + 1e-6
            shadow |= (dot >= cos_tol * pnorm * np.float32(np.sqrt(cc))) & (dot >= lo * cc) & (dot <= hi * cc)
        out.append(fg & ~shadow.reshape(fg.shape))
    return [*out, fg]


def _silhouette(fg: np.ndarray, close_frac: float) -> np.ndarray | None:
    """The largest connected component of ``fg`` after a closing of radius ``close_frac`` x the long side, holes
    filled (uint8 0/255), or None."""
    h, w = fg.shape
    r = max(1, round(close_frac * max(h, w)))
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    m = cv2.morphologyEx(fg.astype(np.uint8) * 255, cv2.MORPH_CLOSE, ker)
    r = max(1, round(0.006 * max(h, w)))
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return None
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    comp = (lab == big).astype(np.uint8) * 255
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(comp)
    cv2.drawContours(filled, contours, -1, 255, thickness=cv2.FILLED)
    return filled


def _rect_geometry(rect: tuple) -> tuple[np.ndarray, float, float, float]:
    """minAreaRect -> corners (4, 2), long side, short side, long-side angle in (-90, 90] degrees."""
    corners = cv2.boxPoints(rect).astype(np.float64)
    e1, e2 = corners[1] - corners[0], corners[2] - corners[1]
    l1, l2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    e = e1 if l1 >= l2 else e2
    ang = math.degrees(math.atan2(e[1], e[0]))
    ang = (ang + 90.0) % 180.0 - 90.0  # direction of a line: (-90, 90]
    if ang <= -90.0:
        ang += 180.0
    return corners, max(l1, l2), min(l1, l2), ang


def fitting_form_factors(aspect: float, config: LocalizeConfig) -> tuple[str, ...]:
    """Form factors whose nominal aspect ratio is within ``aspect_tol`` of ``aspect`` (best fit first)."""
    names = FORM_FACTORS_MM if config.form_factor == "auto" else {config.form_factor: None}
    err = {n: abs(aspect / (FORM_FACTORS_MM[n][0] / FORM_FACTORS_MM[n][1]) - 1) for n in names}
    return tuple(sorted((n for n, e in err.items() if e <= config.aspect_tol), key=lambda n: err[n]))


def locate_drive(rgb: np.ndarray, config: LocalizeConfig | None = None) -> DriveOutline:
    """The drive's outline in an (H, W, 3) uint8 RGB image seen from above: orientation and px-per-mm scale.

    >>> d = locate_drive(rgb)
    >>> d.found, d.form_factor, d.scale_px_per_mm, d.angle_deg   # doctest: +SKIP
    (True, '3.5', 3.27, -0.4)
    """
    config = config or LocalizeConfig()
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    H, W = rgb.shape[:2]
    if min(H, W) < 16:
        return DriveOutline(False, f"image of {W}x{H} px is too small to find a drive in")
    work, s = _working_copy(rgb, config)
    out = first = DriveOutline(False, "no object stands out from the background")
    for fg in foreground_masks(work, config):
        for close in config.close_frac:
            sil = _silhouette(fg, close)
            if sil is None:
                continue
            out = _measure(sil, s, config)
            if out.found and config.refine:
                out = _refine(rgb, out, config)
            if out.found:
                return out
            first = out if first.corners_px is None else first
    return first


def _measure(sil: np.ndarray, s: float, config: LocalizeConfig) -> DriveOutline:
    """The outline of a silhouette (uint8, working copy at ``s`` work px per input px), judged."""
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    hull = cv2.convexHull(np.concatenate(contours))
    rect = cv2.minAreaRect(hull)
    corners, long_w, short_w, ang = _rect_geometry(rect)
    area = long_w * short_w
    fill = float((sil > 0).sum()) / max(area, 1.0)
    out = DriveOutline(False, "", corners / s, (rect[0][0] / s, rect[0][1] / s), long_w / s, short_w / s, ang,
                       long_w / max(short_w, 1e-9), fill)
    h, w = sil.shape
    return _judge(out, area / (h * w), corners, (w, h), config)


def _judge(out: DriveOutline, area_frac: float, corners_work: np.ndarray, size_work: tuple[int, int],
           config: LocalizeConfig) -> DriveOutline:
    """Apply the checks of step 4 to a measured outline; set found / reason / form factor / scale."""
    w, h = size_work
    m = config.edge_margin_px
    assert out.aspect is not None and out.fill is not None and out.length_px is not None
    if area_frac < config.min_area_frac:
        out.reason = f"the largest object covers {100 * area_frac:.1f} % of the image (a drive: >= " \
                     f"{100 * config.min_area_frac:.0f} %)"
    elif area_frac > config.max_area_frac:
        out.reason = "the object fills the whole image: no outline against a background"
    elif ((corners_work < m) | (corners_work > np.array([w - 1 - m, h - 1 - m]))).any():
        out.reason = "the outline is cut by the image border (the whole drive must be in view)"
    elif out.fill < config.min_fill:
        out.reason = f"the object fills {100 * out.fill:.0f} % of its rectangle (a drive: >= " \
                     f"{100 * config.min_fill:.0f} %): not a drive's outline"
    else:
        fits = fitting_form_factors(out.aspect, config)
        out.form_factors_fitting = fits
        if not fits:
            nominal = ", ".join(f'{n}" {a / b:.3f}' for n, (a, b) in FORM_FACTORS_MM.items())
            out.reason = f"outline aspect ratio {out.aspect:.3f} fits no drive form factor ({nominal})"
            return out
        # the aspect ratios of the form factors differ by 1 %: any fit is a fit of the preferred one under "auto"
        ff = config.prefer if config.form_factor == "auto" else config.form_factor
        L, Wd = FORM_FACTORS_MM[ff]
        assert out.width_px is not None
        out.found, out.form_factor = True, ff
        out.scale_px_per_mm = (out.length_px / L + out.width_px / Wd) / 2
        out.reason = f'{ff}" drive outline' + ("" if len(fits) == 1 else
                                                f" (aspect ratio fits {', '.join(fits)}: {ff} preferred)")
    return out


def _edge_image(rgb: np.ndarray, config: LocalizeConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """x and y derivatives (h, w, 3) float32 of the lightly smoothed image at ``refine_side``, and its scale."""
    h, w = rgb.shape[:2]
    s = min(1.0, config.refine_side / max(h, w))
    img = cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA) if s < 1 else rgb
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    return cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3), s


def _side_line(gx: np.ndarray, gy: np.ndarray, a: np.ndarray, b: np.ndarray, centre: np.ndarray, band: float,
               n_samples: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The side a -> b moved to the strongest edge across it: (point, unit direction) of the fitted line, or None
    when too few profiles found an edge."""
    d = (b - a) / np.linalg.norm(b - a)
    n = np.array([-d[1], d[0]])
    if n @ ((a + b) / 2 - centre) < 0:
        n = -n                                           # outward normal
    ts = np.linspace(0.1, 0.9, n_samples)
    offs = np.arange(-band, band + 0.5, 0.5)
    pts = a[None, None] + (ts[:, None, None] * (b - a)[None, None]) + offs[None, :, None] * n[None, None]
    mx, my = pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32)
    sx = cv2.remap(gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    sy = cv2.remap(gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    g = ((sx * n[0] + sy * n[1]) ** 2).sum(-1)  # (samples, offsets): colour edge strength across the side
    best = np.argmax(g, axis=1)
    strength = g[np.arange(len(g)), best]
    ok = strength >= 0.25 * np.median(strength)
    if ok.sum() < max(6, n_samples // 4):
        return None
    t, off = ts[ok], offs[best[ok]]
    for _ in range(3):                                   # line fit with outlier trimming (screws, notches)
        A = np.column_stack([np.ones_like(t), t])
        coef, *_ = np.linalg.lstsq(A, off, rcond=None)
        res = np.abs(off - A @ coef)
        keep = res <= max(1.0, 2.5 * np.median(res))
        if keep.all() or keep.sum() < 6:
            break
        t, off = t[keep], off[keep]
    p0 = a + coef[0] * n
    p1 = b + (coef[0] + coef[1]) * n
    return p0, (p1 - p0) / np.linalg.norm(p1 - p0)


def _intersect(l1: tuple[np.ndarray, np.ndarray], l2: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    (p, u), (q, v) = l1, l2
    t = np.linalg.solve(np.column_stack([u, -v]), q - p)[0]
    return p + t * u


def _refine(rgb: np.ndarray, out: DriveOutline, config: LocalizeConfig) -> DriveOutline:
    """Step 5: each side of the rectangle moved to the strongest colour edge within ``refine_band`` across it; the
    corners are the fitted lines' intersections. Sizes are the mean of opposite sides. Unchanged when an edge is
    not found on every side."""
    assert out.corners_px is not None and out.length_px is not None
    gx, gy, s = _edge_image(rgb, config)
    c = out.corners_px * s
    centre = c.mean(0)
    band = max(2.0, config.refine_band * out.length_px * s)
    lines = [_side_line(gx, gy, c[i], c[(i + 1) % 4], centre, band, config.refine_samples) for i in range(4)]
    if any(ln is None for ln in lines):
        return out
    try:
        q = np.array([_intersect(lines[i - 1], lines[i]) for i in range(4)]) / s  # type: ignore[arg-type]
    except np.linalg.LinAlgError:
        return out
    sides = np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)
    la, lb = (sides[0] + sides[2]) / 2, (sides[1] + sides[3]) / 2
    e = (q[1] - q[0]) + (q[2] - q[3]) if la >= lb else (q[2] - q[1]) + (q[3] - q[0])
    ang = (math.degrees(math.atan2(e[1], e[0])) + 90.0) % 180.0 - 90.0
    length, width = max(la, lb), min(la, lb)
    fits = fitting_form_factors(length / width, config)
    if not fits:
        out.found, out.form_factor, out.scale_px_per_mm, out.form_factors_fitting = False, None, None, ()
        out.reason = f"the refined outline's aspect ratio {length / width:.3f} fits no drive form factor"
        return out
    out.form_factors_fitting = fits
    L, W = FORM_FACTORS_MM[out.form_factor or config.prefer]
    out.corners_px, out.center_px = q, (float(q[:, 0].mean()), float(q[:, 1].mean()))
    out.length_px, out.width_px, out.angle_deg, out.aspect = length, width, ang, length / width
    out.scale_px_per_mm = (length / L + width / W) / 2
    return out
