"""COCO run-length encoding of binary masks (pycocotools)."""

from __future__ import annotations

from typing import Any

import numpy as np
from pycocotools import mask as mask_utils


def encode_mask(mask: np.ndarray) -> dict[str, Any]:
    """(H, W) bool -> COCO compressed RLE ``{"size": [H, W], "counts": str}``."""
    rle = mask_utils.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    return {"size": [int(s) for s in rle["size"]], "counts": rle["counts"].decode("ascii")}


def decode_mask(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE (compressed string or uncompressed list counts) -> (H, W) bool."""
    r = dict(rle)
    if isinstance(r.get("counts"), list):
        r = mask_utils.frPyObjects(r, *r["size"])
    elif isinstance(r.get("counts"), str):
        r["counts"] = r["counts"].encode("ascii")
    return mask_utils.decode(r).astype(bool)


def encode_masks(masks: np.ndarray) -> list[dict[str, Any]]:
    return [encode_mask(m) for m in masks]


def decode_masks(rles: list[dict[str, Any]], shape: tuple[int, int]) -> np.ndarray:
    if not rles:
        return np.zeros((0, *shape), dtype=bool)
    return np.stack([decode_mask(r) for r in rles])
