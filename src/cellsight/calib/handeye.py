"""Hand-eye calibration (AX = XB) through OpenCV, every method selectable, ``all`` picks the most consistent.

eye_in_hand: camera on the flange; solves X = T_gripper_camera from robot poses T_base_gripper_i and board poses
T_camera_board_i. Consistency check: the board's pose in the base, T_base_gripper_i X T_camera_board_i, must be the
same for every i; its spread (rotation deg, translation mm) is each method's residual.
eye_to_hand: fixed camera, board on the flange; solves X = T_base_camera; the board's pose in the gripper,
T_gripper_base_i X T_camera_board_i, must be constant.
Methods: tsai, park, horaud, andreff, daniilidis (cv2.calibrateHandEye) and, for eye_in_hand, shah and li
(cv2.calibrateRobotWorldHandEye, which also estimates the board pose).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.core.errors import InputError, UsageError
from cellsight.core.transforms import check_transform, from_xyz_quat, invert, make_transform, to_xyz_quat

HAND_EYE = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
MODES = ("eye_in_hand", "eye_to_hand")


@dataclass
class MethodResult:
    method: str
    T: np.ndarray | None
    rot_deg: float = math.nan
    trans_mm: float = math.nan
    status: str = "ok"

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"status": self.status}
        if self.T is not None:
            d.update(T=np.round(self.T, 9).tolist(), residual_rot_deg=round(self.rot_deg, 5),
                     residual_trans_mm=round(self.trans_mm, 4))
        return d


@dataclass
class HandEyeResult:
    mode: str
    method: str
    T: np.ndarray  # T_gripper_camera (eye_in_hand) or T_base_camera (eye_to_hand)
    methods: dict[str, MethodResult] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return "T_gripper_camera" if self.mode == "eye_in_hand" else "T_base_camera"

    def to_json(self) -> dict[str, Any]:
        best = self.methods[self.method]
        return {self.name: np.round(self.T, 9).tolist(), "mode": self.mode, "method": self.method,
                "residual_rot_deg": round(best.rot_deg, 5), "residual_trans_mm": round(best.trans_mm, 4),
                "methods": {k: v.to_json() for k, v in self.methods.items()},
                "failed": [k for k, v in self.methods.items() if v.status != "ok"]}

    def easy_handeye_yaml(self, base: str = "base_link", effector: str = "tool0", camera: str = "camera_link",
                          marker: str = "board") -> str:
        """The calibration file layout of easy_handeye (ROS), so ROS users can load the result."""
        xyz, q = to_xyz_quat(self.T)
        return (f"eye_on_hand: {'true' if self.mode == 'eye_in_hand' else 'false'}\n"
                f"robot_base_frame: {base}\nrobot_effector_frame: {effector}\n"
                f"tracking_base_frame: {camera}\ntracking_marker_frame: {marker}\n"
                "transformation:\n"
                f"  x: {xyz[0]:.9f}\n  y: {xyz[1]:.9f}\n  z: {xyz[2]:.9f}\n"
                f"  qx: {q[0]:.9f}\n  qy: {q[1]:.9f}\n  qz: {q[2]:.9f}\n  qw: {q[3]:.9f}\n")


def _split(Ts: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    return [T[:3, :3] for T in Ts], [T[:3, 3].reshape(3, 1) for T in Ts]


def board_chain(mode: str, X: np.ndarray, T_base_gripper: list[np.ndarray], T_cam_board: list[np.ndarray]
                ) -> list[np.ndarray]:
    """The board pose implied by each view (in the base for eye_in_hand, in the gripper for eye_to_hand)."""
    if mode == "eye_in_hand":
        return [A @ X @ B for A, B in zip(T_base_gripper, T_cam_board)]
    return [invert(A) @ X @ B for A, B in zip(T_base_gripper, T_cam_board)]


def view_residuals_mm(mode: str, X: np.ndarray, T_base_gripper: list[np.ndarray], T_cam_board: list[np.ndarray]
                      ) -> np.ndarray:
    """Per view: distance (mm) of its implied board origin from the mean over all views."""
    t = np.array([T[:3, 3] for T in board_chain(mode, X, T_base_gripper, T_cam_board)])
    return 1000 * np.linalg.norm(t - t.mean(0), axis=1)


def consistency(mode: str, X: np.ndarray, T_base_gripper: list[np.ndarray], T_cam_board: list[np.ndarray]
                ) -> tuple[float, float]:
    """RMS spread (deg, mm) of the board pose that should be constant (see the module docstring)."""
    chain = board_chain(mode, X, T_base_gripper, T_cam_board)
    t = np.array([T[:3, 3] for T in chain])
    rots = Rotation.from_matrix(np.array([T[:3, :3] for T in chain]))
    mean = rots.mean()
    ang = (mean.inv() * rots).magnitude()
    trans = 1000 * np.sqrt(np.mean(np.sum((t - t.mean(0)) ** 2, axis=1)))
    return float(np.degrees(np.sqrt(np.mean(ang**2)))), float(trans)


def calibrate_handeye(T_base_gripper: list[np.ndarray], T_cam_board: list[np.ndarray], mode: str = "eye_in_hand",
                      method: str = "all") -> HandEyeResult:
    """Solve AX = XB with one method or ``all`` (the most consistent wins; NaN or failing methods are reported)."""
    if mode not in MODES:
        raise UsageError(f"unknown mode {mode!r}; choose eye_in_hand or eye_to_hand")
    known = list(HAND_EYE) + (list(ROBOT_WORLD) if mode == "eye_in_hand" else [])
    if method != "all" and method not in known:
        raise UsageError(f"unknown method {method!r} for {mode}; choose all or one of {', '.join(known)}")
    if len(T_base_gripper) != len(T_cam_board):
        raise InputError(f"{len(T_base_gripper)} robot poses but {len(T_cam_board)} board poses")
    if len(T_base_gripper) < 3:
        raise InputError(f"hand-eye calibration needs at least 3 poses (use 10-20), got {len(T_base_gripper)}")
    A = [check_transform(T, f"robot pose {i}") for i, T in enumerate(T_base_gripper)]
    B = [check_transform(T, f"board pose {i}") for i, T in enumerate(T_cam_board)]
    robot = A if mode == "eye_in_hand" else [invert(T) for T in A]
    Rr, tr = _split(robot)
    Rb, tb = _split(B)
    results: dict[str, MethodResult] = {}
    for name in (known if method == "all" else [method]):
        try:
            if name in HAND_EYE:
                R, t = cv2.calibrateHandEye(Rr, tr, Rb, tb, method=HAND_EYE[name])
                X = make_transform(R, t.ravel())
            else:
                # Robot-world-hand-eye: world = board. Inputs world->camera and base->gripper.
                Rw, tw = _split([T for T in B])
                Rg, tg = _split([invert(T) for T in A])
                _, _, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(Rw, tw, Rg, tg, method=ROBOT_WORLD[name])
                X = invert(make_transform(R_g2c, t_g2c.ravel()))
            if not np.all(np.isfinite(X)):
                results[name] = MethodResult(name, None, status="failed: NaN")
                continue
            U, _, Vt = np.linalg.svd(X[:3, :3])
            X[:3, :3] = U @ Vt
            rot, trans = consistency(mode, X, A, B)
            results[name] = MethodResult(name, X, rot, trans)
        except cv2.error as e:
            results[name] = MethodResult(name, None, status=f"failed: {str(e).splitlines()[-1][:80]}")
    ok = {k: v for k, v in results.items() if v.T is not None}
    if not ok:
        raise InputError("every hand-eye method failed: " + "; ".join(f"{k}: {v.status}" for k, v in results.items()))
    best = min(ok.values(), key=lambda r: (r.trans_mm, r.rot_deg))
    for r in ok.values():  # a method far less consistent than the best has effectively failed
        if r is not best and r.trans_mm > 10 * max(best.trans_mm, 0.05) + 1.0:
            r.status = "inconsistent"
    return HandEyeResult(mode, best.method, best.T, results)


def load_poses(path: str | os.PathLike[str]) -> list[np.ndarray]:
    """Robot poses T_base_gripper: JSON list of 4x4 matrices or of {"xyz": [..], "quat_xyzw": [..]} (metres), or CSV
    with columns x,y,z,qx,qy,qz,qw."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such poses file")
    if p.suffix.lower() == ".csv":
        import csv

        with p.open(newline="") as f:
            rows = list(csv.DictReader(f))
        try:
            return [from_xyz_quat([float(r[k]) for k in "xyz"], [float(r[k]) for k in ("qx", "qy", "qz", "qw")])
                    for r in rows]
        except (KeyError, ValueError, TypeError) as e:
            raise InputError(f"{p}: expected columns x,y,z,qx,qy,qz,qw with numbers ({e})") from None
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: invalid JSON ({e.__class__.__name__})") from None
    if isinstance(data, dict):
        data = data.get("poses", data.get("T_base_gripper"))
    if not isinstance(data, list):
        raise InputError(f"{p}: expected a list of poses")
    out = []
    for i, d in enumerate(data):
        if isinstance(d, dict):
            out.append(from_xyz_quat(d["xyz"], d["quat_xyzw"]))
        else:
            out.append(check_transform(d, f"{p}: pose {i}"))
    return out
