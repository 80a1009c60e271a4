"""Export labelled frame folders in the YOLO segmentation format (what ultralytics' ``task=segment`` trains on).

Layout written under ``out``::

    images/{train,val}/NAME.png      the frames' rgb.png, copied (or symlinked with ``link``)
    labels/{train,val}/NAME.txt      one line per instance: "class x1 y1 x2 y2 ..." normalised to [0, 1]
    data.yaml                        path, train, val, names

An instance seen in several pieces (a shaft crossed by its neighbour) becomes one polygon: its outer contours are
joined by zero-width bridges between their closest points, the same thing ultralytics' COCO converter does, so the
filled polygon covers every piece. Holes cannot be expressed in this format and are dropped. Frames without
instances get an empty label file (background images). Split and names as in ``io/coco.py``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from cellsight.core.classes import ClassPreset
from cellsight.core.errors import NoDataError
from cellsight.core.files import write_atomic
from cellsight.io.coco import SPLITS, ExportSummary, frame_names, mask_polygons, place_image, prepare_out, split_frames
from cellsight.io.labelled import MIN_PIXELS, load_sample


def merge_polygons(polys: Sequence[np.ndarray]) -> np.ndarray:
    """One (K, 2) polygon from several: starting from the first, the piece closest to the growing outline is
    attached next, by a zero-width bridge between the closest pair of vertices (out along the bridge, around the
    piece, back), which keeps the bridges short."""
    merged = np.asarray(polys[0], np.float64)
    rest = [np.asarray(p, np.float64) for p in polys[1:]]
    while rest:
        d = [((merged[:, None, :] - p[None, :, :]) ** 2).sum(-1) for p in rest]
        k = int(np.argmin([x.min() for x in d]))
        i, j = np.unravel_index(int(np.argmin(d[k])), d[k].shape)
        p = rest.pop(k)
        loop = np.concatenate([p[j:], p[: j + 1]])  # starts and ends at p[j]
        merged = np.concatenate([merged[: i + 1], loop, merged[i:]])
    return merged


def mask_to_yolo(mask: np.ndarray) -> np.ndarray | None:
    """(H, W) bool mask -> (K, 2) polygon of boundary-pixel centres normalised by (W, H) (cv2.fillPoly of it, as
    ultralytics rasterises labels, gives the mask back up to the bridges), or None for fewer than 3 vertices."""
    polys = mask_polygons(mask, min_points=1)  # specks too: a bridge to them covers them
    if not polys or sum(len(p) for p in polys) < 3:
        return None
    h, w = mask.shape
    return merge_polygons(polys) / np.array([w, h], np.float64)


def export_yolo(frames: Sequence[Path], out: str | os.PathLike[str], preset: ClassPreset,
                min_pixels: int = MIN_PIXELS, val_fraction: float = 0.0, seed: int = 0, link: bool = False,
                overwrite: bool = False) -> ExportSummary:
    """Write ``frames`` in the YOLO-seg format; see the module docstring. With no val frames, data.yaml's ``val``
    points at the train images (ultralytics needs one)."""
    if not frames:
        raise NoDataError("no labelled frame folders to export")
    out = Path(out)
    names = dict(zip(sorted(frames), frame_names(sorted(frames)), strict=True))
    splits = split_frames(frames, val_fraction, seed)
    prepare_out(out, overwrite)
    summary = ExportSummary(out)
    for split in SPLITS:
        if not splits[split]:
            continue
        n_inst = 0
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
        for f in splits[split]:
            s = load_sample(f, preset.class_map, min_pixels)
            place_image(f / "rgb.png", out / "images" / split / f"{names[f]}.png", link)
            lines = []
            for m, c in zip(s.masks, s.class_ids, strict=True):
                poly = mask_to_yolo(m)
                if poly is not None:
                    lines.append(" ".join([str(int(c)), *(f"{v:.6f}" for v in poly.ravel())]))
            write_atomic(out / "labels" / split / f"{names[f]}.txt", "".join(ln + "\n" for ln in lines))
            n_inst += len(lines)
        summary.images[split], summary.instances[split] = len(splits[split]), n_inst
    data = {"path": str(out.resolve()), "train": "images/train",
            "val": "images/val" if splits["val"] else "images/train",
            "names": dict(enumerate(preset.names))}
    write_atomic(out / "data.yaml", f"# cellsight export yolo (preset {preset.name})\n"
                 + yaml.safe_dump(data, sort_keys=False))
    summary.files.append(out / "data.yaml")
    return summary
