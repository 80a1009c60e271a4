"""The server's camera (``--camera``): where ``{"capture": true}`` and the robot socket get their frames.

- ``sim``: each capture renders a new simulated scene of the asked cell (tube rack from above, a camshaft pallet from
  station 0 with the depalletizing sensor, an HDD from the 45-degree RGB-D camera), seeded (seed, capture number).
  The pallet's camera-to-robot transform is the one the simulated cell's own ``calibrate points`` run estimates
  (never the simulator's truth), as in the realistic pick loop.
- ``folder:DIR``: the frame folders (v1) in DIR in name order (DIR itself when it is one), round robin.
- ``realsense``: a RealSense camera (cell.yaml's ``realsense:`` section); the hand-eye comes from cell.yaml.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError, UsageError
from cellsight.core.frame import RGBDFrame, load_frame


@dataclass
class Captured:
    frame: RGBDFrame
    T_robot_camera: np.ndarray | None = None
    source: str = ""


class FolderCamera:
    name = "folder"

    def __init__(self, folder: str | Path):
        root = Path(folder)
        if not root.is_dir():
            raise UsageError(f"--camera folder:{root}: no such folder")
        frames = [root] if (root / "camera.json").is_file() else sorted(
            p for p in root.iterdir() if (p / "camera.json").is_file())
        if not frames:
            raise UsageError(f"--camera folder:{root}: no frame folders (with camera.json) in it")
        self.frames, self._next, self._lock = frames, 0, threading.Lock()

    def capture(self, cell: str) -> Captured:
        with self._lock:
            path = self.frames[self._next % len(self.frames)]
            self._next += 1
        return Captured(load_frame(path), None, str(path))


class SimCamera:
    """A new simulated scene per capture (see the module docstring)."""

    name = "sim"

    def __init__(self, seed: int = 0):
        self.seed, self._count, self._lock = seed, 0, threading.Lock()

    def _index(self) -> int:
        with self._lock:
            self._count += 1
            return self._count - 1

    def capture(self, cell: str) -> Captured:
        i = self._index()
        if cell == "tuberack":
            return self._tuberack(i)
        if cell == "depalletize":
            return self._pallet(i)
        if cell == "disassembly":
            return self._hdd(i)
        raise UsageError(f"no simulated camera for cell {cell!r}")

    def _tuberack(self, i: int) -> Captured:
        from cellsight.sim.capture import capture
        from cellsight.sim.render import Renderer
        from cellsight.sim.scenes.tuberack import make_tuberack_scene
        from cellsight.sim.sensors import get_sensor

        trs = make_tuberack_scene(self.seed, i)
        cap = capture(Renderer(trs.scene), trs.global_view(), get_sensor(trs.config.sensor), trs.config.render,
                      np.random.default_rng([self.seed, i, 5]))
        return Captured(cap.frame, None, f"sim tuberack ({self.seed}, {i})")

    def _pallet(self, i: int) -> Captured:
        from cellsight.hw.sim_pallet import REALISTIC_SENSOR, simulate_calibration
        from cellsight.sim.capture import capture
        from cellsight.sim.render import Renderer
        from cellsight.sim.scenes.pallet import make_pallet_scene, sensor_rng
        from cellsight.sim.sensors import get_sensor

        ps = make_pallet_scene(self.seed, i)
        sensor = get_sensor(REALISTIC_SENSOR)
        T_err, _ = simulate_calibration(ps, sensor, 12, self.seed)
        view = ps.view(0)
        cap = capture(Renderer(ps.build_scene()), view, sensor, ps.config.render, sensor_rng(ps, 0))
        return Captured(cap.frame, ps.T_robot_camera(view) @ T_err, f"sim pallet ({self.seed}, {i})")

    def _hdd(self, i: int) -> Captured:
        import tempfile

        from cellsight.sim.scenes.hdd import write_hdd_scene

        with tempfile.TemporaryDirectory(prefix="cellsight-sim-hdd-") as tmp:
            write_hdd_scene(tmp, self.seed, i, views=("rgbd",))
            frame = load_frame(Path(tmp) / "rgbd")
        return Captured(frame, None, f"sim hdd ({self.seed}, {i})")


class RealSenseCapture:
    name = "realsense"

    def __init__(self, cell_config: Any):
        from cellsight.hw.realsense import RealSenseCamera

        rs = cell_config.raw.get("realsense") or {}
        self._cam = RealSenseCamera(rs.get("serial"), int(rs.get("width", 848)), int(rs.get("height", 480)),
                                    int(rs.get("fps", 30)), rs.get("preset", "High Accuracy"))
        self._lock = threading.Lock()

    def capture(self, cell: str) -> Captured:
        with self._lock:
            return Captured(self._cam.capture(), None, "realsense")

    def close(self) -> None:
        self._cam.close()


def open_camera(spec: str, cell_config: Any, seed: int = 0) -> Any:
    """The camera of ``--camera``: sim | realsense | folder:DIR."""
    if spec == "sim":
        return SimCamera(seed)
    if spec.startswith("folder:"):
        return FolderCamera(spec[len("folder:"):])
    if spec == "realsense":
        return RealSenseCapture(cell_config)
    raise UsageError(f"--camera must be sim, realsense or folder:DIR, got {spec!r}")


def no_camera_frame(cell: str) -> InputError:
    return InputError(f"no frame: upload rgb/depth/camera files, or send {{\"capture\": true}} for cell {cell}")
