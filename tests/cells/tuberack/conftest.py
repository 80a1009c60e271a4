"""Rendered tube-rack scans shared by the tube-rack cell tests: every scene is rendered once per session.

Ground truth comes from gt.json: the camera pose of the rack is inv(T_world_camera) @ T_world_rack.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from cellsight.cells.tuberack import OccupancyResult, estimate_occupancy
from cellsight.core.frame import RGBDFrame, load_frame
from cellsight.core.rack import RackModel
from cellsight.sim.capture import capture
from cellsight.sim.render import Renderer
from cellsight.sim.scene import Scene, View
from cellsight.sim.scenes.tuberack import TubeRackConfig, TubeRackScene, make_tuberack_scene, write_tuberack_scan
from cellsight.sim.sensors import get_sensor

SEED = 4242
N_D405 = 6
IDEAL_LEAN = TubeRackConfig(sensor="ideal", tubes=(30, 40), lean_probability=1.0)


@dataclass
class Scan:
    """A written scan (global view only), its gt.json and the global frame read back from disk."""

    name: str
    path: Path
    gt: dict
    frame: RGBDFrame
    _result: OccupancyResult | None = field(default=None, repr=False)

    @property
    def occupancy(self) -> np.ndarray:
        return np.array(self.gt["occupancy"], bool)

    @property
    def T_world_camera(self) -> np.ndarray:
        return np.array(self.gt["views"]["global"]["T_world_camera"])

    @property
    def T_camera_rack(self) -> np.ndarray:
        return np.linalg.inv(self.T_world_camera) @ np.array(self.gt["T_world_rack"])

    def cap_center_camera(self, r: int, c: int) -> np.ndarray:
        p = np.append(self.gt["cap_center_world_m"][r][c], 1.0)
        return (np.linalg.inv(self.T_world_camera) @ p)[:3]

    def cap_center_rack(self, r: int, c: int) -> np.ndarray:
        p = np.append(self.gt["cap_center_world_m"][r][c], 1.0)
        return (np.linalg.inv(np.array(self.gt["T_world_rack"])) @ p)[:3]

    def cap_center_px(self, r: int, c: int) -> np.ndarray:
        return np.array(self.gt["views"]["global"]["cap_center_px"][r][c])

    @property
    def geometric(self) -> OccupancyResult:
        """``estimate_occupancy(frame, rack, "geometric")``, computed once."""
        if self._result is None:
            self._result = estimate_occupancy(self.frame, RackModel.from_yaml(self.path / "rack.yaml"), "geometric")
        return self._result


def _pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float]:
    """(translation error mm, yaw error deg about the rack's z axis, total rotation error deg)."""
    dt = 1000 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    R = T_true[:3, :3].T @ T_est[:3, :3]
    yaw = abs(math.degrees(math.atan2(R[1, 0], R[0, 0])))
    ang = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    return dt, yaw, ang


def write_scan(root: Path, name: str, index: int, config: TubeRackConfig | None = None) -> Scan:
    path = write_tuberack_scan(root / name, SEED, index, config)
    return Scan(name, path, json.loads((path / "gt.json").read_text()), load_frame(path / "global"))


@pytest.fixture(scope="session")
def pose_error():
    """``pose_error(T_est, T_true)`` -> (translation mm, yaw deg, rotation deg)."""
    return _pose_error


@pytest.fixture(scope="session")
def rack() -> RackModel:
    return RackModel.standard()


@pytest.fixture(scope="session")
def scan_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("tuberack_scans")


@pytest.fixture(scope="session")
def d405_scans(scan_root) -> list[Scan]:
    """Scenes 0..5 of seed 4242, default config (D405 sensor, 10-50 tubes, noisy camera)."""
    return [write_scan(scan_root, f"d405_{i}", i) for i in range(N_D405)]


@pytest.fixture(scope="session")
def empty_scan(scan_root) -> Scan:
    return write_scan(scan_root, "empty", 0, TubeRackConfig(tubes=(0, 0)))


@pytest.fixture(scope="session")
def full_scan(scan_root) -> Scan:
    return write_scan(scan_root, "full", 1, TubeRackConfig(tubes=(50, 50)))


@pytest.fixture(scope="session")
def ideal_scans(scan_root) -> list[Scan]:
    """Two ideal-sensor scenes where every tube leans at its maximum tilt."""
    return [write_scan(scan_root, f"ideal_lean_{i}", i, IDEAL_LEAN) for i in (1, 2)]


@dataclass
class LiveScene:
    """Scene 0 of seed 4242 kept in memory, to render views that write_tuberack_scan does not make."""

    trs: TubeRackScene
    renderer: Renderer

    def render(self, view: View, scene: Scene | None = None, sensor: str = "d405") -> RGBDFrame:
        r = self.renderer if scene is None else Renderer(scene)
        return capture(r, view, get_sensor(sensor), self.trs.config.render, np.random.default_rng(7)).frame

    def shifted_global(self, dx: float) -> View:
        g = self.trs.global_view()
        T = g.T_world_camera.copy()
        T[0, 3] += dx
        return View(f"global_dx{dx:+.2f}", g.intrinsics, T)

    def true_slots_in_view(self, view: View) -> float:
        """Share of slot centres that project into the image under the TRUE pose."""
        from cellsight.core.geometry import project_points, transform_points

        K = view.intrinsics
        T = np.linalg.inv(view.T_world_camera) @ self.trs.T_world_rack
        uv, z = project_points(transform_points(T, self.trs.rack.slot_centers().reshape(-1, 3)), K)
        return float(np.mean((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0)
                             & (uv[:, 1] < K.height)))


@pytest.fixture(scope="session")
def live() -> LiveScene:
    trs = make_tuberack_scene(SEED, 0)
    return LiveScene(trs, Renderer(trs.scene))


@pytest.fixture(scope="session")
def table_only_frame(live) -> RGBDFrame:
    """The global view of scene 0 with the rack and tubes removed: just the table."""
    s = live.trs.scene
    table = Scene([b for b in s.bodies if b.name == "table"], s.lights, s.ambient, s.background)
    assert len(table.bodies) == 1
    return live.render(live.trs.global_view(), table)
