"""UFACTORY xArm / Lite 6 adapter (optional extra ``xarm``: ``pip install 'cellsight[xarm]'`` = xarm-python-sdk).

Uses ``xarm.wrapper.XArmAPI`` in position mode (mode 0, state 0): ``set_position(x, y, z, roll, pitch, yaw,
speed=mm/s, mvacc=mm/s^2, is_radian=False, wait=True)`` for straight Cartesian moves, ``get_position``,
the Lite 6 gripper (``open_lite6_gripper`` / ``close_lite6_gripper``) or the xArm Gripper
(``set_gripper_position``). Every SDK call's return code is checked: a non-zero code stops the arm (``set_state(4)``)
and raises HardwareError with the controller's error and warning codes. Speeds are capped at ``max_speed_mm_s`` and
moves below ``z_min_mm`` (base frame) are refused before anything is sent.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cellsight.hw.base import (
    HardwareError,
    MissingSDKError,
    RackPlacement,
    Slot,
    distance_m,
    pose_from_xyzrpy,
    xyzrpy_from_pose,
)
from cellsight.hw.motion import MotionModel


def import_xarm_api() -> Any:
    try:
        from xarm.wrapper import XArmAPI
    except ImportError:
        raise MissingSDKError("the xArm adapter needs the UFACTORY SDK: pip install 'cellsight[xarm]' "
                              "(xarm-python-sdk)") from None
    return XArmAPI


class XArm:
    """An xArm / Lite 6 serving one rack (``placement``)."""

    name = "xarm"

    def __init__(self, ip: str, placement: RackPlacement, speed_mm_s: float = 100.0, accel_mm_s2: float = 500.0,
                 max_speed_mm_s: float = 250.0, z_min_mm: float = 10.0, gripper: str = "lite6",
                 gripper_open: float = 850, gripper_closed: float = 300, gripper_s: float = 0.8):
        if gripper not in ("lite6", "xarm"):
            raise HardwareError(f"unknown gripper {gripper!r}; use lite6 or xarm")
        XArmAPI = import_xarm_api()
        self.placement = placement
        self.speed_mm_s = min(speed_mm_s, max_speed_mm_s)
        self.max_speed_mm_s, self.accel_mm_s2, self.z_min_mm = max_speed_mm_s, accel_mm_s2, z_min_mm
        self.gripper, self.gripper_open, self.gripper_closed, self.gripper_s = (gripper, gripper_open,
                                                                                gripper_closed, gripper_s)
        self.model = MotionModel(v_max_m_s=self.speed_mm_s / 1000, accel_m_s2=accel_mm_s2 / 1000)
        try:
            self.api = XArmAPI(ip, is_radian=False)
        except Exception as e:
            raise HardwareError(f"xArm at {ip}: cannot connect ({e.__class__.__name__}: {e})") from None
        if not getattr(self.api, "connected", True):
            raise HardwareError(f"xArm at {ip}: not connected (check the cable, the IP and the controller)")
        self._held: bool | None = None
        self._code("clean_error", self.api.clean_error())
        self._code("clean_warn", self.api.clean_warn())
        self._code("motion_enable", self.api.motion_enable(enable=True))
        self._code("set_mode", self.api.set_mode(0))
        self._code("set_state", self.api.set_state(state=0))
        if gripper == "xarm":
            self._code("set_gripper_enable", self.api.set_gripper_enable(True))

    def _code(self, what: str, ret: Any) -> Any:
        code = ret[0] if isinstance(ret, tuple) else ret
        if code not in (0, None):
            err, warn = getattr(self.api, "error_code", "?"), getattr(self.api, "warn_code", "?")
            self.stop()
            raise HardwareError(f"xArm {what} returned code {code} (controller error {err}, warning {warn})")
        return ret[1] if isinstance(ret, tuple) and len(ret) > 1 else None

    def pose(self) -> np.ndarray:
        p = self._code("get_position", self.api.get_position(is_radian=False))
        return pose_from_xyzrpy(p[:3], p[3:6])

    def motion_time(self, T_base_tcp: np.ndarray) -> float:
        return self.model.move_time(distance_m(self.pose(), T_base_tcp)) + self.model.settle_s

    def move_to(self, T_base_tcp: np.ndarray, speed_m_s: float | None = None) -> float:
        xyz, rpy = xyzrpy_from_pose(T_base_tcp)
        if xyz[2] < self.z_min_mm:
            raise HardwareError(f"xArm move to z = {xyz[2]:.1f} mm refused: below z_min_mm {self.z_min_mm}")
        speed = self.speed_mm_s if speed_m_s is None else min(1000 * speed_m_s, self.max_speed_mm_s)
        t0 = time.monotonic()
        self._code("set_position", self.api.set_position(
            x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]), roll=float(rpy[0]), pitch=float(rpy[1]),
            yaw=float(rpy[2]), speed=float(speed), mvacc=float(self.accel_mm_s2), is_radian=False, wait=True))
        return time.monotonic() - t0

    def _grip(self, close: bool) -> None:
        if self.gripper == "lite6":
            self._code("close_lite6_gripper" if close else "open_lite6_gripper",
                       self.api.close_lite6_gripper() if close else self.api.open_lite6_gripper())
            time.sleep(self.gripper_s)  # the Lite 6 gripper reports no completion
        else:
            pos = self.gripper_closed if close else self.gripper_open
            self._code("set_gripper_position", self.api.set_gripper_position(pos, wait=True))
        self._held = close

    def _visit(self, slot: Slot, close: bool) -> float:
        t0 = time.monotonic()
        approach, grasp = self.placement.pick_waypoints(slot)
        if close:
            self._grip(False)
        self.move_to(approach)
        self.move_to(grasp)
        self._grip(close)
        self.move_to(approach)
        return time.monotonic() - t0

    def pick(self, slot: Slot) -> float:
        return self._visit(slot, True)

    def place(self, slot: Slot) -> float:
        return self._visit(slot, False)

    def holding(self) -> bool | None:
        """The xArm Gripper reports its opening (closed on a tube: between closed and open); the Lite 6 gripper
        cannot tell, so only this session's last command is known (None after a restart)."""
        if self.gripper == "xarm":
            ret = self.api.get_gripper_position()
            if isinstance(ret, tuple) and ret[0] == 0 and ret[1] is not None:
                return bool(float(ret[1]) < self.gripper_open - 50)
            return None
        return self._held

    def stop(self) -> None:
        """Halt motion (state 4 = stop), keeping power and the gripper as they are. Never raises."""
        try:
            self.api.set_state(state=4)
        except Exception:  # noqa: BLE001 - a stop must not raise while handling another error
            pass

    def close(self) -> None:
        try:
            self.api.disconnect()
        except Exception:  # noqa: BLE001
            pass
