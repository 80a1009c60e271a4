"""Depth-sensor models: noise against their sigma_z formulas, range limits, occlusion shadows, dropouts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import UsageError
from cellsight.core.transforms import make_transform
from cellsight.sim import primitives as prim
from cellsight.sim.render import Renderer
from cellsight.sim.scene import Body, Light, Material, Scene, View
from cellsight.sim.sensors import (
    SENSORS,
    IdealSensor,
    StereoSensor,
    StructuredLightSensor,
    get_sensor,
    nerian_like,
    stereo_occlusion,
)

DOWN = np.diag([1.0, -1.0, -1.0])  # camera looking straight down: x = world x, y = -world y, z = -world z


def plane_capture(z: float, K: CameraIntrinsics, albedo: float = 0.8, extra: list[Body] = ()):
    """Render a fronto-parallel table at distance z (matte, lit) and return (renderer output, view)."""
    s = Scene(lights=[Light("directional", direction=(0, 0, -1), intensity=0.8)], ambient=(0.2, 0.2, 0.2))
    s.add(Body("table", prim.plane(4.0, 4.0), np.eye(4), Material((albedo,) * 3, specular=0.0), 1, 1))
    for b in extra:
        s.add(b)
    view = View("v", K, make_transform(DOWN, [0.0, 0.0, z]))
    return Renderer(s).render(view), view


@pytest.mark.parametrize("z", [0.2, 0.4])
def test_d405_noise_matches_sigma_z(z):
    sensor = get_sensor("d405")
    assert isinstance(sensor, StereoSensor)
    K = sensor.default_intrinsics()
    out, _ = plane_capture(z, K)
    assert np.allclose(out.depth_m, z, atol=1e-6)
    depth = sensor.apply(out, K, np.random.default_rng(1))
    valid = np.isfinite(depth)
    assert valid.mean() > 0.99
    err = (depth[valid] - out.depth_m[valid]).astype(float)
    sigma = float(sensor.sigma_z(z, K.fx))
    assert sigma == pytest.approx(z * z * 0.08 / (K.fx * 0.018))
    assert err.std() == pytest.approx(sigma, rel=0.2)
    assert abs(err.mean()) < 0.1 * sigma  # unbiased to second order; the bound in the brief is 1 sigma
    # Disparity is quantised to 1/32 px: every depth is f B / (k / 32) for an integer k.
    k = K.fx * sensor.baseline_m / depth[valid][:1000].astype(float) * 32
    assert np.abs(k - np.round(k)).max() < 1e-2


def test_d405_datasheet_figures():
    s = StereoSensor()
    K = s.default_intrinsics()
    assert (K.width, K.height, K.cx, K.cy) == (640, 480, 319.5, 239.5)
    assert float(s.sigma_z(0.2, K.fx)) == pytest.approx(0.0005, rel=0.1)
    assert float(s.sigma_z(0.5, K.fx)) == pytest.approx(0.003, rel=0.1)
    n = nerian_like()
    assert float(n.sigma_z(0.35, n.fx)) == pytest.approx(0.0006, rel=1e-12)


@pytest.mark.parametrize("z, valid_expected", [(0.6, False), (0.05, False), (0.3, True)])
def test_d405_range_limits(z, valid_expected):
    s = StereoSensor(width=160, height=120, fx=95.5)
    K = s.default_intrinsics()
    out, _ = plane_capture(z, K)
    depth = s.apply(out, K, np.random.default_rng(0))
    if valid_expected:
        assert np.isfinite(depth).mean() > 0.99
    else:
        assert np.isnan(depth).all()
    fin = depth[np.isfinite(depth)]
    assert ((fin >= s.z_min_m) & (fin <= s.z_max_m)).all()


def test_d405_near_range_edge_is_clipped_not_kept():
    # At 0.49 m the noise (11 mm at fx 95.5 px) spreads readings past z_max = 0.5 m: those must be NaN.
    s = StereoSensor(width=160, height=120, fx=95.5)
    K = s.default_intrinsics()
    out, _ = plane_capture(0.49, K)
    depth = s.apply(out, K, np.random.default_rng(0))
    assert 0.05 < np.isnan(depth).mean() < 0.95
    assert np.nanmax(depth) <= s.z_max_m


def synthetic_step(z_f: float, z_b: float, w: int = 120, h: int = 8, a: int = 50, b: int = 80) -> np.ndarray:
    d = np.full((h, w), z_b, np.float32)
    d[:, a:b] = z_f
    return d


def test_stereo_occlusion_band_left_of_a_near_object():
    fx, B, z_f, z_b, a, b = 382.0, 0.018, 0.2, 0.3, 50, 80
    occ = stereo_occlusion(synthetic_step(z_f, z_b, a=a, b=b), fx, B)
    band = fx * B * (1 / z_f - 1 / z_b)  # 11.46 px
    for row in occ:
        cols = np.flatnonzero(row)
        assert len(cols) == pytest.approx(band, abs=1.5)
        assert cols.max() == a - 1 and np.array_equal(cols, np.arange(cols.min(), a))  # contiguous, just left
    assert not occ[:, a:].any()  # neither the object nor the background on its right
    # A far strip between near regions: the band lies in the far strip, just left of the near region on its right.
    occ2 = stereo_occlusion(synthetic_step(z_b, z_f, a=a, b=b), fx, B)
    for row in occ2:
        cols = np.flatnonzero(row)
        assert len(cols) == pytest.approx(band, abs=1.5) and cols.max() == b - 1 and cols.min() >= a
    assert not stereo_occlusion(np.full((4, 40), 0.3, np.float32), fx, B).any()


def test_stereo_occlusion_ignores_invalid_pixels():
    d = synthetic_step(0.2, 0.3)
    d[:, 90:] = np.nan
    occ = stereo_occlusion(d, 382.0, 0.018)
    assert not occ[:, 90:].any()
    assert np.array_equal(occ[:, :90], stereo_occlusion(synthetic_step(0.2, 0.3), 382.0, 0.018)[:, :90])


def test_d405_shadow_band_beside_a_rendered_box():
    s = get_sensor("d405")
    K = CameraIntrinsics(320, 240, 191.0, 191.0, 159.5, 119.5)
    z_cam, top = 0.3, 0.1
    box = Body("box", prim.box((0.06, 0.05, top)), make_transform(None, [0, 0, top / 2]),
               Material((0.8, 0.8, 0.8), specular=0.0), 2, 2)
    out, _ = plane_capture(z_cam, K, extra=[box])
    inside = out.instance_ids == 2
    rows = np.flatnonzero(inside.any(axis=1))[3:-3]
    z_f, z_b = z_cam - top, z_cam
    band = K.fx * s.baseline_m * (1 / z_f - 1 / z_b)
    occ = stereo_occlusion(out.depth_m, K.fx, s.baseline_m)
    depth = s.apply(out, K, np.random.default_rng(3))
    for r in rows:
        a, b = np.flatnonzero(inside[r])[[0, -1]]
        cols = np.flatnonzero(occ[r])
        assert len(cols) == pytest.approx(band, abs=1.5)
        assert cols.max() == a - 1 and cols.min() > a - band - 2
        assert np.isnan(depth[r, cols]).all()
        assert np.isfinite(depth[r, b + 2:]).mean() > 0.98  # right of the box: valid background
    assert not occ[:, K.width // 2:].any()


def test_d405_dark_surface_mostly_invalid():
    s = StereoSensor(width=160, height=120, fx=95.5)
    K = s.default_intrinsics()
    out, _ = plane_capture(0.25, K, albedo=0.01)
    depth = s.apply(out, K, np.random.default_rng(0))
    assert np.isnan(depth).mean() > 0.7
    assert np.isnan(depth).mean() == pytest.approx(s.dark_dropout, abs=0.03)
    bright, _ = plane_capture(0.25, K, albedo=0.5)
    assert np.isfinite(s.apply(bright, K, np.random.default_rng(0))).mean() > 0.99


def test_specular_and_grazing_surfaces_drop_out():
    s = StereoSensor(width=160, height=120, fx=95.5)
    K = s.default_intrinsics()
    out, _ = plane_capture(0.25, K)
    out.specular[:, :40] = 0.9
    out.cos_incidence[:, 40:60] = 0.05
    depth = s.apply(out, K, np.random.default_rng(0))
    assert np.isnan(depth[:, :60]).all() and np.isfinite(depth[:, 60:]).mean() > 0.99


def test_structured_light_sigma_and_noise():
    s = StructuredLightSensor()
    assert float(s.sigma_z(0.9)) == pytest.approx(0.00056, abs=1e-9)
    assert float(s.sigma_z(2.0)) == pytest.approx(0.00314, abs=1e-9)
    assert s.exponent == pytest.approx(math.log(3.14 / 0.56) / math.log(2.0 / 0.9)) and abs(s.exponent - 2.16) < 5e-3
    K = CameraIntrinsics(320, 240, 272.5, 272.5, 159.5, 119.5)
    out, _ = plane_capture(0.9, K)
    depth = s.apply(out, K, np.random.default_rng(2))
    valid = np.isfinite(depth)
    assert valid.mean() > 0.99
    err = (depth[valid] - out.depth_m[valid]).astype(float)
    assert err.std() == pytest.approx(0.00056, rel=0.2)
    assert abs(err.mean()) < 0.1 * 0.00056
    assert np.isnan(s.apply(plane_capture(0.4, K)[0], K, np.random.default_rng(2))).all()  # below 0.5 m


def test_ideal_sensor_is_exact():
    s = get_sensor("ideal")
    assert isinstance(s, IdealSensor)
    K = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    box = Body("box", prim.box((0.04, 0.04, 0.04)), make_transform(None, [0.03, 0, 0.02]), Material(), 2, 2)
    out, _ = plane_capture(0.3, K, extra=[box])
    out.depth_m[:3] = np.nan
    d = s.apply(out, K, np.random.default_rng(0))
    assert np.array_equal(d, out.depth_m, equal_nan=True) and d is not out.depth_m


def test_sensor_registry():
    for name in SENSORS:
        assert get_sensor(name).name == name
    with pytest.raises(UsageError, match="unknown sensor 'nope'"):
        get_sensor("nope")


def test_sensor_is_deterministic_per_generator():
    s = get_sensor("d405")
    K = StereoSensor(width=160, height=120, fx=95.5).default_intrinsics()
    out, _ = plane_capture(0.3, K)
    a, b = (s.apply(out, K, np.random.default_rng(5)) for _ in range(2))
    assert np.array_equal(a, b, equal_nan=True)
    assert not np.array_equal(a, s.apply(out, K, np.random.default_rng(6)), equal_nan=True)
