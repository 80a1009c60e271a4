"""From a rendered view to what a camera delivers: an RGBDFrame (sensor depth + camera RGB) plus label images,
and writing it as a frame folder with ``instances.png`` / ``classes.png`` (uint16) beside it."""

from __future__ import annotations

import errno
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.files import write_atomic, write_folder_atomic
from cellsight.core.frame import RGBDFrame, save_frame
from cellsight.sim.render import RenderConfig, Renderer, RenderOutput
from cellsight.sim.scene import View
from cellsight.sim.sensors import IdealSensor, StereoSensor, StructuredLightSensor

Sensor = IdealSensor | StereoSensor | StructuredLightSensor


@dataclass
class Capture:
    """A simulated camera frame with its exact ground truth: ``render.depth_m`` is the noise-free z-depth."""

    frame: RGBDFrame
    render: RenderOutput

    @property
    def instance_ids(self) -> np.ndarray:
        return self.render.instance_ids

    @property
    def class_ids(self) -> np.ndarray:
        return self.render.class_ids


def capture(renderer: Renderer, view: View, sensor: Sensor, config: RenderConfig, rng: np.random.Generator,
            meta: dict[str, Any] | None = None) -> Capture:
    """Render ``view`` and pass it through ``sensor`` (depth) and the camera model in ``config`` (RGB)."""
    out = renderer.render(view, config, rng)
    depth = sensor.apply(out, view.intrinsics, rng)
    frame = RGBDFrame(view.intrinsics, out.rgb, depth, view.T_world_camera,
                      {"view": view.name, "sensor": sensor.name, **(meta or {})}, sensor.depth_scale)
    return Capture(frame, out)


def write_capture(cap: Capture, path: str | Path, extra_meta: dict[str, Any] | None = None) -> Path:
    """Frame folder v1 plus ``instances.png`` and ``classes.png`` (uint16 label images), written in a temp folder
    beside ``path`` and moved in file by file (no half-written file; nothing left behind on error)."""
    def write(tmp: Path) -> None:
        save_frame(cap.frame, tmp, extra_meta)
        for name, img in (("instances.png", cap.instance_ids), ("classes.png", cap.class_ids)):
            if not cv2.imwrite(str(tmp / name), img.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3]):
                raise OSError(errno.EIO, "could not write PNG", str(tmp / name))

    if Path(path).suffix.lower() == ".npz":  # a single file: save_frame writes it whole, no labels beside it
        return save_frame(cap.frame, path, extra_meta)
    return write_folder_atomic(path, write)


def write_json(path: Path, data: Any) -> None:
    """Deterministic JSON (sorted keys are not used: field order is part of the documented layout), atomically."""
    write_atomic(path, json.dumps(data, indent=1) + "\n")
