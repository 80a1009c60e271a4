"""Frame folder v1 and .npz: round trips, frames written by other programs, and every error path."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import CellsightError, ConfigError, InputError
from cellsight.core.frame import RGBDFrame, _suggest_scale, depth_to_u16, load_frame, save_frame
from cellsight.core.transforms import make_transform

K = CameraIntrinsics(32, 24, 30.0, 31.0, 15.5, 11.5)


def _random_frame(depth_scale=0.001, rgb=True, depth=True):
    rng = np.random.default_rng(0)
    d = rng.uniform(0.3, 2.0, K.shape).astype(np.float32)
    d[rng.random(K.shape) < 0.15] = np.nan
    T = make_transform(Rotation.random(rng=np.random.default_rng(1)).as_matrix(), rng.uniform(-1, 1, 3))
    return RGBDFrame(
        K,
        rng.integers(0, 256, (*K.shape, 3), dtype=np.uint8) if rgb else None,
        d if depth else None,
        T,
        {"scene": "rack_a", "n": 3, "tags": ["x", "y"]},
        depth_scale,
    )


@pytest.mark.parametrize("scale", [0.001, 0.0001])
@pytest.mark.parametrize("target", ["folder", "f.npz"])
def test_save_load_round_trip(tmp_path, target, scale):
    f = _random_frame(depth_scale=scale)  # 2 m max fits 16 bits even at 0.1 mm units
    out = save_frame(f, tmp_path / target, extra_meta={"run": 7})
    assert out == tmp_path / target
    g = load_frame(out)
    assert g.intrinsics == K and g.depth_scale == scale
    np.testing.assert_array_equal(g.rgb, f.rgb)
    assert g.depth_m.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(g.depth_m), np.isnan(f.depth_m))
    ok = ~np.isnan(f.depth_m)
    err = np.abs(g.depth_m[ok].astype(np.float64) - f.depth_m[ok])
    assert err.max() <= scale / 2 + 4 * np.finfo(np.float32).eps * 2.0  # half a unit + float32 rounding
    np.testing.assert_allclose(g.depth_m[ok], np.rint(f.depth_m[ok] / scale) * scale, rtol=1e-6)
    np.testing.assert_allclose(g.T_world_camera, f.T_world_camera, atol=1e-12)
    assert g.meta == {**f.meta, "run": 7}


def test_folder_layout_written_by_save_frame(tmp_path):
    f = _random_frame()
    save_frame(f, tmp_path / "fr")
    cam = json.loads((tmp_path / "fr" / "camera.json").read_text())
    assert cam["depth_scale"] == 0.001 and cam["width"] == 32 and cam["fx"] == 30.0
    raw = cv2.imread(str(tmp_path / "fr" / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw == 0, np.isnan(f.depth_m))
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "fr" / "rgb.png")), f.rgb)  # RGB, not BGR


def test_load_frame_written_by_another_program(make_frame_dir):
    ff = make_frame_dir(T_world_camera=np.eye(4).tolist())
    (ff.path / "meta.json").write_text('["not", "a", "dict"]')
    f = load_frame(ff.path)
    assert f.intrinsics == CameraIntrinsics(32, 24, 30.0, 31.0, 15.5, 11.5)
    np.testing.assert_array_equal(f.rgb, ff.rgb)  # channel order preserved
    valid = ff.depth_raw > 0
    np.testing.assert_array_equal(f.valid_depth(), valid)
    np.testing.assert_array_equal(np.isnan(f.depth_m), ~valid)
    np.testing.assert_allclose(f.depth_m[valid], ff.depth_raw[valid] * 0.001, rtol=1e-6)
    np.testing.assert_array_equal(f.T_world_camera, np.eye(4))
    assert f.meta == {"value": ["not", "a", "dict"]}


@pytest.mark.parametrize("mode", ["L", "RGBA"])
def test_gray_and_rgba_png_become_rgb(make_frame_dir, mode):
    rng = np.random.default_rng(0)
    shape = (24, 32) if mode == "L" else (24, 32, 4)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    ff = make_frame_dir(rgb=False, depth=False)
    Image.fromarray(img, mode).save(ff.path / "rgb.png")
    f = load_frame(ff.path)
    expected = np.repeat(img[..., None], 3, axis=2) if mode == "L" else img[..., :3]
    np.testing.assert_array_equal(f.rgb, expected)


def test_depth_only_and_rgb_only(make_frame_dir):
    d = load_frame(make_frame_dir("d", rgb=False).path)
    assert d.has_depth and not d.has_rgb and d.rgb is None
    assert d.xyz().shape == (24, 32, 3)
    r = load_frame(make_frame_dir("r", depth=False).path)
    assert r.has_rgb and not r.has_depth
    assert not r.valid_depth().any() and r.valid_depth().shape == (24, 32)
    with pytest.raises(InputError, match="no depth"):
        r.xyz()


def test_check_depth_false_skips_plausibility(make_frame_dir):
    ff = make_frame_dir(depth_scale=1.0)
    f = load_frame(ff.path, check_depth=False)
    assert np.nanmedian(f.depth_m) > 100


def test_bad_frame_raises_the_right_error(bad_frame, request):
    bad_frame.xfail_if_known_bug(request)
    with pytest.raises(CellsightError) as ei:
        load_frame(bad_frame.path)
    assert type(ei.value) is bad_frame.exc, f"{type(ei.value).__name__}: {ei.value}"
    msg = str(ei.value)
    assert bad_frame.fragment in msg and "\n" not in msg


def test_implausible_scale_message_is_actionable(make_frame_dir):
    ff = make_frame_dir(depth_scale=1e-6)
    with pytest.raises(InputError) as ei:
        load_frame(ff.path)
    med = float(np.median(ff.depth_raw[ff.depth_raw > 0]))
    assert f"median depth {med * 1e-6:.4g} m with depth_scale 1e-06" in str(ei.value)
    assert f"would give {med * 0.001:.3g} m" in str(ei.value)


@pytest.mark.parametrize("raw, best", [(800, 0.001), (2500, 0.0005), (9000, 0.0001), (3, 0.01), (1e9, None)])
def test_suggest_scale_picks_the_one_nearest_one_metre(raw, best):
    assert _suggest_scale(raw) == best


def test_depth_to_u16():
    d = np.array([[np.nan, 0.0, -1.0], [0.0004, 0.0006, 65.535]], np.float32)
    np.testing.assert_array_equal(depth_to_u16(d, 0.001), [[0, 0, 0], [0, 1, 65535]])
    with pytest.raises(InputError, match="does not fit 16 bits"):
        depth_to_u16(np.array([[70.0]]), 0.001)


def test_rgbdframe_validation():
    with pytest.raises(InputError, match="neither rgb nor depth"):
        RGBDFrame(K)
    with pytest.raises(InputError, match="uint8"):
        RGBDFrame(K, rgb=np.zeros((24, 32, 3), np.float32))
    with pytest.raises(InputError, match="2-D float"):
        RGBDFrame(K, depth_m=np.zeros((24, 32), np.uint16))
    with pytest.raises(InputError, match="depth is 31x24 but the camera is 32x24"):
        RGBDFrame(K, depth_m=np.zeros((24, 31), np.float32))
    with pytest.raises(ConfigError, match="depth_scale"):
        RGBDFrame(K, rgb=np.zeros((24, 32, 3), np.uint8), depth_scale=0.0)
    with pytest.raises(InputError, match="T_world_camera"):
        RGBDFrame(K, rgb=np.zeros((24, 32, 3), np.uint8), T_world_camera=np.zeros((4, 4)))


def test_npz_with_separate_fields_and_depth_m(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 1.0, K.shape)
    d[0, :5] = 0.0
    np.savez(tmp_path / "a.npz", depth_m=d, K=K.matrix, depth_scale=0.001)
    f = load_frame(tmp_path / "a.npz")
    assert f.intrinsics == K
    assert np.isnan(f.depth_m[0, :5]).all()
    np.testing.assert_allclose(f.depth_m[1:], d[1:], rtol=1e-6)
    np.savez(tmp_path / "b.npz", depth=np.full(K.shape, 7, np.uint8), K=K.matrix)
    with pytest.raises(InputError, match="8-bit"):
        load_frame(tmp_path / "b.npz")


def test_npz_depth_m_non_finite_is_no_measurement(tmp_path):
    d = np.full(K.shape, 0.8)
    d[0, 0], d[0, 1], d[0, 2] = np.inf, 1e300, -np.inf  # 1e300 overflows float32 to inf
    np.savez(tmp_path / "a.npz", depth_m=d, K=K.matrix)
    f = load_frame(tmp_path / "a.npz")
    assert np.isnan(f.depth_m[0, :3]).all() and np.isfinite(f.depth_m[1:]).all()
    assert f.depth_m.dtype == np.float32


@pytest.mark.parametrize("arrays, message", [
    ({"K": np.eye(2), "depth_m": np.ones((24, 32))}, r"K must be a 3x3 matrix \(9 values\)"),
    ({"K": np.diag([30.0, 30.0, 2.0]), "depth_m": np.ones((24, 32))}, "K must be a pinhole matrix"),
    ({"K": np.eye(3) * 30, "depth_m": np.ones((24, 32), np.int16)}, "depth_m must be float metres"),
    ({"width": np.arange(3), "height": 24, "fx": 30.0, "fy": 30.0, "cx": 1.0, "cy": 1.0, "depth_m": np.ones((24, 32))},
     r"width must be a single value, got an array of shape \(3,\)"),
])
def test_npz_fields_are_checked_with_the_file_named(tmp_path, arrays, message):
    np.savez(tmp_path / "b.npz", **arrays)
    with pytest.raises(InputError, match=f"b.npz: {message}"):
        load_frame(tmp_path / "b.npz")
