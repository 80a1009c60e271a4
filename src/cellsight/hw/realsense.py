"""Intel RealSense adapter (optional extra ``realsense``: ``pip install 'cellsight[realsense]'`` = pyrealsense2).

Depth is aligned to the colour stream (``rs.align``) so both share the colour camera's intrinsics, which are read
from the device, as is the depth scale (D405: 0.0001 m per unit; depth.png keeps the raw units). The visual preset is
chosen by its name as the device reports it (D405: "Default", "High Accuracy", "High Density", ...). Mounted on an arm
(``arm`` + ``T_tcp_camera``), each frame carries ``T_world_camera`` from the arm's pose at capture time.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.frame import RGBDFrame
from cellsight.hw.base import Arm, HardwareError, MissingSDKError, camera_pose

#: Frames dropped after start so auto-exposure settles (librealsense examples use 5-30).
WARMUP_FRAMES = 15


def import_pyrealsense2() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise MissingSDKError("the RealSense camera needs pyrealsense2: pip install 'cellsight[realsense]'") from None
    return rs


class RealSenseCamera:
    """A RealSense D4xx (D405 by default settings) streaming aligned depth + RGB."""

    name = "realsense"

    def __init__(self, serial: str | None = None, width: int = 848, height: int = 480, fps: int = 30,
                 preset: str | None = "High Accuracy", arm: Arm | None = None, T_tcp_camera: np.ndarray | None = None,
                 T_world_base: np.ndarray | None = None, timeout_ms: int = 5000):
        rs = self.rs = import_pyrealsense2()
        self.arm, self.T_tcp_camera, self.T_world_base = arm, T_tcp_camera, T_world_base
        self.timeout_ms = timeout_ms
        self._pipe = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(str(serial))
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as e:
            raise HardwareError(f"RealSense: cannot start {width}x{height}@{fps} depth + colour ({e})") from None
        dev = profile.get_device()
        self.serial = _info(rs, dev, "serial_number")
        self.product = _info(rs, dev, "name")
        depth_sensor = dev.first_depth_sensor()
        self.depth_scale = float(depth_sensor.get_depth_scale())
        self.preset = set_preset(rs, depth_sensor, preset) if preset else None
        self._align = rs.align(rs.stream.color)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        coeffs = [float(c) for c in getattr(intr, "coeffs", [])]
        self.intrinsics = CameraIntrinsics(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy),
                                           float(intr.ppx), float(intr.ppy),
                                           coeffs if any(coeffs) else None)  # type: ignore[arg-type]
        for _ in range(WARMUP_FRAMES):
            self._pipe.wait_for_frames(self.timeout_ms)

    def capture(self) -> RGBDFrame:
        try:
            frames = self._pipe.wait_for_frames(self.timeout_ms)
        except RuntimeError as e:
            raise HardwareError(f"RealSense {self.serial}: no frames within {self.timeout_ms} ms ({e})") from None
        aligned = self._align.process(frames)
        d, c = aligned.get_depth_frame(), aligned.get_color_frame()
        if not d or not c:
            raise HardwareError(f"RealSense {self.serial}: frame set without depth or colour")
        raw = np.asanyarray(d.get_data()).astype(np.uint16, copy=True)
        rgb = np.ascontiguousarray(np.asanyarray(c.get_data()), dtype=np.uint8)
        depth = raw.astype(np.float32) * np.float32(self.depth_scale)
        depth[raw == 0] = np.nan
        meta = {"device": self.product, "serial": self.serial, "preset": self.preset,
                "timestamp_ms": float(frames.get_timestamp()), "aligned_to": "color"}
        return RGBDFrame(self.intrinsics, rgb, depth, camera_pose(self.arm, self.T_tcp_camera, self.T_world_base),
                         meta, self.depth_scale)

    def close(self) -> None:
        try:
            self._pipe.stop()
        except RuntimeError:
            pass


def _info(rs: Any, dev: Any, key: str) -> str | None:
    field = getattr(rs.camera_info, key)
    return str(dev.get_info(field)) if dev.supports(field) else None


def set_preset(rs: Any, sensor: Any, name: str) -> str:
    """Select the visual preset whose device description equals ``name`` (case-insensitive); returns it."""
    opt = rs.option.visual_preset
    if not sensor.supports(opt):
        raise HardwareError("RealSense: this device has no visual presets")
    r = sensor.get_option_range(opt)
    names = {}
    for v in range(int(r.min), int(r.max) + 1):
        names[str(sensor.get_option_value_description(opt, v))] = v
    for desc, v in names.items():
        if desc.lower() == name.lower():
            sensor.set_option(opt, v)
            return desc
    raise HardwareError(f"RealSense: no preset {name!r}; the device offers {', '.join(names)}")
