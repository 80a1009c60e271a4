"""``cellsight bench disassembly-screws``: screw detection AP@0.5 on held-out simulated drives (top camera).

Variants: Hough candidates alone (scored by their accumulator rank, the paper's candidate stage), Hough + the CNN
ensemble (the paper's detector), Hough + blobs + the ensemble, the centre-heatmap network alone, and the full
detector: all candidates (Hough + blobs + heatmap peaks, radius hypotheses) + the ensemble mixed with the heatmap
(ours).
AP@0.5 is COCO's (pycocotools, box IoU of the head's bounding square); precision / recall at the detector's score
threshold with one-to-one matching at IoU 0.5. GT: screws with at least 30 % of the head visible. Drives come from
``EVAL_SEED``, never used in training or validation.

``appearance`` (issue #22 item 5): ``classic`` (the look the shipped models were trained on: the in-distribution
row), ``shifted`` (the same drives in the held-out look of ``sim/scenes/hdd_appearance.py``) or ``both`` (the two
rows and the gap: the relative drop of AP@0.5).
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

from cellsight.bench.hdd_appearance import appearance_gap, check_appearance, scenes_dir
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


def render_drives(out: Path, n: int, appearance: str = "classic",
                  progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None) -> list[Path]:
    """Held-out drives ``scenes_dir(out, appearance)/scene_NNNNN`` (top camera; kept for a rerun)."""
    from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

    scenes = []
    it: Iterable[int] = range(n) if progress is None else progress(range(n), n, f"rendering drives ({appearance})")
    for i in it:
        p = scenes_dir(out, appearance) / f"scene_{i:05d}"
        if not (p / "gt.json").is_file():
            cfg = HddConfig(stages=(SCREW_STAGES[i % len(SCREW_STAGES)],), appearance=appearance)
            write_hdd_scene(p, EVAL_SEED, i, cfg, views=("top",))
        scenes.append(p)
    return scenes


def run(out: Path, n: int = 30, quick: bool = False,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
        appearance: str = "classic") -> dict[str, Any]:
    """Render, detect and score (``appearance``: classic | shifted | both; with both the summary is the classic
    one plus ``by_appearance``, ``ap50_in_distribution``, ``ap50_shifted`` and ``appearance_gap``)."""
    if check_appearance(appearance) != "both":
        return _run_one(out, n, quick, progress, appearance)
    rows = {a: _run_one(out, n, quick, progress, a) for a in ("classic", "shifted")}
    table = {a: {k: r[k] for k in ("drives", "gt_screws", "ap50", "precision", "recall", "variants")}
             for a, r in rows.items()}
    return {**rows["classic"], "appearance": "both", "by_appearance": table,
            "ap50_in_distribution": rows["classic"]["ap50"], "ap50_shifted": rows["shifted"]["ap50"],
            "appearance_gap": appearance_gap({a: r["ap50"] for a, r in rows.items()})}


def _run_one(out: Path, n: int, quick: bool, progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None,
             appearance: str) -> dict[str, Any]:
    n = min(n, 8) if quick else n
    data = [load_top(p) for p in render_drives(out, n, appearance, progress)]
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
    return {"benchmark": "disassembly-screws", "appearance": appearance, "drives": n, "seed": EVAL_SEED,
            "gt_screws": int(sum(map(len, gts))),
            "ap50": full["ap50"], "precision": full["precision"], "recall": full["recall"],
            "ms_1200x900_median": round(float(np.median(runs)), 1),
            "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
            "targets": {"ap50": 0.95, "classifier_accuracy": 0.99, "ms_1200x900": 200},
            "paper": {"detector_ap": 0.80, "classifier_accuracy": 0.990}, "variants": table,
            "realdata": "no real screw photos in ../shared/realdata (vial racks and PhoXi bins only): not evaluated"}
