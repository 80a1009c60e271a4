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


# --- rack-aligned design (what `learned` runs on frames with depth) ---------------------------------------------
#
# The rack is localised first (the same plane fit + grid alignment as the geometric method), every depth point is
# mapped into the rack frame and rasterised top-down (max height per ``SLOT_GRID_MM`` cell), and one small CNN,
# shared by all slots, decides each slot from a ``SLOT_PATCH`` x ``SLOT_PATCH`` patch centred on it. Perspective,
# rack pose and camera height are removed before the network sees anything, every frame gives rows x cols training
# samples, and the model works for any rack whose pitch is close to the one it was trained on.

SLOT_MODEL_FILE = "occupancy_slots/occupancy_slots.onnx"
SLOT_GRID_MM = 1.0
SLOT_PATCH = 40  # cells: 40 mm, the slot and half of each neighbour (pitch ~21 mm)
HEIGHT_SCALE_M = 0.03  # height above the plate / this -> channel 0 (caps sit 20-80 mm above the plate)


def rack_height_map(frame: Any, rack: Any, T_camera_rack: np.ndarray, grid_mm: float = SLOT_GRID_MM,
                    margin_mm: float = SLOT_PATCH / 2) -> np.ndarray:
    """(2, H, W) float32 top-down map of the rack from a depth frame: channel 0 = highest point per cell (height
    above the top plate / ``HEIGHT_SCALE_M``, clipped to [-1, 3]; 0 where nothing was seen), channel 1 = 1 where a
    point fell. Raster column grows with rack x (slot column), raster row with slot row (rack -y); the map spans
    the rack's footprint plus ``margin_mm`` on every side."""
    from cellsight.core.geometry import transform_points
    from cellsight.core.transforms import invert

    g = grid_mm / 1000
    hx, hy = rack.size_mm[0] / 2000 + margin_mm / 1000, rack.size_mm[1] / 2000 + margin_mm / 1000
    W, H = int(round(2 * hx / g)), int(round(2 * hy / g))
    xyz = frame.xyz()
    pts = xyz[np.isfinite(xyz[..., 2])]
    P = transform_points(invert(T_camera_rack), pts)
    ix = np.floor((P[:, 0] + hx) / g).astype(np.int64)
    iy = np.floor((hy - P[:, 1]) / g).astype(np.int64)
    ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    flat = iy[ok] * W + ix[ok]
    h = np.clip((P[ok, 2] - rack.top_height_mm / 1000) / HEIGHT_SCALE_M, -1.0, 3.0).astype(np.float32)
    top = np.full(W * H, -np.inf, np.float32)
    np.maximum.at(top, flat, h)
    seen = np.isfinite(top)
    out = np.zeros((2, H * W), np.float32)
    out[0, seen], out[1, seen] = top[seen], 1.0
    return out.reshape(2, H, W)


def slot_patches(hmap: np.ndarray, rack: Any, grid_mm: float = SLOT_GRID_MM, margin_mm: float = SLOT_PATCH / 2
                 ) -> np.ndarray:
    """(rows * cols, 2, SLOT_PATCH, SLOT_PATCH) patches of a ``rack_height_map``, row-major, each centred on its
    slot."""
    r, c = np.meshgrid(np.arange(rack.rows), np.arange(rack.cols), indexing="ij")
    xy = rack.slot_xy(r, c).reshape(-1, 2) * 1000  # mm
    hx, hy = rack.size_mm[0] / 2 + margin_mm, rack.size_mm[1] / 2 + margin_mm
    cols = np.round((xy[:, 0] + hx) / grid_mm).astype(int) - SLOT_PATCH // 2
    rows = np.round((hy - xy[:, 1]) / grid_mm).astype(int) - SLOT_PATCH // 2
    pad = SLOT_PATCH
    padded = np.pad(hmap, ((0, 0), (pad, pad), (pad, pad)))
    return np.stack([padded[:, y + pad:y + pad + SLOT_PATCH, x + pad:x + pad + SLOT_PATCH]
                     for y, x in zip(rows, cols)]).astype(np.float32)


def slot_inputs(frame: Any, rack: Any, T_camera_rack: np.ndarray) -> np.ndarray:
    """The slot model's input for a frame with depth and a localised rack."""
    return slot_patches(rack_height_map(frame, rack, T_camera_rack), rack)


def build_slot_model(width: int = 16) -> Any:
    """PyTorch slot classifier (training only): three conv stages (40 -> 20 -> 10 -> 5 cells) and a two-layer head
    over the flattened 5 x 5 map, so the head knows where in the patch the evidence lies (own slot vs a
    neighbour). No BatchNorm: the ONNX export keeps every weight as it is, so fine-tuning can start from it."""
    from torch import nn

    c = width

    def conv(cin: int, cout: int) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, 3, 1, 1), nn.ReLU()]

    return nn.Sequential(*conv(2, c), *conv(c, c), nn.MaxPool2d(2), *conv(c, 2 * c), *conv(2 * c, 2 * c),
                         nn.MaxPool2d(2), *conv(2 * c, 4 * c), nn.MaxPool2d(2), nn.Flatten(), nn.Dropout(0.2),
                         nn.Linear(4 * c * (SLOT_PATCH // 8) ** 2, 4 * c), nn.ReLU(), nn.Linear(4 * c, 1))


def slot_probabilities(frame: Any, rack: Any, T_camera_rack: np.ndarray, model: str | None = None) -> np.ndarray:
    """(rows, cols) occupancy probabilities from the slot model (the shipped one unless ``model`` names a file)."""
    from cellsight.models.runtime import OnnxModel, shipped

    net = shipped(SLOT_MODEL_FILE) if model is None else OnnxModel(model)
    logits = net.run(slot_inputs(frame, rack, T_camera_rack)).reshape(rack.rows, rack.cols)
    return 1.0 / (1.0 + np.exp(-logits))
