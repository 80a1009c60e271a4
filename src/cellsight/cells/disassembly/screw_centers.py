"""Screw-centre heatmap network: the candidate source that does not need circle edges.

A small fully convolutional network (CenterNet-style) looks at the whole image, rescaled so that the expected head
radius is ``R_REF`` input pixels, and predicts per ``STRIDE`` x ``STRIDE`` cell a screw-centre probability and the
head radius. Its peaks are candidates that Hough and the blob detector miss (a black head on a dark board seen at
45 degrees has no clean circular edge but is still a screw to a network that sees its context), and its heatmap
gives every candidate of any source a second score. Trained by ``cellsight train screws`` on simulated drives,
shipped as ``models/screws/screw_centers.onnx``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

CENTER_MODEL = "screw_centers.onnx"
R_REF = 4.0  # expected head radius at the network's input, pixels
STRIDE = 2  # one heatmap cell = STRIDE x STRIDE input pixels
PAD = 16  # input sides are padded to a multiple of this (three stride-2 stages)


def input_scale(r: tuple[float, float]) -> float:
    """Resize factor that brings the expected radius (geometric mean of the range) to ``R_REF``."""
    return R_REF / float(np.sqrt(r[0] * r[1]))


def to_cell(u: Any, scale: float) -> Any:
    """Image pixel coordinate -> heatmap cell coordinate (pixel centres at integers; OpenCV's resize convention)."""
    return (u + 0.5) * scale / STRIDE - 0.5


def to_image(c: Any, scale: float) -> Any:
    """Heatmap cell coordinate -> image pixel coordinate (the inverse of ``to_cell``)."""
    return (c + 0.5) * STRIDE / scale - 0.5


def net_input(rgb: np.ndarray, scale: float) -> np.ndarray:
    """(1, 3, h, w) float32: the image resized by ``scale``, standardised, zero-padded to a multiple of PAD."""
    h, w = rgb.shape[:2]
    nh, nw = max(PAD, round(h * scale)), max(PAD, round(w * scale))
    img = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    ph, pw = -nh % PAD, -nw % PAD
    x = (img.astype(np.float32) / 255.0 - 0.5) / 0.25
    x = np.pad(x, ((0, ph), (0, pw), (0, 0)))
    return x.transpose(2, 0, 1)[None].copy()


def build_center_model(width: int = 16) -> Any:
    """PyTorch model (training only): encoder at strides 1/2/4/8 of the input, a decoder back to stride 2 with skip
    connections, and a 1x1 head with two channels: centre logit and log radius (in heatmap cells)."""
    import torch
    from torch import nn

    def cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    c = width

    class CenterNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.e1 = nn.Sequential(cbr(3, c), cbr(c, c))
            self.e2 = nn.Sequential(cbr(c, 2 * c, 2), cbr(2 * c, 2 * c))
            self.e3 = nn.Sequential(cbr(2 * c, 4 * c, 2), cbr(4 * c, 4 * c))
            self.e4 = nn.Sequential(cbr(4 * c, 4 * c, 2), cbr(4 * c, 4 * c))
            self.d3 = cbr(8 * c, 4 * c)
            self.d2 = nn.Sequential(cbr(6 * c, 2 * c), cbr(2 * c, 2 * c))
            self.head = nn.Conv2d(2 * c, 2, 1)
            nn.init.constant_(self.head.bias, 0.0)
            with torch.no_grad():
                self.head.bias[0] = -4.0  # start near the background prior (CenterNet)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            f2 = self.e2(self.e1(x))
            f3 = self.e3(f2)
            f4 = self.e4(f3)
            up = nn.functional.interpolate
            y = self.d3(torch.cat([up(f4, scale_factor=2.0, mode="nearest"), f3], 1))
            y = self.d2(torch.cat([up(y, scale_factor=2.0, mode="nearest"), f2], 1))
            return self.head(y)

    return CenterNet()


def decode(out: np.ndarray, scale: float, shape: tuple[int, int], threshold: float, max_peaks: int = 400
           ) -> np.ndarray:
    """Network output (1, 2, H, W) -> candidates (N, 4) u, v, radius (original pixels), peak probability. Peaks are
    3 x 3 local maxima above ``threshold``; their position is refined by the probability-weighted centroid of the
    3 x 3 window."""
    hm = 1.0 / (1.0 + np.exp(-out[0, 0]))
    peak = (hm >= cv2.dilate(hm, np.ones((3, 3), np.uint8))) & (hm >= threshold)
    ys, xs = np.nonzero(peak)
    if len(ys) > max_peaks:
        keep = np.argsort(-hm[ys, xs])[:max_peaks]
        ys, xs = ys[keep], xs[keep]
    padded = np.pad(hm, 1)
    win = np.stack([padded[ys + 1 + dy, xs + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], 1)
    off = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], float)
    w = win / np.maximum(win.sum(1, keepdims=True), 1e-9)
    cy, cx = ys + w @ off[:, 0], xs + w @ off[:, 1]
    u, v = to_image(cx, scale), to_image(cy, scale)
    r = np.exp(out[0, 1, ys, xs]) * STRIDE / scale
    inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    return np.column_stack([u, v, r, hm[ys, xs]])[inside]


def sample(out: np.ndarray, scale: float, uv: np.ndarray) -> np.ndarray:
    """Heatmap probability at image points (N, 2): the 3 x 3 maximum around each point's cell (a candidate's
    centre may sit a cell off the network's peak)."""
    hm = 1.0 / (1.0 + np.exp(-out[0, 0]))
    hm = cv2.dilate(hm, np.ones((3, 3), np.uint8))
    H, W = hm.shape
    cx = np.clip(np.round(to_cell(uv[:, 0], scale)).astype(int), 0, W - 1)
    cy = np.clip(np.round(to_cell(uv[:, 1], scale)).astype(int), 0, H - 1)
    return hm[cy, cx].astype(np.float32)


class CenterModel:
    """The shipped heatmap network: ``model(rgb, r)`` -> (raw output, scale)."""

    def __init__(self, path: Path):
        from cellsight.models.runtime import OnnxModel

        self.net = OnnxModel(path)

    def __call__(self, rgb: np.ndarray, r: tuple[float, float]) -> tuple[np.ndarray, float]:
        s = input_scale(r)
        return self.net.run(net_input(rgb, s)), s


def get_center_model(model_dir: Path) -> CenterModel | None:
    """The heatmap network in ``model_dir`` (cached), or None when that folder has none."""
    path = Path(model_dir) / CENTER_MODEL
    if not path.is_file():
        return None
    from cellsight.models.runtime import cached_model

    return cached_model("screw-centers", str(path.resolve()), lambda: CenterModel(path))
