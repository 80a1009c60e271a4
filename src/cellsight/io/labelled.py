"""Labelled frame folders: frame folder v1 plus ``instances.png`` (uint16 instance ids, 0 = none) and ``classes.png``
(uint16 class ids), as ``sim/capture.py`` writes them -> one mask per instance of the classes a ``class_map`` keeps.

The reader shared by the exporters (``io/coco.py``, ``io/yolo.py``) and the training data (``segment/data.py``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.frame import load_frame
from cellsight.core.geometry import xyz_map
from cellsight.core.instances import masks_to_boxes

#: Instances with fewer visible pixels (at the frame's own resolution) are not targets: slivers of shafts under
#: their neighbours that no annotator would outline.
MIN_PIXELS = 50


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


def read_label_png(path: Path, shape: tuple[int, int]) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: not a readable PNG")
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: expected a single-channel 8/16-bit label image, got {img.shape} {img.dtype}")
    if img.shape != shape:
        raise InputError(f"{path} is {img.shape[1]}x{img.shape[0]} but camera.json says {shape[1]}x{shape[0]}")
    return img


@dataclass
class LabelledFrame:
    """A decoded frame before resizing: the label image stands in for N masks (cheap to cache and resize)."""

    rgb: np.ndarray
    xyz: np.ndarray
    labels: np.ndarray  # (H, W) uint16 instance ids, non-target ids already 0
    instance_ids: np.ndarray
    class_ids: np.ndarray
    source: Path


def load_labelled(frame_dir: Path, class_map: Mapping[int, int], min_pixels: int) -> LabelledFrame:
    frame = load_frame(frame_dir)
    if frame.rgb is None:
        raise InputError(f"{frame_dir}: training frames need rgb.png")
    shape = frame.shape
    inst = read_label_png(frame_dir / "instances.png", shape).astype(np.int64)
    cls = read_label_png(frame_dir / "classes.png", shape).astype(np.int64)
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
    return LabelledFrame(frame.rgb, xyz, labels, ids,
                     np.asarray(keep_cls, np.int64), frame_dir)


def to_target(d: LabelledFrame, rgb: np.ndarray, xyz: np.ndarray, labels: np.ndarray, valid: np.ndarray
              ) -> InstanceTarget:
    """The InstanceTarget of ``d`` from (possibly resized or augmented) images; instances a resize dropped go."""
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
    d = load_labelled(Path(frame_dir), class_map, min_pixels)
    return to_target(d, d.rgb, d.xyz, d.labels, d.xyz[..., 2] > 0)
