"""The active scan loop, run in the simulator: global view -> rack pose + occupancy -> view plan -> the arm visits
each planned view with the in-hand camera -> a scan folder that ``analyze_scan`` reads like a real robot's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.cells.tuberack.pipeline import estimate_occupancy
from cellsight.cells.tuberack.views import plan_views, raster_plan
from cellsight.core.errors import UsageError
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert
from cellsight.hw.motion import MotionModel, TimedArm
from cellsight.io.rerun import Recorder, log_occupancy, log_scan_view
from cellsight.sim.capture import capture, write_capture
from cellsight.sim.render import Renderer
from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene
from cellsight.sim.sensors import get_sensor

PLANNERS = ("planned", "raster")


def simulated_scan(out_dir: str | Path, seed: int, index: int = 0, config: TubeRackConfig | None = None,
                   rack: RackModel | None = None, planner: str = "planned", model: MotionModel = MotionModel(),
                   recorder: Recorder | None = None) -> dict[str, Any]:
    """Run the loop on simulated scene (seed, index); writes global/, local/vNN/, rack.yaml, gt.json, scan.json.

    A local view's meta.json holds only what the robot knows: the slots the view ``covers`` and ``checks``; all
    ground truth (per view: ``T_world_camera``, ``cap_center_px``, ``cap_visible``) is in gt.json's ``views``.

    ``recorder`` (``cellsight.io.rerun``): the global view and its occupancy, then each local view as a step of the
    robot's motion time; the files written are the same with or without it."""
    if planner not in PLANNERS:
        raise UsageError(f"unknown planner {planner!r}; choose planned or raster")
    trs = make_tuberack_scene(seed, index, config, rack)
    rack = trs.rack
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renderer, sensor = Renderer(trs.scene), get_sensor(trs.config.sensor)
    rng = np.random.default_rng([seed, index, 31])
    gview = trs.global_view()
    gcap = capture(renderer, gview, sensor, trs.config.render, rng)
    write_capture(gcap, out / "global")
    gt = trs.ground_truth()
    gt["views"] = {"global": trs.view_ground_truth(gview, gcap.instance_ids)}
    occ = estimate_occupancy(gcap.frame, rack, "auto")
    if recorder is not None:
        log_occupancy(recorder, gcap.frame, occ.to_json(), rack)
    summary: dict[str, Any] = {"planner": planner, "status": occ.status, "views": 0, "motion_s": 0.0}
    if occ.status == "ok" and occ.pose is not None:
        T_world_rack = gview.T_world_camera @ occ.pose.T_camera_rack
        start = (invert(T_world_rack) @ np.append(gview.T_world_camera[:3, 3], 1.0))[:2]
        if planner == "planned":
            plan = plan_views(rack, occ.occupancy, model=model, start_xy=start, unobserved=occ.unobserved)
        else:
            plan = raster_plan(rack, occ.occupancy, model=model, start_xy=start)
        arm = TimedArm(model, position=np.append(start, 0.0))
        checks = plan.checks or [[] for _ in plan.covers]
        for k, (xy, covers, chk) in enumerate(zip(plan.centers_rack, plan.covers, checks)):
            view = trs.view_at(xy, f"local/v{k:02d}", k, T_world_rack)
            arm.move_to(np.append(xy, 0.0))
            cap = capture(renderer, view, sensor, trs.config.render, rng)
            # The plan goes into the view's meta.json (a robot knows it); ground truth goes into gt.json only.
            write_capture(cap, out / view.name, {"covers": [list(s) for s in covers], "checks": [list(s) for s in chk]})
            gt["views"][view.name] = trs.view_ground_truth(view, cap.instance_ids)
            if recorder is not None:
                log_scan_view(recorder, cap.frame, view.name, arm.elapsed_s)
        summary.update(views=len(plan.centers_rack), motion_s=round(arm.elapsed_s, 3), plan=plan.to_json())
    rack.to_yaml(out / "rack.yaml")
    (out / "gt.json").write_text(json.dumps(gt, indent=1) + "\n")
    (out / "scan.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
