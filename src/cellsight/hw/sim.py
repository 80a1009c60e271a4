"""The simulator behind the hardware interfaces: a rack world whose tubes move when the simulated arm moves them,
a camera that renders it, and an arm with the xArm Lite 6 motion-time model (``cellsight.hw.motion``).

``SimRackWorld`` holds the rack, the table, the lights and one tube per occupied slot. Tubes that are not moved keep
their exact pose; a placed tube draws a new lean from a stream seeded by (seed, move number, slot), so a resumed
collection run renders the same images as an uninterrupted one. World frame = robot base frame: the table top is
z = 0 and the rack stands near the origin within its fixture tolerance (``SimSetting``).

Two settings of the look of the cell (``SIM_SETTINGS``):

- ``train``: what the shipped occupancy model was trained on (D405-like depth at 0.32 m, 640x480, the training rack
  colours, the simulator's default lighting).
- ``shifted``: a deliberately different cell, the sim stand-in for "real" data: the camera 4 cm lower (0.28 m),
  a noisier D405 (sub-pixel sigma 0.15 px instead of 0.08, more edge drop-outs), a green rack (held out of the
  model's training) and a brighter lamp (x1.6, more saturated highlights). The shipped model loses ~8-12 points of
  per-slot accuracy there (BENCHMARKS.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame
from cellsight.core.rack import RackModel
from cellsight.core.transforms import make_transform
from cellsight.hw.base import HardwareError, RackPlacement, Slot, distance_m
from cellsight.hw.motion import MotionModel
from cellsight.hw.state import RackState
from cellsight.sim.scene import Body, Scene, View
from cellsight.sim.sensors import StereoSensor

#: Random streams of the world (disjoint from the scene generator's 0-3).
_TUBE_POSE, _CAPTURE = 11, 12
DEFAULT_TYPE = "serum_red_13x100"


@dataclass(frozen=True)
class SimSetting:
    """The look of a simulated cell. ``rack_colors``: drawn from these per seed; ``rack_offset_mm`` /
    ``rack_yaw_deg``: the fixture tolerance of the rack's placement (uniform +-)."""

    name: str
    sensor: StereoSensor = field(default_factory=StereoSensor)
    image_size: tuple[int, int] = (640, 480)
    capture_height_m: float = 0.32
    rack_colors: tuple[str, ...] = ("white", "grey", "blue", "yellow", "black")
    light_gain: float = 1.0
    rack_offset_mm: float = 10.0
    rack_yaw_deg: float = 4.0
    rgb: bool = True  # False renders depth only (faster; the occupancy CNN reads depth only)


SIM_SETTINGS: dict[str, SimSetting] = {
    "train": SimSetting("train"),
    "shifted": SimSetting("shifted", StereoSensor(name="d405-shifted", subpixel_sigma=0.15, edge_dropout=0.8),
                          capture_height_m=0.28, rack_colors=("green",), light_gain=1.6, rack_offset_mm=5.0,
                          rack_yaw_deg=2.0),
}


def get_setting(name: str) -> SimSetting:
    try:
        return SIM_SETTINGS[name]
    except KeyError:
        from cellsight.core.errors import UsageError

        raise UsageError(f"unknown simulated setting {name!r}; choose one of {', '.join(SIM_SETTINGS)}") from None


#: The simulated in-hand camera sits 60 mm off the tool axis, looking along the tool's z (OpenCV axes = tool axes),
#: its bracket tilted by 2 deg / -1.5 deg about x / y as a real bracket is never exactly level. (A perfectly level
#: view of a flat table makes the learned model's median/MAD normalisation collapse: see docs/hardware.md.)
SIM_T_TCP_CAMERA = make_transform(Rotation.from_euler("xy", [2.0, -1.5], degrees=True).as_matrix(), [0.0, 0.06, 0.0])


class SimRackWorld:
    """The simulated cell: rack + tubes + table + lights. ``moves`` counts completed placements (the world's
    version); ``occupancy()`` is the simulator's truth."""

    def __init__(self, rack: RackModel, state: RackState, seed: int, setting: SimSetting | str = "train",
                 moves: int = 0):
        from cellsight.sim.scenes.tube_types import get_types
        from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene

        self.setting = get_setting(setting) if isinstance(setting, str) else setting
        if state.shape != rack.shape:
            raise InputError(f"rack state is {state.shape[0]}x{state.shape[1]} but the rack is "
                             f"{rack.rows}x{rack.cols}")
        s = self.setting
        cfg = TubeRackConfig(tubes=(0, 0), types=(1, 1), image_size=s.image_size, rack_colors=s.rack_colors,
                             rack_offset_mm=s.rack_offset_mm, rack_yaw_deg=s.rack_yaw_deg,
                             global_height_m=s.capture_height_m)
        if not s.rgb:
            cfg = replace(cfg, render=replace(cfg.render, rgb=False, shadows=False))
        base = make_tuberack_scene(seed, 0, cfg, rack)  # table, rack and lights; no tubes
        self.rack, self.seed, self.config, self.moves = rack, seed, cfg, moves
        self.T_world_rack = base.T_world_rack
        self.intrinsics = base.intrinsics
        self.meta = dict(base.meta, setting=s.name, sensor=s.sensor.name)
        self._static = list(base.scene.bodies)
        self._lights = [replace(L, intensity=L.intensity * s.light_gain) for L in base.scene.lights]
        self._ambient = base.scene.ambient
        self._catalogue = {t.name: t for t in get_types(None)}
        self._tubes: dict[Slot, tuple[Any, np.ndarray]] = {}  # slot -> (TubeType, T_rack_tube)
        self._renderer: Any = None
        self._place_initial(state)

    # --- state -----------------------------------------------------------------------------------------------
    def _type(self, name: str | None) -> Any:
        name = name or DEFAULT_TYPE
        if name not in self._catalogue:
            raise InputError(f"unknown simulated tube type {name!r}; known: {', '.join(sorted(self._catalogue))}")
        return self._catalogue[name]

    def _place_initial(self, state: RackState) -> None:
        from cellsight.sim.scenes.tuberack import _place_tubes

        slots = state.occupied()
        types = [self._type(state.types[s]) for s in slots]
        rng = np.random.default_rng([self.seed, _TUBE_POSE, 0])
        for s, (t, T, _) in zip(slots, _place_tubes(self.rack, slots, types, rng, self.config.lean_probability)):
            self._tubes[s] = (t, T)
        self._renderer = None

    def occupancy(self) -> np.ndarray:
        occ = np.zeros(self.rack.shape, bool)
        for r, c in self._tubes:
            occ[r, c] = True
        return occ

    def state(self) -> RackState:
        s = RackState.empty(*self.rack.shape)
        for slot, (t, _) in self._tubes.items():
            s.occupancy[slot], s.types[slot] = True, t.name
        return s

    def remove(self, slot: Slot) -> Any:
        """Take the tube out of ``slot`` (the gripper holds it); returns its type."""
        if slot not in self._tubes:
            raise HardwareError(f"simulated gripper closed on nothing: slot {slot} is empty")
        t, _ = self._tubes.pop(slot)
        self._renderer = None
        return t

    def put(self, slot: Slot, tube_type: Any) -> None:
        """Put a tube into ``slot`` with a fresh lean (stream seeded by this placement's number and the slot)."""
        from cellsight.sim.scenes.tuberack import _tilt_pose

        if slot in self._tubes:
            raise HardwareError(f"simulated place into slot {slot}, which already holds a tube")
        rng = np.random.default_rng([self.seed, _TUBE_POSE, 1 + self.moves, *slot])
        tmax = math.radians(self.rack.max_tilt_deg(tube_type.diameter_mm))
        lean = rng.random() < self.config.lean_probability
        tilt, phi, frac = (tmax if lean else tmax * rng.random()), rng.uniform(0, 2 * math.pi), rng.random()
        for _ in range(8):  # keep clear of the neighbours' caps (as the scene generator does)
            T = _tilt_pose(self.rack, tube_type, slot[0], slot[1], tilt, phi, 1.0 if lean else frac)
            if not self._clashes(T, tube_type, slot):
                break
            tilt *= 0.5
        self._tubes[slot] = (tube_type, T)
        self.moves += 1
        self._renderer = None

    def _clashes(self, T: np.ndarray, t: Any, slot: Slot) -> bool:
        top = T[:3, 3] + T[:3, 2] * t.cap_top_mm / 1000
        for s, (u, U) in self._tubes.items():
            if s == slot:
                continue
            other = U[:3, 3] + U[:3, 2] * u.cap_top_mm / 1000
            if np.linalg.norm(top[:2] - other[:2]) < (t.cap_diameter_mm + u.cap_diameter_mm) / 2000 + 0.0005:
                return True
        return False

    # --- rendering -------------------------------------------------------------------------------------------
    def scene(self) -> Scene:
        from cellsight.sim.scene import Material
        from cellsight.sim.scenes.tuberack import CLASS_ID, _cap_bodies

        sc = Scene(bodies=list(self._static), lights=list(self._lights), ambient=self._ambient)
        glass = Material((0.78, 0.8, 0.82), specular=0.5, roughness=0.12)
        from cellsight.sim import primitives as prim

        for (r, c), (t, T_rack_tube) in sorted(self._tubes.items()):
            k = r * self.rack.cols + c
            tube_id, cap_id = 3 + 2 * k, 4 + 2 * k  # stable per slot
            T_wt = self.T_world_rack @ T_rack_tube
            body_len = (t.length_mm - t.cap_overlap_mm + 1.0) / 1000
            sc.add(Body("tube", prim.cylinder(t.diameter_mm / 2000, body_len, top=False), T_wt, glass,
                        CLASS_ID["tube"], tube_id))
            sc.bodies += _cap_bodies(t, T_wt, cap_id, np.random.default_rng([self.seed, _TUBE_POSE, 99, k]))
        return sc

    def render(self, T_world_camera: np.ndarray, key: int) -> RGBDFrame:
        """A frame from ``T_world_camera``; ``key`` seeds the sensor noise (with the seed and ``moves``)."""
        from cellsight.sim.capture import capture
        from cellsight.sim.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.scene())
        view = View("global", self.intrinsics, np.asarray(T_world_camera, float))
        rng = np.random.default_rng([self.seed, _CAPTURE, self.moves, key])
        cap = capture(self._renderer, view, self.setting.sensor, self.config.render, rng)
        cap.frame.meta.update({"sim": {**self.meta, "seed": self.seed, "moves": self.moves,
                                       "occupancy": self.occupancy().astype(int).tolist()}})
        return cap.frame

    def capture_tcp_pose(self, T_tcp_camera: np.ndarray) -> np.ndarray:
        """T_base_tcp (tool straight down) that puts a camera mounted at ``T_tcp_camera`` over the rack's nominal
        centre at the setting's height."""
        R = np.diag([1.0, -1.0, -1.0])
        p = np.array([0.0, 0.0, self.setting.capture_height_m]) - R @ np.asarray(T_tcp_camera, float)[:3, 3]
        return make_transform(R, p)

    def overhead_camera_pose(self, T_tcp_camera: np.ndarray | None = None) -> np.ndarray:
        """T_world_camera of the capture view (the in-hand camera at the capture pose)."""
        T = SIM_T_TCP_CAMERA if T_tcp_camera is None else np.asarray(T_tcp_camera, float)
        return self.capture_tcp_pose(T) @ T

    def placement(self) -> RackPlacement:
        """Where the arm believes the rack is: the nominal fixture position (the world origin)."""
        return RackPlacement(self.rack, np.eye(4))




class SimCamera:
    """Renders a ``SimRackWorld``: from the arm's pose (``T_tcp_camera`` mounted) or, without an arm, from a fixed
    overhead pose."""

    name = "sim"

    def __init__(self, world: SimRackWorld, arm: Any = None, T_tcp_camera: np.ndarray | None = None):
        self.world, self.arm = world, arm
        self.T_tcp_camera = SIM_T_TCP_CAMERA if T_tcp_camera is None else np.asarray(T_tcp_camera, float)
        self._last_moves, self._n = -1, 0

    def capture_pose(self) -> np.ndarray:
        """The TCP pose that puts this camera at the world's capture view (for the collection loop)."""
        return self.world.capture_tcp_pose(self.T_tcp_camera)

    def capture(self) -> RGBDFrame:
        if self.world.moves != self._last_moves:
            self._last_moves, self._n = self.world.moves, 0
        if self.arm is not None:
            T = self.arm.pose() @ self.T_tcp_camera
        else:
            T = self.world.overhead_camera_pose(self.T_tcp_camera)
        frame = self.world.render(T, self._n)
        self._n += 1
        return frame

    def close(self) -> None:
        pass


class SimArm:
    """An arm acting on a ``SimRackWorld``: exact poses (the Lite 6's 0.2 mm repeatability is below the render's
    resolution), durations from ``MotionModel``; a pick or place is approach -> grasp -> gripper -> approach.
    ``fail_at`` (tests): raise HardwareError on that call number of pick/place (0-based)."""

    name = "sim"

    def __init__(self, world: SimRackWorld, placement: RackPlacement | None = None,
                 model: MotionModel | None = None, gripper_s: float = 0.6, fail_at: int | None = None,
                 holding: Any = None):
        self.world = world
        self.placement = placement or world.placement()
        self.model = model or MotionModel()
        self.gripper_s = gripper_s
        self.fail_at = fail_at
        self._T = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, -0.25, 0.3])  # home: beside the rack
        self._held = holding
        self._calls = 0
        self.elapsed_s = 0.0

    def pose(self) -> np.ndarray:
        return self._T.copy()

    def motion_time(self, T_base_tcp: np.ndarray) -> float:
        return self.model.move_time(distance_m(self._T, T_base_tcp)) + self.model.settle_s

    def move_to(self, T_base_tcp: np.ndarray, speed_m_s: float | None = None) -> float:
        T = np.asarray(T_base_tcp, float)
        if T[2, 3] < self.world.rack.top_height_mm / 1000 + 0.01:
            raise HardwareError(f"move to z = {T[2, 3]:.3f} m refused: below the safe height over the rack")
        dt = self.motion_time(T)
        self._T = T.copy()
        self.elapsed_s += dt
        return dt

    def _check_fail(self, what: str) -> None:
        k, self._calls = self._calls, self._calls + 1
        if self.fail_at is not None and k == self.fail_at:
            raise HardwareError(f"simulated arm fault during {what} (call {k})")

    def _visit(self, slot: Slot, grip: Any) -> float:
        approach, grasp = self.placement.pick_waypoints(slot)
        t = self.move_to(approach) + self.move_to(grasp)
        grip()
        self.elapsed_s += self.gripper_s
        return t + self.gripper_s + self.move_to(approach)

    def pick(self, slot: Slot) -> float:
        if self._held is not None:
            raise HardwareError(f"pick at {slot} refused: the gripper already holds a tube")
        self._check_fail(f"pick at {slot}")

        def grip() -> None:
            self._held = self.world.remove(slot)

        return self._visit(slot, grip)

    def place(self, slot: Slot) -> float:
        if self._held is None:
            raise HardwareError(f"place at {slot} refused: the gripper holds nothing")
        self._check_fail(f"place at {slot}")

        def grip() -> None:
            self.world.put(slot, self._held)
            self._held = None

        return self._visit(slot, grip)

    def holding(self) -> bool | None:
        return self._held is not None

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


__all__ = ["SIM_SETTINGS", "SimArm", "SimCamera", "SimRackWorld", "SimSetting", "get_setting"]
