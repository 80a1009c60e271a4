"""Instance-segmentation training data from frame folders (simulator output or any instance-labelled frames).

A labelled frame folder is frame folder v1 (``camera.json``, ``rgb.png``, ``depth.png``) plus ``instances.png``
(uint16 instance ids, 0 = none) and ``classes.png`` (uint16 class ids), as ``sim/capture.py`` writes them.
``class_map`` maps the simulator's class ids to the model's contiguous 0-based classes; instances of other classes
are not targets (they stay in the image as background).

Everything here is NumPy/OpenCV; the trainer converts to tensors. Example::

    frames = find_frames(["data/pallets"])
    ds = InstanceDataset(frames, PALLET.class_map, size=(320, 240), augment=True, seed=0)
    s = ds.sample(0, epoch=3)   # rgb (240, 320, 3) uint8, xyz (240, 320, 3) float32, masks (N, 240, 320) bool
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import cv2
import numpy as np

from cellsight.core.errors import InputError
from cellsight.io.labelled import (
    MIN_PIXELS,
    InstanceTarget,
    LabelledFrame,
    load_labelled,
    to_target,
)

#: Scale (metres) that normalise_xyz divides by: a pallet layer spans about +-0.5 m around its median point and a
#: drive +-0.1 m, so values stay within a few units for both without per-image statistics beyond the median.
XYZ_SCALE_M = 0.25
#: The paper's augmentations (MaskNet section): flip probability, colour jitter range, depth noise on Z.
FLIP_P = 0.5
JITTER = 0.15
DEPTH_NOISE_M = 0.01


def normalise_xyz(xyz: np.ndarray, scale_m: float = XYZ_SCALE_M) -> np.ndarray:
    """Network input from an xyz_map: (xyz - median valid point) / ``scale_m``, invalid pixels 0.

    The median (per axis, over pixels with Z > 0) removes the camera's stand-off so the network sees shape, not
    mounting height; the fixed scale keeps metric size comparable across images. All-invalid input gives zeros.
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    valid = xyz[..., 2] > 0
    if not valid.any():
        return np.zeros_like(xyz)
    centre = np.median(xyz[valid], axis=0).astype(np.float32)
    out = (xyz - centre) * np.float32(1.0 / scale_m)
    out *= valid[..., None]
    return out


def jitter_colour(rgb: np.ndarray, brightness: float, contrast: float, saturation: float) -> np.ndarray:
    """Scale brightness, contrast (about the mean grey) and saturation (about each pixel's grey) by the given
    factors, in that order; (H, W, 3) uint8 in and out."""
    img = rgb.astype(np.float32) * np.float32(brightness)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)  # 0.299 R + 0.587 G + 0.114 B
    mean = np.float32(grey.mean())
    c, s = np.float32(contrast), np.float32(saturation)
    img = img * c + mean * (1 - c)
    grey = grey * c + mean * (1 - c)  # the grey of the contrast-scaled image (the weights sum to 1)
    img = img * s + (grey * (1 - s))[..., None] + np.float32(0.5)
    return np.clip(img, 0, 255, out=img).astype(np.uint8)


class InstanceDataset:
    """Labelled frames resized to the model input and, with ``augment``, the paper's augmentations.

    ``size`` (W, H) is the model input; every frame is resized to it (nearest-neighbour for xyz and labels so
    that no point is interpolated across a depth edge, area/linear for RGB). There is no letterbox: the caller
    keeps the aspect ratio by choosing a size with the frames' aspect (e.g. (320, 240) for 640 x 480 frames);
    otherwise the image is stretched. ``size=None`` keeps each frame's resolution.

    Augmentations (``augment=True``), drawn from ``np.random.default_rng([seed, epoch, index])`` so a sample is
    reproducible: horizontal flip with p = 0.5 (image, masks, xyz mirrored and X negated: the flipped image is what
    a mirrored camera sees), colour jitter with brightness / contrast / saturation factors uniform in
    [0.85, 1.15], Gaussian noise sigma = 0.01 m added to Z of valid pixels (X and Y are not recomputed).
    ``normalise`` applies normalise_xyz last (after the noise); otherwise xyz stays in metres.
    ``cache`` keeps decoded frames (before resizing) in memory.
    """

    def __init__(self, frames: Iterable[str | os.PathLike[str]], class_map: Mapping[int, int],
                 size: tuple[int, int] | None = None, augment: bool = False, seed: int = 0,
                 min_pixels: int = MIN_PIXELS, normalise: bool = True, cache: bool = False) -> None:
        self.frames = [Path(f) for f in frames]
        self.class_map = dict(class_map)
        if size is not None and (len(size) != 2 or min(size) < 1):
            raise InputError(f"size must be (W, H) with positive sides, got {size}")
        self.size = None if size is None else (int(size[0]), int(size[1]))
        self.augment, self.seed, self.min_pixels = augment, seed, min_pixels
        self.normalise, self.cache = normalise, cache
        self._cache: dict[int, LabelledFrame] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> InstanceTarget:
        return self.sample(index, 0)

    def _decoded(self, index: int) -> LabelledFrame:
        if index in self._cache:
            return self._cache[index]
        d = load_labelled(self.frames[index], self.class_map, self.min_pixels)
        if self.cache:
            self._cache[index] = d
        return d

    def sample(self, index: int, epoch: int = 0) -> InstanceTarget:
        """Sample ``index`` as seen in ``epoch`` (the same arrays for the same seed, epoch and index)."""
        if not 0 <= index < len(self.frames):
            raise IndexError(f"index {index} out of range for {len(self.frames)} frames")
        d = self._decoded(index)
        rgb, xyz, labels = d.rgb, d.xyz, d.labels
        if self.size is not None and self.size != (rgb.shape[1], rgb.shape[0]):
            shrink = self.size[0] < rgb.shape[1]
            rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            xyz = cv2.resize(xyz, self.size, interpolation=cv2.INTER_NEAREST)
            labels = cv2.resize(labels, self.size, interpolation=cv2.INTER_NEAREST)
        valid = xyz[..., 2] > 0
        if self.augment:
            rng = np.random.default_rng([self.seed, epoch, index])
            flip = rng.random() < FLIP_P
            b, c, s = rng.uniform(1 - JITTER, 1 + JITTER, 3)
            noise = rng.standard_normal(valid.shape, dtype=np.float32) * np.float32(DEPTH_NOISE_M)
            if flip:
                rgb, xyz, labels, valid = rgb[:, ::-1], xyz[:, ::-1].copy(), labels[:, ::-1], valid[:, ::-1]
                xyz[..., 0] *= -1
            rgb = jitter_colour(rgb, b, c, s)
            xyz = xyz.copy() if xyz is d.xyz else xyz
            # Keep noisy points in front of the camera so Z > 0 still means valid.
            xyz[..., 2] = np.where(valid, np.maximum(xyz[..., 2] + noise, 1e-4), 0.0)
        if self.normalise:
            xyz = normalise_xyz(xyz)
        return to_target(d, np.ascontiguousarray(rgb), np.ascontiguousarray(xyz, dtype=np.float32),
                       np.ascontiguousarray(labels), np.ascontiguousarray(valid))
