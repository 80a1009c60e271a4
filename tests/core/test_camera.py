"""CameraIntrinsics: matrix, constructors, scaling under the pixel-centre convention, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.core.camera import FOCAL_RANGE_PX, MAX_IMAGE_SIDE, MAX_PRINCIPAL_POINT_PX, CameraIntrinsics
from cellsight.core.errors import ConfigError
from cellsight.core.geometry import project_points

K = CameraIntrinsics(640, 480, 600.0, 610.0, 319.5, 239.5, (0.1, -0.2, 0.001, 0.002, 0.05))


def test_matrix_and_shape():
    np.testing.assert_array_equal(K.matrix, [[600, 0, 319.5], [0, 610, 239.5], [0, 0, 1]])
    assert K.matrix.dtype == np.float64 and K.shape == (480, 640)


def test_from_matrix_and_dict_round_trip():
    assert CameraIntrinsics.from_matrix(K.matrix.tolist(), 640, 480, K.distortion) == K
    assert CameraIntrinsics.from_matrix(K.matrix, 640, 480, []).distortion is None
    assert CameraIntrinsics.from_dict(K.to_dict()) == K
    d = CameraIntrinsics(4, 3, 1.0, 1.0, 1.5, 1.0).to_dict()
    assert "distortion" not in d and set(d) == {"width", "height", "fx", "fy", "cx", "cy"}


@pytest.mark.parametrize("hfov", [30.0, 69.4, 90.0, 120.0])
def test_from_fov(hfov):
    c = CameraIntrinsics.from_fov(640, 480, hfov)
    assert c.fx == c.fy == pytest.approx(320 / math.tan(math.radians(hfov / 2)))
    assert (c.cx, c.cy) == (319.5, 239.5)
    assert math.degrees(2 * math.atan2(320, c.fx)) == pytest.approx(hfov)


@pytest.mark.parametrize("factor", [0.5, 2.0, 0.25, 1 / 3, 1.0])
def test_scaled_keeps_pixel_centre_mapping(factor):
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(0.5, 3.0, 50)])
    S = K.scaled(factor)
    assert (S.width, S.height) == (round(640 * factor), round(480 * factor))
    sx, sy = S.width / K.width, S.height / K.height
    uv, _ = project_points(P, K)
    uv_s, _ = project_points(P, S)
    # A point seen at pixel u lands at (u + 0.5) * s - 0.5 in the resized image (pixel edges scale, not centres).
    np.testing.assert_allclose(uv_s[:, 0], (uv[:, 0] + 0.5) * sx - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv_s[:, 1], (uv[:, 1] + 0.5) * sy - 0.5, atol=1e-9)
    # The image corners (pixel edges) map to the resized image's corners.
    assert (S.cx + 0.5) / S.width == pytest.approx((K.cx + 0.5) / K.width)
    assert S.distortion == K.distortion


def test_scaled_identity():
    assert K.scaled(1.0) == K


BAD = [
    ({"width": 0}, "width must be a positive integer"),
    ({"height": -4}, "height must be a positive integer"),
    ({"width": 640.0}, "width must be a positive integer"),
    ({"width": MAX_IMAGE_SIDE + 1}, "exceeds the limit"),
    ({"fx": 0.0}, "focal lengths must be positive"),
    ({"fy": -600.0}, "focal lengths must be positive"),
    ({"fx": float("nan")}, "fx must be finite"),
    ({"cx": float("inf")}, "cx must be finite"),
    ({"cy": float("-inf")}, "cy must be finite"),
    ({"distortion": (0.1, 0.2, 0.3)}, "distortion must have 4, 5, 8, 12 or 14"),
    ({"distortion": (0.1, float("nan"), 0, 0, 0)}, "distortion coefficients must be finite"),
    ({"distortion": (1e300, 0, 0, 0, 0)}, "distortion coefficients must be within"),
    ({"width": True}, "width must be a positive integer"),
    ({"fx": "600"}, "fx must be a number"),
    ({"fx": 1e300}, "fx 1e\\+300 px is outside the plausible"),
    ({"fy": 1e-300}, "fy 1e-300 px is outside the plausible"),
    ({"cx": -1e300}, "cx -1e\\+300 px is further than"),
]


@pytest.mark.parametrize("override, message", BAD, ids=[m for _, m in BAD])
def test_invalid_intrinsics_raise_config_error(override, message):
    kw = {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5, **override}
    with pytest.raises(ConfigError, match=message):
        CameraIntrinsics(**kw)


def test_focal_and_principal_point_bounds_are_inclusive():
    lo, hi = FOCAL_RANGE_PX
    assert CameraIntrinsics(64, 48, lo, hi, -MAX_PRINCIPAL_POINT_PX, MAX_PRINCIPAL_POINT_PX).fx == lo


@pytest.mark.parametrize("field, value, message", [
    ("width", float("inf"), "width must be an integer, got inf"),
    ("width", 640.5, "width must be an integer, got 640.5"),
    ("width", "640", "width must be an integer, got '640'"),
    ("height", False, "height must be an integer, got False"),
    ("fx", float("nan"), "fx must be finite, got nan"),
    ("cy", True, "cy must be a number, got True"),
    ("distortion", "0 0 0 0", "distortion must be a list of numbers"),
])
def test_from_dict_is_strict_and_names_the_field(field, value, message):
    d = {"width": 640, "height": 480, "fx": 600, "fy": 600, "cx": 319.5, "cy": 239.5, field: value}
    with pytest.raises(ConfigError, match="^cam.json: " + message.replace("(", r"\(")):
        CameraIntrinsics.from_dict(d, source="cam.json")


def test_from_dict_accepts_integral_floats_for_sizes():
    K = CameraIntrinsics.from_dict({"width": 640.0, "height": 480, "fx": 600, "fy": 600, "cx": 319.5, "cy": 239.5})
    assert (K.width, K.height) == (640, 480) and isinstance(K.width, int)


def test_max_side_is_accepted():
    assert CameraIntrinsics(MAX_IMAGE_SIDE, 1, 1.0, 1.0, 0.0, 0.0).width == MAX_IMAGE_SIDE


@pytest.mark.parametrize("d, message", [
    ({"width": 640, "height": 480, "fx": 600}, r"src\.json: missing field\(s\) fy, cx, cy"),
    ({"width": 640, "height": 480, "fx": "six hundred", "fy": 1, "cx": 1, "cy": 1}, "src.json: fx must be a number"),
    ({"width": None, "height": 480, "fx": 1, "fy": 1, "cx": 1, "cy": 1}, "src.json: width must be an integer"),
    ({"width": 640, "height": 480, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "distortion": [1, "x", 0, 0]},
     r"distortion\[1\] must be a number"),
    ({"width": 640, "height": 480, "fx": -1, "fy": 1, "cx": 1, "cy": 1}, "focal lengths must be positive"),
])
def test_from_dict_errors(d, message):
    with pytest.raises(ConfigError, match=message):
        CameraIntrinsics.from_dict(d, source="src.json")
