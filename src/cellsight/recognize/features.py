"""Cap features for open-set type recognition: colour of the cap's centre and rim, and its metric geometry.

Default vector (each component divided by its typical within-type spread on simulated caps, so one unit is "one
sigma"; see ``SCALE``):

- centre colour and rim colour (CIELAB L, a, b medians over the inner disc r < 0.45 R and the outer ring
  0.65 R < r < R): a ring cap (sst_gold, citrate_blue) differs between the two, the paper's look-alikes of close hue
  differ in a, b. L is down-weighted (exposure varies by +-12 % between scans).
- diameter (mm) and height of the cap top above the rack (mm, i.e. tube length + cap): separate the same-colour
  look-alikes of different size (serum_red 13x100 vs 16x100), which the paper's embedding confused.
- relief (mm): height of the highest surface above the median top surface — a raised centre stands out.
"""

from __future__ import annotations

import cv2
import numpy as np

from cellsight.cells.tuberack.caps import Cap

NAMES = ("L_in", "a_in", "b_in", "L_out", "a_out", "b_out", "diameter_mm", "height_mm", "relief_mm")
#: Within-type spread of each component measured on simulated D405 local views of the look-alike types (L varies
#: most: exposure; the diameter least: 0.04-0.14 mm); features are divided by it, so distances count sigmas.
SCALE = np.array([10.0, 2.5, 1.5, 10.0, 2.5, 1.5, 0.15, 0.25, 0.3], np.float32)


def _lab_stats(lab: np.ndarray) -> np.ndarray:
    if len(lab) == 0:
        return np.zeros(3, np.float32)
    return np.median(lab, axis=0).astype(np.float32)


def cap_features(rgb: np.ndarray, cap: Cap, points_rack: np.ndarray | None = None) -> np.ndarray:
    """Scaled feature vector (len(NAMES),) of one extracted cap in its view's RGB image."""
    ys, xs = np.nonzero(cap.mask)
    lab = cv2.cvtColor(rgb[ys, xs][None].astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)[0]
    u, v = cap.center_px
    r_px = np.hypot(xs - u, ys - v)
    R = max(float(np.percentile(r_px, 97)), 1.0)
    inner = _lab_stats(lab[r_px < 0.45 * R])
    outer = _lab_stats(lab[(r_px > 0.65 * R) & (r_px <= R)])
    f = np.concatenate([inner, outer, [cap.diameter_mm, cap.height_above_rack_mm, cap.relief_mm]]).astype(np.float32)
    return f / SCALE
