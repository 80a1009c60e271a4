"""``cellsight bench disassembly-real``: the disassembly cell measured on a user's own labelled photos (COCO JSON or
YOLO txt, ``io/labels.py``), so that an integrator can measure on their drives.

Every labelled image is read as a plain photo (``cells.disassembly.photo.read_photo``) and run through what
``cellsight disassembly parts PHOTO`` and ``cellsight disassembly screws PHOTO`` run on it: the parts model on the
photo (``parts.detect_parts_image``, the parts step of ``parts_image.find_image_parts``; here with the score
threshold ``conf``, COCO practice for AP) and the screw detector with the drive's outline as its scale
(``screws_image.find_image_screws`` with no camera, depth or distance, at the detector's own score threshold).

Reported (COCO's 0-100 scale for AP):

- parts, per class of the 12: mask AP@[.5:.95] and AP50 (pycocotools ``COCOeval`` "segm") for classes with mask
  labels, box AP@[.5:.95] and AP50 ("bbox") for classes with any labels, and the mean over the classes present;
  None (printed n/a) for a class without labels. Box-only labels count for box AP; in the mask evaluation they
  are regions the scoring ignores (like ``iscrowd``), so a detection on them is no false positive.
- screws: AP@0.5 and AP@[.5:.95] (pycocotools bbox, up to 300 detections an image, one area range) and
  precision / recall / TP / FP / FN at the detector's threshold with one-to-one (Hungarian) matching at box IoU
  >= 0.5; the detection's box is the head's bounding square, shifted by half a pixel into COCO's pixel-edge
  coordinates (the detector's centres are pixel-centre coordinates). A detection on a crowd region is neither TP
  nor FP. None without screw labels.
- per image: instances, detections, screw TP / FP / FN, milliseconds for the parts model and the screw detector.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

from cellsight.bench.sim import cpu_name
from cellsight.cells.disassembly.localize import LocalizeConfig
from cellsight.cells.disassembly.parts import PartsModel, cached_parts_model, detect_parts_image
from cellsight.cells.disassembly.parts_image import default_parts_model
from cellsight.cells.disassembly.photo import check_photo, read_photo
from cellsight.cells.disassembly.screws import ScrewConfig
from cellsight.cells.disassembly.screws_image import find_image_screws
from cellsight.core.classes import PART_CLASSES, SCREW_CLASS
from cellsight.core.errors import InputError
from cellsight.io.labels import ImageLabels, LabelSet, read_labels

#: COCO AP is computed over all part detections down to this score (as `bench disassembly-parts` does).
AP_CONF = 0.01
#: Screws are matched at this box IoU (the screw benchmark's AP@0.5).
SCREW_IOU = 0.5
#: Detections per image the screw AP counts (a drive shows up to ~20 screws; circle_ap50 uses the same).
SCREW_MAX_DETS = (1, 10, 300)


def parts_model(model: str | Path | None, conf: float | None) -> PartsModel:
    """The parts model ``disassembly parts`` would use (``model`` or the shipped rgb one), with the score threshold
    ``conf`` (None: the model's own). InputError for a model a plain photo cannot use (rgbxyz)."""
    from cellsight.segment.masknet.infer import MaskNetSegmenter

    pm = cached_parts_model(model) if model is not None else default_parts_model()
    if pm.variant != "rgb":
        raise InputError(f"{pm.folder}: a {pm.variant} parts model needs depth; photos have none (use an rgb model, "
                         "e.g. the shipped parts_rgb)")
    return pm if conf is None else PartsModel(pm.folder, pm.variant, MaskNetSegmenter(pm.folder, conf=conf))


def _box_xywh(b: np.ndarray) -> list[float]:
    return [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]


def _gt_anns(labels: Sequence[ImageLabels], classes: Sequence[int], kind: str) -> list[dict[str, Any]]:
    """COCO ground-truth annotations of ``classes`` for the "segm" or "bbox" evaluation (image ids from 1)."""
    anns: list[dict[str, Any]] = []
    for k, im in enumerate(labels, start=1):
        for c, box, rle, crowd in zip(im.class_ids, im.boxes_xyxy, im.rles, im.crowd, strict=True):
            if int(c) not in classes:
                continue
            a: dict[str, Any] = {"id": len(anns) + 1, "image_id": k, "category_id": int(c), "bbox": _box_xywh(box),
                                 "iscrowd": int(crowd)}
            if kind == "segm":
                if rle is None:  # box only: a region the mask scoring ignores
                    x0, y0, x1, y1 = box
                    xywh = np.array([[x0, y0, x1 - x0, y1 - y0]], np.float64)
                    rle = mask_utils.frPyObjects(xywh, im.height, im.width)[0]
                    a["iscrowd"] = 1
                a["segmentation"], a["area"] = rle, float(mask_utils.area(rle))
            else:
                a["area"] = float((box[2] - box[0]) * (box[3] - box[1]))
            anns.append(a)
    return anns


def per_class_ap(labels: Sequence[ImageLabels], dets: Sequence[dict[str, Any]], classes: Sequence[int], kind: str,
                 max_dets: Sequence[int] = (1, 10, 100)) -> dict[int, tuple[float | None, float | None]]:
    """Class id -> (AP@[.5:.95], AP50) as fractions, pycocotools ``COCOeval(iouType=kind)`` over one area range;
    (None, None) for a class without (non-crowd) ground truth. ``dets``: COCO result dicts (image_id from 1,
    category_id, score, bbox or segmentation)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gts = _gt_anns(labels, classes, kind)
    present = {a["category_id"] for a in gts if not a["iscrowd"]}
    out: dict[int, tuple[float | None, float | None]] = {c: (None, None) for c in classes}
    if not present:
        return out
    dets = [{**d, "id": i + 1} for i, d in enumerate(dets) if d["category_id"] in classes]
    if not dets:
        return {c: ((0.0, 0.0) if c in present else (None, None)) for c in classes}
    images = [{"id": k, "width": im.width, "height": im.height} for k, im in enumerate(labels, start=1)]
    cats = [{"id": int(c)} for c in classes]
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress
        gt, dt = COCO(), COCO()
        gt.dataset = {"images": images, "annotations": gts, "categories": cats}
        dt.dataset = {"images": images, "annotations": dets, "categories": cats}
        gt.createIndex()
        dt.createIndex()
        ev = COCOeval(gt, dt, iouType=kind)
        ev.params.catIds = [int(c) for c in classes]
        ev.params.maxDets = list(max_dets)
        ev.params.areaRng, ev.params.areaRngLbl = [[0, 1e10]], ["all"]
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"]  # [IoU T, recall R, class K, area A, maxDets M]
    for i, c in enumerate(ev.params.catIds):
        pk = prec[:, :, i, 0, -1]
        ok = pk > -1
        if ok.any():
            out[c] = (float(pk[ok].mean()), float(pk[0][ok[0]].mean()) if ok[0].any() else None)
    return out


def match_boxes(det_xyxy: np.ndarray, gt_xyxy: np.ndarray, gt_crowd: np.ndarray, iou: float = SCREW_IOU
                ) -> tuple[int, int, int]:
    """(TP, FP, FN) of one image: one-to-one (Hungarian) matches at box IoU >= ``iou`` with the non-crowd ground
    truth; an unmatched detection covering a crowd region (IoU over its own area, COCO's crowd rule) is ignored."""
    from scipy.optimize import linear_sum_assignment

    det_xyxy, gt_xyxy = np.asarray(det_xyxy, float).reshape(-1, 4), np.asarray(gt_xyxy, float).reshape(-1, 4)
    crowd = np.asarray(gt_crowd, bool).reshape(-1)
    d = [_box_xywh(b) for b in det_xyxy]
    g, gc = [_box_xywh(b) for b in gt_xyxy[~crowd]], [_box_xywh(b) for b in gt_xyxy[crowd]]
    m = np.asarray(mask_utils.iou(d, g, [0] * len(g))).reshape(len(d), len(g)) if d and g else np.zeros((len(d), 0))
    hit = np.zeros(len(d), bool)
    if m.size:
        r, k = linear_sum_assignment(-m)
        ok = m[r, k] >= iou
        hit[r[ok]] = True
    ignored = 0
    if gc and (~hit).any():
        free = [d[i] for i in np.flatnonzero(~hit)]
        ignored = int((np.asarray(mask_utils.iou(free, gc, [1] * len(gc))).reshape(len(free), -1).max(1) >= iou)
                      .sum())
    tp = int(hit.sum())
    return tp, len(d) - tp - ignored, len(g) - tp


def screw_boxes(screws: Any) -> np.ndarray:
    """(N, 4) xyxy of the detected heads' bounding squares in COCO's pixel-edge coordinates (+0.5 px)."""
    return np.asarray(screws.boxes_xyxy, np.float64).reshape(-1, 4) + 0.5


def _ap100(v: float | None) -> float | None:
    return None if v is None else round(100 * v, 2)


def _mean(vals: Iterable[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return round(float(np.mean(v)), 2) if v else None


def _detect_all(ls: LabelSet, pm: PartsModel,
                progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None
                ) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[dict[str, Any]]]:
    """COCO results of the parts (image ids from 1) and of the screws, and the per-image rows."""
    part_dets: list[dict[str, Any]] = []
    screw_dets: list[dict[str, Any]] = []
    rows = []
    it: Iterable[tuple[int, ImageLabels]] = enumerate(ls.images, start=1)
    if progress is not None:
        it = progress(it, len(ls.images), "parts + screws")
    for k, im in it:
        rgb = read_photo(im.path)
        t0 = time.perf_counter()
        parts = detect_parts_image(pm, rgb, "photo")  # `disassembly parts PHOTO`'s parts step
        t1 = time.perf_counter()
        sc = find_image_screws(rgb, None, None, None, "all", LocalizeConfig()).screws  # `disassembly screws PHOTO`
        t2 = time.perf_counter()
        inst = parts.instances
        assert inst.scores is not None
        for m, c, s, b in zip(parts.masks, parts.class_ids, inst.scores, inst.boxes_xyxy, strict=True):
            rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
            part_dets.append({"image_id": k, "category_id": int(c), "score": float(s), "segmentation": rle,
                              "area": float(mask_utils.area(rle)), "bbox": _box_xywh(b)})
        boxes = screw_boxes(sc)
        for b, s in zip(boxes, sc.scores, strict=True):
            screw_dets.append({"image_id": k, "category_id": SCREW_CLASS, "score": float(s), "bbox": _box_xywh(b),
                               "area": float((b[2] - b[0]) * (b[3] - b[1]))})
        is_screw = im.class_ids == SCREW_CLASS
        tp, fp, fn = match_boxes(boxes, im.boxes_xyxy[is_screw], im.crowd[is_screw])
        rows.append({"image": im.name, "width": im.width, "height": im.height, "instances": len(im),
                     "screws_labelled": int(is_screw.sum()), "parts_found": len(parts), "screws_found": len(sc),
                     "screws_tp": tp, "screws_fp": fp, "screws_fn": fn,
                     "ms_parts": round((t1 - t0) * 1000, 1), "ms_screws": round((t2 - t1) * 1000, 1)})
    return part_dets, screw_dets, rows


def _parts_summary(ls: LabelSet, part_dets: list[dict[str, Any]]) -> dict[str, Any]:
    part_ids = sorted(PART_CLASSES)
    mask_ap = per_class_ap(ls.images, part_dets, part_ids, "segm")
    box_ap = per_class_ap(ls.images, part_dets, part_ids, "bbox")
    per_class = {}
    for c in part_ids:
        sel = [im.class_ids == c for im in ls.images]
        per_class[PART_CLASSES[c]] = {
            "instances": int(sum(s.sum() for s in sel)),
            "mask_instances": int(sum((s & im.has_mask & ~im.crowd).sum() for s, im in zip(sel, ls.images))),
            "mask_ap": _ap100(mask_ap[c][0]), "mask_ap50": _ap100(mask_ap[c][1]),
            "box_ap": _ap100(box_ap[c][0]), "box_ap50": _ap100(box_ap[c][1])}
    v = per_class.values()
    return {"mask_ap": _mean(e["mask_ap"] for e in v), "mask_ap50": _mean(e["mask_ap50"] for e in v),
            "box_ap": _mean(e["box_ap"] for e in v), "box_ap50": _mean(e["box_ap50"] for e in v),
            "classes_with_mask_labels": sum(e["mask_ap"] is not None for e in v),
            "classes_with_labels": sum(e["box_ap"] is not None for e in v), "per_class": per_class}


def _screws_summary(ls: LabelSet, screw_dets: list[dict[str, Any]], rows: list[dict[str, Any]]) -> dict[str, Any]:
    tp, fp, fn = (sum(r[f"screws_{k}"] for r in rows) for k in ("tp", "fp", "fn"))
    n = int(sum((im.class_ids == SCREW_CLASS).sum() for im in ls.images))
    out: dict[str, Any] = {"labelled": n, "ap50": None, "ap": None, "precision": None, "recall": None,
                           "tp": tp, "fp": fp, "fn": fn, "score_threshold": ScrewConfig().score_threshold,
                           "iou": SCREW_IOU}
    if n:
        ap, ap50 = per_class_ap(ls.images, screw_dets, [SCREW_CLASS], "bbox", SCREW_MAX_DETS)[SCREW_CLASS]
        out.update(ap50=_ap100(ap50), ap=_ap100(ap), precision=round(tp / max(tp + fp, 1), 4),
                   recall=round(tp / (tp + fn), 4) if tp + fn else None)
    return out


def run(images: str | Path, labels: str | Path, model: str | Path | None = None, conf: float = AP_CONF,
        seed: int = 0, command: str | None = None,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None) -> dict[str, Any]:
    """Read the labels, run the parts model and the screw detector on every labelled photo, score; returns the
    summary (the caller writes it as summary.json). ``seed`` is recorded only (nothing here is random)."""
    ls = read_labels(labels, images, check_photo)  # every label and image checked before a model runs
    pm = parts_model(model, conf)
    part_dets, screw_dets, rows = _detect_all(ls, pm, progress)

    def median(key: str) -> float | None:
        return round(float(np.median([r[key] for r in rows])), 1) if rows else None

    return {"benchmark": "disassembly-real", "command": command, "date": time.strftime("%Y-%m-%d"), "seed": seed,
            "machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "python": platform.python_version()},
            "labels": _labels_doc(ls), "images": len(ls.images),
            "model": {"folder": str(pm.folder), "variant": pm.variant,
                      "input_size": list(pm.segmenter.config.input_size),
                      "conf_model": cached_parts_model(pm.folder).segmenter.decode_config.conf},
            "conf": conf, "scale": "COCO 0-100", "parts": _parts_summary(ls, part_dets),
            "screws": _screws_summary(ls, screw_dets, rows), "ms_parts_median": median("ms_parts"),
            "ms_screws_median": median("ms_screws"), "per_image": rows}


def _labels_doc(ls: LabelSet) -> dict[str, Any]:
    return {"source": str(ls.source), "format": ls.format, "instances": ls.instances, "categories": ls.categories,
            "skipped": ls.skipped, "unlabelled_images": ls.unlabelled_images, "note": ls.note(),
            "box_only_instances": int(sum((~im.has_mask).sum() for im in ls.images)),
            "crowd_instances": int(sum(im.crowd.sum() for im in ls.images))}
