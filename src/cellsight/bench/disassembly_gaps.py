"""``cellsight bench disassembly-gaps``: the HDD paper's Tables 3-4 protocol on simulated drives.

For every scene the 45-degree RGB-D frame is analysed; the drive sits on a flat table (the camera sees it at
45 degrees) or on the tilted table (the camera faces it, the paper's top-down case). A detection matches a
ground-truth gap when their centres (mean of extrema, in the drive frame) are within ``max(5 mm, 0.2 x the GT
gap's diagonal)``; pairs are assigned by the Hungarian method. Detections that land on a recess smaller than the
GT volume floor are ignored, not counted. Volume error is |V - V_gt| / V_gt over matched gaps.

Scenes use seed 2026 by default; the detector's defaults were set on seed 0 scenes only.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from cellsight.cells.disassembly.gaps import GapConfig, detect_gaps
from cellsight.core.frame import load_frame


def match_gaps(det_drive_mm: np.ndarray, gt: list[dict[str, Any]], ignore: list[dict[str, Any]]
               ) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """(matches (det index, gt index), unmatched detection indices that are real false positives, missed GT)."""
    def tol(g: dict[str, Any]) -> float:
        lo, hi = np.array(g["bounds_drive_mm"])
        return max(5.0, 0.2 * float(np.linalg.norm((hi - lo)[:2])))

    def dist(gs: list[dict[str, Any]]) -> np.ndarray:
        if not len(det_drive_mm) or not gs:
            return np.zeros((len(det_drive_mm), len(gs)))
        c = np.array([g["center_drive_mm"][:2] for g in gs])
        return np.linalg.norm(det_drive_mm[:, None, :2] - c[None], axis=2)

    D = dist(gt)
    ok = D <= np.array([tol(g) for g in gt])[None] if gt else D > 0
    matches: list[tuple[int, int]] = []
    if D.size:
        r, c = linear_sum_assignment(np.where(ok, D, 1e9))
        matches = [(int(i), int(j)) for i, j in zip(r, c) if ok[i, j]]
    md = {i for i, _ in matches}
    Di = dist(ignore)
    tol_i = np.array([tol(g) for g in ignore])
    fp = [i for i in range(len(det_drive_mm)) if i not in md and not (Di.size and (Di[i] <= tol_i).any())]
    missed = [j for j in range(len(gt)) if j not in {j for _, j in matches}]
    return matches, fp, missed


def evaluate_scene(scene_dir: Path, config: GapConfig) -> dict[str, Any]:
    gt = json.loads((scene_dir / "gt.json").read_text())
    frame = load_frame(scene_dir / "rgbd")
    res = detect_gaps(frame, config=config)
    T_drive_cam = np.linalg.inv(np.array(gt["T_world_drive"])) @ frame.T_world_camera
    det = np.array([T_drive_cam[:3, :3] @ g.center_camera_m + T_drive_cam[:3, 3] for g in res.gaps]).reshape(-1, 3)
    matches, fp, missed = match_gaps(det * 1000, gt["gaps"], gt["ignore_gaps"])
    errs = [abs(res.gaps[i].volume_cm3 - gt["gaps"][j]["volume_cm3"]) / gt["gaps"][j]["volume_cm3"] for i, j in matches]
    return {"scene": scene_dir.name, "stage": gt["stage"], "brand": gt["brand"], "table": gt["table_state"],
            "tp": len(matches), "fp": len(fp), "fn": len(missed), "vol_err": errs, "ms": res.timing_ms["total"],
            "gt_volumes": [g["volume_cm3"] for g in gt["gaps"]]}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    tp, fp, fn = (sum(r[k] for r in rows) for k in ("tp", "fp", "fn"))
    errs = [e for r in rows for e in r["vol_err"]]
    return {"gt_gaps": tp + fn, "found": tp, "false_positives": fp,
            # No vacuous figures: nothing found gives no precision, nothing to find no recall (null, printed n/a).
            "precision": round(tp / (tp + fp), 4) if tp + fp else None,
            "recall": round(tp / (tp + fn), 4) if tp + fn else None,
            "volume_error_mean": round(float(np.mean(errs)), 4) if errs else None,
            "volume_error_median": round(float(np.median(errs)), 4) if errs else None,
            "ms_median": round(float(np.median([r["ms"] for r in rows])), 1) if rows else None}


def run(out: Path, n: int = 24, seed: int = 2026, quick: bool = False,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None) -> dict[str, Any]:
    from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

    n = min(n, 8) if quick else n
    data = out / "scenes"
    scenes = []
    t0 = time.time()
    it: Iterable[int] = range(n)
    if progress:
        it = progress(it, n, "rendering drives")
    for i in it:
        p = data / f"scene_{i:05d}"
        if not (p / "gt.json").is_file():
            write_hdd_scene(p, seed, i, HddConfig())
        scenes.append(p)
    render_s = time.time() - t0
    variants = {
        # The paper's steps (Otsu split, clustering in 3-D, convex hull + correction) on our support-plane heights
        # and automatic ROI (the paper's fixed passthrough box does not exist for these scenes).
        "paper (otsu + dbscan + hull)": GapConfig(threshold="otsu", volume="hull", cluster_space="3d"),
        "paper + hdbscan": GapConfig(threshold="otsu", volume="hull", cluster_space="3d", clusterer="hdbscan"),
        "ours (surface + dbscan + footprint)": GapConfig(),
        "ours + hdbscan": GapConfig(clusterer="hdbscan"),
    }
    table: dict[str, Any] = {}
    for name, cfg in variants.items():
        rows = [evaluate_scene(p, cfg) for p in scenes]
        entry = {"all": summarise(rows)}
        for view, key in (("45deg", "flat"), ("top_down", "tilted")):
            entry[view] = summarise([r for r in rows if r["table"] == key])
        table[name] = entry
        if name.startswith("ours (surface"):
            entry["per_scene"] = rows
    ours = table["ours (surface + dbscan + footprint)"]["all"]
    pixel_map = pixel_map_errors(scenes)
    return {"benchmark": "disassembly-gaps", "scenes": n, "seed": seed, "render_s": round(render_s, 1),
            "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
            "precision": ours["precision"], "recall": ours["recall"],
            "volume_error_mean": ours["volume_error_mean"], "ms_median": ours["ms_median"],
            "targets": {"precision": 0.95, "recall": 0.90, "volume_error_mean": 0.10, "ms": 300},
            "paper": {"found": "18 of 21", "precision_dbscan": 0.833, "precision_hdbscan": 0.727,
                      "volume_error_mean": 0.243},
            "variants": table, "pixel_map": pixel_map}


def pixel_map_errors(scenes: list[Path]) -> dict[str, Any]:
    """The pixel -> 3-D map from the RGB-D cloud into the top camera against the top camera's exact depth, on the
    drive's pixels: the paper's kNN and ours (kNN after the z-buffer); per view, the medians over scenes."""
    import cv2

    from cellsight.cells.disassembly.pixel3d import PixelMapConfig, fit_pixel_map, mapping_error_mm
    from cellsight.core.geometry import transform_points

    rows = []
    for p in scenes:
        gt = json.loads((p / "gt.json").read_text())
        top, rgbd = load_frame(p / "top", check_depth=False), load_frame(p / "rgbd")
        d = cv2.imread(str(p / "top" / "depth_gt.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * 1e-4
        d[d == 0] = np.nan
        drive = cv2.imread(str(p / "top" / "instances.png"), cv2.IMREAD_UNCHANGED) > 1  # 1 = table
        P = transform_points(rgbd.T_world_camera, rgbd.xyz()[rgbd.valid_depth()])
        row = {"table": gt["table_state"]}
        for name, zb in (("paper_knn", False), ("ours_zbuffer", True)):
            m = fit_pixel_map(P, top.intrinsics, top.T_world_camera, PixelMapConfig(zbuffer=zb))
            row[name] = mapping_error_mm(m, d, drive, n=5000)
        rows.append(row)
    out: dict[str, Any] = {}
    for view, key in (("45deg_rgbd_flat_table", "flat"), ("tilted_table", "tilted")):
        sel = [r for r in rows if r["table"] == key]
        out[view] = {name: {k: round(float(np.median([r[name][k] for r in sel])), 3) for k in
                            ("mean_mm", "median_mm", "p95_mm", "coverage")} for name in ("paper_knn", "ours_zbuffer")
                     } if sel else None
    return out


def run_realdata(root: Path, config: GapConfig | None = None) -> dict[str, Any] | None:
    """The real PhoXi bin frames (gqcnn): the bin interior is a recess. Reports what is found; nothing is tuned on
    them. Returns None when the folder is absent."""
    import cv2

    from cellsight.core.frame import RGBDFrame
    from cellsight.io.autolab import load_intr, load_tf

    if not (root / "phoxi.intr").is_file():
        return None
    K = load_intr(root / "phoxi.intr")
    _, _, T_world_phoxi = load_tf(root / "phoxi_to_world.tf")
    rows = []
    for sub in ("dex-net_4.0", "fcgqcnn"):
        for dp in sorted((root / sub).glob("depth_*.npy")):
            d = np.load(dp)[..., 0].astype(np.float32)
            d[d <= 0] = np.nan
            rgb = None
            cp = dp.with_name(dp.name.replace("depth_", "color_").replace(".npy", ".png"))
            if cp.is_file():
                rgb = cv2.resize(cv2.cvtColor(cv2.imread(str(cp)), cv2.COLOR_BGR2RGB), (K.width, K.height),
                                 interpolation=cv2.INTER_AREA)
            res = detect_gaps(RGBDFrame(K, rgb, d, T_world_phoxi, {}, 0.0001), config=config)
            rows.append({"frame": f"{sub}/{dp.stem}", "gaps": len(res.gaps),
                         "volumes_cm3": [round(g.volume_cm3, 1) for g in res.gaps[:5]],
                         "largest_extent_mm": [round(float(v) * 1000, 1) for v in
                                               (np.ptp(res.gaps[0].bounds_camera_m, axis=0) if res.gaps else [])],
                         "ms": res.timing_ms["total"]})
    return {"frames": len(rows), "rows": rows}
