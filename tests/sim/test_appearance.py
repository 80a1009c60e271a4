"""Scene appearance: the black-body colours, the draws of the shifted ranges, and the tube-rack knob (default renders
byte for byte as before the knob existed; shifted changes the light and colours, not the geometry)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from cellsight.core.errors import UsageError
from cellsight.sim.appearance import APPEARANCES, SHIFTED, SHIFTED_RACK_COLORS, draw_appearance, kelvin_rgb
from cellsight.sim.capture import capture
from cellsight.sim.render import RenderConfig, Renderer, _gamma_lut, _tone_lut, camera_model
from cellsight.sim.scenes.tuberack import _SENSOR, RACK_COLORS, TubeRackConfig, _rng, make_tuberack_scene
from cellsight.sim.sensors import get_sensor

TINY = TubeRackConfig(tubes=(6, 6), types=(2, 2), image_size=(96, 72))
# sha256 of the global view's RGB + depth bytes of the TINY scene, recorded with the code from before the
# appearance knob (commit 1c90be1): "default" must keep rendering exactly this.
BEFORE = {7: "27db23a79bf79a04fcf94513e77858ce1dddbeb0beb33d86e20b3ca2e2ebaf6f",
          11: "293977eb591e10451412136f70b557fce9ca8b9c57e92d9a31b41057596b71ff"}


def _render(seed: int, appearance: str = "default"):
    from dataclasses import replace

    trs = make_tuberack_scene(seed, 0, replace(TINY, appearance=appearance))
    cap = capture(Renderer(trs.scene), trs.global_view(), get_sensor(trs.config.sensor), trs.config.render,
                  _rng(seed, 0, _SENSOR, 0))
    return trs, cap


@pytest.mark.parametrize("seed", sorted(BEFORE))
def test_default_appearance_renders_as_before(seed):
    _, cap = _render(seed)
    h = hashlib.sha256(cap.frame.rgb.tobytes())
    h.update(np.nan_to_num(cap.frame.depth_m, nan=-1).tobytes())
    assert h.hexdigest() == BEFORE[seed]


def test_shifted_changes_light_not_geometry():
    d_trs, d_cap = _render(7)
    s_trs, s_cap = _render(7, "shifted")
    gt_d, gt_s = d_trs.ground_truth(), s_trs.ground_truth()
    assert gt_s.pop("rack_color") in SHIFTED_RACK_COLORS and gt_d.pop("rack_color") in RACK_COLORS
    assert gt_d == gt_s  # same tubes, poses, types, instance ids
    np.testing.assert_array_equal(d_cap.render.depth_m, s_cap.render.depth_m)  # exact geometry
    np.testing.assert_array_equal(d_cap.instance_ids, s_cap.instance_ids)
    assert np.abs(d_cap.frame.rgb.astype(int) - s_cap.frame.rgb.astype(int)).mean() > 5
    cfg = s_trs.config.render
    assert cfg.gamma != 2.2 and cfg.white_balance != (1.0, 1.0, 1.0)
    assert any(li.color != (1.0, 1.0, 1.0) for li in s_trs.scene.lights)
    assert d_trs.config.render == TINY.render and all(li.color == (1.0, 1.0, 1.0) for li in d_trs.scene.lights)


def test_unknown_appearance():
    with pytest.raises(UsageError, match="unknown appearance"):
        make_tuberack_scene(1, 0, TubeRackConfig(appearance="night"))
    assert APPEARANCES["default"] is None


def test_kelvin_rgb():
    np.testing.assert_allclose(kelvin_rgb(6504), [1, 1, 1], atol=1e-12)
    warm, cool = kelvin_rgb(3300), kelvin_rgb(10000)
    assert warm[0] > warm[1] > warm[2] and cool[2] > cool[1] > cool[0]
    assert warm.mean() == pytest.approx(1.0) and cool.mean() == pytest.approx(1.0)
    # 2856 K (CIE illuminant A): x, y = 0.4476, 0.4074 -> XYZ (1.0987, 1, 0.3559) -> linear sRGB B / R = 0.126
    # (D65, near the 6504 K reference, maps to 1, 1, 1)
    a = kelvin_rgb(2856)
    assert a[2] / a[0] == pytest.approx(0.126, abs=0.006)


def test_draws_lie_in_the_shifted_ranges():
    rng = np.random.default_rng(0)
    for _ in range(200):
        d = draw_appearance(SHIFTED, rng)
        assert (0.5 <= d.white_level <= 0.7) or (0.97 <= d.white_level <= 1.05)
        assert (1.8 <= d.gamma <= 2.0) or (2.4 <= d.gamma <= 2.7)
        assert 0.0 <= d.s_curve <= 0.3 and 0.6 <= d.lamp_xyz_m[2] <= 0.9
        assert all(0.5 <= abs(v) <= 0.9 for v in d.lamp_xyz_m[:2])
        wb = np.abs(np.log([d.white_balance[0], d.white_balance[2]]))
        assert d.white_balance[1] == 1.0 and np.all((wb >= 0.08 - 1e-9) & (wb <= 0.2 + 1e-9))
        assert d.rack_color in SHIFTED_RACK_COLORS


def test_tone_lut_and_white_balance():
    np.testing.assert_array_equal(_tone_lut(2.2, 0.0), _gamma_lut(2.2))
    lut = _tone_lut(2.2, 0.3)
    g = np.linspace(0, 1, len(lut)) ** (1 / 2.2)
    np.testing.assert_array_equal(lut, (((0.7 * g + 0.3 * (3 * g**2 - 2 * g**3)) * 255) + 0.5).astype(np.uint8))
    assert lut[0] == 0 and lut[-1] == 255
    img = np.full((2, 2, 3), 0.2, np.float32)
    out = camera_model(img, RenderConfig(white_balance=(2.0, 1.0, 0.5), gamma=1.0), None)
    np.testing.assert_array_equal(out[0, 0], [int(0.4 * 255 + 0.5), int(0.2 * 255 + 0.5), int(0.1 * 255 + 0.5)])
