"""Intrinsics in other programs' formats: round trips, format detection, real-world files, errors."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import yaml

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import ConfigError, InputError
from cellsight.io.camera_info import (
    FORMATS,
    detect_format,
    intrinsics_from_dict,
    intrinsics_to_dict,
    load_intrinsics,
    save_intrinsics,
    to_open3d,
)

DIST = (0.11, -0.23, 0.0012, -0.0021, 0.045)
K = CameraIntrinsics(1280, 720, 912.5, 911.25, 641.3, 362.7, DIST)
K0 = CameraIntrinsics(640, 480, 600.0, 601.0, 319.5, 239.5)


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml"])
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("cam", [K, K0], ids=["distorted", "undistorted"])
def test_round_trip_every_format(tmp_path, fmt, suffix, cam):
    p = save_intrinsics(cam, tmp_path / f"cam{suffix}", fmt)
    text = p.read_text()
    d = yaml.safe_load(text) if suffix != ".json" else json.loads(text)
    assert detect_format(d) == fmt
    expected = cam if fmt != "open3d" else CameraIntrinsics(*[getattr(cam, f) for f in ("width", "height", "fx",
                                                                                            "fy", "cx", "cy")])
    assert load_intrinsics(p) == expected
    assert load_intrinsics(p, fmt) == expected


def test_open3d_matrix_is_column_major():
    m = to_open3d(K)["intrinsic_matrix"]
    assert m == [K.fx, 0.0, 0.0, 0.0, K.fy, 0.0, K.cx, K.cy, 1.0]
    assert m[2] == 0.0 and m[6] == K.cx and m[7] == K.cy


def test_file_written_by_open3d(tmp_path):
    intr = o3d.camera.PinholeCameraIntrinsic(640, 480, 600.0, 601.0, 319.5, 239.5)
    o3d.io.write_pinhole_camera_intrinsic(str(tmp_path / "o3d.json"), intr)
    assert load_intrinsics(tmp_path / "o3d.json") == K0
    np.testing.assert_allclose(intr.intrinsic_matrix, K0.matrix)


def test_camera_calibration_parsers_yaml(tmp_path):
    (tmp_path / "cal.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [600.0, 0.0, 319.5, 0.0, 601.0, 239.5, 0.0, 0.0, 1.0]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.11, -0.23, 0.0012, -0.0021, 0.045]\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
    )
    c = load_intrinsics(tmp_path / "cal.yaml")
    assert c == CameraIntrinsics(640, 480, 600.0, 601.0, 319.5, 239.5, DIST)


def test_ros_message_dumps_and_realsense():
    base = {"height": 480, "width": 640, "distortion_model": "plumb_bob"}
    k = [600.0, 0, 319.5, 0, 601.0, 239.5, 0, 0, 1]
    assert intrinsics_from_dict({**base, "K": k, "D": [0.0] * 5}) == K0  # all-zero distortion means none
    assert intrinsics_from_dict({**base, "k": k, "d": list(DIST)}).distortion == DIST
    rs = {"width": 640, "height": 480, "ppx": 319.5, "ppy": 239.5, "fx": 600.0, "fy": 601.0,
          "model": "none", "coeffs": [0, 0, 0, 0, 0]}
    assert intrinsics_from_dict(rs) == K0
    assert intrinsics_to_dict(K, "realsense")["model"] == "brown_conrady"
    assert intrinsics_to_dict(K0, "ros1_msg")["P"] == [600.0, 0, 319.5, 0, 0, 601.0, 239.5, 0, 0, 0, 1, 0]


@pytest.mark.parametrize("d, message", [
    ({"width": 640}, "unrecognised intrinsics format"),
    ({"width": 640, "height": 480, "K": [1, 2, 3]}, "invalid ros1_msg intrinsics"),
    ({"image_width": 640, "camera_matrix": {"rows": 3}}, "invalid ros intrinsics"),
    ({"width": 640, "height": 480, "intrinsic_matrix": [0.0] * 9}, "focal lengths must be positive"),
    ({"width": 640, "ppx": 1, "fx": 1, "fy": 1, "ppy": 1}, "invalid realsense intrinsics"),
])
def test_invalid_dicts_raise_config_error(d, message):
    with pytest.raises(ConfigError, match=message):
        intrinsics_from_dict(d)


def test_unknown_format_name():
    with pytest.raises(ConfigError, match="unknown intrinsics format 'kalibr'"):
        intrinsics_from_dict(K.to_dict(), "kalibr")
    with pytest.raises(ConfigError, match="choose one of camera_json"):
        intrinsics_to_dict(K, "kalibr")


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_intrinsics(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{oops")
    with pytest.raises(ConfigError, match="cannot parse"):
        load_intrinsics(tmp_path / "bad.json")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_intrinsics(tmp_path / "list.yaml")
    (tmp_path / "nan.json").write_text(json.dumps({**K0.to_dict(), "fx": float("nan")}))
    with pytest.raises(ConfigError, match=r"nan\.json: .*fx must be finite"):
        load_intrinsics(tmp_path / "nan.json")


def test_load_non_utf8_file(tmp_path):
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ConfigError):
        load_intrinsics(tmp_path / "bin.json")


@pytest.mark.parametrize("field, value", [("width", 640.7), ("width", True), ("height", "480"), ("fx", True),
                                          ("ppx", float("nan")), ("fy", "601"), ("coeffs", [0, "x", 0, 0, 0]),
                                          ("coeffs", 5)])
def test_realsense_numbers_are_read_strictly(field, value, tmp_path):
    """``width: 640.7`` used to become 640 and ``true`` 1; now each is refused, naming the file and the field."""
    rs = {"width": 640, "height": 480, "ppx": 319.5, "ppy": 239.5, "fx": 600.0, "fy": 601.0, "model": "none",
          "coeffs": [0, 0, 0, 0, 0], field: value}
    p = tmp_path / "rs.json"
    p.write_text(json.dumps(rs))
    with pytest.raises(ConfigError, match=f"rs.json: .*{field}"):
        load_intrinsics(p)
    assert load_intrinsics_ok(tmp_path) == K0


def load_intrinsics_ok(tmp_path):
    rs = {"width": 640.0, "height": 480, "ppx": 319.5, "ppy": 239.5, "fx": 600, "fy": 601.0, "coeffs": [0] * 5}
    (tmp_path / "ok.json").write_text(json.dumps(rs))
    return load_intrinsics(tmp_path / "ok.json")
