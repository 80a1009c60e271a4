"""Simulated hand-eye calibration: a ChArUco board seen from an in-hand camera at N robot poses (eye_in_hand), or
from a fixed camera while the robot holds the board (eye_to_hand). World frame = robot base. Ground truth: the
hand-eye transform, the board pose, every robot pose."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.calib.board import CharucoSpec
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.transforms import invert, look_at, make_transform
from cellsight.sim.capture import capture, write_capture
from cellsight.sim.primitives import plane
from cellsight.sim.render import RenderConfig, Renderer
from cellsight.sim.scene import Body, Light, Material, Scene, View
from cellsight.sim.sensors import IdealSensor

RENDER = RenderConfig(exposure_jitter=0.05, blur_sigma_px=0.5, read_noise=0.003, shot_noise=0.0005)


@dataclass
class HandEyeSim:
    mode: str
    spec: CharucoSpec
    intrinsics: CameraIntrinsics
    X_true: np.ndarray  # T_gripper_camera (eye_in_hand) or T_base_camera (eye_to_hand)
    T_base_gripper: list[np.ndarray]  # what the robot reports (with pose noise)
    frames: list[Any]  # RGBDFrame per pose
    T_board: np.ndarray  # T_base_board (eye_in_hand) or T_gripper_board (eye_to_hand)

    def write(self, out: str | Path) -> Path:
        o = Path(out)
        (o / "frames").mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(self.frames):
            write_capture(f, o / "frames" / f"{i:03d}")
        (o / "poses.json").write_text(json.dumps([np.round(T, 9).tolist() for T in self.T_base_gripper], indent=1))
        self.spec.to_yaml(o / "board.yaml")
        key = "T_gripper_camera" if self.mode == "eye_in_hand" else "T_base_camera"
        board_key = "T_base_board" if self.mode == "eye_in_hand" else "T_gripper_board"
        (o / "gt.json").write_text(json.dumps({"mode": self.mode, key: np.round(self.X_true, 9).tolist(),
                                               board_key: np.round(self.T_board, 9).tolist()}, indent=1))
        return o


def _board_scene(spec: CharucoSpec, T_base_board_body: np.ndarray) -> Scene:
    w, h = spec.size_m
    sc = Scene(ambient=(0.3, 0.3, 0.3))
    sc.add(Body("floor", plane(3, 3), make_transform(None, [0, 0, -0.2]), Material((0.35, 0.33, 0.3)), 1, 1))
    sc.add(Body("board", plane(w + 0.01, h + 0.01), T_base_board_body,
                Material(image=spec.image(), image_size_m=(w, h), specular=0.03, roughness=0.6), 2, 2))
    sc.lights.append(Light("point", (0.3, 0.2, 1.5), intensity=2.2))
    return sc


def simulate_handeye(n: int = 15, mode: str = "eye_in_hand", seed: int = 0, robot_noise_mm: float = 0.05,
                     robot_noise_deg: float = 0.01, spec: CharucoSpec | None = None) -> HandEyeSim:
    """Render n calibration views. Camera/board orientations vary by up to ~35 deg so that every AX = XB method is
    well conditioned; the robot reports its poses with small noise (repeatability-like)."""
    rng = np.random.default_rng([seed, 77])
    spec = spec or CharucoSpec()
    K = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    sensor = IdealSensor()
    X = make_transform(Rotation.from_euler("xyz", rng.uniform(-10, 10, 3), degrees=True).as_matrix(),
                       [rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), rng.uniform(0.03, 0.08)])
    w, h = spec.size_m
    centre = make_transform(None, [w / 2, -h / 2, 0.0])  # body centred on the board's print
    frames, poses = [], []
    if mode == "eye_in_hand":
        T_base_board = make_transform(None, [0.45, 0.0, 0.0])
        T_body = T_base_board @ centre
        renderer = Renderer(_board_scene(spec, T_body))
        target = T_body[:3, 3]
        for i in range(n):
            az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(55, 85))
            dist = rng.uniform(0.32, 0.5)
            eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            T_cam = look_at(eye, target + rng.uniform(-0.03, 0.03, 3), up=(math.cos(az + 1.6), math.sin(az + 1.6), 0))
            T_cam = T_cam @ make_transform(Rotation.from_euler("z", rng.uniform(-30, 30), degrees=True).as_matrix())
            T_bg = T_cam @ invert(X)
            cap = capture(renderer, View(f"pose{i}", K, T_cam), sensor, RENDER, np.random.default_rng([seed, i]))
            frames.append(cap)
            poses.append(_noisy(T_bg, rng, robot_noise_mm, robot_noise_deg))
        board = spec.T_body_board()
        return HandEyeSim(mode, spec, K, X, poses, frames, T_body @ board)
    # eye_to_hand: a fixed camera above the work area looks down; the gripper carries the board.
    T_base_cam = look_at([0.45, 0.0, 0.75], [0.45, 0.0, 0.0], up=(1, 0, 0))
    # Printed side away from the flange (gripper z points down at the table, the print faces up at the camera).
    T_gripper_body = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.01]) @ centre
    for i in range(n):
        R = Rotation.from_euler("xyz", [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-90, 90)],
                                degrees=True).as_matrix()
        T_bg = make_transform(R @ np.diag([1.0, -1.0, -1.0]),
                              [0.45 + rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(0.2, 0.35)])
        T_body = T_bg @ T_gripper_body
        renderer = Renderer(_board_scene(spec, T_body))
        cap = capture(renderer, View(f"pose{i}", K, T_base_cam), sensor, RENDER, np.random.default_rng([seed, i]))
        frames.append(cap)
        poses.append(_noisy(T_bg, rng, robot_noise_mm, robot_noise_deg))
    return HandEyeSim(mode, spec, K, T_base_cam, poses, frames, T_gripper_body @ spec.T_body_board())


def _noisy(T: np.ndarray, rng: np.random.Generator, mm: float, deg: float) -> np.ndarray:
    dR = Rotation.from_rotvec(np.radians(rng.normal(0, deg, 3))).as_matrix()
    return make_transform(T[:3, :3] @ dR, T[:3, 3] + rng.normal(0, mm / 1000, 3))
