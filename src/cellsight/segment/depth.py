"""Classical depth segmenter for elongated parts seen from above (camshafts on a pallet), no training needed.

Steps: fill narrow measurement holes (specular dropouts on metal), a 5x5 median, drop pixels more than ``band_mm``
below their local top (a height band: support and floor), cut the image wherever two neighbouring pixels differ by
more than ``step_mm`` (gaps between shafts and layers are >= 30 mm deep; a shaft's own steps — lobes 6 mm, flange
12 mm, spline tail 7 mm — are smaller), 4-connected components of what is left, then keep
the components shaped like a shaft: long, of plausible width, and curved across (``relief``: the edges lie deeper
than the centre line; flat strips of floor seen between shafts have none).

Thresholds are metric and converted to pixels with the frame's focal length and median depth, so the same config
works at any resolution.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from cellsight.core.errors import InputError, NoDataError, UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.instances import Instances

#: A frame with fewer valid depth pixels than this share shows nothing we can work on.
MIN_VALID_SHARE = 0.01


class Segmenter(Protocol):
    """A backend: ``segment(frame)`` -> Instances with (N, H, W) masks and scores in [0, 1]."""

    def segment(self, frame: RGBDFrame) -> Instances: ...


@dataclass(frozen=True)
class DepthSegmenterConfig:
    """Defaults fit camshafts (diameter 42-45 mm, 500-800 mm long) seen from ~0.8 m."""

    step_mm: float = 15.0  # neighbour depth step that separates parts (largest own step: flange 10 mm)
    band_mm: float = 28.0  # pixels deeper than this below the local top are floor/support (body radius 22 mm)
    local_mm: float = 24.0  # window of the local top (less than a shaft's width: a higher neighbour stays out)
    hole_mm: float = 4.0  # holes (NaN) narrower than this are filled from their surroundings
    min_length_m: float = 0.12  # shorter pieces are not shafts (a shaft cut at the image border still counts)
    min_width_m: float = 0.012  # a visible sliver of a covered shaft is still reported (the planner rejects it)
    max_width_m: float = 0.085  # two shafts side by side would be wider than a flange (64 mm)
    min_relief_mm: float = 3.0  # centre line at least this much above the edges: a cylinder, not a floor strip
    full_relief_mm: float = 8.0  # relief that earns score 1

    @classmethod
    def for_shaft(cls, diameter_mm: tuple[float, float], length_mm: tuple[float, float],
                  head_diameter_mm: float | None = None) -> DepthSegmenterConfig:
        """Thresholds that encode the part's size, from its drawing (product.yaml): the shipped camshafts (42-45 mm,
        500-800 mm, 64 mm flange) give exactly the defaults above.

        - ``band_mm`` = d_max / 2 + 5.5: below the local top by more than the visible half of the body is support;
        - ``local_mm`` = d_max / 2 + 1.5: the local-top window stays narrower than a shaft;
        - ``step_mm`` = 1.5 x the flange's step (head_d - d_max) / 2, within 15-20 (a shaft's own steps never cut it,
          the >= 30 mm gaps always do);
        - ``min_length_m`` = min(0.12, 0.24 x length_min); ``max_width_m`` = max(2 d_min + 1, head_d + 10) mm (two
          bodies side by side are wider; a flange is not);
        - ``min_relief_mm`` / ``full_relief_mm`` = d_min / 14 and 4 d_min / 21 (a cylinder's relief grows with its
          radius)."""
        d_lo, d_hi = diameter_mm
        head = head_diameter_mm if head_diameter_mm is not None else max(64.0, d_hi + 19.0)
        return cls(step_mm=round(min(20.0, max(15.0, 1.5 * (head - d_hi) / 2)), 3), band_mm=round(d_hi / 2 + 5.5, 3),
                   local_mm=round(d_hi / 2 + 1.5, 3), min_length_m=round(min(0.12, 0.24 * length_mm[0] / 1000), 4),
                   max_width_m=round(max(2 * d_lo + 1, head + 10) / 1000, 4),
                   min_relief_mm=round(d_lo / 14, 3), full_relief_mm=round(4 * d_lo / 21, 3))


def _odd(n: float) -> int:
    k = max(1, int(round(n)))
    return k if k % 2 else k + 1


class DepthSegmenter:
    """``DepthSegmenter(config).segment(frame)``: instances of shaft-like surfaces (masks are visible pixels).
    ``data``: ``length_m``, ``width_m`` (visible extent), ``relief_mm``, ``depth_m`` (median)."""

    def __init__(self, config: DepthSegmenterConfig | None = None):
        self.config = config or DepthSegmenterConfig()

    def segment(self, frame: RGBDFrame) -> Instances:
        if frame.depth_m is None:
            raise InputError("the depth segmenter needs depth (depth.png); this frame has only RGB")
        c, K = self.config, frame.intrinsics
        z = np.asarray(frame.depth_m, np.float32)
        valid = np.isfinite(z) & (z > 0)
        if valid.mean() < MIN_VALID_SHARE:
            raise NoDataError(f"nothing in view: only {int(valid.sum())} of {valid.size} depth pixels are valid")
        z_med = float(np.median(z[valid]))
        px_per_m = K.fx / z_med
        # Fill narrow holes with the nearest-higher surface (min depth): specular stripes along a shaft's top.
        k = _odd(c.hole_mm / 1000 * px_per_m)
        if k > 1:
            kern = np.ones((k, k), np.uint8)
            closed = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_CLOSE, kern).astype(bool)
            holes = closed & ~valid
            if holes.any():
                zmin = cv2.erode(np.where(valid, z, np.float32(1e4)), kern)
                z = np.where(holes, zmin, z)
                valid = closed & (z < 1e3)
        z = np.where(valid, z, np.float32(0.0))
        z = cv2.medianBlur(z, 5)
        valid &= z > 0
        step = np.float32(c.step_mm / 1000)
        # Height band: what lies far below the local top is support or floor; removing it detaches shafts whose
        # flange touches the layer below (depth is continuous down the flange face to the support).
        kw = _odd(c.local_mm / 1000 * px_per_m)
        z_top = cv2.erode(np.where(valid, z, np.float32(1e4)), np.ones((kw, kw), np.uint8))
        cut = ~valid | (z > z_top + np.float32(c.band_mm / 1000))
        dx = np.abs(z[:, 1:] - z[:, :-1]) > step
        dy = np.abs(z[1:, :] - z[:-1, :]) > step
        cut[:, 1:] |= dx
        cut[:, :-1] |= dx
        cut[1:, :] |= dy
        cut[:-1, :] |= dy
        n, labels, stats, _ = cv2.connectedComponentsWithStats((~cut).astype(np.uint8), connectivity=4)
        min_px = (c.min_length_m * c.min_width_m) * px_per_m**2 * 0.5
        masks, boxes, scores, data = [], [], [], {"length_m": [], "width_m": [], "relief_mm": [], "depth_m": []}
        H, W = z.shape
        for i in range(1, n):
            x0, y0, w, h, area = stats[i]
            if area < min_px:
                continue
            sub = labels[y0:y0 + h, x0:x0 + w] == i
            vs, us = np.nonzero(sub)
            zz = z[y0:y0 + h, x0:x0 + w][sub]
            zi = float(np.median(zz))
            m_per_px = zi / K.fx
            step = max(1, len(us) // 8000)  # shape statistics from a fixed-stride subsample
            pts = np.stack([us[::step], vs[::step]], 1).astype(np.float32)
            zz = zz[::step]
            ctr = pts.mean(0)
            evals, evecs = np.linalg.eigh(np.cov((pts - ctr).T))
            a, b = evecs[:, 1], evecs[:, 0]
            pa, pb = (pts - ctr) @ a, (pts - ctr) @ b
            length, width = float(np.ptp(pa) + 1) * m_per_px, float(np.percentile(pb, 98) - np.percentile(pb, 2)
                                                                      + 1) * m_per_px
            if length < c.min_length_m or not c.min_width_m <= width <= c.max_width_m:
                continue
            bc = pb - np.median(pb)
            half = max(np.percentile(np.abs(bc), 95), 1.0)
            centre, edge = np.abs(bc) < 0.25 * half, np.abs(bc) > 0.6 * half
            if centre.sum() < 10 or edge.sum() < 10:
                continue
            relief = (float(np.median(zz[edge])) - float(np.median(zz[centre]))) * 1000
            if relief < c.min_relief_mm:
                continue
            m = np.zeros((H, W), bool)
            m[y0:y0 + h, x0:x0 + w] = sub
            masks.append(m)
            boxes.append((x0, y0, x0 + w, y0 + h))
            scores.append(min(1.0, relief / c.full_relief_mm))
            for key, v in (("length_m", length), ("width_m", width), ("relief_mm", relief), ("depth_m", zi)):
                data[key].append(v)
        if not masks:
            return Instances.empty(H, W)
        return Instances(np.array(boxes, np.float32), np.stack(masks), np.array(scores, np.float32),
                         data={k: np.array(v, np.float32) for k, v in data.items()})


def _masknet(path: str | None = None) -> Segmenter:
    from cellsight.segment.masknet.infer import cached_segmenter

    return cached_segmenter(path)


#: Backends by name: factories taking an optional argument (``name:ARG`` on the command line, e.g.
#: ``masknet:models_out/masknet`` for a model folder of your own).
SEGMENTERS: dict[str, Callable[..., Segmenter]] = {"depth": lambda arg=None: DepthSegmenter(), "masknet": _masknet}


def get_segmenter(name: str = "depth") -> Segmenter:
    """A segmenter backend by name (``SEGMENTERS``), optionally ``name:ARG`` (the model folder for masknet)."""
    base, _, arg = name.partition(":")
    if base not in SEGMENTERS:
        raise UsageError(f"unknown segmenter {base!r}; choose one of {', '.join(SEGMENTERS)}")
    return SEGMENTERS[base](arg or None)
