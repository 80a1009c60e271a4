"""Instances: detections/segments as parallel arrays (in the spirit of supervision's ``Detections``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellsight.core.errors import InputError


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """(N, H, W) bool masks -> (N, 4) float32 xyxy boxes (pixel-edge convention: x2 = last column + 1)."""
    n = len(masks)
    boxes = np.zeros((n, 4), dtype=np.float32)
    for i in range(n):
        rows = np.flatnonzero(masks[i].any(axis=1))
        cols = np.flatnonzero(masks[i].any(axis=0))
        if len(rows):
            boxes[i] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return boxes


@dataclass
class Instances:
    """N instances. ``masks`` (N, H, W) bool or None; ``boxes_xyxy`` (N, 4) float32 pixels; ``scores`` (N,) float32;
    ``class_ids`` (N,) int64; ``data`` maps names to arrays of length N (e.g. ``centers_m`` (N, 3))."""

    boxes_xyxy: np.ndarray
    masks: np.ndarray | None = None
    scores: np.ndarray | None = None
    class_ids: np.ndarray | None = None
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.boxes_xyxy = np.asarray(self.boxes_xyxy, dtype=np.float32).reshape(-1, 4)
        n = len(self.boxes_xyxy)
        self.scores = np.ones(n, np.float32) if self.scores is None else np.asarray(self.scores, np.float32)
        self.class_ids = np.zeros(n, np.int64) if self.class_ids is None else np.asarray(self.class_ids, np.int64)
        if self.masks is not None:
            self.masks = np.asarray(self.masks, dtype=bool)
            if self.masks.ndim != 3:
                raise InputError(f"masks must be (N, H, W), got shape {self.masks.shape}")
        for name, arr in [("scores", self.scores), ("class_ids", self.class_ids), ("masks", self.masks)]:
            if arr is not None and len(arr) != n:
                raise InputError(f"Instances: {name} has {len(arr)} entries but boxes_xyxy has {n}")
        for k, v in self.data.items():
            if len(v) != n:
                raise InputError(f"Instances: data[{k!r}] has {len(v)} entries but boxes_xyxy has {n}")

    @classmethod
    def from_masks(cls, masks: np.ndarray, **kw: Any) -> Instances:
        masks = np.asarray(masks, dtype=bool)
        return cls(masks_to_boxes(masks), masks=masks, **kw)

    @classmethod
    def from_label_image(cls, labels: np.ndarray, class_image: np.ndarray | None = None) -> Instances:
        """One instance per non-zero label of an (H, W) id image; ``data['instance_id']`` keeps the ids."""
        ids = np.unique(labels)
        ids = ids[ids != 0]
        masks = labels[None, :, :] == ids[:, None, None]
        cls_ids = None
        if class_image is not None:
            cls_ids = np.array([np.bincount(class_image[m].ravel()).argmax() for m in masks], dtype=np.int64)
        return cls.from_masks(masks, class_ids=cls_ids, data={"instance_id": ids.astype(np.int64)})

    @classmethod
    def empty(cls, height: int | None = None, width: int | None = None) -> Instances:
        masks = None if height is None or width is None else np.zeros((0, height, width), dtype=bool)
        return cls(np.zeros((0, 4), np.float32), masks=masks)

    def __len__(self) -> int:
        return len(self.boxes_xyxy)

    def __getitem__(self, index: int | slice | np.ndarray | list[int]) -> Instances:
        """Select instances by integer, slice, index array or boolean array; always returns Instances."""
        if isinstance(index, int | np.integer):
            index = [int(index)]
        idx = np.asarray(index) if not isinstance(index, slice) else index
        return Instances(
            self.boxes_xyxy[idx],
            None if self.masks is None else self.masks[idx],
            self.scores[idx],
            self.class_ids[idx],
            {k: np.asarray(v)[idx] for k, v in self.data.items()},
        )

    @property
    def areas(self) -> np.ndarray:
        """Mask areas in pixels (or box areas when there are no masks)."""
        if self.masks is not None:
            return self.masks.reshape(len(self), -1).sum(axis=1)
        b = self.boxes_xyxy
        return (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict; masks as COCO RLE."""
        from cellsight.core.rle import encode_masks

        out: dict[str, Any] = {
            "boxes_xyxy": self.boxes_xyxy.round(2).tolist(),
            "scores": self.scores.round(4).tolist(),
            "class_ids": self.class_ids.tolist(),
            "data": {k: np.asarray(v).tolist() for k, v in self.data.items()},
        }
        if self.masks is not None:
            out["masks_rle"] = encode_masks(self.masks)
            out["image_size"] = list(self.masks.shape[1:])
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Instances:
        from cellsight.core.rle import decode_masks

        masks = None
        if "masks_rle" in d:
            h, w = d.get("image_size", [0, 0])
            masks = decode_masks(d["masks_rle"], (h, w))
        return cls(
            np.asarray(d.get("boxes_xyxy", []), np.float32),
            masks,
            np.asarray(d.get("scores", []), np.float32) if "scores" in d else None,
            np.asarray(d.get("class_ids", []), np.int64) if "class_ids" in d else None,
            {k: np.asarray(v) for k, v in d.get("data", {}).items()},
        )
