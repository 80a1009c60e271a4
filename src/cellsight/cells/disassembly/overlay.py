"""Overlay PNG of detected gaps on the RGB-D frame's image (or its depth, colourised, when there is no RGB)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cellsight.cells.disassembly.gaps import GapResult
from cellsight.core.files import write_image
from cellsight.core.frame import RGBDFrame

_COLORS = [(230, 60, 60), (60, 200, 90), (70, 110, 240), (240, 200, 40), (200, 80, 220), (40, 210, 220)]


def gaps_overlay(frame: RGBDFrame, result: GapResult) -> np.ndarray:
    """(H, W, 3) uint8 RGB: each gap's pixels tinted, outlined and labelled with its volume."""
    if frame.rgb is not None:
        img = frame.rgb.copy()
    else:
        d = np.nan_to_num(frame.depth_m, nan=0.0)
        ok = d > 0
        lo, hi = (np.percentile(d[ok], [1, 99]) if ok.any() else (0.0, 1.0))
        g = np.clip((d - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
        img = cv2.cvtColor(cv2.applyColorMap(g, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    for k, gap in enumerate(result.gaps):
        if gap.mask is None:
            continue
        c = np.array(_COLORS[k % len(_COLORS)])
        img[gap.mask] = (0.45 * img[gap.mask] + 0.55 * c).astype(np.uint8)
        contours, _ = cv2.findContours(gap.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, tuple(int(v) for v in c), 2)
        vv, uu = np.nonzero(gap.mask)
        cv2.putText(img, f"{gap.volume_cm3:.2f} cm3", (int(uu.mean()) - 30, int(vv.mean())),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def write_overlay(img: np.ndarray, path: str | Path) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_image(p, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
