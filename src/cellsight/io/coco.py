"""Export labelled frame folders as a COCO instance-segmentation data set (and the split/naming shared with YOLO).

Layout written under ``out``::

    images/{train,val}/NAME.png          the frames' rgb.png, copied (or symlinked with ``link``)
    annotations/instances_{train,val}.json

NAME joins the frame folder's path below the frames' common folder with ``__`` (``pallet_00003__station1``).
Category ids are the model class index + 1 (COCO reserves 0); ``bbox`` is [x, y, w, h] in pixels with pixel-edge
extents; ``area`` is the mask's pixel count; segmentations are compressed RLE (exact) or polygons in COCO's
pixel-edge coordinates (outer contours, see mask_polygons; holes dropped, near-exact otherwise).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.classes import ClassPreset
from cellsight.core.errors import InputError, NoDataError, UsageError
from cellsight.core.files import copy_atomic, write_atomic
from cellsight.core.rle import encode_mask
from cellsight.io.labelled import MIN_PIXELS, load_sample

SPLITS = ("train", "val")
#: What an export writes at the top of ``out``; only these are removed by ``overwrite``.
EXPORT_ENTRIES = ("images", "labels", "annotations", "data.yaml")


@dataclass
class ExportSummary:
    """What an export wrote: images and instances per split, and the index files (annotation JSON, data.yaml)."""

    out: Path
    images: dict[str, int] = field(default_factory=dict)
    instances: dict[str, int] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "images": self.images, "instances": self.instances,
                "files": [str(f) for f in self.files]}


def frame_names(frames: Sequence[Path]) -> list[str]:
    """Unique file stems for frames: the path below their common folder joined with ``__``."""
    frames = [Path(f).resolve() for f in frames]
    if not frames:
        return []
    common = Path(os.path.commonpath(frames)) if len(frames) > 1 else frames[0].parent
    names = ["__".join(f.relative_to(common).parts) or f.name for f in frames]
    if len(set(names)) != len(names):
        raise InputError("two frame folders map to the same export name; pass each frame folder once")
    return names


def split_frames(frames: Sequence[Path], val_fraction: float, seed: int = 0) -> dict[str, list[Path]]:
    """Deterministic train/val split by scene: frames sharing a parent folder (the stations of one pallet, the
    cameras of one drive) go to the same split, so no scene is seen in both. ``round(val_fraction x scenes)``
    scenes go to val, at least 1 and at most all but one when val_fraction > 0; with a single scene the frames
    themselves are split the same way. Each split is sorted by path."""
    if not 0.0 <= val_fraction < 1.0:
        raise UsageError(f"val fraction must be in [0, 1), got {val_fraction}")
    frames = sorted(Path(f) for f in frames)
    groups: dict[Path, list[Path]] = {}
    for f in frames:
        groups.setdefault(f.parent, []).append(f)
    units = list(groups.values()) if len(groups) > 1 else [[f] for f in frames]
    n_val = 0
    if val_fraction > 0 and len(units) > 1:
        n_val = min(max(round(val_fraction * len(units)), 1), len(units) - 1)
    order = np.random.default_rng(seed).permutation(len(units))
    val = {f for k in order[:n_val] for f in units[k]}
    return {"train": [f for f in frames if f not in val], "val": [f for f in frames if f in val]}


def prepare_out(out: Path, overwrite: bool) -> None:
    """Create ``out``; refuse (UsageError) if it holds a previous export unless ``overwrite`` (which removes only
    the export's own entries)."""
    present = [e for e in EXPORT_ENTRIES if (out / e).exists()]
    if present and not overwrite:
        raise UsageError(f"{out} already holds an export ({', '.join(present)}); pass --overwrite to replace it")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    for e in present:
        p = out / e
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def place_image(src: Path, dst: Path, link: bool) -> None:
    """Copy (or symlink, absolute) a frame's rgb.png to ``dst``."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if link:
        dst.symlink_to(src.resolve())
    else:
        copy_atomic(src, dst)


def mask_polygons(mask: np.ndarray, edges: bool = False, min_points: int = 3) -> list[np.ndarray]:
    """Outer contours of an (H, W) bool mask as (K, 2) float64 polygons with K >= ``min_points``, largest first.

    By default the vertices are the centres of boundary pixels (OpenCV's convention: cv2.fillPoly of the polygon
    gives the mask back). ``edges`` gives polygons in COCO's pixel-edge coordinates (pixel (x, y) spans
    [x, x + 1] x [y, y + 1]; pycocotools fills pixels whose centre is inside): the contour is traced on the mask
    upsampled 2x, so it runs a quarter pixel outside the boundary pixels' centres. Holes are not represented.
    """
    m = mask.astype(np.uint8)
    if edges:
        m = cv2.resize(m, (2 * m.shape[1], 2 * m.shape[0]), interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = [c.reshape(-1, 2).astype(np.float64) for c in contours if len(c) >= min_points]
    if edges:
        polys = [(p + 0.5) / 2 for p in polys]
    return sorted(polys, key=lambda p: -abs(cv2.contourArea(p.astype(np.float32))))


def _annotation(mask: np.ndarray, segmentation: str) -> dict[str, Any]:
    ys, xs = np.nonzero(mask)
    x0, y0 = int(xs.min()), int(ys.min())
    ann: dict[str, Any] = {"bbox": [x0, y0, int(xs.max()) + 1 - x0, int(ys.max()) + 1 - y0],
                           "area": int(len(xs)), "iscrowd": 0}
    polys = mask_polygons(mask, edges=True) if segmentation == "polygon" else []
    ann["segmentation"] = [p.ravel().round(2).tolist() for p in polys] if polys else encode_mask(mask)
    return ann


def export_coco(frames: Sequence[Path], out: str | os.PathLike[str], preset: ClassPreset,
                min_pixels: int = MIN_PIXELS, val_fraction: float = 0.0, seed: int = 0,
                segmentation: str = "rle", link: bool = False, overwrite: bool = False) -> ExportSummary:
    """Write ``frames`` (labelled frame folders) as COCO instance segmentation; see the module docstring.

    ``segmentation`` is "rle" (exact) or "polygon" (a mask without a usable contour falls back to RLE).
    """
    if segmentation not in ("rle", "polygon"):
        raise UsageError(f"segmentation must be rle or polygon, got {segmentation!r}")
    if not frames:
        raise NoDataError("no labelled frame folders to export")
    out = Path(out)
    names = dict(zip(sorted(frames), frame_names(sorted(frames)), strict=True))
    splits = split_frames(frames, val_fraction, seed)
    prepare_out(out, overwrite)
    summary = ExportSummary(out)
    categories = [{"id": i + 1, "name": n, "supercategory": preset.name} for i, n in enumerate(preset.names)]
    for split in SPLITS:
        if not splits[split]:
            continue
        images, anns = [], []
        for image_id, f in enumerate(splits[split], start=1):
            s = load_sample(f, preset.class_map, min_pixels)
            file_name = f"{names[f]}.png"
            place_image(f / "rgb.png", out / "images" / split / file_name, link)
            images.append({"id": image_id, "file_name": file_name, "width": s.size[0], "height": s.size[1],
                           "frame": str(f)})
            for m, c in zip(s.masks, s.class_ids, strict=True):
                anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": int(c) + 1,
                             **_annotation(m, segmentation)})
        path = out / "annotations" / f"instances_{split}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"info": {"description": f"cellsight export ({preset.name})", "version": "1"},
               "images": images, "annotations": anns, "categories": categories}
        write_atomic(path, json.dumps(doc) + "\n")
        summary.images[split], summary.instances[split] = len(images), len(anns)
        summary.files.append(path)
    return summary
