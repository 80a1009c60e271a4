"""The steps of building a drive's parts on their own: the parts of each open stage, the (bent) lid pose, the
reference surface, the screws on the pivot and the misplaced part."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.sim.scenes import hdd_parts as hp
from cellsight.sim.scenes.hdd import _build_parts, lid_pose, stage_parts
from cellsight.sim.scenes.hdd_parts import LENGTH_MM, LID_MM


def test_stage_parts():
    rng = np.random.default_rng(0)
    assert stage_parts("bay", None, rng) == set() and stage_parts("bay", "missing", rng) == set()
    assert stage_parts("no_head_stack", None, rng) == {"spindle_hub", "parking_ramp", "air_filter"}
    full = stage_parts("lid_off", None, rng)
    assert len(full) == 8 and "platter" in full and "head_stack" in full
    assert "platter" not in stage_parts("no_platters", None, rng)
    # "missing" drops exactly one part, drawn from the generator over the sorted names.
    dropped = stage_parts("lid_off", "missing", np.random.default_rng(5))
    k = int(np.random.default_rng(5).integers(8))
    assert dropped == full - {sorted(full)[k]}


def test_lid_pose_resting_and_bent():
    rim = 24.0
    T = lid_pose(rim)
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[:3, 3], [0, 0, (rim + LID_MM / 2) / 1000])
    a = 5.0
    B = lid_pose(rim, a)
    L, h = LENGTH_MM / 1000, LID_MM / 1000

    def bottom(x: float) -> np.ndarray:  # a point of the lid's bottom face on its centre line, drive frame
        return (B @ np.array([x, 0.0, -h / 2, 1.0]))[:3]

    np.testing.assert_allclose(bottom(-L / 2), [-L / 2, 0, rim / 1000], atol=1e-12)  # the hinge stays on the rim
    r = math.radians(a)
    np.testing.assert_allclose(bottom(L / 2), [-L / 2 + L * math.cos(r), 0, rim / 1000 + L * math.sin(r)],
                               atol=1e-12)


@pytest.mark.parametrize("stage", ["pcb", "lid_on", "lid_off", "bay"])
def test_build_parts_surface_and_ids(stage):
    brand = hp.BRANDS[2]
    parts, surface = _build_parts(brand, stage, np.random.default_rng(3), None, False)
    assert surface == pytest.approx(brand.rim_mm + (LID_MM if stage == "lid_on" else 0.0))
    assert [p.instance_id for p in parts] == list(range(2, 2 + len(parts)))
    assert parts[0].name == "base" and not any(p.misplaced for p in parts)


def test_head_stack_screw_on_the_pivot_and_misplaced_part():
    brand = hp.BRANDS[0]
    parts, _ = _build_parts(brand, "no_platters", np.random.default_rng(1), None, True)
    pivot = hp.layout(brand).pivot_xy
    screws = [p for p in parts if p.name == "screw"]
    assert [p.xy_mm for p in screws] == [pivot] and screws[0].head_d_mm == 4.0
    moved = [p for p in parts if p.misplaced]
    assert len(moved) == 1 and moved[0].name in ("platter", "clamp", "actuator_magnet")
    T = moved[0].bodies[0][1]
    assert T[2, 3] == pytest.approx((brand.rim_mm + 2.0) / 1000)  # lying on top of the rim
    tilt = math.degrees(math.acos(np.clip(T[2, 2], -1, 1)))
    assert tilt == pytest.approx(2.0)
