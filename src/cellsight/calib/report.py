"""Residual report image (rug + histogram, like the depalletizing paper's Fig. 18), drawn with OpenCV."""

from __future__ import annotations

import cv2
import numpy as np


def residual_plot(residuals_mm: np.ndarray, title: str, inliers: np.ndarray | None = None,
                  size: tuple[int, int] = (640, 360)) -> np.ndarray:
    """BGR image: histogram of residuals (mm) with a rug of the individual values; outliers in red."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    r = np.asarray(residuals_mm, float)
    inl = np.ones(len(r), bool) if inliers is None else np.asarray(inliers, bool)
    x0, x1, y0, y1 = 50, W - 20, 40, H - 60
    top = max(float(r.max()) * 1.1, 1e-3) if len(r) else 1.0
    bins = np.linspace(0, top, 16)
    hist, _ = np.histogram(r[inl], bins)
    hmax = max(int(hist.max()) if len(hist) else 1, 1)
    for i, h in enumerate(hist):
        xa = int(x0 + (x1 - x0) * bins[i] / top)
        xb = int(x0 + (x1 - x0) * bins[i + 1] / top) - 2
        ya = int(y1 - (y1 - y0) * h / hmax)
        cv2.rectangle(img, (xa, ya), (xb, y1), (200, 140, 60), -1)
    for v, ok in zip(r, inl):
        x = int(x0 + (x1 - x0) * v / top)
        cv2.line(img, (x, y1 + 8), (x, y1 + 22), (40, 40, 40) if ok else (0, 0, 220), 2)
    cv2.line(img, (x0, y1), (x1, y1), (0, 0, 0), 1)
    for k in range(6):
        v = top * k / 5
        x = int(x0 + (x1 - x0) * k / 5)
        cv2.putText(img, f"{v:.2f}", (x - 15, H - 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "residual (mm)", (W // 2 - 50, H - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    stats = title
    if inl.any():
        stats = f"{title}: mean {r[inl].mean():.2f} mm, max {r[inl].max():.2f} mm, n={int(inl.sum())}"
    cv2.putText(img, stats, (x0, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img
