"""Opening a cell's camera and arm by name (``sim`` / ``realsense``, ``sim`` / ``xarm``), from ``cell.yaml`` for
hardware (see docs/hardware.md)::

    xarm: {ip: 192.168.1.185, speed_mm_s: 100, accel_mm_s2: 500, gripper: lite6, z_min_mm: 10}
    realsense: {serial: null, width: 848, height: 480, fps: 30, preset: High Accuracy}
    handeye: T.json                          # T_gripper_camera from `cellsight calibrate handeye`
    rack_pose_mm_deg: [300, 0, 0, 0, 0, 0]   # T_base_rack: x, y, z (mm), roll, pitch, yaw (deg)
    capture_pose_mm_deg: [300, -60, 330, 180, 0, 0]   # TCP pose for each capture
    grasp_above_top_mm: 45
    approach_above_top_mm: 150
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cellsight.core.errors import ConfigError, InputError, UsageError, read_float, read_floats
from cellsight.core.files import check_yaml_nesting
from cellsight.core.rack import RackModel
from cellsight.hw.base import Arm, Camera, RackPlacement, load_gripper_camera, pose_from_xyzrpy
from cellsight.hw.state import RackState

#: Poses and heights in cell.yaml are within a robot's reach: 10 m catches metres-for-mm mix-ups and garbage.
MAX_POSE_MM = 10_000.0
CAMERAS = ("sim", "realsense")
ARMS = ("sim", "xarm")


@dataclass
class CellConfig:
    raw: dict[str, Any] = field(default_factory=dict)
    source: str = "cell.yaml"

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str] | None) -> CellConfig:
        if path is None:
            return cls()
        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: no such cell file")
        try:
            text = p.read_text(encoding="utf-8-sig")
            check_yaml_nesting(text, str(p))
            d = yaml.safe_load(text) or {}
        except (yaml.YAMLError, UnicodeDecodeError, RecursionError) as e:
            raise ConfigError(f"{p}: invalid YAML ({e.__class__.__name__})") from None
        if not isinstance(d, dict):
            raise ConfigError(f"{p}: expected a mapping")
        if isinstance(d.get("handeye"), str) and not Path(d["handeye"]).is_absolute():
            d["handeye"] = str(p.parent / d["handeye"])
        return cls(d, str(p))

    def section(self, name: str) -> dict[str, Any]:
        s = self.raw.get(name)
        if not isinstance(s, dict):
            raise ConfigError(f"{self.source}: needs a '{name}:' section (see docs/hardware.md)")
        return s

    def pose(self, key: str) -> np.ndarray:
        v = self.raw.get(key)
        if not isinstance(v, list) or len(v) != 6:
            raise ConfigError(f"{self.source}: {key} must be [x, y, z, roll, pitch, yaw] in mm and degrees")
        xyz = read_floats(v[:3], key, self.source, lo=-MAX_POSE_MM, hi=MAX_POSE_MM, unit=" mm")
        rpy = read_floats(v[3:], key, self.source, lo=-360.0, hi=360.0, unit=" deg")
        return pose_from_xyzrpy(list(xyz), list(rpy))

    def placement(self, rack: RackModel) -> RackPlacement:
        heights = (read_float(self.raw.get(k, default), k, self.source, 0.0, MAX_POSE_MM, " mm") / 1000
                   for k, default in (("grasp_above_top_mm", 45), ("approach_above_top_mm", 150)))
        return RackPlacement(rack, self.pose("rack_pose_mm_deg"), *heights)


@dataclass
class Cell:
    camera: Camera
    arm: Arm
    capture_pose: np.ndarray | None
    world: Any = None  # the SimRackWorld in simulation

    def close(self) -> None:
        self.camera.close()
        self.arm.close()


def open_cell(camera: str, arm: str, rack: RackModel, initial: RackState, cell: CellConfig, seed: int = 0,
              setting: str = "train", moves: list[tuple[Any, Any]] | None = None, picked: Any = None,
              depth_only: bool = False) -> Cell:
    """Camera + arm for the collection loop. In simulation the world starts from ``initial`` and replays the
    completed ``moves`` (and a tube ``picked`` into the gripper) so a resumed run sees the cell as it was."""
    if camera not in CAMERAS:
        raise UsageError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)}")
    if arm not in ARMS:
        raise UsageError(f"unknown arm {arm!r}; choose one of {', '.join(ARMS)}")
    if (camera == "sim") != (arm == "sim"):
        raise UsageError("the simulated camera only sees the simulated arm's moves: use --camera sim --arm sim, "
                         "or real devices for both")
    if camera == "sim":
        from dataclasses import replace

        from cellsight.hw.sim import SimArm, SimCamera, SimRackWorld, get_setting

        st = get_setting(setting)
        world = SimRackWorld(rack, initial, seed, replace(st, rgb=not depth_only))
        for src, dst in moves or []:
            world.put(tuple(dst), world.remove(tuple(src)))
        held = world.remove(tuple(picked)) if picked is not None else None
        sim_arm = SimArm(world, holding=held)
        cam = SimCamera(world, sim_arm)
        return Cell(cam, sim_arm, cam.capture_pose(), world)
    from cellsight.hw.realsense import RealSenseCamera
    from cellsight.hw.xarm import XArm

    xa = cell.section("xarm")
    if "ip" not in xa:
        raise ConfigError(f"{cell.source}: xarm.ip is required")
    real_arm = XArm(str(xa["ip"]), cell.placement(rack), float(xa.get("speed_mm_s", 100)),
                    float(xa.get("accel_mm_s2", 500)), float(xa.get("max_speed_mm_s", 250)),
                    float(xa.get("z_min_mm", 10)), str(xa.get("gripper", "lite6")))
    try:
        rs = cell.raw.get("realsense") or {}
        T_tc = load_gripper_camera(cell.raw["handeye"]) if cell.raw.get("handeye") else None
        if T_tc is None:
            raise ConfigError(f"{cell.source}: handeye (T.json with T_gripper_camera) is required for the in-hand "
                              f"camera")
        cam = RealSenseCamera(rs.get("serial"), int(rs.get("width", 848)), int(rs.get("height", 480)),
                              int(rs.get("fps", 30)), rs.get("preset", "High Accuracy"), real_arm, T_tc)
    except BaseException:
        real_arm.close()
        raise
    return Cell(cam, real_arm, cell.pose("capture_pose_mm_deg"))
