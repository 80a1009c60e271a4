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
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError
from cellsight.core.frame import load_frame
from cellsight.core.geometry import backproject_depth
from cellsight.core.instances import masks_to_boxes
from cellsight.sim.scenes.hdd_parts import PART_CLASSES

#: Scale (metres) that normalise_xyz divides by: a pallet layer spans about +-0.5 m around its median point and a
#: drive +-0.1 m, so values stay within a few units for both without per-image statistics beyond the median.
XYZ_SCALE_M = 0.25
#: Instances with fewer visible pixels (at the frame's own resolution) are not targets: slivers of shafts under
#: their neighbours that no annotator would outline.
MIN_PIXELS = 50
#: The paper's augmentations (MaskNet section): flip probability, colour jitter range, depth noise on Z.
FLIP_P = 0.5
JITTER = 0.15
DEPTH_NOISE_M = 0.01


@dataclass(frozen=True)
class ClassPreset:
    """Named class set: ``class_map`` sim class id -> model class index (0-based, contiguous); ``names`` by index."""

    name: str
    class_map: Mapping[int, int]
    names: tuple[str, ...]


PALLET_CLASSES = {3: 0}
PALLET_NAMES = ("camshaft",)
HDD_PART_CLASSES = {cid: i for i, cid in enumerate(sorted(PART_CLASSES))}
HDD_PART_NAMES = tuple(PART_CLASSES[cid] for cid in sorted(PART_CLASSES))
PALLET = ClassPreset("pallet", PALLET_CLASSES, PALLET_NAMES)
HDD_PARTS = ClassPreset("hdd-parts", HDD_PART_CLASSES, HDD_PART_NAMES)
PRESETS = {p.name: p for p in (PALLET, HDD_PARTS)}


def xyz_map(depth_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) float32 camera-frame XYZ (metres, OpenCV frame) aligned with the image pixels.

    Invalid depth (NaN or <= 0) gives (0, 0, 0); a real point always has Z > 0, so ``xyz[..., 2] > 0`` is the
    validity mask.
    """
    xyz = backproject_depth(depth_m, intrinsics)
    return np.nan_to_num(xyz, nan=0.0, posinf=0.0, neginf=0.0)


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


@dataclass
class InstanceTarget:
    """One training sample. rgb (H, W, 3) uint8; xyz (H, W, 3) float32 (metres from xyz_map, or normalise_xyz
    output; invalid = 0); valid (H, W) bool depth validity; masks (N, H, W) bool; class_ids (N,) int64 model
    classes; boxes_xyxy (N, 4) float32 pixels (x2 = last column + 1); instance_ids (N,) int64 ids in
    instances.png (zeros if not given); source: the frame folder."""

    rgb: np.ndarray
    xyz: np.ndarray
    masks: np.ndarray
    class_ids: np.ndarray
    boxes_xyxy: np.ndarray
    source: Path
    valid: np.ndarray | None = None
    instance_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = self.rgb.shape[:2]
        if self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise InputError(f"{self.source}: rgb must be (H, W, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.xyz.shape != (h, w, 3):
            raise InputError(f"{self.source}: xyz is {self.xyz.shape}, expected {(h, w, 3)}")
        self.xyz = self.xyz.astype(np.float32, copy=False)
        self.masks = np.asarray(self.masks, bool).reshape(-1, h, w)
        n = len(self.masks)
        self.class_ids = np.asarray(self.class_ids, np.int64).reshape(n)
        self.boxes_xyxy = np.asarray(self.boxes_xyxy, np.float32).reshape(n, 4)
        ids = np.zeros(n, np.int64) if self.instance_ids is None else self.instance_ids
        self.instance_ids = np.asarray(ids, np.int64).reshape(n)
        if self.valid is None:
            self.valid = self.xyz[..., 2] != 0
        if self.valid.shape != (h, w):
            raise InputError(f"{self.source}: valid is {self.valid.shape}, expected {(h, w)}")

    def __len__(self) -> int:
        return len(self.masks)

    @property
    def size(self) -> tuple[int, int]:
        """(W, H)."""
        return self.rgb.shape[1], self.rgb.shape[0]


def is_frame_folder(path: Path) -> bool:
    """True for a folder with camera.json, instances.png and classes.png."""
    return all((path / f).is_file() for f in ("camera.json", "instances.png", "classes.png"))


def find_frames(roots: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Every labelled frame folder at or under ``roots``, sorted by path, each once. A missing root is an InputError;
    a root without frames contributes nothing (the caller decides whether an empty result is an error)."""
    if isinstance(roots, str | os.PathLike):
        roots = [roots]
    found: set[Path] = set()
    for r in roots:
        root = Path(r)
        if not root.exists():
            raise InputError(f"{root}: no such folder")
        if not root.is_dir():
            raise InputError(f"{root}: expected a folder of frame folders")
        for dirpath, dirnames, _ in os.walk(root):
            dirnames.sort()
            p = Path(dirpath)
            if is_frame_folder(p):
                found.add(p)
    return sorted(found)


def _read_label_png(path: Path, shape: tuple[int, int]) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: not a readable PNG")
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: expected a single-channel 8/16-bit label image, got {img.shape} {img.dtype}")
    if img.shape != shape:
        raise InputError(f"{path} is {img.shape[1]}x{img.shape[0]} but camera.json says {shape[1]}x{shape[0]}")
    return img


@dataclass
class _Labelled:
    """A decoded frame before resizing: the label image stands in for N masks (cheap to cache and resize)."""

    rgb: np.ndarray
    xyz: np.ndarray
    labels: np.ndarray  # (H, W) uint16 instance ids, non-target ids already 0
    instance_ids: np.ndarray
    class_ids: np.ndarray
    source: Path


def _load_labelled(frame_dir: Path, class_map: Mapping[int, int], min_pixels: int) -> _Labelled:
    frame = load_frame(frame_dir)
    if frame.rgb is None:
        raise InputError(f"{frame_dir}: training frames need rgb.png")
    shape = frame.shape
    inst = _read_label_png(frame_dir / "instances.png", shape).astype(np.int64)
    cls = _read_label_png(frame_dir / "classes.png", shape).astype(np.int64)
    # Majority class per instance from one joint histogram over (instance, class) pairs.
    fg = inst > 0
    pairs, counts = np.unique(inst[fg] * 65536 + cls[fg], return_counts=True)
    ids_all, cls_all = pairs // 65536, pairs % 65536
    keep_ids, keep_cls = [], []
    for iid in np.unique(ids_all):
        sel = ids_all == iid
        c = int(cls_all[sel][np.argmax(counts[sel])])
        if c in class_map and counts[sel].sum() >= min_pixels:
            keep_ids.append(int(iid))
            keep_cls.append(int(class_map[c]))
    ids = np.asarray(keep_ids, np.int64)
    labels = np.where(np.isin(inst, ids), inst, 0).astype(np.uint16)
    xyz = np.zeros((*shape, 3), np.float32) if frame.depth_m is None else xyz_map(frame.depth_m, frame.intrinsics)
    return _Labelled(frame.rgb, xyz, labels, ids,
                     np.asarray(keep_cls, np.int64), frame_dir)


def _target(d: _Labelled, rgb: np.ndarray, xyz: np.ndarray, labels: np.ndarray, valid: np.ndarray) -> InstanceTarget:
    masks = labels[None] == d.instance_ids[:, None, None].astype(labels.dtype)
    keep = masks.any(axis=(1, 2))  # resizing can drop an instance entirely
    masks = masks[keep]
    return InstanceTarget(rgb, xyz, masks, d.class_ids[keep], masks_to_boxes(masks), d.source, valid,
                          d.instance_ids[keep])


def load_sample(frame_dir: str | os.PathLike[str], class_map: Mapping[int, int],
                min_pixels: int = MIN_PIXELS) -> InstanceTarget:
    """A labelled frame at its own resolution: xyz in metres (xyz_map), one mask per instance whose majority class
    (in classes.png) is a key of ``class_map`` and that has >= ``min_pixels`` pixels; class_ids are the mapped
    model classes; instances are in instance-id order. rgb.png is required; a frame without depth.png (the HDD
    scenes' RGB-only top camera) gets xyz = 0 and valid = False everywhere."""
    d = _load_labelled(Path(frame_dir), class_map, min_pixels)
    return _target(d, d.rgb, d.xyz, d.labels, d.xyz[..., 2] > 0)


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
        self._cache: dict[int, _Labelled] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> InstanceTarget:
        return self.sample(index, 0)

    def _decoded(self, index: int) -> _Labelled:
        if index in self._cache:
            return self._cache[index]
        d = _load_labelled(self.frames[index], self.class_map, self.min_pixels)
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
        return _target(d, np.ascontiguousarray(rgb), np.ascontiguousarray(xyz, dtype=np.float32),
                       np.ascontiguousarray(labels), np.ascontiguousarray(valid))
