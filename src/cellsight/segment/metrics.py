"""Instance-segmentation metrics: matched precision / recall / F1, COCO mask mAP (pycocotools), PR and
F1-confidence curves with OpenCV plots (the depalletizing paper's Fig. 10). Generic over classes and models.

Ground truth for one image is ``(masks (M, H, W) bool, class_ids (M,) int)``; predictions are ``Instances`` with
masks, scores and class_ids in the same (model) class space. Matching is greedy in descending score order: each
prediction takes the unmatched ground-truth instance of its own class with the highest mask IoU, if that IoU is
>= the threshold (the paper reports P/R/F1 at IoU 0.6). Greedy matching is prefix-consistent, so the matches of
all predictions give the matches at every score threshold, which is what the curves use.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.files import write_image
from cellsight.core.instances import Instances, masks_to_boxes

#: The paper's matching threshold for P/R/F1 (MaskNet evaluation).
MATCH_IOU = 0.6
GroundTruth = tuple[np.ndarray, np.ndarray]


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU between (N, H, W) and (M, H, W) bool masks (0 where both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    a, b = a.reshape(len(a), int(np.prod(a.shape[1:]))), b.reshape(len(b), int(np.prod(b.shape[1:])))
    if a.shape[1] != b.shape[1] and len(a) and len(b):
        raise InputError(f"mask sizes differ: {a.shape[1]} vs {b.shape[1]} pixels")
    if not len(a) or not len(b):
        return np.zeros((len(a), len(b)))
    inter = (a.astype(np.float32) @ b.T.astype(np.float32)).astype(np.float64)  # exact: counts < 2**24 pixels
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


@dataclass
class Match:
    """Matching result for one image. pred_tp (N,) bool and pred_iou (N,) (IoU with the matched GT, else the best
    same-class IoU) in the predictions' order; pred_gt (N,) matched GT index or -1; gt_matched (M,) bool."""

    pred_tp: np.ndarray
    pred_iou: np.ndarray
    pred_gt: np.ndarray
    gt_matched: np.ndarray

    @property
    def tp(self) -> int:
        return int(self.pred_tp.sum())

    @property
    def fp(self) -> int:
        return int((~self.pred_tp).sum())

    @property
    def fn(self) -> int:
        return int((~self.gt_matched).sum())


def _check_pred(pred: Instances) -> np.ndarray:
    if pred.masks is None:
        if len(pred):
            raise InputError("predictions need masks for mask metrics")
        return np.zeros((0, 0, 0), bool)
    return pred.masks


def match_instances(pred: Instances, gt_masks: np.ndarray, gt_classes: np.ndarray, iou: float = MATCH_IOU,
                    score_threshold: float = 0.0) -> Match:
    """Greedy score-ordered, class-aware mask-IoU matching of one image (see the module docstring). Predictions
    scoring below ``score_threshold`` are dropped first (they are then not in the result's arrays)."""
    pred = pred[pred.scores >= score_threshold]
    pm = _check_pred(pred)
    gt_masks = np.asarray(gt_masks, bool)
    gt_classes = np.asarray(gt_classes, np.int64).reshape(len(gt_masks))
    n, m = len(pred), len(gt_masks)
    if n and m and pm.shape[1:] != gt_masks.shape[1:]:
        raise InputError(f"prediction masks are {pm.shape[1:]} but ground truth is {gt_masks.shape[1:]}")
    ious = mask_iou(pm, gt_masks) if n and m else np.zeros((n, m))
    ious = np.where(pred.class_ids[:, None] == gt_classes[None, :], ious, 0.0)
    tp, best, gt_of = np.zeros(n, bool), np.zeros(n), np.full(n, -1, np.int64)
    taken = np.zeros(m, bool)
    for i in np.argsort(-pred.scores, kind="stable"):
        if not m:
            break
        cand = np.where(taken, -1.0, ious[i])
        j = int(np.argmax(cand))
        best[i] = ious[i].max()
        if cand[j] >= iou:
            tp[i], gt_of[i], taken[j], best[i] = True, j, True, cand[j]
    return Match(tp, best, gt_of, taken)


def prf1(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """(precision, recall, F1). An empty denominator scores 1.0 only when there is nothing at all (no GT, no
    prediction: a perfect empty frame), otherwise 0.0."""
    if tp + fp + fn == 0:
        return 1.0, 1.0, 1.0
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def evaluate(preds: Sequence[Instances], gts: Sequence[GroundTruth], iou: float = MATCH_IOU,
             score_threshold: float = 0.0) -> dict[str, float | int]:
    """Summed TP / FP / FN over images and the P / R / F1 of the sums."""
    if len(preds) != len(gts):
        raise InputError(f"{len(preds)} predictions for {len(gts)} ground-truth images")
    tp = fp = fn = 0
    for p, (gm, gc) in zip(preds, gts, strict=True):
        r = match_instances(p, gm, gc, iou, score_threshold)
        tp, fp, fn = tp + r.tp, fp + r.fp, fn + r.fn
    p_, r_, f = prf1(tp, fp, fn)
    return {"tp": tp, "fp": fp, "fn": fn, "precision": p_, "recall": r_, "f1": f, "iou": iou,
            "score_threshold": score_threshold}


# --- COCO mask mAP -----------------------------------------------------------------------------------------------

def _rle(mask: np.ndarray) -> dict[str, Any]:
    from pycocotools import mask as mask_utils

    return mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))


def _ann(ann_id: int, image_id: int, mask: np.ndarray, cls: int, score: float | None = None) -> dict[str, Any]:
    x0, y0, x1, y1 = (float(v) for v in masks_to_boxes(mask[None])[0])
    a = {"id": ann_id, "image_id": image_id, "category_id": int(cls) + 1, "segmentation": _rle(mask),
         "area": float(mask.sum()), "bbox": [x0, y0, x1 - x0, y1 - y0], "iscrowd": 0}
    if score is not None:
        a["score"] = float(score)
    return a


def _stat(v: float) -> float | None:
    return None if v < 0 else float(v)  # pycocotools writes -1 where a figure is undefined (e.g. no small GT)


def coco_mask_map(preds: Sequence[Instances], gts: Sequence[GroundTruth],
                  class_names: Sequence[str]) -> dict[str, Any]:
    """COCO mask AP via pycocotools ``COCOeval(iouType="segm")`` with its defaults (10 IoUs 0.5:0.05:0.95,
    101 recall points, up to 100 detections per image, COCO's area ranges small < 32^2 <= medium < 96^2 px).

    Returns fractions in [0, 1] (not percent): ``map`` (mAP@0.5:0.95), ``map50``, ``map75``, ``ap_small``,
    ``ap_medium``, ``ap_large`` (None where undefined, e.g. no GT in that size range) and ``per_class``
    {name: {"map", "map50"}} (None for a class without GT). Images without predictions count as misses; with no
    predictions at all every AP is 0 (pycocotools itself cannot load an empty result set).
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(preds) != len(gts):
        raise InputError(f"{len(preds)} predictions for {len(gts)} ground-truth images")
    images, gt_anns, dt_anns = [], [], []
    for k, (p, (gm, gc)) in enumerate(zip(preds, gts, strict=True), start=1):
        gm = np.asarray(gm, bool)
        pm = _check_pred(p)
        h, w = gm.shape[1:] if gm.ndim == 3 and gm.shape[1] else pm.shape[1:]
        if len(p) and len(gm) and pm.shape[1:] != gm.shape[1:]:
            raise InputError(f"image {k - 1}: prediction masks are {pm.shape[1:]} but ground truth is {gm.shape[1:]}")
        images.append({"id": k, "width": int(w), "height": int(h)})
        for m, c in zip(gm, np.asarray(gc).reshape(-1), strict=True):
            gt_anns.append(_ann(len(gt_anns) + 1, k, m, c))
        for m, c, s in zip(pm, p.class_ids, p.scores, strict=True):
            if m.any():
                dt_anns.append(_ann(len(dt_anns) + 1, k, m, c, s))
    cats = [{"id": i + 1, "name": n} for i, n in enumerate(class_names)]
    keys = ("map", "map50", "map75", "ap_small", "ap_medium", "ap_large")
    gt_present = {a["category_id"] for a in gt_anns}
    if not gt_anns:
        return {**dict.fromkeys(keys), "per_class": {n: {"map": None, "map50": None} for n in class_names}}
    if not dt_anns:
        return {**dict.fromkeys(keys, 0.0), "per_class": {
            n: ({"map": 0.0, "map50": 0.0} if i + 1 in gt_present else {"map": None, "map50": None})
            for i, n in enumerate(class_names)}}
    gt, dt = COCO(), COCO()
    gt.dataset = {"images": images, "annotations": gt_anns, "categories": cats}
    dt.dataset = {"images": images, "annotations": dt_anns, "categories": cats}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress and the summary table
        gt.createIndex()
        dt.createIndex()
        ev = COCOeval(gt, dt, iouType="segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    out: dict[str, Any] = {k: _stat(v) for k, v in zip(keys, ev.stats[:6], strict=True)}
    prec = ev.eval["precision"]  # [IoU T, recall R, class K, area A, maxDets M]
    per_class = {}
    for i, name in enumerate(class_names):
        pk = prec[:, :, i, 0, -1]
        ok = pk > -1
        per_class[name] = {"map": float(pk[ok].mean()) if ok.any() else None,
                           "map50": float(pk[0][ok[0]].mean()) if ok[0].any() else None}
    out["per_class"] = per_class
    return out


# --- curves --------------------------------------------------------------------------------------------------------

@dataclass
class PRCurve:
    """Precision / recall at every score threshold, predictions sorted by descending score: scores (K,),
    precision (K,), recall (K,) and tp (K,) cumulative true positives after the k-th prediction; ``ap`` is the
    all-point interpolated area under the curve; n_gt the ground-truth count."""

    name: str
    scores: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    tp: np.ndarray
    ap: float
    n_gt: int


@dataclass
class F1Curve:
    """F1, precision and recall (T,) at score thresholds ``confidence`` (T,) (predictions with score >= t kept)."""

    name: str
    confidence: np.ndarray
    f1: np.ndarray
    precision: np.ndarray
    recall: np.ndarray

    @property
    def best(self) -> tuple[float, float]:
        """(confidence, F1) of the best threshold."""
        k = int(np.argmax(self.f1))
        return float(self.confidence[k]), float(self.f1[k])


def pr_curve(preds: Sequence[Instances], gts: Sequence[GroundTruth], iou: float = 0.5,
             class_id: int | None = None, name: str = "") -> PRCurve:
    """PR curve over all images at mask IoU ``iou`` (one class with ``class_id``, else all, class-aware)."""
    if len(preds) != len(gts):
        raise InputError(f"{len(preds)} predictions for {len(gts)} ground-truth images")
    scores, tps, n_gt = [], [], 0
    for p, (gm, gc) in zip(preds, gts, strict=True):
        gc = np.asarray(gc, np.int64).reshape(len(gm))
        if class_id is not None:
            p, keep = p[p.class_ids == class_id], gc == class_id
            gm, gc = np.asarray(gm)[keep], gc[keep]
        r = match_instances(p, gm, gc, iou)
        scores.append(p.scores)
        tps.append(r.pred_tp)
        n_gt += len(gc)
    s = np.concatenate(scores) if scores else np.zeros(0, np.float32)
    t = np.concatenate(tps) if tps else np.zeros(0, bool)
    order = np.argsort(-s, kind="stable")
    s, t = s[order], t[order]
    ctp, cfp = np.cumsum(t), np.cumsum(~t)
    precision = ctp / np.maximum(ctp + cfp, 1)
    recall = ctp / max(n_gt, 1)
    # All-point interpolation: precision made monotone from the right, integrated over recall steps.
    mono = np.maximum.accumulate(precision[::-1])[::-1] if len(precision) else precision
    ap = float(np.sum(np.diff(np.concatenate([[0.0], recall])) * mono)) if n_gt else 0.0
    return PRCurve(name, s.astype(np.float32), precision, recall, ctp, ap, n_gt)


def f1_confidence_curve(preds: Sequence[Instances], gts: Sequence[GroundTruth], iou: float = MATCH_IOU,
                        confidences: np.ndarray | None = None, name: str = "") -> F1Curve:
    """F1 against the score threshold (the paper's F1-confidence plot), at mask IoU ``iou``."""
    c = np.linspace(0.0, 1.0, 101) if confidences is None else np.asarray(confidences, float)
    pr = pr_curve(preds, gts, iou, name=name)
    k = np.searchsorted(-pr.scores.astype(np.float64), -c, side="right")  # predictions with score >= c
    tp = np.where(k > 0, pr.tp[np.maximum(k - 1, 0)] if len(pr.tp) else 0, 0).astype(float)
    if pr.n_gt == 0:  # nothing to find: perfect where nothing is predicted
        p = r = f1 = (k == 0).astype(float)
    else:
        p = np.where(k > 0, tp / np.maximum(k, 1), 0.0)
        r = tp / pr.n_gt
        f1 = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    return F1Curve(name, c, f1, p, r)


# --- plots (OpenCV; no matplotlib) ------------------------------------------------------------------------------

_COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]  # BGR tab10


def _plot(series: Sequence[tuple[str, np.ndarray, np.ndarray]], xlabel: str, ylabel: str, title: str,
          size: tuple[int, int] = (640, 480)) -> np.ndarray:
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    x0, x1, y0, y1 = 60, W - 20, 40, H - 55
    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.stack([x0 + (x1 - x0) * np.clip(x, 0, 1), y1 - (y1 - y0) * np.clip(y, 0, 1)], -1)

    for k in range(6):
        v = k / 5
        gx, gy = int(x0 + (x1 - x0) * v), int(y1 - (y1 - y0) * v)
        cv2.line(img, (gx, y0), (gx, y1), (225, 225, 225), 1)
        cv2.line(img, (x0, gy), (x1, gy), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.1f}", (gx - 10, y1 + 18), font, 0.4, black, 1, cv2.LINE_AA)
        cv2.putText(img, f"{v:.1f}", (x0 - 32, gy + 4), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
    cv2.putText(img, xlabel, ((x0 + x1) // 2 - 4 * len(xlabel), H - 12), font, 0.5, black, 1, cv2.LINE_AA)
    label = np.full((20, 8 * len(ylabel) + 10, 3), 255, np.uint8)
    cv2.putText(label, ylabel, (4, 15), font, 0.5, black, 1, cv2.LINE_AA)
    label = cv2.rotate(label, cv2.ROTATE_90_COUNTERCLOCKWISE)
    ly = max((y0 + y1) // 2 - label.shape[0] // 2, 0)
    img[ly:ly + label.shape[0], 2:2 + label.shape[1]] = label[: H - ly]
    cv2.putText(img, title, (x0, 25), font, 0.55, black, 1, cv2.LINE_AA)
    for i, (name, x, y) in enumerate(series):
        colour = _COLOURS[i % len(_COLOURS)]
        pts = px(np.asarray(x, float), np.asarray(y, float))
        if len(pts) > 1:
            cv2.polylines(img, [np.round(pts).astype(np.int32)], False, colour, 2, cv2.LINE_AA)
        elif len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in np.round(pts[0])), 3, colour, -1)
        ly = y0 + 18 + 20 * i  # legend, top right
        cv2.line(img, (x1 - 200, ly - 4), (x1 - 176, ly - 4), colour, 2)
        cv2.putText(img, name[:28], (x1 - 170, ly), font, 0.42, black, 1, cv2.LINE_AA)
    return img


def _write(path: str | Path, img: np.ndarray) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return write_image(p, img)


def draw_pr_curves(path: str | Path, curves: Sequence[PRCurve], title: str = "Precision-recall") -> Path:
    """PNG of PR curves, one per model/class, legend "name AP=0.xxx" (the curve starts at recall 0 with the
    first prediction's precision)."""
    series = [(f"{c.name} AP={c.ap:.3f}", np.concatenate([[0.0], c.recall]),
               np.concatenate([[c.precision[0] if len(c.precision) else 1.0], c.precision])) for c in curves]
    return _write(path, _plot(series, "recall", "precision", title))


def draw_f1_curves(path: str | Path, curves: Sequence[F1Curve], title: str = "F1-confidence") -> Path:
    """PNG of F1 against the confidence threshold, legend "name F1=0.xxx@0.yy" (best point)."""
    series = [(f"{c.name} F1={c.best[1]:.3f}@{c.best[0]:.2f}", c.confidence, c.f1) for c in curves]
    return _write(path, _plot(series, "confidence", "F1", title))


# Matching against a label image and circle detections (the pallet and screw benchmarks, and training validation).


def match_label_image(masks: np.ndarray, instance_ids: np.ndarray, visible: dict[int, float], iou: float = 0.6,
                    min_visible: float = 0.5) -> dict[str, Any]:
    """Greedy one-to-one matching of predicted ``masks`` (N, H, W) to the ground-truth label image.

    Ground truth counted: shafts with visible fraction >= ``min_visible`` (``visible`` maps id -> fraction). A
    prediction whose best ground truth is a less visible shaft is ignored (neither TP nor FP)."""
    pairs = []
    for k, m in enumerate(masks):
        vals, cnt = np.unique(instance_ids[m], return_counts=True)
        for v, n in zip(vals, cnt):
            if int(v) in visible:
                union = int(m.sum()) + int((instance_ids == v).sum()) - int(n)
                pairs.append((n / union, k, int(v)))
    pairs.sort(reverse=True)
    used_p, used_g, tp, ignored = set(), set(), 0, 0
    for q, k, v in pairs:
        if q < iou or k in used_p or v in used_g:
            continue
        used_p.add(k)
        used_g.add(v)
        if visible[v] >= min_visible:
            tp += 1
        else:
            ignored += 1
    for k in set(range(len(masks))) - used_p:  # unmatched predictions over a barely visible shaft are ignored
        vals, cnt = np.unique(instance_ids[masks[k]], return_counts=True)
        best = int(vals[np.argmax(cnt)])
        if best in visible and visible[best] < min_visible:
            ignored += 1
    n_gt = sum(1 for f in visible.values() if f >= min_visible)
    fp = len(masks) - tp - ignored
    return {"tp": tp, "fp": fp, "fn": n_gt - tp, "ignored": ignored}


def f1_score(tp: int, fp: int, fn: int) -> float:
    """F1 from counts; 1.0 when there is nothing to find and nothing was found."""
    return 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0


def circle_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of the circles' bounding boxes, (len(a), len(b))."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    la, lb = a[:, None, :2] - a[:, None, 2:3], b[None, :, :2] - b[None, :, 2:3]
    ha, hb = a[:, None, :2] + a[:, None, 2:3], b[None, :, :2] + b[None, :, 2:3]
    wh = np.clip(np.minimum(ha, hb) - np.maximum(la, lb), 0, None)
    inter = wh[..., 0] * wh[..., 1]
    area_a, area_b = (2 * a[:, 2]) ** 2, (2 * b[:, 2]) ** 2
    return inter / (area_a[:, None] + area_b[None] - inter)


def circle_ap50(gts: Sequence[np.ndarray], dets: Sequence[Any]) -> float:
    """COCO AP at IoU 0.5 (pycocotools, on the circles' boxes) over images; gts are (N, 3) u, v, r; each det has
    ``centers_px`` (N, 2), ``radii_px`` (N,) and ``scores`` (N,) (the screw detector's result)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, res = [], [], []
    for i, (g, d) in enumerate(zip(gts, dets)):
        images.append({"id": i, "width": 2000, "height": 2000})
        for u, v, r in g:
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": 1, "bbox": [u - r, v - r, 2 * r, 2 * r],
                         "area": float(4 * r * r), "iscrowd": 0})
        for (u, v), r, s in zip(d.centers_px, d.radii_px, d.scores):
            res.append({"image_id": i, "category_id": 1, "bbox": [float(u - r), float(v - r), float(2 * r),
                                                                   float(2 * r)], "score": float(s)})
    if not anns:
        return float("nan")
    if not res:
        return 0.0
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "screw"}]}
        gt.createIndex()
        dt = gt.loadRes(res)
        ev = COCOeval(gt, dt, "bbox")
        ev.params.maxDets = [1, 10, 300]
        ev.params.areaRng = [[0, 1e10]] * 4
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[1])


def circle_precision_recall(gts: Sequence[np.ndarray], dets: Sequence[Any], iou: float = 0.5
                            ) -> tuple[float, float, int, int, int]:
    """Precision, recall, tp, fp, fn of one-to-one (Hungarian) circle matches at box IoU >= ``iou``."""
    from scipy.optimize import linear_sum_assignment

    tp = fp = fn = 0
    for g, d in zip(gts, dets):
        c = np.column_stack([d.centers_px, d.radii_px]) if len(d) else np.zeros((0, 3))
        m = circle_iou(c, g) if len(c) and len(g) else np.zeros((len(c), len(g)))
        r, k = linear_sum_assignment(-m) if m.size else (np.zeros(0, int), np.zeros(0, int))
        hit = int((m[r, k] >= iou).sum()) if m.size else 0
        tp, fp, fn = tp + hit, fp + len(c) - hit, fn + len(g) - hit
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1), tp, fp, fn
