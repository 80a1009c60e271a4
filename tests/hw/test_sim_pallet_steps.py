"""The steps of the simulated pick loop on their own: which shafts are targets, which one to pick, the shaft under
a mask, the consecutive-failure count and the planner's settings."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from cellsight.hw.sim_pallet import LoopConfig, choose_pick, count_failure, loop_plan_config, part_under, target_parts
from cellsight.sim.scenes.pallet import PalletConfig, make_pallet_scene


def test_target_parts_by_layer_from_ground_truth():
    ps = make_pallet_scene(7300, 3, PalletConfig(layers=(3, 3), top_remaining=(2, 2), image_scale=0.5))
    layers = {i: ps.parts[i].layer for i in ps.present}
    top = max(layers.values())
    assert target_parts(ps, None) == set(ps.present)
    assert target_parts(ps, 1) == {i for i, la in layers.items() if la == top} and len(target_parts(ps, 1)) == 2
    assert target_parts(ps, 2) == {i for i, la in layers.items() if la >= top - 1}
    for i in target_parts(ps, 1):
        ps.remove(i)
    assert all(ps.parts[i].layer == top - 1 for i in target_parts(ps, 1))  # the next layer is the top now


def test_target_parts_of_an_empty_pallet():
    ps = make_pallet_scene(0, 0, PalletConfig(layers=(0, 0), top_remaining=(0, 0), image_scale=0.5))
    assert target_parts(ps, None) == set() and target_parts(ps, 1) == set()


def test_loop_plan_config_knows_the_product():
    ps = make_pallet_scene(7300, 0, PalletConfig(layers=(1, 1), top_remaining=(1, 1), image_scale=0.5))
    g = loop_plan_config(LoopConfig(mode="oracle"), ps).grasp  # oracle: the simulated shaft itself
    assert g.part_length_m == ps.spec.length_m and g.radius_m == ps.spec.radius_m
    assert loop_plan_config(LoopConfig(mode="oracle", know_length=False), ps).grasp.part_length_m is None
    real = loop_plan_config(LoopConfig(), ps)  # realistic: the product.yaml a line would write
    assert real.product.length_mm == (round(ps.spec.length_m * 1000),) * 2 and real.product.diameter_mm == (42, 45)
    assert real.grasp.part_length_m == round(ps.spec.length_m * 1000) / 1000
    assert real.grasp.radius_m == pytest.approx(0.02175) != ps.spec.radius_m


def test_simulated_calibration_error_is_measured_not_assumed():
    from cellsight.hw.sim_pallet import simulate_calibration
    from cellsight.sim.sensors import get_sensor

    ps = make_pallet_scene(7300, 0, PalletConfig(layers=(1, 1), top_remaining=(1, 1), image_scale=0.5))
    T_err, rep = simulate_calibration(ps, get_sensor("fm811_table2"), 12, 0)
    assert rep["pairs"] == 12 and 1.0 < rep["residual_mean_mm"] < 6.0  # Table 2: 3.29 mm Z error at 0.8 m
    assert 0.1 < rep["error_at_top_layer_mm"] < 5.0 and not np.allclose(T_err, np.eye(4))
    T_same, _ = simulate_calibration(ps, get_sensor("fm811_table2"), 12, 0)
    assert np.array_equal(T_same, T_err)  # seeded


@dataclass
class FakePlan:
    ids: list[int]
    pick_order: list[int]
    grasp_robot_m: np.ndarray

    def index(self, iid: int) -> int:
        return self.ids.index(iid)


def test_choose_pick_prefers_the_top_layer_then_the_last_failure():
    z = np.array([0.50, 0.56, 0.44, 0.559])
    g = np.column_stack([np.arange(4) * 0.1, np.zeros(4), z])
    plan = FakePlan([10, 11, 12, 13], [12, 10, 13, 11], g)
    # Top level 0.56: 0.50 and 0.44 are a layer below (TOP_TOL_M = 0.03); 13 comes first in pick order.
    assert choose_pick(plan, 0.56, None, 0.03) == 3
    assert choose_pick(plan, 0.70, None, 0.03) == 2  # nothing near the top: the first in pick order
    assert choose_pick(plan, 0.56, g[1] + [0.02, 0, 0], 0.03) == 1  # retry the shaft that just failed
    assert choose_pick(plan, 0.56, g[1] + [0.05, 0, 0], 0.03) == 3  # too far from it: the usual choice


def test_part_under_is_the_majority_id():
    ids = np.array([[0, 5, 5], [7, 7, 7], [5, 5, 0]])
    mask = np.ones_like(ids, bool)
    assert part_under(ids, mask) == 5  # 4 x 5, 3 x 7, 2 x 0
    mask[2] = False
    assert part_under(ids, mask) == 7


def test_count_failure():
    p = np.array([0.5, 0.2, 0.3])
    assert count_failure(0, None, p, 0.03) == 1
    assert count_failure(1, p + [0.02, 0, 0], p, 0.03) == 2  # same place
    assert count_failure(4, p + [0.0, 0.03, 0], p, 0.03) == 1  # 30 mm away: a new place
