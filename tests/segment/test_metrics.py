"""segment/metrics.py on exact cases: perfect, missing, shifted (known IoU), wrong class, empty; curves, plots."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cellsight.core.errors import InputError
from cellsight.core.instances import Instances
from cellsight.segment.metrics import (
    coco_mask_map,
    draw_f1_curves,
    draw_pr_curves,
    evaluate,
    f1_confidence_curve,
    mask_iou,
    match_instances,
    pr_curve,
    prf1,
)

H, W = 64, 96


def square(x: int, y: int, w: int = 20, h: int = 20) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y:y + h, x:x + w] = True
    return m


def gt_three() -> tuple[np.ndarray, np.ndarray]:
    return np.stack([square(2, 2), square(40, 2), square(2, 40)]), np.array([0, 0, 1])


def pred(masks: list[np.ndarray], classes: list[int], scores: list[float] | None = None) -> Instances:
    m = np.stack(masks) if masks else np.zeros((0, H, W), bool)
    return Instances.from_masks(m, class_ids=np.array(classes, np.int64),
                                scores=None if scores is None else np.array(scores, np.float32))


def test_mask_iou_exact():
    a = np.stack([square(0, 0), square(5, 0)])
    iou = mask_iou(a, a[:1])
    assert iou.shape == (2, 1) and iou[0, 0] == 1.0 and iou[1, 0] == 15 / 25
    assert mask_iou(a[:0], a).shape == (0, 2)
    assert mask_iou(np.zeros((1, 4, 4), bool), np.zeros((1, 4, 4), bool))[0, 0] == 0.0


def test_perfect_predictions():
    gm, gc = gt_three()
    p = pred(list(gm), [0, 0, 1], [0.9, 0.8, 0.7])
    r = match_instances(p, gm, gc)
    assert (r.tp, r.fp, r.fn) == (3, 0, 0) and r.pred_gt.tolist() == [0, 1, 2]
    e = evaluate([p], [(gm, gc)])
    assert e["precision"] == e["recall"] == e["f1"] == 1.0
    m = coco_mask_map([p], [(gm, gc)], ["a", "b"])
    assert m["map"] == m["map50"] == m["map75"] == pytest.approx(1.0)
    assert m["ap_small"] == pytest.approx(1.0) and m["ap_medium"] is None and m["ap_large"] is None  # 400 px
    assert m["per_class"] == {"a": {"map": pytest.approx(1.0), "map50": pytest.approx(1.0)},
                              "b": {"map": pytest.approx(1.0), "map50": pytest.approx(1.0)}}


def test_one_missing_instance():
    gm, gc = gt_three()
    p = pred([gm[0], gm[1]], [0, 0], [0.9, 0.8])
    e = evaluate([p], [(gm, gc)])
    assert (e["tp"], e["fp"], e["fn"]) == (2, 0, 1)
    assert e["precision"] == 1.0 and e["recall"] == pytest.approx(2 / 3) and e["f1"] == pytest.approx(0.8)
    m = coco_mask_map([p], [(gm, gc)], ["a", "b"])
    # class a: AP 1; class b: no prediction, AP 0 -> mean 0.5
    assert m["map"] == pytest.approx(0.5) and m["per_class"]["b"]["map"] == 0.0
    one_class = coco_mask_map([p], [(gm, np.zeros(3, np.int64))], ["a"])
    assert one_class["map50"] == pytest.approx(67 / 101)  # precision 1 up to recall 2/3 on 101 recall points


@pytest.mark.parametrize(("shift", "tp"), [(0, 1), (4, 1), (5, 1), (6, 0)])
def test_shifted_mask_around_threshold(shift, tp):
    gm, gc = square(10, 10)[None], np.array([0])
    p = pred([square(10 + shift, 10)], [0])
    iou = (20 - shift) / (20 + shift)  # 5 px -> exactly 0.6: a match (>=)
    r = match_instances(p, gm, gc, iou=0.6)
    assert r.pred_iou[0] == pytest.approx(iou) and (r.tp, r.fp, r.fn) == (tp, 1 - tp, 1 - tp)


def test_shifted_mask_map_counts_iou_thresholds():
    gm, gc = square(10, 10)[None], np.array([0])
    p = pred([square(12, 10)], [0])  # IoU 18/22 = 0.818: a hit at 0.50 ... 0.80 (7 of 10 thresholds)
    m = coco_mask_map([p], [(gm, gc)], ["a"])
    assert m["map50"] == pytest.approx(1.0) and m["map75"] == pytest.approx(1.0) and m["map"] == pytest.approx(0.7)


def test_class_mismatch_is_fp_and_fn():
    gm, gc = square(10, 10)[None], np.array([1])
    r = match_instances(pred([gm[0]], [0]), gm, gc)
    assert (r.tp, r.fp, r.fn) == (1 - 1, 1, 1) and r.pred_iou[0] == 0.0
    m = coco_mask_map([pred([gm[0]], [0])], [(gm, gc)], ["a", "b"])
    assert m["map"] == 0.0 and m["per_class"]["a"]["map"] is None


def test_greedy_in_score_order_and_score_threshold():
    gm, gc = square(10, 10)[None], np.array([0])
    p = pred([square(12, 10), square(10, 10)], [0, 0], [0.9, 0.5])  # the worse mask scores higher
    r = match_instances(p, gm, gc)
    assert r.pred_tp.tolist() == [True, False] and r.pred_gt.tolist() == [0, -1]
    r2 = match_instances(p, gm, gc, score_threshold=0.95)
    assert (r2.tp, r2.fp, r2.fn) == (0, 0, 1)


def test_empty_cases():
    assert prf1(0, 0, 0) == (1.0, 1.0, 1.0)
    assert prf1(0, 0, 3) == (0.0, 0.0, 0.0) and prf1(0, 2, 0) == (0.0, 0.0, 0.0)
    gm0, gc0 = np.zeros((0, H, W), bool), np.zeros(0, np.int64)
    empty = pred([], [])
    e = evaluate([empty, Instances.empty()], [(gm0, gc0), (gm0, gc0)])
    assert (e["tp"], e["fp"], e["fn"], e["f1"]) == (0, 0, 0, 1.0)
    gm, gc = gt_three()
    assert evaluate([empty], [(gm, gc)])["fn"] == 3
    m = coco_mask_map([empty], [(gm, gc)], ["a", "b"])
    assert m["map"] == 0.0 and m["per_class"]["b"]["map50"] == 0.0
    assert coco_mask_map([empty], [(gm0, gc0)], ["a"])["map"] is None
    c = pr_curve([empty], [(gm, gc)])
    assert len(c.scores) == 0 and c.ap == 0.0
    f = f1_confidence_curve([], [])
    assert np.all(f.f1 == 1.0)


def test_bad_inputs():
    gm, gc = gt_three()
    with pytest.raises(InputError, match="prediction masks are"):
        match_instances(Instances.from_masks(np.zeros((1, 8, 8), bool)), gm, gc)
    with pytest.raises(InputError, match="need masks"):
        match_instances(Instances(np.zeros((1, 4), np.float32)), gm, gc)
    with pytest.raises(InputError, match="2 predictions for 1"):
        evaluate([pred([], []), pred([], [])], [(gm, gc)])


def curve_case() -> tuple[list[Instances], list[tuple[np.ndarray, np.ndarray]]]:
    """3 GT; predictions 0.9 hit, 0.8 miss (empty area), 0.7 hit (second image)."""
    gm, gc = gt_three()
    p1 = pred([gm[0], square(70, 40)], [0, 0], [0.9, 0.8])
    p2 = pred([gm[2]], [1], [0.7])
    return [p1, p2], [(gm[:2], gc[:2]), (gm[2:], gc[2:])]


def test_pr_curve_exact():
    preds, gts = curve_case()
    c = pr_curve(preds, gts, name="m")
    np.testing.assert_allclose(c.scores, [0.9, 0.8, 0.7])
    np.testing.assert_allclose(c.precision, [1, 0.5, 2 / 3])
    np.testing.assert_allclose(c.recall, [1 / 3, 1 / 3, 2 / 3])
    assert c.ap == pytest.approx(1 / 3 + 1 / 3 * 2 / 3) and c.n_gt == 3
    b = pr_curve(preds, gts, class_id=1)
    assert b.n_gt == 1 and b.ap == pytest.approx(1.0)


def test_f1_confidence_curve_exact():
    preds, gts = curve_case()
    f = f1_confidence_curve(preds, gts, confidences=[0.0, 0.75, 0.85, 0.95])
    np.testing.assert_allclose(f.precision, [2 / 3, 0.5, 1.0, 0.0])
    np.testing.assert_allclose(f.recall, [2 / 3, 1 / 3, 1 / 3, 0.0])
    np.testing.assert_allclose(f.f1, [2 / 3, 0.4, 0.5, 0.0])
    assert f.best == (0.0, pytest.approx(2 / 3))
    assert len(f1_confidence_curve(preds, gts).confidence) == 101


def test_plots_written(tmp_path):
    preds, gts = curve_case()
    curves = [pr_curve(preds, gts, name="masknet"), pr_curve(preds[:1] + [pred([], [])], gts, name="yolo11n")]
    p = draw_pr_curves(tmp_path / "pr.png", curves)
    img = cv2.imread(str(p))
    assert img.shape == (480, 640, 3)
    blue, orange = np.all(img == (180, 119, 31), axis=-1), np.all(img == (14, 127, 255), axis=-1)
    assert blue.sum() > 100 and orange.sum() > 50  # both curves (and legend swatches) drawn
    f = draw_f1_curves(tmp_path / "sub" / "f1.png", [f1_confidence_curve(preds, gts, name="masknet")])
    assert cv2.imread(str(f)).shape == (480, 640, 3)
    assert draw_pr_curves(tmp_path / "empty.png", []).is_file()
