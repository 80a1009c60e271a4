"""Cap features for open-set type recognition: colour of the cap's centre and rim, and its metric geometry.

Default vector (``FEATURE_VERSION`` "cap-v3"; each component divided by its spread across scans on simulated caps,
``SCALE``, so one unit is "one sigma" of what the same type does between racks, lamps and cameras):

- per region (the inner disc r < 0.45 R and the outer ring 0.7 R < r <= 0.95 R, R the mask's 97th-percentile
  radius, so the ring stays short of the border, whose pixels mix with what lies around the cap; a ring cap
  differs between the two):
  hue, chroma and lightness of the median colour in *linear* RGB. Hue is the angle of the colour around the grey
  axis: a change of lamp intensity or exposure scales every channel and a white specular highlight adds the same
  amount to every channel, and neither moves the hue. It is embedded as chroma-weighted (cos, sin), so the hue of a
  near-grey cap, which is noise, weighs nothing. Chroma = (max - min) / max; lightness = log of the channel mean (it
  follows the lighting: a cap in a neighbour's shadow is darker).
- per view, the colour is first corrected by the rack plate seen in that view, relative to the scan's mean plate
  colour, at half strength: part of what the camera's exposure and white balance did to this view alone is undone
  (the plate's own colour varies between views about as much; see ``view_gains``). Clipped pixels (a channel
  >= 250) are left out; a region clipped throughout takes the other region's colour.
- diameter (mm) and height of the cap top above the rack (mm, i.e. tube length + cap): separate the same-colour
  look-alikes of different size (serum_red 13x100 vs 16x100), which the paper's embedding confused.
- relief (mm): height of the highest surface above the median top surface — a raised centre stands out.

The first version ("cap-v1": CIELAB medians) mixed the lighting into a* and b*: a cap's a*, b* moved by 2-4 units
between scans (their lightness changes with the lamp), so known types came back as new ones.
"cap-v3" computes the same quantities as "cap-v2" with ``SCALE`` measured again (see there): "cap-v2"'s scales
were guesses about twice the measured spread, and the hue, which separates the green look-alikes, was the most
over-estimated (sigma 0.9 degrees, not 2), so the greens lay only ~9 "units" apart; they are ~20 apart now. And the
per-view plate correction is applied at half strength (``view_gains``).

Under other light (the tube-types benchmark's ``--appearance shifted``: lamps of 3300-5000 K or 8000-11000 K, other
exposure, white balance and tone curve) a known type's hue moves between scans by more than the match limit. Before
matching, ``register_scan`` can remove (opt-in, off by default: on the benchmark's seed 930000 it cost the default
row 0.3 / 3.1 points, worst cells 96.9 / 78.3 %) the scan's colour cast against the library when significant: its
colour part at least ``RegisterConfig.min_chroma_cast`` (~3x what the estimate gives under default light) and the
corrected scan matching at least ``min_matched_gain`` of its tubes more, so a default scan is left as it is (see
``recognize.register.RegisterConfig``). On the calibration seeds' full Table III protocol (offline replay) the shifted
rows went from 52.4 / 94.0 % (940000) and 49.7 / 94.6 % (945000) matching / new-type to 79.5 / 90.7 % and
85.2 / 90.1 %, the default row of 940000 unchanged (99.9 / 100 %). The correction: in ``registration_space`` (log
chromaticity and log lightness, where a per-channel gain is one shift for every cap) ``recognize.register`` finds
the shift that puts the scan's tubes on the library's prototypes, and the gain it stands for is applied to each
cap's colour (``feature_colours`` inverts ``colour_stats``; ``with_gain``). The vector itself is unchanged.
"""

from __future__ import annotations

import cv2
import numpy as np

from cellsight.cells.tuberack.cap_result import Caps
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import transform_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert
from cellsight.recognize.openset import OpenSetConfig, match_known
from cellsight.recognize.register import RegisterConfig, estimate_cast

FEATURE_VERSION = "cap-v3"
NAMES = ("hue_x_in", "hue_y_in", "chroma_in", "light_in", "hue_x_out", "hue_y_out", "chroma_out", "light_out",
         "diameter_mm", "height_mm", "relief_mm")
#: Spread of each component across scans, measured on simulated D405 scans of seed 940 000 (12 racks of 30 tubes of
#: the six tube-types benchmark types; calibration only, the benchmark uses 930 000): the RMS deviation of a tube
#: from its type's mean over all types, one value per kind (the hue's two components and the two regions share
#: one), with the half-strength plate correction of ``view_gains``. Hue sigma 0.9 degrees at full chroma
#: (``HUE_SIGMA_DEG``), chroma 0.057, log lightness 0.23, diameter 0.12 mm, top height 0.13 mm, relief 0.056 mm.
#: The tails are heavy (a cap in a neighbour's shadow is darker and takes the ambient's tint): the farthest of the
#: 360 tubes lay ~10 sigma from its type's mean.
HUE_SIGMA_DEG = 0.9
SCALE = np.array([1.0, 1.0, 0.057, 0.23, 1.0, 1.0, 0.057, 0.23, 0.12, 0.13, 0.056], np.float32)
#: 8-bit values at or above this count as clipped; a region's clipped pixels are left out when MIN_PIXELS
#: others remain in it.
CLIPPED, MIN_PIXELS = 250, 20
CLIPPED_CHROMA = 0.25
#: Chroma at which a cap's hue counts fully; below it the hue's weight falls linearly to zero at GREY_CHROMA (a
#: white ring picks up a little colour from its surroundings, and the hue of that colour is noise).
FULL_CHROMA, GREY_CHROMA = 0.3, 0.1


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """8-bit sRGB values scaled to [0, 1] -> linear light (the IEC 61966-2-1 curve)."""
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def colour_stats(linear: np.ndarray) -> np.ndarray:
    """(4,) hue embedding x, y (in hue sigmas), chroma, log lightness of the median of (N, 3) linear RGB pixels."""
    if len(linear) == 0:
        return np.zeros(4, np.float32)
    m = np.median(linear, axis=0).astype(np.float64)
    mx, mn = float(m.max()), float(m.min())
    chroma = (mx - mn) / max(mx, 1e-4)
    hsv = cv2.cvtColor(np.clip(m, 0, None).astype(np.float32)[None, None], cv2.COLOR_RGB2HSV)[0, 0]
    h = np.deg2rad(float(hsv[0]))  # OpenCV's float HSV: hue in degrees, the same angle as max/min hue
    weight = float(np.clip((chroma - GREY_CHROMA) / (FULL_CHROMA - GREY_CHROMA), 0.0, 1.0))
    radius = np.rad2deg(1.0) / HUE_SIGMA_DEG * weight
    return np.array([radius * np.cos(h), radius * np.sin(h), chroma, np.log(max(m.mean(), 1e-4))], np.float32)


def plate_colour(frame: RGBDFrame, rack: RackModel, T_world_rack: np.ndarray, tolerance_m: float = 0.002
                 ) -> np.ndarray | None:
    """Median linear RGB (3,) of the rack's top plate seen in a view (points on the plate, away from every hole and
    from the rim), or None when fewer than 50 plate pixels are in view."""
    if frame.rgb is None or frame.depth_m is None or frame.T_world_camera is None:
        return None
    xyz = frame.xyz()
    valid = np.isfinite(xyz[..., 2])
    vy, vx = np.nonzero(valid)
    P = transform_points(invert(np.asarray(T_world_rack, float)) @ frame.T_world_camera, xyz[valid])
    px, py = rack.pitch_mm[0] / 1000, rack.pitch_mm[1] / 1000
    col = np.clip(np.rint(P[:, 0] / px + (rack.cols - 1) / 2), 0, rack.cols - 1)
    row = np.clip(np.rint((rack.rows - 1) / 2 - P[:, 1] / py), 0, rack.rows - 1)
    sxy = rack.slot_xy(row, col)
    d = np.hypot(P[:, 0] - sxy[..., 0], P[:, 1] - sxy[..., 1])
    hx, hy = rack.size_mm[0] / 2000 - 0.004, rack.size_mm[1] / 2000 - 0.004
    sel = np.abs(P[:, 2] - rack.top_height_mm / 1000) < tolerance_m
    sel &= (d > rack.slot_diameter_mm / 2000 + 0.0015) & (np.abs(P[:, 0]) < hx) & (np.abs(P[:, 1]) < hy)
    if sel.sum() < 50:
        return None
    lin = srgb_to_linear(frame.rgb[vy[sel], vx[sel]].astype(np.float32) / 255.0)
    # Only the lamp-lit part: tube shadows are lit by the (tinted) ambient alone, and how much of the plate they
    # cover changes from view to view, which would move the median's colour.
    lum = lin @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    return np.median(lin[lum >= np.percentile(lum, 50)], axis=0)


def clipped_fraction(rgb: np.ndarray, mask: np.ndarray) -> float:
    """Fraction of the mask's pixels with a clipped channel (8-bit value >= ``CLIPPED``)."""
    px = rgb[mask]
    return float((px >= CLIPPED).any(axis=1).mean()) if len(px) else 0.0


def cap_features(rgb: np.ndarray, caps: Caps, gain: np.ndarray | None = None, geometry: Caps | None = None
                 ) -> np.ndarray:
    """Scaled feature vectors (N, len(NAMES)) float32 of the caps extracted in one view, from that view's RGB image;
    ``gain`` (3,) multiplies the linear colour first (the view's plate correction, see ``view_gains``).
    ``geometry``: the same N caps extracted in other views, whose diameter, height and relief are used instead (the
    view with the least clipped colour is not always the one that sees the whole cap)."""
    geo = caps if geometry is None else geometry
    if len(geo) != len(caps):
        raise InputError(f"cap_features: {len(caps)} caps but geometry for {len(geo)}")
    F = np.zeros((len(caps), len(NAMES)), np.float32)
    for i in range(len(caps)):
        colour = region_colours(rgb, caps.masks[i], caps.center_px[i], gain)
        shape = [geo.diameter_mm[i], geo.height_above_rack_mm[i], geo.relief_mm[i]]
        F[i] = np.concatenate([colour, shape]).astype(np.float32) / SCALE
    return F


def region_colours(rgb: np.ndarray, mask: np.ndarray, center_px: np.ndarray, gain: np.ndarray | None = None
                   ) -> np.ndarray:
    """(8,) unscaled colour stats (``colour_stats``) of a cap's inner disc and outer ring: the mask's (H, W) pixels
    around ``center_px`` (u, v), radius R the 97th percentile of their distance from it."""
    ys, xs = np.nonzero(mask)
    px = rgb[ys, xs]
    ok = (px < CLIPPED).all(axis=1)  # a clipped channel has lost its value, and the pixel's hue with it
    lin = srgb_to_linear(px.astype(np.float32) / 255.0)
    if gain is not None:
        lin = lin * np.asarray(gain, np.float32)
    u, v = center_px
    r_px = np.hypot(xs - u, ys - v)
    R = max(float(np.percentile(r_px, 97)), 1.0)

    in_sel, out_sel = r_px < 0.45 * R, (r_px > 0.7 * R) & (r_px <= 0.95 * R)
    in_ok, out_ok = (in_sel & ok).sum() >= MIN_PIXELS, (out_sel & ok).sum() >= MIN_PIXELS
    inner = colour_stats(lin[in_sel & ok] if in_ok else lin[in_sel])
    outer = colour_stats(lin[out_sel & ok] if out_ok else lin[out_sel])
    # A region clipped throughout keeps its colour when it is clipped white (all channels: a white ring is white).
    # Clipped but coloured (the lit centre of a bright yellow cap: red and green clipped, blue not), its hue depends
    # on how strongly the lamp clipped it, so it takes the other region's colour.
    if not in_ok and out_ok and inner[2] > CLIPPED_CHROMA:
        inner = outer
    if not out_ok and in_ok and outer[2] > CLIPPED_CHROMA:
        outer = inner
    return np.concatenate([inner, outer])


def view_gains(plates: dict[str, np.ndarray | None], strength: float = 0.5) -> dict[str, np.ndarray | None]:
    """Per-view colour gains from each view's plate colour: (the scan's geometric-mean plate colour / the view's)
    ** ``strength``. Views without a plate measurement, or a scan with fewer than two, get None (no correction).

    Half strength by default: each close-up view sees another patch of the plate, under another lamp angle, with
    its own share of specular highlight (white, which on a yellow plate is most of the blue), so the plate's colour
    moves between views by about as much as the camera's white balance does. On the calibration scans (12 racks
    each of seeds 940 000 and 945 000, the offline Table III protocol) the cross-scan hue spread was 1.0 / 1.3 / 2.1
    (in units of the full-strength spread) at strength 1 / 0.5 / 0 on 940 000, but at strength 1 the scans of
    945 000 went wrong (matching 92.6-95.8 % at limits 12-14, against 99.8-99.96 % at 0.5; on one of its yellow
    racks the plate's blue moved by 18 % (sd) between views)."""
    seen = {k: np.maximum(v, 1e-4) for k, v in plates.items() if v is not None}
    if len(seen) < 2:
        return {k: None for k in plates}
    mean = np.exp(np.mean(np.log(np.stack(list(seen.values()))), axis=0))
    return {k: ((mean / seen[k]) ** strength).astype(np.float32) if k in seen else None for k in plates}


#: The scan-to-library registration (``register_features``) works on the log chromaticity log(R / G), log(B / G)
#: and log lightness (mean of the channel logs) of each region, where a gain per channel (the light's colour, the
#: camera's white balance, exposure) adds the same vector to every cap. Its units: the within-scan spread of known
#: types' caps on the calibration scans of seed 940 000 under the shifted appearance (RMS about the type's mean in
#: the same scan: red 0.49 / 0.15 / 0.41, heparin green 0.36 / 0.18 / 0.45, urine yellow 0.06 / 0.16 / 0.25;
#: pooled ~0.33 / 0.16 / 0.38), rounded down; the geometry keeps ``SCALE``'s units, so a tube only votes for
#: prototypes of its own size. Chosen once, not searched.
REGISTER_SCALE = np.array([0.3, 0.15, 0.3], np.float32)
#: Linear value added to each channel before its log (~8-bit sRGB 12): a red cap's green and blue are ~0.01.
CHANNEL_FLOOR = 0.004
#: (3, 9): a cast (a, b, c) in log(R / G), log(B / G), log lightness moves a registration-space vector by
#: (a, b, c) @ CAST_BASIS (both regions alike, the geometry not).
CAST_BASIS = np.zeros((3, 9), np.float32)
CAST_BASIS[[0, 1, 2], [0, 1, 2]] = CAST_BASIS[[0, 1, 2], [3, 4, 5]] = 1.0 / REGISTER_SCALE


def feature_colours(F: np.ndarray) -> np.ndarray:
    """(N, 2, 3) linear RGB of the inner and outer region recovered from scaled feature vectors F (N, len(NAMES)):
    the inverse of ``colour_stats`` (exact where a region's chroma is >= FULL_CHROMA; below GREY_CHROMA the hue
    is lost and taken as 0)."""
    F = np.asarray(F, np.float64).reshape(-1, len(NAMES)) * SCALE
    out = np.zeros((len(F), 2, 3))
    for r in range(2):
        hx, hy, chroma, light = (F[:, 4 * r + k] for k in range(4))
        h = np.mod(np.degrees(np.arctan2(hy, hx)), 360.0)
        c = np.clip(chroma, 0.0, 1.0)
        # HSV -> RGB with S = chroma, V = 1, then scaled to the channel mean exp(light)
        k = np.mod(np.array([5.0, 3.0, 1.0])[None] + h[:, None] / 60.0, 6.0)
        rgb = 1.0 - c[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
        out[:, r] = rgb * (np.exp(light) / rgb.mean(axis=1))[:, None]
    return out


def log_chromaticity(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) log(R / G), log(B / G) and the mean of the three logs of linear RGB (..., 3), each channel +
    ``CHANNEL_FLOOR``. A per-channel gain g adds (log gR / gG, log gB / gG, mean log g) where the channels are well
    above the floor."""
    lg = np.log(np.clip(np.asarray(rgb, np.float64), 0.0, None) + CHANNEL_FLOOR)
    return np.stack([lg[..., 0] - lg[..., 1], lg[..., 2] - lg[..., 1], lg.mean(axis=-1)], axis=-1)


def registration_space(F: np.ndarray) -> np.ndarray:
    """(N, 9) scaled feature vectors F (N, len(NAMES)) in the registration space: the log chromaticity and lightness
    of both regions in ``REGISTER_SCALE`` units, then diameter, height and relief in ``SCALE`` units."""
    F = np.asarray(F, np.float64).reshape(-1, len(NAMES))
    lc = log_chromaticity(feature_colours(F)) / REGISTER_SCALE
    return np.concatenate([lc.reshape(len(F), 6), F[:, 8:]], axis=1)


def with_gain(F: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Scaled feature vectors F (N, len(NAMES)) as if each cap's linear colour had been multiplied by ``gain`` (3,)
    (float32; the geometry unchanged)."""
    F = np.asarray(F, np.float32).reshape(-1, len(NAMES))
    out = F.copy()
    for i, rgb in enumerate(feature_colours(F) * np.asarray(gain, np.float64)):
        out[i, :8] = np.concatenate([colour_stats(rgb[:1].astype(np.float32)), colour_stats(rgb[1:].astype(np.float32))]
                                    ) / SCALE[:8]
    return out


def scan_cast(F: np.ndarray, prototypes: np.ndarray, config: RegisterConfig = RegisterConfig()) -> np.ndarray:
    """The correction (3,) float64 that ``register_features`` applies to the scan's features F (N, len(NAMES)) against
    the library's ``prototypes`` (M, len(NAMES)): log(R / G), log(B / G) and log lightness to add (minus the scan's
    cast; ``recognize.register.estimate_cast`` in ``registration_space``). Zeros when disabled, when no cast can be
    estimated (an empty library, one known type, a scan without known types) or when its colour part
    |(log R / G, log B / G)| is below ``config.min_chroma_cast`` (the noise of the estimate under the light the
    features were calibrated on: a change of exposure alone never triggers it)."""
    F = np.asarray(F, np.float32).reshape(-1, len(NAMES))
    if not config.enabled:
        return np.zeros(3)
    P = np.asarray(prototypes, np.float32).reshape(-1, len(NAMES))
    c = estimate_cast(registration_space(F), registration_space(P), CAST_BASIS, config)
    return c if np.hypot(c[0], c[1]) >= config.min_chroma_cast else np.zeros(3)


def register_features(F: np.ndarray, prototypes: np.ndarray, config: RegisterConfig = RegisterConfig(),
                      cast: np.ndarray | None = None) -> np.ndarray:
    """The scan's features F (N, len(NAMES)) with its colour cast against the library's ``prototypes`` (M,
    len(NAMES)) removed, as float32: ``cast`` (the correction of ``scan_cast``, computed here when None) applied
    as a per-channel gain; F itself when that correction is zero."""
    F = np.asarray(F, np.float32).reshape(-1, len(NAMES))
    c = scan_cast(F, prototypes, config) if cast is None else np.asarray(cast, np.float64)
    if not c.any():
        return F
    a, b, light = c
    lg = light - (a + b) / 3.0  # the green gain's log: the mean of the three logs moves by ``light``
    return with_gain(F, np.exp([a + lg, lg, b + lg]))


def register_scan(F: np.ndarray, prototypes: np.ndarray, spreads: np.ndarray, config: RegisterConfig = RegisterConfig(),
                  openset: OpenSetConfig = OpenSetConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(features (N, len(NAMES)) float32 to match, the correction (3,) applied): the scan's features F with its
    colour cast removed (``scan_cast``, ``register_features``) when the corrected features match at least
    ``config.min_matched_gain`` x N more tubes than F does against the library's ``prototypes`` (M, len(NAMES))
    with their ``spreads`` (M,) under ``openset``'s limits; otherwise F itself and zeros. Under the light the
    features were calibrated on, a spurious cast (a look-alike pulled onto its twin) matches no more tubes."""
    F = np.asarray(F, np.float32).reshape(-1, len(NAMES))
    c = scan_cast(F, prototypes, config)
    if not c.any():
        return F, c
    P = np.asarray(prototypes, np.float32).reshape(-1, len(NAMES))
    Fr = register_features(F, P, config, c)
    n0 = int((match_known(F, P, spreads, openset)[0] >= 0).sum())
    n1 = int((match_known(Fr, P, spreads, openset)[0] >= 0).sum())
    if n1 - n0 < config.min_matched_gain * len(F):
        return F, np.zeros(3)
    return Fr, c
