"""``cellsight bench tuberack-occupancy``: the tube-rack paper's Table I protocol on simulated scenes.

Conditions: a single tube type and 2-4 mixed types x 10/20/30 tubes, an empty and a full rack, and a 10..50 tube
sweep for scaling. Evaluation scenes use their own seed (``EVAL_SEED``) and are never used for anything else.
Metrics: per-slot accuracy, rack exact-match rate, cap-centre error in pixels (vs the simulator's projected cap
centres), latency (localisation + occupancy) median and p95.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

EVAL_SEED = 910_000  # disjoint from the demo (7), tests (< 10 000) and any training seed (< 900 000)


def conditions() -> list[dict[str, Any]]:
    out = []
    for label, types in (("single", (1, 1)), ("mixed", (2, 4))):
        for n in (10, 20, 30):
            out.append({"name": f"{label}-{n}", "tubes": (n, n), "types": types, "table1": True})
    out += [{"name": "empty", "tubes": (0, 0), "types": (1, 1), "table1": True},
            {"name": "full", "tubes": (50, 50), "types": (2, 4), "table1": True}]
    out += [{"name": "mixed-40", "tubes": (40, 40), "types": (2, 4), "table1": False}]  # with full: 10..50 sweep
    return out


def score_scene(job: tuple[dict[str, Any], int, int, str, tuple[int, int], tuple[str, ...]]) -> dict[str, Any]:
    """One evaluation scene (a job for ``cellsight.dist.jobs.map_jobs``): (condition, condition index, k, sensor,
    image size, methods) -> per method: status, wrong slots, cap-centre errors (px) and latency (ms). Scene
    ``ci * 1000 + k`` of ``EVAL_SEED`` and its sensor noise depend on nothing else, so any worker gives the same."""
    from cellsight.cells.tuberack import estimate_occupancy
    from cellsight.core.rack import RackModel
    from cellsight.sim.capture import capture
    from cellsight.sim.render import Renderer
    from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene
    from cellsight.sim.sensors import get_sensor

    c, ci, k, sensor, image_size, methods = job
    rack = RackModel.standard()
    cfg = TubeRackConfig(tubes=c["tubes"], types=c["types"], sensor=sensor, image_size=image_size)
    index = ci * 1000 + k
    trs = make_tuberack_scene(EVAL_SEED, index, cfg, rack)
    rng = np.random.default_rng([EVAL_SEED, index])
    cap = capture(Renderer(trs.scene), trs.global_view(), get_sensor(sensor), cfg.render, rng)
    gt = trs.occupancy()
    vgt = trs.view_ground_truth(trs.global_view(), cap.instance_ids)["cap_center_px"]
    out: dict[str, Any] = {}
    for m in methods:
        t0 = time.perf_counter()
        res = estimate_occupancy(cap.frame, rack, m)
        r: dict[str, Any] = {"status": res.status, "ms": 1000 * (time.perf_counter() - t0)}
        if res.status != "error":
            r["wrong"] = int((res.occupancy != gt).sum())
            r["err"] = [float(np.linalg.norm(np.asarray(vgt[s.row][s.col]) - s.cap_center_px)) for s in res.slots
                        if s.cap_center_px is not None and vgt[s.row][s.col] is not None]
        out[m] = r
    return out


def run(n_per_condition: int = 10, sensor: str = "d405", image_size: tuple[int, int] = (848, 480),
        methods: tuple[str, ...] = ("geometric", "learned", "auto"), progress: Any = None, workers: int = 1,
        ray: str | None = None) -> dict[str, Any]:
    """The Table I protocol; scenes run as jobs (``workers`` processes or Ray tasks, ``ray``: local or a cluster
    address) with the same summary, latencies aside, as one after the other."""
    from cellsight.bench.sim import cpu_name
    from cellsight.core.rack import RackModel
    from cellsight.dist.jobs import map_jobs, ticker

    rack = RackModel.standard()
    conds = conditions()
    keys = [(ci, k) for ci in range(len(conds)) for k in range(n_per_condition)]
    jobs = [(conds[ci], ci, k, sensor, tuple(image_size), tuple(methods)) for ci, k in keys]
    results = map_jobs(score_scene, jobs, workers=workers, ray=ray,
                       on_done=ticker(progress, len(jobs), "tube-rack occupancy"))
    per: dict[str, dict[str, list]] = {}
    for (ci, _), scene in zip(keys, results, strict=True):
        for m, r in scene.items():
            d = per.setdefault(m, {}).setdefault(conds[ci]["name"], {"wrong": [], "exact": [], "err": [], "ms": [],
                                                                      "status": []})
            d["status"].append(r["status"])
            if r["status"] == "error":
                continue
            d["wrong"].append(r["wrong"])
            d["exact"].append(r["wrong"] == 0)
            d["ms"].append(r["ms"])
            d["err"].extend(r["err"])
    n_slots = rack.rows * rack.cols
    summary: dict[str, Any] = {"benchmark": "tuberack-occupancy", "methods": {}}
    for m, by_cond in per.items():
        rows = {}
        for name, d in by_cond.items():
            if not d["wrong"]:
                rows[name] = {"status": sorted(set(d["status"]))}
                continue
            rows[name] = {
                "scenes": len(d["wrong"]),
                "slot_accuracy": round(1 - sum(d["wrong"]) / (n_slots * len(d["wrong"])), 5),
                "exact_match": round(float(np.mean(d["exact"])), 4),
                "cap_error_px_median": round(float(np.median(d["err"])), 3) if d["err"] else None,
                "latency_ms_median": round(float(np.median(d["ms"])), 1),
            }
        allw = [w for d in by_cond.values() for w in d["wrong"]]
        allms = [x for d in by_cond.values() for x in d["ms"]]
        allerr = [x for d in by_cond.values() for x in d["err"]]
        summary["methods"][m] = {
            "conditions": rows,
            "slot_accuracy": round(1 - sum(allw) / (n_slots * len(allw)), 5) if allw else None,
            "exact_match": round(float(np.mean([w == 0 for w in allw])), 4) if allw else None,
            "cap_error_px_median": round(float(np.median(allerr)), 3) if allerr else None,
            "cap_error_px_p95": round(float(np.percentile(allerr, 95)), 3) if allerr else None,
            "latency_ms_median": round(float(np.median(allms)), 1) if allms else None,
            "latency_ms_p95": round(float(np.percentile(allms, 95)), 1) if allms else None,
            "available": bool(allw),
        }
    g = summary["methods"].get("geometric", {})
    summary.update({
        "slot_accuracy": g.get("slot_accuracy"), "exact_match": g.get("exact_match"),
        "latency_ms_median": g.get("latency_ms_median"), "latency_ms_p95": g.get("latency_ms_p95"),
        "cap_error_px_median": g.get("cap_error_px_median"),
        "scenes_per_condition": n_per_condition, "sensor": sensor, "image_size": list(image_size),
        "eval_seed": EVAL_SEED, "machine": {"cpu": cpu_name()}, "date": time.strftime("%Y-%m-%d"),
        "paper": {"slot_accuracy": "0.975-0.990", "latency_s": 6.11 + 8.17},
        "targets": {"slot_accuracy": 0.999, "exact_match": 0.98, "latency_ms_median": 150},
    })
    return summary
