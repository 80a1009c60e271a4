"""Ground truth and training crops for the screw detector from simulated drives (top camera)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.cells.disassembly.screws import (
    ScrewConfig,
    all_candidates,
    candidates,
    circle_iou,
    crops,
    preprocess,
    radius_range,
    work_distance_m,
)
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.frame import RGBDFrame, load_frame
from cellsight.core.geometry import project_points

SCREW_STAGES = ("pcb", "lid_on", "lid_off")


def gt_screws_px(gt: dict[str, Any], K: CameraIntrinsics, T_world_camera: np.ndarray, visible: set[int] | None
                 ) -> np.ndarray:
    """(N, 3) u, v, radius px of the GT screws (head top centre projected), visible ones only when given."""
    T_cw = np.linalg.inv(T_world_camera)
    out = []
    for s in gt["screws"]:
        if visible is not None and s["id"] not in visible:
            continue
        p = T_cw[:3, :3] @ np.array(s["center_world_m"]) + T_cw[:3, 3]
        uv, _ = project_points(p[None], K)
        out.append((uv[0, 0], uv[0, 1], s["head_diameter_mm"] / 2000 * (K.fx + K.fy) / 2 / p[2]))
    return np.array(out, float).reshape(-1, 3)


def load_top(scene: Path) -> tuple[RGBDFrame, dict[str, Any], np.ndarray]:
    """(top frame, gt, GT screws (N, 3) with at least 30 % of the head's pixels visible)."""
    f = load_frame(scene / "top", check_depth=False)
    gt = json.loads((scene / "gt.json").read_text())
    px = gt["views"]["top"]["visible_px"]
    K = f.intrinsics
    vis = set()
    for s in gt["screws"]:
        area = np.pi * (s["head_diameter_mm"] / 2000 * K.fx / max(work_distance_m(f) or 0.3, 1e-3)) ** 2
        if px.get(str(s["id"]), 0) >= 0.3 * area:
            vis.add(s["id"])
    return f, gt, gt_screws_px(gt, K, f.T_world_camera, vis)


def labelled_candidates(scene: Path, config: ScrewConfig | None = None, pos_iou: float = 0.5, neg_iou: float = 0.42,
                        centers: Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crops (N, 3, CROP, CROP), labels (N,) 1 = screw, and the candidates (N, 4) of one scene. A candidate is a
    screw at box IoU >= ``pos_iou`` with a visible GT head and an artefact below ``neg_iou``; the thin band in
    between is left out. A head seen at a wrong scale hypothesis (x0.6 or x1.6: IoU 0.36-0.39) is a negative, so
    the classifier learns to pick the scale. ``centers``: a folder with the heatmap network, whose peaks are
    candidates too (as in the detector)."""
    config = config or ScrewConfig()
    f, _, gts = load_top(scene)
    r = radius_range(f.intrinsics, work_distance_m(f), config)
    if centers is None:
        c = candidates(preprocess(f.rgb, config), r, config, "all", expand=True)
    else:  # the detector's own candidate set, with the heatmap network in ``centers`` (a model folder)
        c, _ = all_candidates(f.rgb, r, replace(config, model_dir=Path(centers), centers=True), "all", expand=True)
    best = circle_iou(c[:, :3], gts).max(1) if len(gts) and len(c) else np.zeros(len(c))
    keep = (best >= pos_iou) | (best < neg_iou)
    c = c[keep]
    return crops(f.rgb, c), (best[keep] >= pos_iou).astype(np.float32), c
