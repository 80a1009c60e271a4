"""``cellsight bench tuberack-extraction``: the tube-rack paper's Table II on simulated racks — cap-extraction
success, robot-motion time and extraction time vs 10/20/30/40 tubes, per-slot (raster) visiting vs our plan.

Success: a tube counts when a cap is extracted for its slot with its top centre within 2 mm of the truth.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

EVAL_SEED = 920_000


def run(n_per_cell: int = 5, tube_counts: tuple[int, ...] = (10, 20, 30, 40), progress: Any = None) -> dict[str, Any]:
    from cellsight.bench.sim import cpu_name
    from cellsight.cells.tuberack.analyze import load_scan
    from cellsight.cells.tuberack.caps import extract_caps
    from cellsight.cells.tuberack.pipeline import estimate_occupancy
    from cellsight.core.rack import RackModel
    from cellsight.hw.sim_scan import simulated_scan
    from cellsight.sim.scenes.tuberack import TubeRackConfig

    rack = RackModel.standard()
    jobs = [(n, k, p) for n in tube_counts for k in range(n_per_cell) for p in ("raster", "planned")]
    rows: dict[tuple[int, str], dict[str, list]] = {}
    it = progress(jobs, len(jobs), "tube-rack extraction") if progress else jobs
    with tempfile.TemporaryDirectory() as tmp:
        for n, k, planner in it:
            out = Path(tmp) / f"{n}_{k}_{planner}"
            s = simulated_scan(out, EVAL_SEED, n * 100 + k, TubeRackConfig(tubes=(n, n), types=(1, 4)),
                               planner=planner)
            gt = json.loads((out / "gt.json").read_text())
            g, views = load_scan(out)
            occ = estimate_occupancy(g, rack)
            T_wr = g.T_world_camera @ occ.pose.T_camera_rack
            metas = {name: json.loads((out / "local" / name / "meta.json").read_text()) for name, _ in views}
            occupied = [tuple(x) for m in metas.values() for x in m["covers"]]
            ok = total = false = 0
            t_extract = 0.0
            for name, f in views:
                slots = [tuple(x) for x in metas[name]["covers"]]
                check = [tuple(x) for x in metas[name].get("checks", [])]
                t0 = time.perf_counter()
                caps = extract_caps(f, rack, T_wr, slots, check=check, occupied=occupied)
                t_extract += time.perf_counter() - t0
                for cap in caps:
                    truth = gt["cap_center_world_m"][cap.row][cap.col]
                    if truth is None:
                        false += 1
                    elif np.linalg.norm(cap.center_world_m - np.array(truth)) < 0.002:
                        ok += 1
            total = int(np.sum(gt["occupancy"]))
            d = rows.setdefault((n, planner), {"ok": [], "total": [], "motion": [], "ms_per_tube": [], "views": [],
                                               "false": []})
            d["ok"].append(ok)
            d["false"].append(false)
            d["total"].append(total)
            d["motion"].append(s["motion_s"])
            d["views"].append(s["views"])
            d["ms_per_tube"].append(1000 * t_extract / max(total, 1))
    table = []
    for (n, planner), d in sorted(rows.items()):
        table.append({"tubes": n, "planner": planner, "scenes": len(d["ok"]),
                      "success": round(sum(d["ok"]) / max(sum(d["total"]), 1), 5),
                      "false_caps": int(sum(d["false"])),
                      "motion_s_mean": round(float(np.mean(d["motion"])), 2),
                      "views_mean": round(float(np.mean(d["views"])), 1),
                      "extraction_ms_per_tube_median": round(float(np.median(d["ms_per_tube"])), 2)})
    motion = {(r["tubes"], r["planner"]): r["motion_s_mean"] for r in table}
    ratio_40 = None
    if {(40, "raster"), (40, "planned")} <= motion.keys():
        ratio_40 = round(motion[(40, "planned")] / motion[(40, "raster")], 3)
    return {
        "benchmark": "tuberack-extraction", "rows": table,
        "success": round(sum(sum(rows[(n, "planned")]["ok"]) for n in tube_counts)
                         / max(sum(sum(rows[(n, "planned")]["total"]) for n in tube_counts), 1), 5),
        "motion_ratio_40": ratio_40,
        "paper": {"motion_s": {"10": 12.8, "40": 43.8}, "sam2_success": "99.80-99.98 %", "extraction_s_per_rack":
                  "3.0-10.3 (GPU)"},
        "targets": {"success": 0.999, "ms_per_tube": 20, "motion_ratio_40": 0.5},
        "eval_seed": EVAL_SEED, "machine": {"cpu": cpu_name()}, "date": time.strftime("%Y-%m-%d"),
    }
