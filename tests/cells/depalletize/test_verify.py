"""Product model (product.yaml) and the 3-D verification of candidates against it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.cells.depalletize.product import PRODUCTS_DIR, ProductModel, load_product
from cellsight.cells.depalletize.verify import fit_circle, measure_shaft, verify_shaft
from cellsight.core.errors import ConfigError

UP = np.array([0.0, 0.0, -1.0])  # camera looking straight down: up is toward the camera
PRODUCT = load_product(None)


def _cylinder(radius=0.022, length=0.6, tilt_deg=0.0, z0=0.8, n=6000, noise=0.0005, half_angle_deg=70, seed=0):
    """Camera-frame points of the visible upper part of a horizontal cylinder along x (optionally tilted)."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(-length / 2, length / 2, n)
    phi = np.radians(rng.uniform(-half_angle_deg, half_angle_deg, n))
    # surface point: across = r sin(phi), up = r cos(phi) above the axis; camera z grows downward from the camera
    across, up = radius * np.sin(phi), radius * np.cos(phi)
    P = np.column_stack([t, across, z0 - up])
    a = math.radians(tilt_deg)
    R = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
    return P @ R.T + rng.normal(0, noise, P.shape)


def test_shipped_products_load_and_cover_the_simulated_lengths():
    names = sorted(p.stem for p in PRODUCTS_DIR.glob("*.yaml"))
    assert names == ["camshaft_any", "camshaft_long", "camshaft_medium", "camshaft_short"]
    short, long_ = ProductModel.shipped("camshaft_short"), ProductModel.shipped("camshaft_long")
    assert short.length_mm == (500.0, 600.0) and long_.length_mm == (700.0, 800.0)
    assert PRODUCT.length_mm == (500.0, 800.0) and PRODUCT.diameter_mm == (42.0, 45.0)
    lo, hi = PRODUCT.radius_range_m
    assert lo == pytest.approx(0.021 * 0.75) and hi == pytest.approx(0.0225 * 1.25)
    assert load_product(PRODUCTS_DIR / "camshaft_long.yaml") == long_


@pytest.mark.parametrize("doc, match", [
    ({"diameter_mm": 40}, "missing field 'length_mm'"),
    ({"length_mm": float("nan"), "diameter_mm": 40}, "finite number"),
    ({"length_mm": 0.6, "diameter_mm": 40}, "not below the length"),  # metres given for millimetres
    ({"length_mm": [600, 500], "diameter_mm": 40}, "min <= max"),
    ({"length_mm": [1, 2, 3], "diameter_mm": 40}, "one number or"),
    ({"length_mm": 600, "diameter_mm": 40, "lobes": 2.7}, "integer"),
    ({"length_mm": 600, "diameter_mm": 40, "tolerances": {"max_tilt_deg": 95}}, "max_tilt_deg < 90"),
    ({"length_mm": 600, "diameter_mm": 40, "tolerances": {"radius": 1}}, "unknown tolerance"),
    ("just text", "mapping"),
])
def test_bad_product_yaml_is_refused(doc, match):
    with pytest.raises(ConfigError, match=match):
        ProductModel.from_dict(doc, "product.yaml")


def test_unknown_shipped_product_names_the_choices():
    with pytest.raises(ConfigError, match="camshaft_medium"):
        load_product("camshaft_huge")


def test_fit_circle_is_exact_on_an_arc_and_nan_on_a_line():
    phi = np.linspace(-1.0, 1.0, 50)
    cx, cy, r = fit_circle(3 + 2 * np.cos(phi), -1 + 2 * np.sin(phi))
    assert (cx, cy, r) == pytest.approx((3, -1, 2), abs=1e-9)
    x = np.linspace(0, 1, 20)
    assert math.isnan(fit_circle(x, 2 * x + 1)[2])


def test_measure_shaft_recovers_a_cylinder():
    fit = measure_shaft(_cylinder(radius=0.0215, length=0.62), UP)
    assert fit.radius_m == pytest.approx(0.0215, abs=5e-4)
    assert fit.length_m == pytest.approx(0.62, abs=0.01)
    assert fit.tilt_deg < 1 and fit.convex and fit.inlier_share > 0.95
    assert fit.chord_m == pytest.approx(2 * 0.0215 * math.sin(math.radians(70)), abs=2e-3)


def test_a_camshaft_passes():
    ok, reason, fit = verify_shaft(_cylinder(), UP, PRODUCT)
    assert ok and reason == "", reason


def _box_top(w=0.1, length=0.3, z0=0.75, n=5000, seed=1):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, length, n), rng.uniform(0, w, n), z0 + rng.normal(0, 5e-4, n)])


@pytest.mark.parametrize("points, why", [
    (_box_top(), "flat|radius"),
    (_cylinder(radius=0.04), "radius"),                       # a bottle lying in a bin
    (_cylinder(radius=0.012), "radius"),                      # a thin rod
    (_cylinder(tilt_deg=30), "tilted"),                       # leaning out of the layer
    (_cylinder(length=1.2), "long"),                          # longer than the product
    (_cylinder(n=100), "3-D points"),
    (np.column_stack([_cylinder()[:, :2], 1.6 - _cylinder()[:, 2]]), "concave"),  # a trough (seen from inside)
    (_cylinder(half_angle_deg=12), "narrow|radius"),         # a sliver: too little of the arc to be one
])
def test_what_is_not_a_camshaft_is_refused_with_its_reason(points, why):
    ok, reason, _ = verify_shaft(points, UP, PRODUCT)
    assert not ok
    assert any(w in reason for w in why.split("|")), reason


def test_simulated_scenes_without_camshafts_plan_nothing(tmp_path):
    """An emptied pallet (deck only) and a hard-drive scene: no_parts, nothing planned, with either segmenter."""
    from cellsight.cells.depalletize import PlanConfig, plan_frame
    from cellsight.core.frame import load_frame
    from cellsight.sim.scenes.hdd import write_hdd_scene
    from cellsight.sim.scenes.pallet import PalletConfig, write_pallet_scene

    empty = write_pallet_scene(tmp_path / "empty", 5, 0, PalletConfig(layers=(0, 0), top_remaining=(0, 0)))
    drive = write_hdd_scene(tmp_path / "hdd", 5, 0)
    frames = [load_frame(empty / "station0"), load_frame(drive / "rgbd")]
    for f in frames:
        for seg in ("depth", "masknet"):
            plan = plan_frame(f, PlanConfig(segmenter=seg))
            assert plan.status == "no_parts" and plan.pick_order == [], (seg, [g.reason for g in plan.grasps])


def test_simulated_camshafts_pass_the_product_check(tmp_path):
    """Every uncovered shaft of a simulated pallet that the plan picks is verified as the product (recall kept)."""
    from cellsight.cells.depalletize import PlanConfig, plan_frame
    from cellsight.core.frame import load_frame
    from cellsight.sim.scenes.pallet import PalletConfig, write_pallet_scene

    root = write_pallet_scene(tmp_path / "p", 11, 0, PalletConfig(layers=(2, 2), top_remaining=(16, 16)))
    f = load_frame(root / "station0")
    with_check = plan_frame(f, PlanConfig())
    without = plan_frame(f, PlanConfig(verify=False))
    assert with_check.status == "ok" and len(without.pick_order) >= 6
    assert with_check.pick_order == without.pick_order
    assert all(with_check.verified[with_check.index(i)] for i in with_check.pick_order)
