"""View planning: set cover of the occupied slots, visiting order, unobserved slots checked on the way."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.tuberack.views import plan_views, raster_plan
from cellsight.core.rack import RackModel
from cellsight.hw.motion import MotionModel

M = MotionModel()


@pytest.mark.parametrize("n", [1, 10, 25, 40, 50])
def test_plan_covers_every_occupied_slot_within_the_radius(n):
    rack = RackModel.standard()
    rng = np.random.default_rng(n)
    occ = np.zeros(50, bool)
    occ[rng.choice(50, n, replace=False)] = True
    occ = occ.reshape(5, 10)
    plan = plan_views(rack, occ, M, cover_radius_m=0.022, start_xy=np.zeros(2))
    covered = [s for c in plan.covers for s in c]
    assert sorted(covered) == sorted((int(r), int(c)) for r, c in zip(*np.nonzero(occ)))  # each once
    for centre, slots in zip(plan.centers_rack, plan.covers):
        for r, c in slots:
            assert np.linalg.norm(rack.slot_xy(r, c) - centre) <= 0.022 + 1e-9
    base = raster_plan(rack, occ, M, start_xy=np.zeros(2))
    assert len(base.centers_rack) == n and plan.motion_s <= base.motion_s + 1e-9
    if n == 40:
        assert plan.motion_s <= 0.5 * base.motion_s  # the target


def test_unobserved_slots_are_checked_by_views_planned_anyway():
    rack = RackModel.standard()
    rng = np.random.default_rng(3)
    occ = np.zeros(50, bool)
    occ[rng.choice(50, 25, replace=False)] = True
    occ = occ.reshape(5, 10)
    unobserved = ~occ & (rng.random((5, 10)) < 0.5)
    plain = plan_views(rack, occ, M, start_xy=np.zeros(2))
    plan = plan_views(rack, occ, M, start_xy=np.zeros(2), unobserved=unobserved)
    assert sorted(s for c in plan.covers for s in c) == sorted(s for c in plain.covers for s in c)
    checked = [s for c in plan.checks for s in c]
    assert checked and len(checked) == len(set(checked))
    assert all(unobserved[s] for s in checked)
    for centre, slots in zip(plan.centers_rack, plan.checks):
        for r, c in slots:
            assert np.linalg.norm(rack.slot_xy(r, c) - centre) <= 0.032 + 1e-9
    assert len(plan.centers_rack) <= len(plain.centers_rack) + 1  # checks never need views of their own
    assert plain.checks == [[] for _ in plain.covers]


def test_empty_rack_needs_no_views():
    plan = plan_views(RackModel.standard(), np.zeros((5, 10), bool), M)
    assert len(plan.centers_rack) == 0 and plan.motion_s == 0
