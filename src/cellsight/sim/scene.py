"""Scene model: bodies (mesh + pose + material + ids), lights and cameras. Plain data, deterministic."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.sim.primitives import Mesh

#: Procedural textures the renderer knows (see render.py): None, "grain" (plastic), "brushed" (metal),
#: "wood", "speckle" (laminate / painted table).
TEXTURES = (None, "grain", "brushed", "wood", "speckle")


@dataclass(frozen=True)
class Material:
    """Surface appearance. ``albedo`` linear RGB in [0, 1]; ``specular`` Blinn-Phong strength; ``roughness`` in
    (0, 1] maps to a Phong exponent 2 / r^2 - 1; ``metallic`` tints highlights by the albedo.
    ``texture`` modulates albedo by ``texture_strength`` at ``texture_scale_m`` along ``texture_axis``."""

    albedo: tuple[float, float, float] = (0.7, 0.7, 0.7)
    specular: float = 0.1
    roughness: float = 0.5
    metallic: bool = False
    texture: str | None = None
    texture_scale_m: float = 0.002
    texture_strength: float = 0.08
    texture_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    texture_seed: int = 0
    #: Optional image texture (H, W, 3) uint8 sRGB laid on the body's z = 0 plane, centred, ``image_size_m`` wide
    #: and high (image rows run along -y): a printed calibration board, a label. Replaces albedo where it lands.
    image: np.ndarray | None = field(default=None, compare=False, repr=False)
    image_size_m: tuple[float, float] = (0.1, 0.1)

    @property
    def shininess(self) -> float:
        r = float(np.clip(self.roughness, 0.02, 1.0))
        return 2.0 / r**2 - 2.0 + 1.0


@dataclass
class Body:
    """A rigid body: ``mesh`` in the body frame placed by ``T_world_body``. ``instance_id`` 0 is reserved for
    "nothing hit"; several bodies may share an instance (a cap made of two parts)."""

    name: str
    mesh: Mesh
    T_world_body: np.ndarray
    material: Material
    class_id: int
    instance_id: int


@dataclass(frozen=True)
class Light:
    """``kind`` "point" (at ``position``, inverse-square falloff normalised to 1 m) or "directional" (travelling
    along ``direction``). ``intensity`` scales ``color`` (linear RGB)."""

    kind: str = "point"
    position: tuple[float, float, float] = (0.0, 0.0, 1.0)
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    intensity: float = 1.0
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class Scene:
    bodies: list[Body] = field(default_factory=list)
    lights: list[Light] = field(default_factory=list)
    ambient: tuple[float, float, float] = (0.25, 0.25, 0.25)
    background: tuple[float, float, float] = (0.02, 0.02, 0.02)

    def add(self, body: Body) -> Body:
        self.bodies.append(body)
        return body


@dataclass(frozen=True)
class View:
    """A named camera: intrinsics plus camera-to-world pose (OpenCV camera axes)."""

    name: str
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray
