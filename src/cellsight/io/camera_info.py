"""Intrinsics in other programs' formats: ROS CameraInfo YAML (ROS 1 / ROS 2 / camera_calibration_parsers),
Open3D PinholeCameraIntrinsic JSON and RealSense intrinsics JSON. ``load_intrinsics`` detects the format."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import ConfigError, InputError, read_float, read_floats, read_int
from cellsight.core.files import check_yaml_nesting

FORMATS = ("camera_json", "ros", "ros1_msg", "ros2_msg", "open3d", "realsense")


def _dist(coeffs: Any) -> tuple[float, ...] | None:
    if coeffs is None:
        return None
    c = [float(x) for x in coeffs]
    return None if not c or not any(c) else tuple(c)


def from_ros_camera_info(d: dict[str, Any]) -> CameraIntrinsics:
    """camera_calibration_parsers YAML (``image_width``, ``camera_matrix: {data}``) or a CameraInfo message
    dump with ROS 1 (``K``, ``D``) or ROS 2 (``k``, ``d``) field names."""
    if "camera_matrix" in d:
        K = d["camera_matrix"]["data"] if isinstance(d["camera_matrix"], dict) else d["camera_matrix"]
        dist = d.get("distortion_coefficients", {})
        dist = dist.get("data") if isinstance(dist, dict) else dist
        return CameraIntrinsics.from_matrix(K, d["image_width"], d["image_height"], _dist(dist))
    for kkey, dkey in (("K", "D"), ("k", "d")):
        if kkey in d:
            return CameraIntrinsics.from_matrix(d[kkey], d["width"], d["height"], _dist(d.get(dkey)))
    raise ConfigError("not a ROS CameraInfo: expected camera_matrix, K or k")


def to_ros_camera_info(K: CameraIntrinsics, flavour: str = "ros", name: str = "camera") -> dict[str, Any]:
    """``flavour``: 'ros' (camera_calibration_parsers YAML), 'ros1_msg' (K/D/R/P) or 'ros2_msg' (k/d/r/p)."""
    k = K.matrix.ravel().tolist()
    dist = list(K.distortion) if K.distortion else [0.0] * 5
    P = np.hstack([K.matrix, np.zeros((3, 1))]).ravel().tolist()
    R = np.eye(3).ravel().tolist()
    if flavour == "ros":
        return {
            "image_width": K.width,
            "image_height": K.height,
            "camera_name": name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": k},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": len(dist), "data": dist},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": R},
            "projection_matrix": {"rows": 3, "cols": 4, "data": P},
        }
    keys = ("K", "D", "R", "P") if flavour == "ros1_msg" else ("k", "d", "r", "p")
    return {"height": K.height, "width": K.width, "distortion_model": "plumb_bob", **dict(zip(keys, (k, dist, R, P)))}


def from_open3d(d: dict[str, Any]) -> CameraIntrinsics:
    """Open3D PinholeCameraIntrinsic JSON: ``intrinsic_matrix`` is the 3x3 K in column-major order."""
    K = np.asarray(d["intrinsic_matrix"], dtype=float).reshape(3, 3, order="F")
    return CameraIntrinsics.from_matrix(K, d["width"], d["height"])


def to_open3d(K: CameraIntrinsics) -> dict[str, Any]:
    return {"width": K.width, "height": K.height, "intrinsic_matrix": K.matrix.ravel(order="F").tolist()}


def from_realsense(d: dict[str, Any]) -> CameraIntrinsics:
    """pyrealsense2 ``rs.intrinsics`` as JSON: ``width, height, ppx, ppy, fx, fy, model, coeffs``. Numbers are read
    strictly (``width: 32.7`` or ``true`` is refused, not truncated to 32 or 1)."""
    src = "RealSense intrinsics"
    w, h = (read_int(d[k], k, src) for k in ("width", "height"))
    fx, fy, cx, cy = (read_float(d[k], k, src) for k in ("fx", "fy", "ppx", "ppy"))
    coeffs = d.get("coeffs")
    return CameraIntrinsics(w, h, fx, fy, cx, cy, _dist(None if coeffs is None else read_floats(coeffs, "coeffs", src)))


def to_realsense(K: CameraIntrinsics) -> dict[str, Any]:
    return {
        "width": K.width, "height": K.height, "ppx": K.cx, "ppy": K.cy, "fx": K.fx, "fy": K.fy,
        "model": "brown_conrady" if K.distortion else "none",
        "coeffs": list(K.distortion) if K.distortion else [0.0] * 5,
    }


def detect_format(d: dict[str, Any]) -> str:
    if "camera_matrix" in d:
        return "ros"
    if "K" in d:
        return "ros1_msg"
    if "k" in d:
        return "ros2_msg"
    if "intrinsic_matrix" in d:
        return "open3d"
    if "ppx" in d:
        return "realsense"
    if "fx" in d:
        return "camera_json"
    raise ConfigError("unrecognised intrinsics format (expected camera.json, ROS CameraInfo, Open3D or RealSense)")


def intrinsics_from_dict(d: dict[str, Any], fmt: str | None = None) -> CameraIntrinsics:
    fmt = fmt or detect_format(d)
    try:
        if fmt == "camera_json":
            return CameraIntrinsics.from_dict(d)
        if fmt in ("ros", "ros1_msg", "ros2_msg"):
            return from_ros_camera_info(d)
        if fmt == "open3d":
            return from_open3d(d)
        if fmt == "realsense":
            return from_realsense(d)
    except (KeyError, TypeError, ValueError, OverflowError) as e:  # OverflowError: int(inf), a huge integer
        raise ConfigError(f"invalid {fmt} intrinsics: {e.__class__.__name__} {e}") from None
    raise ConfigError(f"unknown intrinsics format {fmt!r}; choose one of {', '.join(FORMATS)}")


def intrinsics_to_dict(K: CameraIntrinsics, fmt: str) -> dict[str, Any]:
    if fmt == "camera_json":
        return K.to_dict()
    if fmt in ("ros", "ros1_msg", "ros2_msg"):
        return to_ros_camera_info(K, fmt)
    if fmt == "open3d":
        return to_open3d(K)
    if fmt == "realsense":
        return to_realsense(K)
    raise ConfigError(f"unknown intrinsics format {fmt!r}; choose one of {', '.join(FORMATS)}")


def load_intrinsics(path: str | os.PathLike[str], fmt: str | None = None) -> CameraIntrinsics:
    """Read intrinsics from a .json or .yaml/.yml file in any supported format (detected when ``fmt`` is None)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        text = p.read_text(encoding="utf-8-sig")
        if p.suffix.lower() in (".yaml", ".yml"):
            check_yaml_nesting(text, str(p))
            d = yaml.safe_load(text)
        else:
            d = json.loads(text)
    except (json.JSONDecodeError, yaml.YAMLError, UnicodeDecodeError, RecursionError) as e:
        raise ConfigError(f"{p}: cannot parse ({e.__class__.__name__})") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror})") from None
    if not isinstance(d, dict):
        raise ConfigError(f"{p}: expected a mapping of fields")
    try:
        return intrinsics_from_dict(d, fmt)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None


def save_intrinsics(K: CameraIntrinsics, path: str | os.PathLike[str], fmt: str = "camera_json") -> Path:
    """Write intrinsics; YAML for .yaml/.yml paths, JSON otherwise."""
    p = Path(path)
    d = intrinsics_to_dict(K, fmt)
    is_yaml = p.suffix.lower() in (".yaml", ".yml")
    p.write_text(yaml.safe_dump(d, sort_keys=False) if is_yaml else json.dumps(d, indent=1))
    return p


#: CameraInfo distortion models whose ``d`` is OpenCV's standard coefficient list (what camera.json holds).
OPENCV_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")


def from_camera_info_msg(width: Any, height: Any, k: Any, d: Any, distortion_model: str = "plumb_bob",
                         source: str = "CameraInfo") -> CameraIntrinsics:
    """Intrinsics from a CameraInfo message's fields (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d``, passed here by value):
    ``k`` the row-major 3x3 K, ``d`` the coefficients of ``distortion_model``. All-zero ``d`` means no distortion.
    ConfigError "<source>: ..." for a non-pinhole K (skew, projective last row), an uncalibrated camera (K all
    zero) or a distortion model other than plumb_bob / rational_polynomial with non-zero coefficients."""
    w, h = read_int(width, "width", source, 1), read_int(height, "height", source, 1)
    K = np.asarray(k, dtype=float).ravel()
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise ConfigError(f"{source}: k must be 9 finite numbers (the row-major 3x3 camera matrix)")
    if not K.any():
        raise ConfigError(f"{source}: k is all zero (the camera is not calibrated)")
    if K[1] != 0 or K[3] != 0 or not np.array_equal(K[6:], [0.0, 0.0, 1.0]):
        raise ConfigError(f"{source}: k must be a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1], got {K.tolist()}")
    dist = _dist(np.asarray(d, dtype=float).ravel().tolist() if d is not None else None)
    if dist is not None and distortion_model not in OPENCV_DISTORTION_MODELS:
        raise ConfigError(f"{source}: distortion model {distortion_model!r} is not supported "
                          f"(camera.json holds OpenCV's {' / '.join(OPENCV_DISTORTION_MODELS)} coefficients)")
    try:
        return CameraIntrinsics.from_matrix(K.reshape(3, 3), w, h, dist)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
