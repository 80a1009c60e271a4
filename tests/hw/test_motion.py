"""The arm's motion-time model (xArm Lite 6 figures) and the time-keeping arm."""

from __future__ import annotations

import math

from cellsight.hw.motion import MotionModel, TimedArm


def test_trapezoid_motion_time():
    m = MotionModel(v_max_m_s=0.25, accel_m_s2=1.0, settle_s=0.25)
    assert m.move_time(0) == 0
    assert math.isclose(m.move_time(0.01), 2 * math.sqrt(0.01))  # never reaches v_max (needs 62.5 mm)
    assert math.isclose(m.move_time(0.5), 0.5 / 0.25 + 0.25)
    d = 0.0625  # exactly v^2 / a: both formulas agree
    assert math.isclose(d / 0.25 + 0.25, 2 * math.sqrt(d / 1.0))
    arm = TimedArm(m)
    arm.move_to([0.1, 0, 0])
    arm.move_to([0.1, 0.1, 0])
    assert arm.moves == 2 and math.isclose(arm.elapsed_s, 2 * (m.move_time(0.1) + 0.25))
