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

from cellsight.core.errors import ConfigError, InputError, UsageError, read_floats
from cellsight.core.transforms import check_transform, from_xyz_quat, invert, make_transform, to_xyz_quat

HAND_EYE = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
MODES = ("eye_in_hand", "eye_to_hand")
#: AX = XB needs motions between poses that rotate: a motion of less than this (degrees) carries no usable rotation
#: axis (board-pose noise is ~0.1-0.5 deg), and pure translations leave the hand-eye rotation undetermined.
MIN_ROTATION_DEG = 2.0
#: ... about at least two axes this far apart (degrees): with every rotation about one axis, the translation of X
#: along that axis is undetermined (Tsai & Lenz 1989), however many poses there are.
MIN_AXIS_ANGLE_DEG = 5.0
#: Robot and board translations are metres in a cell a few metres across; beyond this they are garbage or mm.
MAX_TRANSLATION_M = 100.0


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
                      method: str = "all", names: tuple[str, str] = ("robot poses", "board poses")) -> HandEyeResult:
    """Solve AX = XB with one method or ``all`` (the most consistent wins; NaN or failing methods are reported).

    Poses must be rigid, in metres, and rotate about two or more axes (``check_motion``); ``names`` say where the
    robot and board poses came from, for the error messages.
    """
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
    for what, Ts in zip(names, (A, B)):
        far = [i for i, T in enumerate(Ts) if np.abs(T[:3, 3]).max() > MAX_TRANSLATION_M]
        if far:
            raise InputError(f"{what}: pose {far[0]} is {np.abs(Ts[far[0]][:3, 3]).max():.3g} m from the origin, "
                             f"beyond {MAX_TRANSLATION_M:g} m: translations must be metres")
    robot = A if mode == "eye_in_hand" else [invert(T) for T in A]
    check_motion(robot, names[0])
    check_motion(B, names[1])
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
            why = (getattr(e, "err", None) or str(e).strip().splitlines()[-1]).strip()
            results[name] = MethodResult(name, None, status=f"failed: {why[:80]}")
    ok = {k: v for k, v in results.items() if v.T is not None}
    if not ok:
        raise InputError("every hand-eye method failed: " + "; ".join(f"{k}: {v.status}" for k, v in results.items()))
    best = min(ok.values(), key=lambda r: (r.trans_mm, r.rot_deg))
    for r in ok.values():  # a method far less consistent than the best has effectively failed
        if r is not best and r.trans_mm > 10 * max(best.trans_mm, 0.05) + 1.0:
            r.status = "inconsistent"
    return HandEyeResult(mode, best.method, best.T, results)


def check_motion(Ts: list[np.ndarray], what: str = "poses") -> None:
    """InputError unless the rotations between the poses ``Ts`` are large enough (MIN_ROTATION_DEG) about at least
    two axes MIN_AXIS_ANGLE_DEG apart: otherwise AX = XB has no unique solution and any "result" is arbitrary.

    Motions are taken relative to the first pose (so every axis is in its frame); if all of those are about one
    axis, so is every motion between two other poses.
    """
    R0 = Rotation.from_matrix(Ts[0][:3, :3])
    rv = (R0.inv() * Rotation.from_matrix(np.array([T[:3, :3] for T in Ts[1:]]))).as_rotvec()
    ang = np.degrees(np.linalg.norm(rv, axis=1))
    if ang.max(initial=0.0) < MIN_ROTATION_DEG:
        raise InputError(f"hand-eye poses are degenerate: the {what} do not rotate (largest rotation "
                         f"{ang.max(initial=0.0):.2f} deg from the first pose); AX = XB needs rotations of at least "
                         f"{MIN_ROTATION_DEG:g} deg about two or more different axes")
    axes = rv[ang >= MIN_ROTATION_DEG] / np.radians(ang[ang >= MIN_ROTATION_DEG])[:, None]
    cos = np.abs(axes @ axes.T).min()  # the two axes furthest apart (an axis and its negative are the same axis)
    spread = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    if spread < MIN_AXIS_ANGLE_DEG:
        raise InputError(f"hand-eye poses are degenerate: the {what} all rotate about the same axis (within "
                         f"{spread:.2f} deg), which leaves the translation along it undetermined; rotate about at "
                         f"least two axes more than {MIN_AXIS_ANGLE_DEG:g} deg apart")


def load_poses(path: str | os.PathLike[str]) -> list[np.ndarray]:
    """Robot poses T_base_gripper: JSON list of 4x4 matrices or of {"xyz": [..], "quat_xyzw": [..]} (metres), or CSV
    with columns x,y,z,qx,qy,qz,qw."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such poses file")
    if p.suffix.lower() == ".csv":
        return _load_poses_csv(p)
    try:
        data = json.loads(p.read_text(encoding="utf-8-sig"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise InputError(f"{p}: invalid JSON ({e.__class__.__name__})") from None
    if isinstance(data, dict):
        data = data.get("poses", data.get("T_base_gripper"))
    if not isinstance(data, list):
        raise InputError(f"{p}: expected a list of poses")
    out = []
    for i, d in enumerate(data):
        if isinstance(d, dict):
            missing = [k for k in ("xyz", "quat_xyzw") if k not in d]
            if missing:
                raise InputError(f"{p}: pose {i} has no {' or '.join(missing)} (expected xyz and quat_xyzw, "
                                 "or a 4x4 matrix)")
            try:
                xyz = read_floats(d["xyz"], "xyz", f"{p}: pose {i}", 3)
                q = read_floats(d["quat_xyzw"], "quat_xyzw", f"{p}: pose {i}", 4)
            except ConfigError as e:
                raise InputError(str(e)) from None
            try:
                out.append(from_xyz_quat(xyz, q))
            except InputError as e:
                raise InputError(f"{p}: pose {i}: {e}") from None
        else:
            out.append(check_transform(d, f"{p}: pose {i}"))
    return out


def _load_poses_csv(p: Path) -> list[np.ndarray]:
    import csv

    cols = ("x", "y", "z", "qx", "qy", "qz", "qw")
    try:
        with p.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            missing = [c for c in cols if c not in [h.strip() for h in reader.fieldnames or []]]
            if missing:
                raise InputError(f"{p}: missing column(s) {', '.join(missing)} (header must be {','.join(cols)})")
            out = []
            for r in reader:
                r = {(k or "").strip(): v for k, v in r.items()}
                where = f"{p}: line {reader.line_num}"
                try:
                    v = [float(r[c]) for c in cols]
                except (TypeError, ValueError):
                    raise InputError(f"{where}: expected numbers under {','.join(cols)}") from None
                try:
                    out.append(from_xyz_quat(v[:3], v[3:]))
                except InputError as e:
                    raise InputError(f"{where}: {e}") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text CSV file") from None
    except csv.Error as e:
        raise InputError(f"{p}: not a readable CSV file ({e})") from None
    for i, T in enumerate(out):
        check_transform(T, f"{p}: pose {i}")
    return out
