"""The closed pick-and-place loop in the simulator: capture -> segment -> plan -> pick (magnetic gripper) ->
transfer platform (head/tail sensor, re-grasp at the centre) -> conveyor (alternating head-to-tail).

The camera sits on a gantry with two stations along the pallet (one 0.94 x 0.70 m view cannot hold 1.2 x 1.2 m); a
lift keeps it 0.8 m above the top layer.

Two modes. ``realistic`` (the default, and the benchmark's) gives the planner only what a real cell knows: the
hand-eye transform from the simulated calibration procedure (``simulate_calibration``: ``calibrate points`` on
marker pairs measured by the sensor, its error carried into every pick), the product from a product.yaml (the
drawing's length in whole millimetres and the line's diameter range, not the simulator's shaft), the lift set from
the last frame's depth (the first from a capture at the cell's home height), and the paper's Table 2 depth noise
(``fm811_table2``). ``oracle`` gives it the simulator's truths: the true hand-eye, the shaft's exact length and
radius, the lift at the true top, the datasheet noise. ``calib_error_*`` perturbs the hand-eye further in both.
On a failed pick the loop re-captures and re-plans; after ``max_consecutive_failures`` failures within
``same_place_m`` of each other it halts and asks for recalibration or an operator.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from cellsight.cells.depalletize.pipeline import PlanConfig, plan_frame
from cellsight.cells.depalletize.product import ProductModel
from cellsight.core.errors import UsageError
from cellsight.core.geometry import backproject_pixels, transform_points
from cellsight.core.transforms import invert, make_transform, rotation_about
from cellsight.hw.pallet_cell import Conveyor, CycleModel, MagneticGripper, TransferPlatform
from cellsight.io.rerun import Recorder, log_pick
from cellsight.sim.scenes.pallet import PalletScene, sensor_rng
from cellsight.sim.sensors import get_sensor

#: Shafts within this height of the highest one seen are on the top layer (layers are 60 mm apart).
TOP_TOL_M = 0.03
MODES = ("realistic", "oracle")
#: The realistic loop's sensor: the FM811 as the paper measured it (Table 2).
REALISTIC_SENSOR = "fm811_table2"
#: Percentile of the frame's world heights taken as the top of the stack when the lift is set from depth (the top
#: layer's shafts and heads are the highest surfaces; 98 % leaves sensor outliers out).
TOP_PERCENTILE = 98.0


@dataclass(frozen=True)
class LoopConfig:
    plan: PlanConfig = field(default_factory=PlanConfig)
    know_length: bool = True  # the product's nominal length is known to the planner (one product per pallet)
    layers_to_clear: int | None = None  # None: empty the whole pallet
    max_consecutive_failures: int = 5  # the halt rule
    same_place_m: float = 0.03  # failures this close count as "at the same place"
    max_cycles: int = 5000
    calib_error_mm: float = 0.0  # translation error of the hand-eye transform (random direction)
    calib_error_deg: float = 0.0  # rotation error (random axis)
    calib_seed: int = 0
    mode: str = "realistic"  # "realistic" | "oracle" (see the module docstring)
    handeye_pairs: int = 12  # realistic: marker positions of the simulated `calibrate points` procedure
    product: ProductModel | None = None  # realistic: None = the pallet's product.yaml (``product_for``)
    gripper: MagneticGripper = field(default_factory=MagneticGripper)
    platform: TransferPlatform = field(default_factory=TransferPlatform)
    cycle: CycleModel = field(default_factory=CycleModel)


@dataclass
class PalletRun:
    """One pallet's log: ``records`` one dict per pick attempt (the JSONL lines)."""

    records: list[dict[str, Any]]
    halted: bool
    message: str
    remaining: int  # target shafts left on the pallet at the end
    double_picks: int
    captures: int
    mode: str = "oracle"
    calibration: dict[str, Any] = field(default_factory=dict)  # realistic: the simulated hand-eye calibration


def calibration_error(mm: float, deg: float, seed: int) -> np.ndarray:
    """T_true_est error transform (camera frame): ``mm`` along a random direction, ``deg`` about a random axis."""
    rng = np.random.default_rng([seed, 77])
    d, a = rng.normal(size=3), rng.normal(size=3)
    return make_transform(rotation_about(a, math.radians(deg)), d / np.linalg.norm(d) * mm / 1000)


@dataclass(frozen=True)
class _Cell:
    """What stays fixed while one pallet is emptied."""

    config: LoopConfig
    plan: PlanConfig
    target: frozenset[int]  # the shafts to move (all, or those of the top ``layers_to_clear`` layers)
    T_err: np.ndarray
    T_robot_world: np.ndarray
    sensor: Any
    stations: list[int]
    calibration: dict[str, Any] = field(default_factory=dict)


@dataclass
class _LoopState:
    """What the loop carries from one pick attempt to the next."""

    station: int = 0
    captures: int = 0
    consecutive: int = 0  # failed picks in a row at the same place
    last_fail: np.ndarray | None = None  # robot-frame grasp point of the last failed pick
    double: int = 0
    level: dict[int, float] = field(default_factory=dict)  # last seen highest grasp point (robot z) per station
    renderer: Any = None
    rendered_state: frozenset[int] | None = None
    halted: bool = False
    message: str = ""
    top_z: float | None = None  # realistic: world z of the stack's top, measured from the last frame's depth


def product_for(ps: PalletScene) -> ProductModel:
    """The product.yaml of a simulated pallet's product, as a line would write it: the drawing's length in whole
    millimetres, the diameter range of the line (``PalletConfig.diameter_m``; a varied pallet's config holds its own
    line's range), the flange and lobe count of the drawing, not the simulated shaft's exact values. Derived from
    the scene's spec, so a shifted shaft is verified against its own product."""
    L = float(round(ps.spec.length_m * 1000))
    lo, hi = (round(1000 * d, 1) for d in ps.config.diameter_m)
    return ProductModel(name=f"camshaft_{L:.0f}mm", length_mm=(L, L), diameter_mm=(lo, hi), lobes=ps.spec.lobes,
                        head_diameter_mm=round(2000 * ps.spec.head_radius_m, 1))


def loop_plan_config(config: LoopConfig, ps: PalletScene) -> PlanConfig:
    """The planner's settings. Realistic: the product from its product.yaml (length, nominal radius; every
    candidate verified against it). Oracle with ``know_length``: the simulated shaft's exact length and radius."""
    plan_cfg = config.plan
    if config.mode == "realistic":
        prod = config.product or product_for(ps)
        length = prod.length_mm[0] / 1000 if prod.length_mm[0] == prod.length_mm[1] else None
        return replace(plan_cfg, product=prod, grasp=replace(plan_cfg.grasp, part_length_m=length,
                                                             radius_m=prod.nominal_radius_m))
    if config.know_length:
        plan_cfg = replace(plan_cfg, grasp=replace(plan_cfg.grasp, part_length_m=ps.spec.length_m,
                                                   radius_m=ps.spec.radius_m))
    return plan_cfg


def target_parts(ps: PalletScene, layers_to_clear: int | None) -> set[int]:
    """Present shafts on the top ``layers_to_clear`` layers (None: every present shaft)."""
    top = max((ps.parts[i].layer for i in ps.present), default=-1)
    lowest = -1 if layers_to_clear is None else top - layers_to_clear
    return {i for i in ps.present if ps.parts[i].layer > lowest}


def simulate_calibration(ps: PalletScene, sensor: Any, n_pairs: int, seed: int) -> tuple[np.ndarray, dict[str, Any]]:
    """The `calibrate points` procedure in the simulated cell: the robot holds a marker at ``n_pairs`` positions
    spread over station 0's view at 0.6-1.0 m; the camera measures each with the sensor's noise (``sigma_z`` along
    the optical axis, a third of it across: a marker's centre comes from many pixels, its depth from the sensor's
    Z error); Kabsch fits T_robot_camera. Returns (T_true_est error in the camera frame, a report with the fit's
    residuals and the transform's true error at the pallet)."""
    from cellsight.calib.points import calibrate_points

    view = ps.view(0)
    T_true, K = ps.T_robot_camera(view), view.intrinsics
    rng = np.random.default_rng([seed, ps.seed, ps.index, 78])  # one calibration per simulated cell (pallet)
    uv = rng.uniform([0.1 * K.width, 0.1 * K.height], [0.9 * K.width, 0.9 * K.height], (n_pairs, 2))
    z = rng.uniform(0.6, 1.0, n_pairs)
    cam_true = backproject_pixels(uv, z, K)
    robot = transform_points(T_true, cam_true)
    sig = np.asarray(sensor.sigma_z(z), float) if hasattr(sensor, "sigma_z") else np.full(n_pairs, 0.001)
    cam = cam_true + rng.normal(size=(n_pairs, 3)) * np.column_stack([sig / 3, sig / 3, sig])
    fit = calibrate_points(cam, robot, "kabsch")
    T_err = invert(T_true) @ fit.T_robot_camera
    # The transform's true error where picks happen: a 5 x 5 grid over the view, on the top layer.
    gu, gv = np.meshgrid(np.linspace(0.1, 0.9, 5) * K.width, np.linspace(0.1, 0.9, 5) * K.height)
    probe = backproject_pixels(np.column_stack([gu.ravel(), gv.ravel()]), ps.config.camera_height_m, K)
    err = 1000 * np.linalg.norm(transform_points(T_err, probe) - probe, axis=1)
    report = {"pairs": n_pairs, "residual_mean_mm": round(float(fit.residuals_mm.mean()), 3),
              "error_at_top_layer_mm": round(float(err.mean()), 3), "error_at_top_layer_max_mm": round(float(
                  err.max()), 3)}
    return T_err, report


def _setup(ps: PalletScene, c: LoopConfig) -> _Cell:
    if c.mode not in MODES:
        raise UsageError(f"unknown loop mode {c.mode!r}; choose realistic or oracle")
    target = frozenset(target_parts(ps, c.layers_to_clear))
    T_err = calibration_error(c.calib_error_mm, c.calib_error_deg, c.calib_seed)
    sensor, calib = get_sensor(ps.config.sensor), {}
    if c.mode == "realistic":
        sensor = get_sensor(REALISTIC_SENSOR)
        T_cal, calib = simulate_calibration(ps, sensor, c.handeye_pairs, c.calib_seed)
        T_err = T_cal @ T_err
    return _Cell(c, loop_plan_config(c, ps), target, T_err, invert(ps.T_world_robot), sensor,
                 list(range(len(ps.config.stations_y_m))), calib)


def run_pallet(ps: PalletScene, config: LoopConfig | None = None, pallet: int = 0,
               on_record: Callable[[dict[str, Any]], None] | None = None, recorder: Recorder | None = None
               ) -> PalletRun:
    """Empty ``ps`` (or its top ``layers_to_clear`` layers) with the loop; mutates ``ps.present``.

    ``recorder`` (``cellsight.io.rerun``): each attempt as a step (the capture it was planned on, the plan, the tool
    at the grasp point); the loop and its records are the same with or without it."""
    c = config or LoopConfig()
    cell = _setup(ps, c)
    conveyor, records, st = Conveyor(), [], _LoopState()
    if c.mode == "realistic":
        _set_lift_from_home(ps, cell, st)
    for cycle in range(c.max_cycles):
        if not cell.target & ps.present:
            st.message = "pallet emptied" if not ps.present else f"top {c.layers_to_clear} layer(s) emptied"
            break
        _refresh_renderer(ps, st)
        seen: dict[int, tuple] = {}
        top_level = choose_station(ps, cell, st, seen)
        view, cap, plan, T_est, _ = seen[st.station]
        if not plan.pick_order:
            st.halted = True
            st.message = (f"no pickable camshaft in view at any station but {len(cell.target & ps.present)} remain "
                          "(covered or unseen): operator needed")
            break
        k = choose_pick(plan, top_level, st.last_fail, c.same_place_m)
        rec = _attempt(ps, cell, st, conveyor, plan, cap, T_est, k, {"pallet": pallet, "cycle": cycle})
        records.append(rec)
        if on_record:
            on_record(rec)
        if recorder is not None:
            log_pick(recorder, cap.frame, plan.to_json(), rec, ps.T_world_robot)
        if st.halted:
            break
    else:
        st.halted, st.message = True, f"halted: cycle limit {c.max_cycles} reached"
    return PalletRun(records, st.halted, st.message, len(cell.target & ps.present), st.double, st.captures, c.mode,
                     cell.calibration)


def _refresh_renderer(ps: PalletScene, st: _LoopState) -> None:
    """A new renderer when the present shafts changed since the last one was built."""
    from cellsight.sim.render import Renderer

    state = frozenset(ps.present)
    if state != st.rendered_state:
        st.renderer, st.rendered_state = Renderer(ps.build_scene()), state


def measure_top_z(frame: Any, T_world_camera: np.ndarray) -> float | None:
    """World z of the stack's top from a frame's depth (``TOP_PERCENTILE`` of its points' heights), or None."""
    pts = frame.xyz()[frame.valid_depth()]
    if len(pts) < 100:
        return None
    return float(np.percentile(transform_points(T_world_camera, pts[::7])[:, 2], TOP_PERCENTILE))


def _set_lift_from_home(ps: PalletScene, cell: _Cell, st: _LoopState) -> None:
    """Realistic start: a capture from the cell's home height (above the tallest stack it takes) measures the top."""
    from cellsight.sim.capture import capture

    _refresh_renderer(ps, st)
    home = ps.axis_z(ps.config.layers[1] - 1) + ps.spec.radius_m
    view = ps.view(0, home)
    cap = capture(st.renderer, view, cell.sensor, ps.config.render, sensor_rng(ps, st.captures))
    st.captures += 1
    st.top_z = measure_top_z(cap.frame, ps.T_world_robot @ ps.T_robot_camera(view) @ cell.T_err)


def _capture_at(ps: PalletScene, cell: _Cell, st: _LoopState, station: int, seen: dict[int, tuple]) -> None:
    seen[station] = _look(ps, station, st.renderer, cell.sensor, st.captures, cell.plan, cell.T_err, st.top_z)
    st.captures += 1
    st.level[station] = seen[station][4]
    if cell.config.mode == "realistic":  # the lift follows the measured top (what a real cell's controller knows)
        top = measure_top_z(seen[station][1].frame, ps.T_world_robot @ seen[station][3])
        st.top_z = top if top is not None else st.top_z


def choose_station(ps: PalletScene, cell: _Cell, st: _LoopState, seen: dict[int, tuple]) -> float:
    """Capture at ``st.station``, then at other stations until one shows a pickable shaft on the top layer; sets
    ``st.station`` to the one to pick at, fills ``seen`` (station -> ``_look`` result) and returns the top level.

    Look where the pallet is highest: each station's last seen top (robot z) says where the top layer is; picking
    at one station only would dig a trench through the layers there."""
    stations = cell.stations
    _capture_at(ps, cell, st, st.station, seen)
    while True:
        top_level = max(st.level.get(s, np.inf) for s in stations)
        plan = seen[st.station][2]
        if any(plan.grasp_robot_m[plan.index(i), 2] > top_level - TOP_TOL_M for i in plan.pick_order):
            break
        nxt = [s for s in stations if s not in seen and st.level.get(s, np.inf) > top_level - TOP_TOL_M]
        if not nxt:
            nxt = [s for s in stations if s not in seen]
            if not nxt:  # nothing pickable at the top anywhere: the highest pickable shaft seen this cycle
                with_picks = [s for s in seen if seen[s][2].pick_order]
                if with_picks:
                    st.station = max(with_picks, key=lambda s: seen[s][2].grasp_robot_m[
                        seen[s][2].index(seen[s][2].pick_order[0]), 2])
                break
        st.station = nxt[0]
        _capture_at(ps, cell, st, st.station, seen)
    return top_level


def choose_pick(plan: Any, top_level: float, last_fail: np.ndarray | None, same_place_m: float) -> int:
    """Index (into ``plan``) of the shaft to pick: the first in pick order on the top layer (within ``TOP_TOL_M``
    of ``top_level``, else the first in pick order), or the one within ``same_place_m`` of the last failed pick."""
    top_picks = [i for i in plan.pick_order if plan.grasp_robot_m[plan.index(i), 2] > top_level - TOP_TOL_M]
    k = plan.index((top_picks or plan.pick_order)[0])
    if last_fail is not None:  # retry the part that just failed, if it is still pickable
        near = [plan.index(i) for i in plan.pick_order
                if np.linalg.norm(plan.grasp_robot_m[plan.index(i)] - last_fail) < same_place_m]
        k = near[0] if near else k
    return k


def part_under(instance_ids: np.ndarray, mask: np.ndarray) -> int:
    """The simulator's instance id most pixels of ``mask`` show (ties: the smallest id)."""
    vals, cnt = np.unique(instance_ids[mask], return_counts=True)
    return int(vals[np.argmax(cnt)])


def _attempt(ps: PalletScene, cell: _Cell, st: _LoopState, conveyor: Conveyor, plan: Any, cap: Any,
             T_est: np.ndarray, k: int, rec: dict[str, Any]) -> dict[str, Any]:
    """Try to pick instance ``k`` of ``plan``; updates ``ps`` and ``st``; returns ``rec`` completed (the JSONL line)."""
    c, T_robot_world = cell.config, cell.T_robot_world
    p_robot = plan.grasp_robot_m[k]
    pid = part_under(cap.instance_ids, plan.instances.masks[k])
    on_part = pid in ps.parts
    if on_part and pid not in ps.present:
        st.double += 1
    truth = (T_robot_world[:3, :3] @ ps.grasp_world(pid) + T_robot_world[:3, 3]) if on_part else np.full(3, np.nan)
    err = float(np.linalg.norm(p_robot - truth) * 1000) if on_part else float("nan")
    covered = ps.covered(pid) if on_part else False
    ok, reason = c.gripper.attempt(err, covered, on_part)
    rec.update({
        "station": st.station, "part_id": pid if on_part else None,
        "layer": ps.parts[pid].layer if on_part else None, "success": ok, "reason": reason,
        "grasp_err_mm": None if not np.isfinite(err) else round(err, 3),
        "grasp_robot_m": [round(float(x), 5) for x in p_robot],
        "truth_robot_m": None if not on_part else [round(float(x), 5) for x in truth],
        "covered": covered, "plan_ms": round(plan.timing_ms["total"], 2),
    })
    if ok:
        rec.update(_picked(ps, cell, st, conveyor, plan.grasps[k].axis_camera, T_est, pid, p_robot,
                           plan.timing_ms["total"] / 1000))
    else:
        rec.update(_failed_pick(c, st, p_robot, reason, plan.timing_ms["total"] / 1000))
    return rec


def _picked(ps: PalletScene, cell: _Cell, st: _LoopState, conveyor: Conveyor, axis_camera: np.ndarray,
            T_est: np.ndarray, pid: int, p_robot: np.ndarray, plan_s: float) -> dict[str, Any]:
    """A held shaft: off the pallet, onto the platform (head/tail sensor) and the conveyor; the record's fields."""
    c, T_robot_world = cell.config, cell.T_robot_world
    ps.remove(pid)
    st.consecutive, st.last_fail = 0, None
    axis_robot = T_est[:3, :3] @ axis_camera
    at_stop = c.platform.place(T_robot_world[:3, :3] @ ps.parts[pid].head_dir_world(), axis_robot)
    head, rotate = conveyor.place(at_stop)
    legs = c.cycle.pick(p_robot, plan_s, rotate)
    return {"platform_sensor": at_stop, "conveyor_head": head, "wrist_turn": rotate,
            "regrasp_offset_mm": round(1000 * c.platform.regrasp_offset_m(ps.spec.length_m,
                                                                           cell.plan.grasp.part_length_m), 3),
            "cycle_s": round(legs["total"], 3)}


def count_failure(consecutive: int, last_fail: np.ndarray | None, p_robot: np.ndarray, same_place_m: float) -> int:
    """Consecutive failures after one at ``p_robot``: one more when within ``same_place_m`` of the last failure
    (or the first), else a new count of 1."""
    same = last_fail is not None and float(np.linalg.norm(p_robot - last_fail)) < same_place_m
    return consecutive + 1 if same or last_fail is None else 1


def _failed_pick(c: LoopConfig, st: _LoopState, p_robot: np.ndarray, reason: str, plan_s: float
                 ) -> dict[str, Any]:
    """A pick that did not hold: count it, halt after ``max_consecutive_failures``; the record's fields."""
    st.consecutive = count_failure(st.consecutive, st.last_fail, p_robot, c.same_place_m)
    st.last_fail = p_robot
    if st.consecutive >= c.max_consecutive_failures:
        st.halted = True
        xyz = ", ".join(f"{v:.3f}" for v in p_robot)
        st.message = (f"halted: {st.consecutive} consecutive failed picks at the same place (robot frame "
                      f"[{xyz}] m, last: {reason}); check the hand-eye calibration (cellsight calibrate "
                      "points) or call an operator")
    return {"consecutive_failures": st.consecutive, "cycle_s": round(c.cycle.failed_pick(p_robot, plan_s), 3)}


def _look(ps: PalletScene, station: int, renderer: Any, sensor: Any, capture_index: int, plan_cfg: PlanConfig,
          T_err: np.ndarray, top_z: float | None = None) -> tuple[Any, Any, Any, np.ndarray, float]:
    """Capture and plan at ``station`` (the lift at ``top_z``, None: the true top): (view, capture, plan,
    T_robot_camera estimate, highest grasp robot z)."""
    from cellsight.sim.capture import capture

    view = ps.view(station, top_z)
    cap = capture(renderer, view, sensor, ps.config.render, sensor_rng(ps, capture_index))
    T_est = ps.T_robot_camera(view) @ T_err
    plan = plan_frame(cap.frame, plan_cfg, T_est)
    z = plan.grasp_robot_m[:, 2] if plan.grasp_robot_m is not None else np.zeros(0)
    return view, cap, plan, T_est, float(np.nanmax(z)) if np.isfinite(z).any() else -np.inf


def summarize(runs: list[PalletRun], length_class: str | None = None) -> dict[str, Any]:
    """success_rate, picks, failures, halted, grasp_err_mm {mean, max, std}, cycle time, double/missed picks."""
    from cellsight.hw.pallet_cell import MANUAL_S_PER_PART, PAPER_ROBOT_S_PER_PART, TABLE5

    recs = [r for run in runs for r in run.records]
    ok = [r for r in recs if r["success"]]
    errs = np.array([r["grasp_err_mm"] for r in recs if r["grasp_err_mm"] is not None], float)
    cyc = np.array([r["cycle_s"] for r in recs], float)
    picks = len(ok)
    out: dict[str, Any] = {
        "pallets": len(runs), "attempts": len(recs), "picks": picks, "failures": len(recs) - picks,
        "success_rate": round(picks / len(recs), 5) if recs else None,
        "halted": any(r.halted for r in runs), "halted_pallets": sum(r.halted for r in runs),
        "messages": sorted({r.message for r in runs}),
        "grasp_err_mm": {k: (round(float(f(errs)), 3) if len(errs) else None)
                         for k, f in (("mean", np.mean), ("max", np.max), ("std", np.std), ("median", np.median))},
        "double_picks": sum(r.double_picks for r in runs), "missed": sum(r.remaining for r in runs),
        "failure_reasons": _count(r["reason"].split(":")[0] for r in recs if not r["success"]),
        "captures": sum(r.captures for r in runs),
        "plan_ms_median": round(float(np.median([r["plan_ms"] for r in recs])), 2) if recs else None,
        # "oracle": the simulator's truths were given to the planner (not comparable with a real cell's figures)
        "mode": "+".join(sorted({r.mode for r in runs})) or None,
    }
    cal = [r.calibration for r in runs if r.calibration]
    if cal:
        out["handeye_error_at_top_layer_mm"] = {
            "mean": round(float(np.mean([c["error_at_top_layer_mm"] for c in cal])), 3),
            "max": round(float(np.max([c["error_at_top_layer_max_mm"] for c in cal])), 3)}
    if picks:
        # Robot time per shaft moved, failed attempts included.
        per_part = float(cyc.sum() / picks)
        manual = MANUAL_S_PER_PART.get(length_class or "", float(np.mean(list(MANUAL_S_PER_PART.values()))))
        n = TABLE5["parts"]
        out["cycle_s"] = {"per_part": round(per_part, 3), "parts_per_hour": round(3600 / per_part, 1),
                          "manual_s_per_part": round(manual, 3), "speedup_vs_manual": round(manual / per_part, 3),
                          "paper_robot_s_per_part": PAPER_ROBOT_S_PER_PART,
                          # Table 5's units: minutes for 160 camshafts (ours simulated, the paper's a real cell)
                          "minutes_per_160": round(per_part * n / 60, 1),
                          "paper_manual_minutes_per_160": round(manual * n / 60, 1),
                          "paper_robot_minutes_per_160": TABLE5["robot_min"]}
    return out


def _count(items: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for it in items:
        out[it] = out.get(it, 0) + 1
    return out
