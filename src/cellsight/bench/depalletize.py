"""``cellsight bench depalletize``: the depalletizing paper's grasping experiment on simulated pallets.

Per camshaft length class, ``pallets`` simulated pallets (FM811-like noise, 1280 x 960): the closed loop clears the
partially emptied top layer plus ``layers - 1`` full layers (the camera lift keeps every later layer in the same
geometry, 0.8 m below the camera, so deeper layers repeat the same task; ``layers=None`` empties whole pallets).
Reported: success rate, grasp error mean / max / std (mm), cycle time; and, on both station frames of every pallet
before the first pick (seeds never used for tuning), the classical segmenter's F1 at IoU 0.6 over shafts at least
half visible, whether the first shaft in ``pick_order`` is an uncovered top-layer one, and the planning time.
Paper: 96-98 % success, grasp error mean 5.61 mm, max 9.85 mm.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.files import write_image
from cellsight.segment.metrics import f1_score, match_label_image

EVAL_SEED = 990_000
PAPER = {"success_rate": "0.96-0.98", "grasp_err_mm": {"mean": 5.61, "max": 9.85}, "masknet_f1": 0.975}
TARGETS = {"success_rate": 0.995, "grasp_err_mm": {"mean": 2.0, "max": 5.0}, "segmenter_f1": 0.95,
           "plan_ms": 200.0, "first5_uncovered": 0.98}
#: ``variation`` values of the benchmark's rows (``both``: default and shifted side by side).
VARIATION_ROWS = {"default": ("default",), "shifted": ("shifted",), "randomised": ("randomised",),
                  "both": ("default", "shifted")}
_COUNTS = ("tp", "fp", "fn", "ignored", "first_pick_ok", "frames", "first5_uncovered", "first5")


def evaluate_frames(ps: Any, plan_config: Any) -> dict[str, Any]:
    """Segmentation counts, first-pick check (an uncovered shaft of the highest layer the frame shows whole) and
    planning time on each station frame of ``ps`` (before picking)."""
    from cellsight.cells.depalletize.pipeline import plan_frame
    from cellsight.sim.capture import capture
    from cellsight.sim.render import Renderer
    from cellsight.sim.scenes.pallet import sensor_rng

    renderer, sensor = Renderer(ps.build_scene()), ps.sensor()
    out: dict[str, Any] = {k: 0 for k in _COUNTS} | {"plan_ms": []}
    for st in range(len(ps.config.stations_y_m)):
        view = ps.view(st)
        cap = capture(renderer, view, sensor, ps.config.render, sensor_rng(ps, 900_000 + st))
        gt = ps.view_ground_truth(view, cap.instance_ids)
        visible = {int(k): p["visible_fraction"] for k, p in gt["parts"].items() if p["visible_px"]}
        plan = plan_frame(cap.frame, plan_config, ps.T_robot_camera(view))
        out["plan_ms"].append(plan.timing_ms["total"])
        masks = plan.instances.masks if len(plan.instances) else np.zeros((0, *cap.instance_ids.shape), bool)
        for k, v in match_label_image(masks, cap.instance_ids, visible).items():
            out[k] += v
        out["frames"] += 1
        # The top layer as this frame sees it: shafts at least half visible and not cut by the image border.
        K = view.intrinsics
        whole = [int(k) for k, p in gt["parts"].items() if p["visible_fraction"] >= 0.5
                 and 0.035 * K.fy / p["grasp_camera_m"][2] < p["grasp_px"][1] < K.height - 0.035 * K.fy
                 / p["grasp_camera_m"][2]]
        top = max((ps.parts[i].layer for i in whole), default=-1)
        if plan.pick_order:
            m = plan.instances.masks[plan.index(plan.pick_order[0])]
            vals, cnt = np.unique(cap.instance_ids[m], return_counts=True)
            pid = int(vals[np.argmax(cnt)])
            out["first_pick_ok"] += int(pid in ps.parts and not ps.covered(pid) and ps.parts[pid].layer == top)
        for iid in plan.pick_order[:5]:  # the first five offered: truly uncovered (a magnet drags nothing)?
            pid = _true_part(cap.instance_ids, plan.instances.masks[plan.index(iid)])
            out["first5"] += 1
            out["first5_uncovered"] += int(pid in ps.parts and not ps.covered(pid))
    return out


def _true_part(instance_ids: np.ndarray, mask: np.ndarray) -> int:
    vals, cnt = np.unique(instance_ids[mask], return_counts=True)
    return int(vals[np.argmax(cnt)]) if len(vals) else 0


def _one_pallet(job: tuple) -> tuple[str, dict[str, Any], Any]:
    """One pallet of the protocol (a job for ``map_jobs``): its frames scored, then the loop run on it."""
    from cellsight.cells.depalletize.grasp import GraspConfig
    from cellsight.cells.depalletize.pipeline import PlanConfig
    from cellsight.hw.sim_pallet import LoopConfig, product_for, run_pallet
    from cellsight.sim.scenes.pallet import PalletConfig, make_pallet_scene

    lc, i, k, seed, layers, image_scale, mode, variation = job
    ps = make_pallet_scene(seed, 1000 * k + i, PalletConfig(length_class=lc, image_scale=image_scale,
                                                            variation=variation))
    # Varied shafts are verified (and segmented) against their own product; default pallets as always (camshaft_any)
    product = None if variation == "default" else product_for(ps)
    ev = evaluate_frames(ps, PlanConfig(grasp=GraspConfig(part_length_m=ps.spec.length_m, radius_m=ps.spec.radius_m),
                                        product=product))
    return lc, ev, run_pallet(ps, LoopConfig(layers_to_clear=layers, mode=mode), pallet=i)


def run(pallets: int = 10, layers: int | None = 2, lengths: tuple[str, ...] = ("short", "medium", "long"),
        seed: int = EVAL_SEED, out_dir: str | Path | None = None, progress: Any = None,
        image_scale: float = 1.0, mode: str = "realistic", ray: str | None = None, workers: int = 1,
        variation: str = "default") -> dict[str, Any]:
    """The protocol's summary; pallets run as jobs (``workers`` processes, or Ray tasks with ``ray``), the same
    summary either way but for timings."""
    from cellsight.bench.sim import cpu_name
    from cellsight.calib.report import residual_plot
    from cellsight.dist.jobs import map_jobs, ticker
    from cellsight.hw.sim_pallet import summarize

    t_start = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else None
    jobs = [(lc, i, k, seed, layers, image_scale, mode, variation) for k, lc in enumerate(lengths)
            for i in range(pallets)]
    results = map_jobs(_one_pallet, jobs, workers=workers, ray=ray, on_done=ticker(progress, len(jobs),
                                                                                     "depalletize"))
    runs: dict[str, list] = {lc: [] for lc in lengths}
    seg: dict[str, Any] = {k: 0 for k in _COUNTS} | {"plan_ms": []}
    lines = []
    for lc, ev, run_ in results:
        for key, v in ev.items():
            seg[key] = seg[key] + v
        for r in run_.records:
            r["length_class"] = lc
            lines.append(json.dumps(r) + "\n")
        runs[lc].append(run_)
    if out is not None:
        from cellsight.core.files import write_atomic

        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "picks.jsonl", "".join(lines))
    per = {lc: summarize(rs, lc) for lc, rs in runs.items()}
    total = summarize([r for rs in runs.values() for r in rs])
    errs = [r["grasp_err_mm"] for rs in runs.values() for run_ in rs for r in run_.records
            if r["grasp_err_mm"] is not None]
    plan_ms = np.array(seg.pop("plan_ms"))
    summary = {
        "benchmark": "depalletize", **{k: total[k] for k in ("success_rate", "picks", "failures", "halted",
                                                                "grasp_err_mm", "double_picks", "missed")},
        "cycle_s": total.get("cycle_s"), "per_length": per,
        "segmentation": {**seg, "f1": round(f1_score(seg["tp"], seg["fp"], seg["fn"]), 4), "iou": 0.6,
                         "min_visible_fraction": 0.5,
                         "first5_uncovered_rate": round(seg["first5_uncovered"] / max(seg["first5"], 1), 4)},
        "variation": variation,
        "plan_ms": {"median": round(float(np.median(plan_ms)), 1), "p95": round(float(np.percentile(plan_ms, 95)), 1),
                    "frames": len(plan_ms), "loop_median": total["plan_ms_median"]},
        "paper": PAPER, "targets": TARGETS,
        # realistic: the calibrated hand-eye, product.yaml, lift from depth, Table 2 noise in the loop (the
        # segmentation rows score the frames as rendered, datasheet noise); oracle: the simulator's truths
        "mode": mode, "handeye_error_at_top_layer_mm": total.get("handeye_error_at_top_layer_mm"),
        "protocol": {"pallets_per_length": pallets, "layers_cleared": layers, "lengths": list(lengths),
                     "image_scale": image_scale, "sensor": "fm811_table2 (loop), fm811 (segmentation rows)"
                     if mode == "realistic" else "fm811"},
        "eval_seed": seed, "machine": {"cpu": cpu_name()}, "date": time.strftime("%Y-%m-%d"),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    if out is not None:
        write_image(out / "grasp_error.png", residual_plot(np.array(errs, float), "grasp error (mm)"))
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def run_rows(variation: str = "both", out_dir: str | Path | None = None, **kw: Any) -> dict[str, Any]:
    """``run`` once per row of ``variation`` (``VARIATION_ROWS``): one summary as ``run`` gives it, or, for
    ``both``, ``{"rows": {name: summary}, "gap": shifted - default}`` with each row under ``out_dir/NAME``."""
    from cellsight.core.errors import UsageError

    if variation not in VARIATION_ROWS:
        raise UsageError(f"--variation must be one of {', '.join(VARIATION_ROWS)}, got {variation!r}")
    names = VARIATION_ROWS[variation]
    if len(names) == 1:
        return run(out_dir=out_dir, variation=names[0], **kw)
    out = Path(out_dir) if out_dir is not None else None
    rows = {n: run(out_dir=None if out is None else out / n, variation=n, **kw) for n in names}
    both = {"benchmark": "depalletize", "variation": variation, "rows": rows, "gap": row_gap(rows[names[0]],
                                                                                              rows[names[-1]])}
    if out is not None:
        (out / "summary.json").write_text(json.dumps(both, indent=1) + "\n")
    return both


def headline(s: dict[str, Any]) -> dict[str, float]:
    """The figures a row of the default / shifted table shows."""
    sg, e = s["segmentation"], s.get("grasp_err_mm") or {}
    return {"segmenter_f1": sg["f1"], "first5_uncovered": sg["first5_uncovered_rate"],
            "success_rate": s["success_rate"], "grasp_err_mean_mm": e.get("mean"), "grasp_err_max_mm": e.get("max")}


def row_gap(a: dict[str, Any], b: dict[str, Any]) -> dict[str, float | None]:
    ha, hb = headline(a), headline(b)
    return {k: None if ha[k] is None or hb[k] is None else round(hb[k] - ha[k], 4) for k in ha}
