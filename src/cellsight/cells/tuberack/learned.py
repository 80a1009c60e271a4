"""Learned occupancy (the tube-rack paper's design): a depth image -> small ResNet -> rows x cols logits (BCE).

Input: the frame's depth (sensor metres, or Depth Anything V2 relative depth for RGB-only frames) resized to
``INPUT_HW`` and normalised per image by its median and median absolute deviation, so metric and relative depth
look alike; a second channel marks valid pixels. Trained on simulator scans with pose noise
(``cellsight train occupancy``); what ships is the ONNX export, run with onnxruntime.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

INPUT_HW = (96, 128)
MODEL_FILE = "occupancy/occupancy_cnn.onnx"


def normalise_depth(depth: np.ndarray, inverse: bool = False) -> np.ndarray:
    """(H, W) depth (NaN invalid) -> (2, h, w) float32: robustly standardised depth (near = negative) and validity.
    ``inverse`` for disparity-like inputs (Depth Anything's relative output): their sign is flipped."""
    valid = np.isfinite(depth) & (depth > 0 if not inverse else np.isfinite(depth))
    d = np.where(valid, depth, 0.0).astype(np.float32)
    if inverse:
        d = -d
    h, w = INPUT_HW
    v = valid.astype(np.float32)
    # Area resize of value and validity, then divide: invalid pixels do not drag the average toward 0.
    num = cv2.resize(d * v, (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(v, (w, h), interpolation=cv2.INTER_AREA)
    small = np.where(den > 0.2, num / np.maximum(den, 1e-6), np.nan)
    ok = np.isfinite(small)
    if ok.sum() < 10:
        return np.zeros((2, h, w), np.float32)
    med = float(np.median(small[ok]))
    mad = float(np.median(np.abs(small[ok] - med))) + 1e-6
    x = np.where(ok, np.clip((small - med) / (3 * mad), -4, 4), 0.0)
    return np.stack([x, ok.astype(np.float32)]).astype(np.float32)


def build_model(rows: int = 5, cols: int = 10, width: int = 24) -> Any:
    """PyTorch model (training only): 4 residual stages (stride 2 each) and a linear head over the flattened
    6 x 8 feature map, so the head keeps the slots' layout."""
    import torch
    from torch import nn

    class Block(nn.Module):
        def __init__(self, cin: int, cout: int, stride: int):
            super().__init__()
            self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.b1 = nn.BatchNorm2d(cout)
            self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.b2 = nn.BatchNorm2d(cout)
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = torch.relu(self.b1(self.c1(x)))
            return torch.relu(self.b2(self.c2(y)) + self.skip(x))

    class OccupancyNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            c = width
            self.stem = nn.Sequential(nn.Conv2d(2, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU())
            self.stages = nn.Sequential(Block(c, c, 2), Block(c, 2 * c, 2), Block(2 * c, 3 * c, 2),
                                        Block(3 * c, 4 * c, 2))
            fh, fw = INPUT_HW[0] // 16, INPUT_HW[1] // 16
            self.drop = nn.Dropout(0.2)
            self.head = nn.Linear(4 * c * fh * fw, rows * cols)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.head(self.drop(torch.flatten(self.stages(self.stem(x)), 1)))

    return OccupancyNet()


def predict_probabilities(depth: np.ndarray, rows: int, cols: int, inverse: bool = False) -> np.ndarray:
    """(rows, cols) occupancy probabilities from the shipped ONNX model."""
    from cellsight.models.runtime import shipped

    x = normalise_depth(depth, inverse)[None]
    logits = shipped(MODEL_FILE).run(x)[0]
    if logits.size != rows * cols:
        from cellsight.core.errors import UsageError

        raise UsageError(f"the learned model predicts {logits.size} slots but the rack has {rows * cols}")
    return (1.0 / (1.0 + np.exp(-logits))).reshape(rows, cols)
