"""The simulated pick-and-place loop: a small pallet emptied without double or missed picks, the halt path with a
wrong hand-eye transform, the empty pallet, the platform / conveyor / cycle models and the summary."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.hw.pallet_cell import Conveyor, CycleModel, MagneticGripper, TransferPlatform
from cellsight.hw.sim_pallet import LoopConfig, calibration_error, run_pallet, summarize
from cellsight.sim.scenes.pallet import PalletConfig, make_pallet_scene

SMALL = PalletConfig(layers=(2, 2), top_remaining=(3, 5), image_scale=0.5)


@pytest.fixture(scope="module")
def emptied():
    ps = make_pallet_scene(7300, 0, SMALL)
    start = set(ps.present)
    return start, ps, run_pallet(ps, LoopConfig())


def test_small_pallet_is_emptied(emptied):
    start, ps, run = emptied
    assert not run.halted and run.message == "pallet emptied" and not ps.present and run.remaining == 0
    picked = [r["part_id"] for r in run.records if r["success"]]
    assert sorted(picked) == sorted(start) and run.double_picks == 0  # every shaft once, none missed
    assert all(r["success"] for r in run.records), [r["reason"] for r in run.records if not r["success"]]
    errs = np.array([r["grasp_err_mm"] for r in run.records])
    assert errs.mean() < 3.0 and errs.max() < 8.0
    # Never a covered shaft; layer by layer across both stations (no trench dug at one station).
    assert not any(r["covered"] for r in run.records)
    layers = [r["layer"] for r in run.records]
    assert layers == sorted(layers, reverse=True) and {r["station"] for r in run.records} == {0, 1}
    heads = [r["conveyor_head"] for r in run.records]
    assert all(a == -b for a, b in zip(heads, heads[1:]))  # alternating head-to-tail on the conveyor
    assert {r["platform_sensor"] for r in run.records} <= {"head", "tail"}


def test_summary_fields(emptied):
    _, _, run = emptied
    s = summarize([run], "medium")
    assert s["success_rate"] == 1.0 and s["picks"] == len(run.records) and s["failures"] == 0
    assert s["halted"] is False and s["double_picks"] == 0 and s["missed"] == 0
    assert set(s["grasp_err_mm"]) >= {"mean", "max", "std"} and s["grasp_err_mm"]["max"] < 8
    cy = s["cycle_s"]
    assert 5 < cy["per_part"] < 30 and cy["manual_s_per_part"] == 41.25  # Table 5: 110 min / 160 (700 mm)
    assert cy["paper_robot_s_per_part"] == 30.0 and cy["paper_manual_minutes_per_160"] == 110.0
    assert cy["minutes_per_160"] == round(cy["per_part"] * 160 / 60, 1)


def test_wrong_handeye_halts_after_five_failures_at_the_same_place():
    ps = make_pallet_scene(7300, 1, SMALL)
    n = len(ps.present)
    run = run_pallet(ps, LoopConfig(calib_error_mm=15.0))
    assert run.halted and len(run.records) == 5 and len(ps.present) == n
    assert [r["consecutive_failures"] for r in run.records] == [1, 2, 3, 4, 5]
    assert all("grasp error" in r["reason"] for r in run.records)
    assert "5 consecutive failed picks at the same place" in run.message and "calibrat" in run.message
    assert "operator" in run.message and "\n" not in run.message
    s = summarize([run])
    assert s["halted"] and s["success_rate"] == 0.0 and s["failures"] == 5


def test_small_calibration_error_is_tolerated():
    ps = make_pallet_scene(7300, 2, PalletConfig(layers=(1, 1), top_remaining=(4, 4), image_scale=0.5))
    run = run_pallet(ps, LoopConfig(calib_error_mm=3.0, calib_error_deg=0.1))
    assert not run.halted and not ps.present and all(r["success"] for r in run.records)


def test_layers_to_clear_stops_early():
    ps = make_pallet_scene(7300, 3, PalletConfig(layers=(3, 3), top_remaining=(2, 2), image_scale=0.5))
    run = run_pallet(ps, LoopConfig(layers_to_clear=1))
    assert not run.halted and len(run.records) == 2 and len(ps.present) == 32


def test_empty_pallet_finishes_at_once():
    ps = make_pallet_scene(0, 0, PalletConfig(layers=(0, 0), top_remaining=(0, 0), image_scale=0.5))
    run = run_pallet(ps, LoopConfig())
    assert not run.halted and run.records == [] and run.message == "pallet emptied"
    assert summarize([run])["success_rate"] is None


def test_gripper_platform_conveyor_models():
    g = MagneticGripper()
    assert g.attempt(9.9, False, True) == (True, "")
    assert not g.attempt(10.1, False, True)[0] and not g.attempt(1.0, True, True)[0]
    assert not g.attempt(1.0, False, False)[0] and not g.attempt(float("nan"), False, True)[0]
    p = TransferPlatform()
    assert p.place(np.array([1.0, 0, 0]), np.array([0.9, 0.1, 0])) == "head"
    assert p.place(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])) == "tail"
    assert p.regrasp_offset_m(0.6, 0.6) == 0 and p.regrasp_offset_m(0.6, 0.62) == pytest.approx(0.01)
    c = Conveyor()
    assert c.place("head") == (1, False) and c.place("head") == (-1, True) and c.place("tail") == (1, True)
    m = CycleModel()
    legs = m.pick(np.array([1.0, 0.0, 0.2]), 0.15, rotate=True)
    assert legs["total"] == pytest.approx(sum(v for k, v in legs.items() if k != "total"))
    assert legs["vision_wait"] == 0.0  # vision runs while the robot is at the platform and conveyor
    assert m.pick(np.array([1.0, 0.0, 0.2]), 0.15, rotate=False)["total"] < legs["total"]
    assert m.failed_pick(np.zeros(3), 0.15) < legs["total"]


def test_calibration_error_transform():
    T = calibration_error(5.0, 0.0, 0)
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(0.005) and np.allclose(T[:3, :3], np.eye(3))
    R = calibration_error(0.0, 2.0, 0)[:3, :3]
    assert np.degrees(np.arccos((np.trace(R) - 1) / 2)) == pytest.approx(2.0)
