"""Cap features for open-set type recognition: colour of the cap's centre and rim, and its metric geometry.

Default vector (``FEATURE_VERSION`` "cap-v2"; each component divided by its spread across scans on simulated caps,
``SCALE``, so one unit is "one sigma" of what the same type does between racks, lamps and cameras):

- per region (the inner disc r < 0.45 R and the outer ring 0.6 R < r < 0.85 R, short of the border, whose pixels
  mix with what lies around the cap; a ring cap differs between the two):
  hue, chroma and lightness of the median colour in *linear* RGB. Hue is the angle of the colour around the grey
  axis: a change of lamp intensity or exposure scales every channel and a white specular highlight adds the same
  amount to every channel, and neither moves the hue. It is embedded as chroma-weighted (cos, sin), so the hue of a
  near-grey cap, which is noise, weighs nothing. Chroma = (max - min) / max; lightness = log of the channel mean,
  down-weighted (it follows the lighting).
- per view, the colour is first corrected by the rack plate seen in that view, relative to the scan's mean plate
  colour: what the camera's exposure and white balance did to this view alone is undone. Clipped pixels (a channel
  >= 250) are left out; a region clipped throughout takes the other region's colour.
- diameter (mm) and height of the cap top above the rack (mm, i.e. tube length + cap): separate the same-colour
  look-alikes of different size (serum_red 13x100 vs 16x100), which the paper's embedding confused.
- relief (mm): height of the highest surface above the median top surface — a raised centre stands out.

The first version ("cap-v1": CIELAB medians) mixed the lighting into a* and b*: a cap's a*, b* moved by 2-4 units
between scans (their lightness changes with the lamp), so known types came back as new ones.
"""

from __future__ import annotations

import cv2
import numpy as np

from cellsight.cells.tuberack.caps import Cap
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import transform_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert

FEATURE_VERSION = "cap-v2"
NAMES = ("hue_x_in", "hue_y_in", "chroma_in", "light_in", "hue_x_out", "hue_y_out", "chroma_out", "light_out",
         "diameter_mm", "height_mm", "relief_mm")
#: Spread of each component across scans on simulated D405 scans of seed 940 000 (8 racks of the six benchmark
#: types; calibration only, the benchmark uses 930 000): robust sigma per type, median over the types, rounded up
#: where a type's tail is heavier (chroma 0.06-0.09 -> 0.1, log lightness 0.2-0.3 -> 0.5, diameter 0.04-0.12 mm ->
#: 0.2). Hue sigma ~1 degree for a saturated cap; 2 degrees leaves room for the clipped centre of a bright yellow.
HUE_SIGMA_DEG = 2.0
SCALE = np.array([1.0, 1.0, 0.1, 0.5, 1.0, 1.0, 0.1, 0.5, 0.2, 0.3, 0.3], np.float32)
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


def cap_features(rgb: np.ndarray, cap: Cap, gain: np.ndarray | None = None) -> np.ndarray:
    """Scaled feature vector (len(NAMES),) of one extracted cap in its view's RGB image; ``gain`` (3,) multiplies
    the linear colour first (the view's plate correction, see ``view_gain``)."""
    ys, xs = np.nonzero(cap.mask)
    px = rgb[ys, xs]
    ok = (px < CLIPPED).all(axis=1)  # a clipped channel has lost its value, and the pixel's hue with it
    lin = srgb_to_linear(px.astype(np.float32) / 255.0)
    if gain is not None:
        lin = lin * np.asarray(gain, np.float32)
    u, v = cap.center_px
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
    f = np.concatenate([inner, outer, [cap.diameter_mm, cap.height_above_rack_mm, cap.relief_mm]]).astype(np.float32)
    return f / SCALE


def view_gains(plates: dict[str, np.ndarray | None]) -> dict[str, np.ndarray | None]:
    """Per-view colour gains from each view's plate colour: the scan's (geometric) mean plate colour / the view's.
    Views without a plate measurement, or a scan with fewer than two, get None (no correction)."""
    seen = {k: np.maximum(v, 1e-4) for k, v in plates.items() if v is not None}
    if len(seen) < 2:
        return {k: None for k in plates}
    mean = np.exp(np.mean(np.log(np.stack(list(seen.values()))), axis=0))
    return {k: (mean / seen[k]).astype(np.float32) if k in seen else None for k in plates}
