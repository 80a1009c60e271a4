"""Screw detector: candidate stages on exact synthetic circles, the maths helpers, and the shipped ensemble on
simulated drives it was not trained on."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cellsight.bench.disassembly_screws import EVAL_SEED
from cellsight.cells.disassembly import screws as S
from cellsight.cells.disassembly.screws import work_distance_m
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError
from cellsight.segment.metrics import circle_ap50, circle_precision_recall
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene
from cellsight.train.screw_data import load_top

MODELS = (S.MODEL_DIR / "screw_cnn_a.onnx").is_file() and (S.MODEL_DIR / "screw_cnn_b.onnx").is_file()


def _disks(n: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A grey image with n light disks with dark rims (screw-like), and their (u, v, r)."""
    rng = np.random.default_rng(seed)
    img = np.full((240, 320, 3), 120, np.uint8)
    circles = []
    for k in range(n):
        u, v, r = 40 + 50 * (k % 5), 50 + 80 * (k // 5), float(rng.uniform(6, 11))
        cv2.circle(img, (u, v), int(r), (200, 200, 205), -1, cv2.LINE_AA)
        cv2.circle(img, (u, v), int(r), (40, 40, 40), 1, cv2.LINE_AA)
        circles.append((u, v, int(r)))
    return img, np.array(circles, float)


def test_hough_and_blob_candidates_cover_synthetic_heads():
    img, gt = _disks()
    cfg = S.ScrewConfig()
    g = S.preprocess(img, cfg)
    for src in ("hough", "all"):
        c = S.candidates(g, (4.0, 14.0), cfg, src, expand=True)
        assert (S.circle_iou(gt, c[:, :3]).max(1) >= 0.5).all(), src
    assert len(S.blob_candidates(g, (4.0, 14.0))) >= 4


def test_circle_iou_and_nms():
    a = np.array([[10.0, 10.0, 5.0]])
    assert S.circle_iou(a, a)[0, 0] == pytest.approx(1.0)
    assert S.circle_iou(a, np.array([[10.0, 10.0, 2.5]]))[0, 0] == pytest.approx(0.25)
    assert S.circle_iou(a, np.array([[30.0, 10.0, 5.0]]))[0, 0] == 0.0
    c = np.array([[10, 10, 5, 0.9], [11, 10, 5, 0.5], [40, 40, 5, 0.7]], float)
    kept = S.nms(c, 0.3)
    assert kept[:, 3].tolist() == [0.9, 0.7]
    assert len(S.nms(np.zeros((0, 4)), 0.3)) == 0


def test_crops_are_centred_and_scaled():
    img = np.zeros((100, 100, 3), np.uint8)
    cv2.circle(img, (50, 40), 6, (255, 255, 255), -1)
    x = S.crops(img, np.array([[50.0, 40.0, 6.0, 1.0]]))
    assert x.shape == (1, 3, S.CROP, S.CROP) and x.dtype == np.float32
    m = x[0, 0] > 0.5
    vv, uu = np.nonzero(m)
    assert abs(uu.mean() - (S.CROP - 1) / 2) < 1.0 and abs(vv.mean() - (S.CROP - 1) / 2) < 1.0
    # the head spans 1 / CROP_SCALE of the window
    assert (uu.max() - uu.min() + 1) == pytest.approx(S.CROP / S.CROP_SCALE, abs=2)


def test_radius_range_from_scale_and_fallback():
    K = CameraIntrinsics.from_fov(1000, 800, 60.0)
    cfg = S.ScrewConfig()
    lo, hi = S.radius_range(K, 0.3, cfg)
    f = K.fx
    assert lo == pytest.approx(0.8 * 3.5 / 2000 * f / 0.3) and hi == pytest.approx(1.25 * 6.5 / 2000 * f / 0.3)
    assert S.radius_range(None, None, cfg) == cfg.radius_px
    assert S.radius_range(K, float("nan"), cfg) == cfg.radius_px


def test_preprocess_rejects_bad_images():
    with pytest.raises(InputError):
        S.preprocess(np.zeros((10, 10), np.uint8), S.ScrewConfig())
    with pytest.raises(InputError):
        S.preprocess(np.zeros((10, 10, 3), np.float32), S.ScrewConfig())


def test_coco_ap_and_precision_recall_exact():
    gts = [np.array([[10.0, 10.0, 5.0], [50.0, 50.0, 6.0]])]
    perfect = [S.Screws.from_circles(gts[0][:, :2], gts[0][:, 2], np.array([0.9, 0.8]))]
    assert circle_ap50(gts, perfect) == pytest.approx(1.0)
    half = [S.Screws.from_circles(gts[0][:1, :2], gts[0][:1, 2], np.array([0.9]))]
    p, r, tp, fp, fn = circle_precision_recall(gts, half)
    assert (p, r, tp, fp, fn) == (1.0, 0.5, 1, 0, 1)
    empty = [S.Screws.from_circles(np.zeros((0, 2)), np.zeros(0), np.zeros(0))]
    assert circle_ap50(gts, empty) == 0.0


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("screws")
    return [write_hdd_scene(root / f"s{i}", EVAL_SEED + 7, i, HddConfig(stages=(st,), table_states=("flat",)),
                            views=("top",)) for i, st in enumerate(("lid_on", "pcb"))]


@pytest.mark.skipif(not MODELS, reason="screw models not shipped")
def test_shipped_detector_finds_screws_on_unseen_drives(held_out):
    gts, dets = [], []
    for p in held_out:
        f, _, g = load_top(p)
        gts.append(g)
        dets.append(S.detect_screws(f.rgb, f.intrinsics, z_m=work_distance_m(f)))
    p, r, *_ = circle_precision_recall(gts, dets)
    assert sum(map(len, gts)) >= 6
    assert r >= 0.8 and p >= 0.8, (p, r)
    # the classifier is what removes the candidates' false positives
    raw = [S.detect_screws(f.rgb, f.intrinsics, z_m=work_distance_m(f), classify=False)
           for f, _, _ in (load_top(q) for q in held_out)]
    assert circle_precision_recall(gts, raw)[0] < p
    d = dets[0].to_json()
    assert {"center_px", "radius_px", "score", "box_xyxy"} <= set(d[0])


@pytest.mark.skipif(not (S.MODEL_DIR.parent / "screws_baseline" / "screw_cnn_a.onnx").is_file(),
                    reason="baseline classifier not shipped")
def test_the_baseline_classifier_loads_and_scores_crops():
    from cellsight.bench.disassembly_screws import BASELINE_DIR

    clf = S.ScrewClassifier(BASELINE_DIR)
    img, circles = _disks()
    p = clf(S.crops(img, np.column_stack([circles, np.ones(len(circles))])))
    assert p.shape == (len(circles),) and ((p >= 0) & (p <= 1)).all()
    assert clf.weights.sum() == pytest.approx(1.0)
