"""The closed pick-and-place loop in the simulator: capture -> segment -> plan -> pick (magnetic gripper) ->
transfer platform (head/tail sensor, re-grasp at the centre) -> conveyor (alternating head-to-tail).

The camera sits on a gantry with two stations along the pallet (one 0.94 x 0.70 m view cannot hold 1.2 x 1.2 m); a
lift keeps it 0.8 m above the top layer (in a real cell: from the last frame's depth; here: from the simulator).
Each station's hand-eye transform is the calibrated one; ``calib_error_*`` perturbs it to exercise failures.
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
from cellsight.core.transforms import invert, make_transform, rotation_about
from cellsight.hw.pallet_cell import Conveyor, CycleModel, MagneticGripper, TransferPlatform
from cellsight.sim.scenes.pallet import PalletScene, sensor_rng
from cellsight.sim.sensors import get_sensor

#: Shafts within this height of the highest one seen are on the top layer (layers are 60 mm apart).
TOP_TOL_M = 0.03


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


def loop_plan_config(config: LoopConfig, ps: PalletScene) -> PlanConfig:
    """The planner's settings: with ``know_length`` the product's nominal length and radius are given to it."""
    plan_cfg = config.plan
    if config.know_length:
        plan_cfg = replace(plan_cfg, grasp=replace(plan_cfg.grasp, part_length_m=ps.spec.length_m,
                                                   radius_m=ps.spec.radius_m))
    return plan_cfg


def target_parts(ps: PalletScene, layers_to_clear: int | None) -> set[int]:
    """Present shafts on the top ``layers_to_clear`` layers (None: every present shaft)."""
    top = max((ps.parts[i].layer for i in ps.present), default=-1)
    lowest = -1 if layers_to_clear is None else top - layers_to_clear
    return {i for i in ps.present if ps.parts[i].layer > lowest}


def _setup(ps: PalletScene, c: LoopConfig) -> _Cell:
    target = frozenset(target_parts(ps, c.layers_to_clear))
    T_err = calibration_error(c.calib_error_mm, c.calib_error_deg, c.calib_seed)
    return _Cell(c, loop_plan_config(c, ps), target, T_err, invert(ps.T_world_robot), get_sensor(ps.config.sensor),
                 list(range(len(ps.config.stations_y_m))))


def run_pallet(ps: PalletScene, config: LoopConfig | None = None, pallet: int = 0,
               on_record: Callable[[dict[str, Any]], None] | None = None) -> PalletRun:
    """Empty ``ps`` (or its top ``layers_to_clear`` layers) with the loop; mutates ``ps.present``."""
    c = config or LoopConfig()
    cell = _setup(ps, c)
    conveyor, records, st = Conveyor(), [], _LoopState()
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
        if st.halted:
            break
    else:
        st.halted, st.message = True, f"halted: cycle limit {c.max_cycles} reached"
    return PalletRun(records, st.halted, st.message, len(cell.target & ps.present), st.double, st.captures)


def _refresh_renderer(ps: PalletScene, st: _LoopState) -> None:
    """A new renderer when the present shafts changed since the last one was built."""
    from cellsight.sim.render import Renderer

    state = frozenset(ps.present)
    if state != st.rendered_state:
        st.renderer, st.rendered_state = Renderer(ps.build_scene()), state


def _capture_at(ps: PalletScene, cell: _Cell, st: _LoopState, station: int, seen: dict[int, tuple]) -> None:
    seen[station] = _look(ps, station, st.renderer, cell.sensor, st.captures, cell.plan, cell.T_err)
    st.captures += 1
    st.level[station] = seen[station][4]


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
          T_err: np.ndarray) -> tuple[Any, Any, Any, np.ndarray, float]:
    """Capture and plan at ``station``: (view, capture, plan, T_robot_camera estimate, highest grasp robot z)."""
    from cellsight.sim.capture import capture

    view = ps.view(station)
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
    }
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
