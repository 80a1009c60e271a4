"""Models of the depalletizing cell's hardware: magnetic gripper, transfer platform, conveyor, robot cycle time.

Assumed figures (ours, documented so the benchmark can be reproduced and changed):

- Gripper: the paper's flexible magnetic gripper holds a shaft when the magnet lands within 10 mm of the grasp point
  (the issue's threshold); on a shaft covered by a neighbour it drags the neighbour: a failure, nothing moves.
- Transfer platform: the shaft is laid along the gripper's axis, pushed against the length stop at the gripper's
  +axis end; a photoelectric sensor at the stop sees the head (T flange) or the tail. The robot re-grasps at the
  centre, ``length / 2`` from the stop: exact for a known product length.
- Conveyor: shafts leave alternating head-to-tail relative to the previous one; the wrist turns 180 deg when the
  platform orientation disagrees.
- Robot (a 20 kg-class industrial arm carrying a 10-16 kg shaft): straight moves at 1.0 m/s, 2.0 m/s^2, 0.1 s
  settling; 0.15 m vertical approach and retreat at every pick/place; magnet on 0.3 s, off 0.2 s; 180 deg wrist turn
  0.8 s; platform sensor 0.1 s. Vision: 0.6 s capture (structured light) plus the measured planning time; it runs
  while the robot is away from the pallet (platform and conveyor legs), so only the excess adds to the cycle.
- Manual handling and the paper's robot: Table 5 of the paper (``TABLE5``), in the same units as ours.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cellsight.hw.motion import MotionModel

#: The paper's Table 5 (real cell): 160 camshafts per length (600 / 700 / 800 mm: our short / medium / long classes'
#: upper ends), manual handling 120 / 110 / 130 min, the robot 80 min, success 98 / 98 / 96 %.
TABLE5 = {"parts": 160, "manual_min": {"short": 120.0, "medium": 110.0, "long": 130.0}, "robot_min": 80.0,
          "success": {"short": 0.98, "medium": 0.98, "long": 0.96}}
#: Manual handling time per camshaft (s) by length class, from Table 5 (45.0 / 41.25 / 48.75 s).
MANUAL_S_PER_PART = {k: 60 * v / TABLE5["parts"] for k, v in TABLE5["manual_min"].items()}
#: The paper's robot time per camshaft (s): 80 min / 160 = 30 s.
PAPER_ROBOT_S_PER_PART = 60 * TABLE5["robot_min"] / TABLE5["parts"]


@dataclass(frozen=True)
class MagneticGripper:
    max_error_mm: float = 10.0

    def attempt(self, error_mm: float, covered: bool, on_part: bool) -> tuple[bool, str]:
        """(held, reason): reason is empty on success."""
        if not on_part:
            return False, "no camshaft under the magnet"
        if covered:
            return False, "camshaft covered by a neighbour: the magnet drags the neighbour"
        if not np.isfinite(error_mm) or error_mm > self.max_error_mm:
            return False, f"grasp error {error_mm:.1f} mm > {self.max_error_mm:.0f} mm: the magnet slips"
        return True, ""


@dataclass(frozen=True)
class TransferPlatform:
    """``place`` returns what the photoelectric sensor at the length stop sees: "head" or "tail"."""

    def place(self, head_dir_robot: np.ndarray, gripper_axis_robot: np.ndarray) -> str:
        return "head" if float(np.dot(head_dir_robot, gripper_axis_robot)) > 0 else "tail"

    def regrasp_offset_m(self, length_m: float, nominal_length_m: float | None) -> float:
        """Re-grasp distance from the centre: the stop-to-centre distance assumed minus the real one."""
        return 0.0 if nominal_length_m is None else abs(nominal_length_m - length_m) / 2


@dataclass
class Conveyor:
    """Alternates head-to-tail: ``place`` returns (head leading +1 / -1, wrist turned 180 deg?)."""

    last_head: int | None = None
    placed: list[int] = field(default_factory=list)

    def place(self, at_stop: str) -> tuple[int, bool]:
        want = 1 if self.last_head is None else -self.last_head
        natural = 1 if at_stop == "head" else -1
        self.last_head = want
        self.placed.append(want)
        return want, natural != want


@dataclass(frozen=True)
class CycleModel:
    """Robot cycle time (s) of one pick, from robot-frame positions (see the module docstring)."""

    motion: MotionModel = field(default_factory=lambda: MotionModel(v_max_m_s=1.0, accel_m_s2=2.0, settle_s=0.1))
    approach_m: float = 0.15
    magnet_on_s: float = 0.3
    magnet_off_s: float = 0.2
    wrist_turn_s: float = 0.8
    sensor_s: float = 0.1
    capture_s: float = 0.6
    platform_robot_m: tuple[float, float, float] = (0.0, 0.9, 0.5)
    conveyor_robot_m: tuple[float, float, float] = (0.0, -0.9, 0.5)

    def _dip(self, magnet_s: float) -> float:
        return 2 * self.motion.move_time(self.approach_m) + magnet_s

    def pick(self, grasp_robot_m: np.ndarray, plan_s: float, rotate: bool) -> dict[str, float]:
        """Successful pick: conveyor -> pallet -> platform -> (re-grasp) -> conveyor. Returns the legs and total."""
        mv = self.motion.move_time
        g = np.asarray(grasp_robot_m, float) + [0.0, 0.0, self.approach_m]
        plat, conv = np.asarray(self.platform_robot_m), np.asarray(self.conveyor_robot_m)
        legs = {
            "to_pallet": mv(float(np.linalg.norm(g - conv))) + self.motion.settle_s,
            "pick": self._dip(self.magnet_on_s),
            "to_platform": mv(float(np.linalg.norm(plat - g))),
            "platform": self._dip(self.magnet_off_s) + self.sensor_s + self._dip(self.magnet_on_s),
            "to_conveyor": mv(float(np.linalg.norm(conv - plat))) + (self.wrist_turn_s if rotate else 0.0),
            "place": self._dip(self.magnet_off_s),
        }
        away = legs["to_platform"] + legs["platform"] + legs["to_conveyor"] + legs["place"] + legs["to_pallet"]
        legs["vision_wait"] = max(0.0, self.capture_s + plan_s - away)
        legs["total"] = float(sum(legs.values()))
        return legs

    def failed_pick(self, grasp_robot_m: np.ndarray, plan_s: float) -> float:
        """A pick that did not hold: dip, retreat, re-capture and re-plan (robot waits above the pallet)."""
        return self._dip(self.magnet_on_s + self.magnet_off_s) + self.capture_s + plan_s
