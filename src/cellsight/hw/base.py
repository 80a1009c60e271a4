"""The hardware interfaces: a ``Camera`` that delivers RGBDFrames and an ``Arm`` that moves a tool and tubes.

Frames: the arm works in its base frame (``T_base_tcp``, metres); the world frame of a cell is the robot base unless
the cell says otherwise (``T_world_base``). An arm-mounted camera reports ``T_world_camera = T_world_base @
T_base_tcp @ T_tcp_camera`` with the hand-eye transform of ``cellsight calibrate handeye`` (its
``T_gripper_camera``).

Every adapter raises ``HardwareError`` (exit code 4) for device failures, with one line a user can act on.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.core.errors import CellsightError, ConfigError, InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.rack import RackModel
from cellsight.core.transforms import check_transform, make_transform

Slot = tuple[int, int]


class HardwareError(CellsightError):
    """A camera or arm failed (connection, motion error, missing frames). The CLI exits with code 4."""

    exit_code = 4


class MissingSDKError(CellsightError):
    """An optional device SDK is not installed (a usage problem: install the extra)."""

    exit_code = 2


@runtime_checkable
class Camera(Protocol):
    """Anything that captures frames: ``capture()`` returns an RGBDFrame with intrinsics, depth in metres (NaN =
    no measurement), RGB when the device has colour, and ``T_world_camera`` when the camera's pose is known."""

    name: str

    def capture(self) -> RGBDFrame: ...

    def close(self) -> None: ...


@runtime_checkable
class Arm(Protocol):
    """A Cartesian arm with a gripper that serves one rack.

    ``pose()`` is ``T_base_tcp`` (4x4, metres). ``move_to`` moves in a straight line (within the adapter's speed
    limits) and returns the move's duration in seconds (simulated or measured); ``motion_time`` estimates it without
    moving. ``pick`` / ``place`` move a tube out of / into a rack slot (row, col) and return their duration.
    ``holding()`` is True / False where the gripper can tell, None where it cannot. ``stop()`` halts motion safely
    and must not raise."""

    name: str

    def pose(self) -> np.ndarray: ...

    def move_to(self, T_base_tcp: np.ndarray, speed_m_s: float | None = None) -> float: ...

    def motion_time(self, T_base_tcp: np.ndarray) -> float: ...

    def pick(self, slot: Slot) -> float: ...

    def place(self, slot: Slot) -> float: ...

    def holding(self) -> bool | None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class RackPlacement:
    """Where the rack stands in the arm's base frame and how the gripper approaches a slot.

    ``T_base_rack``: rack frame (core/rack.py: origin at the footprint centre on the table, z up) in the base frame.
    The tool points down (tool z = base -z, tool x = rack x). ``grasp_above_top_m``: TCP height above the rack's top
    plate when gripping (the tube's upper body); ``approach_above_top_m``: height of the straight-down approach.
    """

    rack: RackModel
    T_base_rack: np.ndarray
    grasp_above_top_m: float = 0.045
    approach_above_top_m: float = 0.15

    def slot_tcp(self, slot: Slot, above_top_m: float) -> np.ndarray:
        """T_base_tcp above slot (row, col) at ``above_top_m`` over the top plate, tool pointing down."""
        r, c = slot
        if not (0 <= r < self.rack.rows and 0 <= c < self.rack.cols):
            raise InputError(f"slot ({r}, {c}) is outside the {self.rack.rows}x{self.rack.cols} rack")
        xy = self.rack.slot_xy(r, c)
        T_rack_tcp = make_transform(np.diag([1.0, -1.0, -1.0]),
                                    [xy[0], xy[1], self.rack.top_height_mm / 1000 + above_top_m])
        return np.asarray(self.T_base_rack, float) @ T_rack_tcp

    def pick_waypoints(self, slot: Slot) -> tuple[np.ndarray, np.ndarray]:
        """(approach, grasp) poses over ``slot``; a pick or place is approach -> grasp -> gripper -> approach."""
        return self.slot_tcp(slot, self.approach_above_top_m), self.slot_tcp(slot, self.grasp_above_top_m)


def pose_from_xyzrpy(xyz_mm: list[float] | np.ndarray, rpy_deg: list[float] | np.ndarray) -> np.ndarray:
    """4x4 from position in mm and roll/pitch/yaw in degrees (R = Rz(yaw) Ry(pitch) Rx(roll), the xArm convention)."""
    R = Rotation.from_euler("xyz", np.radians(np.asarray(rpy_deg, float))).as_matrix()
    return make_transform(R, np.asarray(xyz_mm, float) / 1000.0)


def xyzrpy_from_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``pose_from_xyzrpy``: (xyz_mm (3,), rpy_deg (3,))."""
    T = np.asarray(T, float)
    return T[:3, 3] * 1000.0, np.degrees(Rotation.from_matrix(T[:3, :3]).as_euler("xyz"))


def load_gripper_camera(path: str | os.PathLike[str]) -> np.ndarray:
    """T_gripper_camera (eye-in-hand) from the T.json of ``cellsight calibrate handeye``."""
    from cellsight.core.files import read_json

    p = Path(path)
    d = read_json(p, "no such hand-eye file (write one with `cellsight calibrate handeye`)")
    if not isinstance(d, dict) or "T_gripper_camera" not in d:
        raise ConfigError(f"{p}: no T_gripper_camera field (expected an eye_in_hand result of "
                          f"`cellsight calibrate handeye`)")
    try:
        return check_transform(np.asarray(d["T_gripper_camera"], float), f"{p}: T_gripper_camera")
    except (TypeError, ValueError):
        raise ConfigError(f"{p}: T_gripper_camera must be a 4x4 matrix of numbers") from None


def camera_pose(arm: Arm | None, T_tcp_camera: np.ndarray | None, T_world_base: np.ndarray | None = None
                ) -> np.ndarray | None:
    """T_world_camera of an arm-mounted camera (None when the camera is not on an arm)."""
    if arm is None or T_tcp_camera is None:
        return None
    Tw = np.eye(4) if T_world_base is None else np.asarray(T_world_base, float)
    return Tw @ arm.pose() @ np.asarray(T_tcp_camera, float)


def distance_m(A: np.ndarray, B: np.ndarray) -> float:
    """Straight-line TCP distance between two poses (metres)."""
    return float(math.dist(np.asarray(A)[:3, 3], np.asarray(B)[:3, 3]))
