"""``cellsight bench disassembly-screws``: screw detection AP@0.5 on held-out simulated drives (top camera).

Variants: Hough candidates alone (scored by their accumulator rank, the paper's candidate stage), Hough + the CNN
ensemble (the paper's detector), Hough + blobs + the ensemble, the centre-heatmap network alone, and the full
detector: all candidates (Hough + blobs + heatmap peaks, radius hypotheses) + the ensemble mixed with the heatmap
(ours).
AP@0.5 is COCO's (pycocotools, box IoU of the head's bounding square); precision / recall at the detector's score
threshold with one-to-one matching at IoU 0.5. GT: screws with at least 30 % of the head visible. Drives come from
``EVAL_SEED``, never used in training or validation.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.cells.disassembly.screw_centers import decode, get_center_model
from cellsight.cells.disassembly.screws import (
    MODEL_DIR,
    ScrewConfig,
    Screws,
    center_output,
    detect_screws,
    radius_range,
    work_distance_m,
)
from cellsight.segment.metrics import circle_ap50, circle_precision_recall
from cellsight.train.screw_data import SCREW_STAGES, load_top

EVAL_SEED = 340_000  # fresh: 330_000 was looked at while fixing the scale hypotheses
FULL = "all candidates (hough + blobs + heatmap) + cnn ensemble (ours)"
#: The classifier ensemble trained on Hough + blob candidates alone (``train screws --no-centers``), for the
#: paper-design rows.
BASELINE_DIR = MODEL_DIR.parent / "screws_baseline"


def heatmap_detections(rgb: np.ndarray, K: Any, z_m: float | None, config: ScrewConfig) -> Screws:
    """The centre-heatmap network on its own: its peaks, radius and probability (no classifier, no other source)."""
    r = radius_range(K, z_m, config)
    heat = center_output(rgb, r, config)
    c = decode(heat[0], heat[1], rgb.shape[:2], 0.05) if heat is not None else np.zeros((0, 4))
    return Screws.from_circles(c[:, :2], c[:, 2], c[:, 3])


def run(out: Path, n: int = 30, quick: bool = False,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None) -> dict[str, Any]:
    from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

    n = min(n, 8) if quick else n
    scenes = []
    it: Iterable[int] = range(n) if progress is None else progress(range(n), n, "rendering drives")
    for i in it:
        p = out / "scenes" / f"scene_{i:05d}"
        if not (p / "gt.json").is_file():
            write_hdd_scene(p, EVAL_SEED, i, HddConfig(stages=(SCREW_STAGES[i % len(SCREW_STAGES)],)), views=("top",))
        scenes.append(p)
    data = [load_top(p) for p in scenes]
    gts = [g for _, _, g in data]
    cfg = ScrewConfig()
    has_centers = get_center_model(cfg.model_dir) is not None
    # The paper-design rows use the classifier trained on their own candidates when it is installed.
    base = replace(cfg, centers=False, model_dir=BASELINE_DIR) if (BASELINE_DIR / "screw_cnn_a.onnx").is_file() \
        else replace(cfg, centers=False)
    variants: dict[str, dict[str, Any]] = {
        "hough only (no classifier)": dict(sources="hough", classify=False),
        "hough + cnn ensemble (paper)": dict(sources="hough", classify=True, config=base),
        "hough + blobs + cnn ensemble": dict(sources="all", classify=True, config=base)}
    if has_centers:
        variants["heatmap network alone (peaks, no classifier)"] = dict(heatmap_only=True)
    variants[FULL] = dict(sources="all", classify=True)
    table = {}
    for name, kw in variants.items():
        dets, ms = [], []
        for f, _, _ in data:
            t0 = time.perf_counter()
            if kw.get("heatmap_only"):
                dets.append(heatmap_detections(f.rgb, f.intrinsics, work_distance_m(f), cfg))
            else:
                kw2 = {"config": cfg, **kw}
                dets.append(detect_screws(f.rgb, f.intrinsics, z_m=work_distance_m(f), **kw2))
            ms.append((time.perf_counter() - t0) * 1000)
        p, r, tp, fp, fn = circle_precision_recall(gts, dets)
        table[name] = {"ap50": round(circle_ap50(gts, dets), 4), "precision": round(p, 4), "recall": round(r, 4),
                       "tp": tp, "fp": fp, "fn": fn, "ms_median": round(float(np.median(ms)), 1)}
    # Speed at the 1200 x 900 (one drive image resized, intrinsics scaled), median of 5 runs.
    f = data[0][0]
    big = cv2.resize(f.rgb, (1200, 900), interpolation=cv2.INTER_LINEAR)
    K = f.intrinsics.scaled(1200 / f.intrinsics.width)
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        detect_screws(big, K, z_m=work_distance_m(f), config=cfg)
        runs.append((time.perf_counter() - t0) * 1000)
    full = table[FULL]
    return {"benchmark": "disassembly-screws", "drives": n, "seed": EVAL_SEED, "gt_screws": int(sum(map(len, gts))),
            "ap50": full["ap50"], "precision": full["precision"], "recall": full["recall"],
            "ms_1200x900_median": round(float(np.median(runs)), 1),
            "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
            "targets": {"ap50": 0.95, "classifier_accuracy": 0.99, "ms_1200x900": 200},
            "paper": {"detector_ap": 0.80, "classifier_accuracy": 0.990}, "variants": table,
            "realdata": "no real screw photos in ../shared/realdata (vial racks and PhoXi bins only): not evaluated"}
