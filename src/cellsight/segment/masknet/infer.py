"""MaskNet inference: frame -> network inputs, raw outputs -> Instances (NumPy/OpenCV only), and the ONNX segmenter
registered as ``masknet`` in ``cellsight.segment.SEGMENTERS``.

A model folder holds ``masknet.onnx`` and ``masknet.json`` (the MaskNetConfig plus the thresholds); the shipped one
is ``cellsight/models/masknet/``. The same decoding runs behind the PyTorch model during training evaluation.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import CellsightError, InputError, NoDataError, read_float, read_int
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import xyz_map
from cellsight.core.instances import Instances
from cellsight.models.runtime import cached_model
from cellsight.segment.data import normalise_xyz
from cellsight.segment.masknet.config import MaskNetConfig

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "masknet"


@dataclass(frozen=True)
class DecodeConfig:
    conf: float = 0.25  # minimum class score kept
    iou_nms: float = 0.5  # class-aware box NMS
    max_det: int = 100
    pre_nms: int = 1000  # best-scoring anchors considered


def prepare(frame: RGBDFrame, cfg: MaskNetConfig) -> dict[str, np.ndarray]:
    """Network inputs for one frame: ``rgb`` (1, 3, H, W) 0-255 and, for RGB + XYZ models, ``xyz`` (1, 3, H, W)
    normalised (``segment.data.normalise_xyz``), both resized to the model's input size."""
    if frame.rgb is None:
        raise InputError("MaskNet needs an RGB image (rgb.png)")
    w, h = cfg.input_size
    rgb = cv2.resize(frame.rgb, (w, h), interpolation=cv2.INTER_AREA)
    out = {"rgb": rgb.transpose(2, 0, 1)[None].astype(np.float32)}
    if cfg.uses_xyz:
        if frame.depth_m is None:
            raise InputError("this MaskNet model uses depth (RGB + XYZ) but the frame has no depth.png")
        if not np.isfinite(frame.depth_m).any():
            raise NoDataError("the frame has no valid depth pixel")
        xyz = cv2.resize(xyz_map(frame.depth_m, frame.intrinsics), (w, h), interpolation=cv2.INTER_NEAREST)
        out["xyz"] = normalise_xyz(xyz).transpose(2, 0, 1)[None].astype(np.float32)
    return out


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -60, 60)))


def decode(cls_logits: np.ndarray, boxes: np.ndarray, coef: np.ndarray, protos: np.ndarray,
           input_size: tuple[int, int], out_size: tuple[int, int], dc: DecodeConfig = DecodeConfig()) -> Instances:
    """One image's raw outputs -> Instances at ``out_size`` (W, H): class-aware NMS on boxes, then masks =
    sigmoid(coef . protos) upsampled (bilinear on the logits) and cut to the box."""
    W0, H0 = out_size
    scores_all = _sigmoid(cls_logits)
    cls_ids = scores_all.argmax(1)
    scores = scores_all[np.arange(len(cls_ids)), cls_ids]
    keep = np.flatnonzero(scores >= dc.conf)
    if len(keep) > dc.pre_nms:
        keep = keep[np.argsort(-scores[keep])[:dc.pre_nms]]
    if not len(keep):
        return Instances.empty(H0, W0)
    b = boxes[keep].astype(np.float32)
    xywh = np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1)
    sel = cv2.dnn.NMSBoxesBatched(xywh.tolist(), scores[keep].tolist(), cls_ids[keep].tolist(), dc.conf, dc.iou_nms)
    sel = np.asarray(sel, np.int64).reshape(-1)
    sel = sel[np.argsort(-scores[keep][sel])][:dc.max_det]
    idx = keep[sel]
    sx, sy = W0 / input_size[0], H0 / input_size[1]
    bx = boxes[idx] * np.array([sx, sy, sx, sy], np.float32)
    bx[:, [0, 2]] = bx[:, [0, 2]].clip(0, W0)
    bx[:, [1, 3]] = bx[:, [1, 3]].clip(0, H0)
    K, ph, pw = protos.shape
    logits = (coef[idx] @ protos.reshape(K, -1)).reshape(-1, ph, pw)
    masks = np.zeros((len(idx), H0, W0), bool)
    for i, lg in enumerate(logits):
        x1, y1 = int(np.floor(bx[i, 0])), int(np.floor(bx[i, 1]))
        x2, y2 = int(np.ceil(bx[i, 2])), int(np.ceil(bx[i, 3]))
        if x2 <= x1 or y2 <= y1:
            continue
        # upsample only the box's window of the logits: map output pixel centres to prototype coordinates
        fx, fy = pw / W0, ph / H0
        mx = ((np.arange(x1, x2) + 0.5) * fx - 0.5).astype(np.float32)
        my = ((np.arange(y1, y2) + 0.5) * fy - 0.5).astype(np.float32)
        mapx, mapy = np.meshgrid(mx, my)
        win = cv2.remap(lg.astype(np.float32), mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        masks[i, y1:y2, x1:x2] = win > 0
    ok = masks.any((1, 2))
    return Instances(bx[ok], masks=masks[ok], scores=scores[idx][ok], class_ids=cls_ids[idx][ok])


def load_model_config(folder: str | os.PathLike[str]) -> tuple[MaskNetConfig, DecodeConfig, dict[str, Any]]:
    p = Path(folder) / "masknet.json"
    if not p.is_file():
        raise InputError(f"{p}: not found (train a model with `cellsight train masknet`)")
    try:
        meta = json.loads(p.read_text(encoding="utf-8-sig"))
        if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
            raise InputError(f"{p}: not a MaskNet model description (no 'config' object)")
        cfg = MaskNetConfig.from_dict(meta["config"])
        dc = DecodeConfig(**meta.get("decode", {}))
        src = f"{p}: decode"
        read_float(dc.conf, "conf", src, 0.0, 1.0), read_float(dc.iou_nms, "iou_nms", src, 0.0, 1.0)
        read_int(dc.max_det, "max_det", src, 1), read_int(dc.pre_nms, "pre_nms", src, 1)
    except (ValueError, KeyError, TypeError, ArithmeticError, RecursionError) as e:  # ArithmeticError: heads: 0
        raise InputError(f"{p}: not a MaskNet model description ({e.__class__.__name__}: {_short(e)})") from None
    except CellsightError as e:  # the config's own checks (UsageError "patch must be even ..."): the file is wrong
        raise InputError(str(e) if str(e).startswith(str(p)) else f"{p}: {_short(e)}") from None
    return cfg, dc, meta


def _short(e: BaseException, limit: int = 160) -> str:
    s = " ".join(str(e).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


class MaskNetSegmenter:
    """``MaskNetSegmenter(folder).segment(frame)`` -> Instances at the frame's resolution (ONNX Runtime).

    ``folder`` defaults to the shipped model (``cellsight/models/masknet``); ``conf`` overrides its threshold."""

    def __init__(self, folder: str | os.PathLike[str] | None = None, conf: float | None = None,
                 threads: int | None = None):
        from cellsight.models.runtime import OnnxModel

        folder = Path(folder) if folder else SHIPPED
        self.config, dc, self.meta = load_model_config(folder)
        self.decode_config = dc if conf is None else DecodeConfig(conf, dc.iou_nms, dc.max_det, dc.pre_nms)
        self.session = OnnxModel(folder / "masknet.onnx", threads).session
        self.inputs = [i.name for i in self.session.get_inputs()]

    def raw(self, frame: RGBDFrame) -> list[np.ndarray]:
        x = prepare(frame, self.config)
        return self.session.run(None, {k: x[k] for k in self.inputs})

    def segment(self, frame: RGBDFrame) -> Instances:
        cls, boxes, coef, protos = self.raw(frame)
        h, w = frame.shape
        return decode(cls[0], boxes[0], coef[0], protos[0], self.config.input_size, (w, h), self.decode_config)


def cached_segmenter(folder: str | None = None) -> MaskNetSegmenter:
    """One loaded segmenter per model folder and process (``get_segmenter("masknet[:FOLDER]")``)."""
    key = None if folder is None else str(Path(folder).resolve())
    return cached_model("masknet", key, lambda: MaskNetSegmenter(folder))
