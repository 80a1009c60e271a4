"""Instance predictions of an external model, one document for many frames (``cellsight-yolo-predictions-v1``).

Written by the YOLO baseline's worker (``bench/_yolo_worker.py``): ``{"format", "frames": [{"key", "image",
"image_size": [H, W], ...Instances.to_json fields (masks as RLE)}], ...}``; read here into ``Predictions`` so any
benchmark can score them with the same code as our own models.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from cellsight.core.errors import InputError
from cellsight.core.instances import Instances

FORMAT = "cellsight-yolo-predictions-v1"  # = _yolo_worker.FORMAT


class Predictions(dict):
    """Frame folder (resolved path, str) -> Instances; looking up an unresolved path works too."""

    meta: dict[str, Any]

    def __missing__(self, key: str) -> Instances:
        k = str(Path(key).resolve())
        if k != key and k in self:
            return self[k]
        raise InputError(f"no YOLO prediction for frame {key}: run `cellsight bench yolo-baseline` with "
                         "--eval-data covering it")


def parse_predictions(doc: dict[str, Any]) -> Predictions:
    """The worker's predictions document -> Predictions (see ``_yolo_worker`` for the format)."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("frames"), list):
        raise InputError(f"not a YOLO predictions file (expected format {FORMAT!r})")
    out = Predictions()
    out.meta = {k: v for k, v in doc.items() if k != "frames"}
    for f in doc["frames"]:
        try:
            inst = Instances.from_json(f)
            h, w = (int(v) for v in f["image_size"])
            key = str(f["key"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"YOLO predictions: bad frame entry ({e.__class__.__name__}: {e})") from None
        if inst.masks is None or inst.masks.shape[1:] != (h, w):
            raise InputError(f"YOLO predictions: frame {key} has no masks of its image size {h}x{w}")
        out[key] = inst
    return out


def load_predictions(path: str | os.PathLike[str]) -> Predictions:
    """Predictions from ``predictions.json``, or from a bench summary.json that names it."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{p}: cannot read YOLO predictions ({e.__class__.__name__})") from None
    if isinstance(doc, dict) and doc.get("benchmark") == "yolo-baseline":
        if doc.get("status") != "ok" or not doc.get("predictions"):
            raise InputError(f"{p}: the YOLO baseline run holds no predictions (status {doc.get('status')!r})")
        pred = Path(doc["predictions"])
        return load_predictions(pred if pred.is_absolute() else p.parent / pred)
    return parse_predictions(doc)
