"""Camshaft pallet scenes (the depalletizing paper's Table 1): 8-12 layers of 16 camshafts on a 1200 x 1200 mm
pallet, neighbours alternating head-to-tail, a partially emptied top layer, and an FM811-like camera 0.8 m above
the top layer at one of two gantry stations (the 0.94 x 0.70 m view at 0.8 m cannot hold the whole pallet).

World frame: pallet centre, deck top at z = 0, z up; shafts lie along world x, rows run along world y. Layers are
stacked aligned (each shaft above the one below, head directions alternating between layers too). Only the layers
that can be seen are meshed: the top non-empty layer and every layer down to the first full one; the layers below
are one box ("stack" block) whose top is the bottom of the lowest meshed layer. The stack's height is the real one.

Randomness: scene i of seed S uses ``default_rng([S, i, stream, ...])``: the product and layer count (stream 0),
layer k's jitter and lobe phases (stream 1, k), the camera mount (stream 2), sensor noise (stream 3, capture), and
with ``PalletConfig.variation`` other than "default" the pallet's look (stream 4: shaft geometry, finish, layer
pattern, separators, deck, light, sensor noise; ``pallet_variation.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.errors import UsageError
from cellsight.core.geometry import project_points
from cellsight.core.transforms import invert, make_transform, rotation_about
from cellsight.sim import primitives as prim
from cellsight.sim.render import RenderConfig
from cellsight.sim.scene import Body, Light, Material, Scene, View
from cellsight.sim.scenes.pallet_variation import DECKS, PalletLook, draw_look, get_variation
from cellsight.sim.sensors import get_sensor

CLASSES = {0: "background", 1: "pallet", 2: "stack", 3: "camshaft"}
PALLET_ID, STACK_ID, FIRST_PART_ID = 1, 2, 3
_SCENE, _LAYER, _VIEW, _SENSOR = 0, 1, 2, 3
#: Table 1 of the paper: length classes (m) and the 10-16 kg mass range split evenly across them (assumed).
LENGTH_CLASSES = {"short": (0.50, 0.60), "medium": (0.60, 0.70), "long": (0.70, 0.80)}
MASS_KG = {"short": (10.0, 12.0), "medium": (12.0, 14.0), "long": (14.0, 16.0)}
#: Cylinder segments of every camshaft part (modest triangle counts: ~1 300 triangles a shaft).
SEGMENTS = 24
_R_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # primitive +z axis -> shaft +x axis


@dataclass(frozen=True)
class CamshaftSpec:
    """One product. Shaft frame: origin on the axis at the tail end, +x toward the head, z up. The body has
    ``diameter_m`` (the paper's section diameter); ``lobes`` eccentric cam lobes rise ``lobe_lift_m`` above it; the
    T-shaped head is a neck plus a flange of ``head_radius_m``; the spline tail is narrower (``tail_radius_m``)."""

    length_m: float
    diameter_m: float
    mass_kg: float
    lobes: int = 8
    lobe_width_m: float = 0.016
    lobe_lift_m: float = 0.006
    head_radius_m: float = 0.032
    head_length_m: float = 0.012
    neck_radius_m: float = 0.020
    neck_length_m: float = 0.030
    tail_radius_m: float = 0.015
    tail_length_m: float = 0.045
    journals: int = 0  # bearing journals between the lobes (none on the default product)
    journal_width_m: float = 0.022
    journal_lift_m: float = 0.0025

    @property
    def radius_m(self) -> float:
        return self.diameter_m / 2

    def mesh(self, lobe_phases: np.ndarray) -> prim.Mesh:
        """Triangle mesh in the shaft frame; ``lobe_phases`` (lobes,) rad give each lobe's eccentric direction."""
        def along(m: prim.Mesh, x0: float) -> prim.Mesh:
            return m.transformed(make_transform(_R_X, [x0, 0.0, 0.0]))

        r, L = self.radius_m, self.length_m
        x_neck = L - self.head_length_m - self.neck_length_m
        parts = [
            along(prim.ridged_cylinder(self.tail_radius_m, self.tail_length_m, ridges=12, depth=0.0012), 0.0),
            along(prim.cylinder(r, x_neck - self.tail_length_m, SEGMENTS), self.tail_length_m),
            along(prim.cylinder(self.neck_radius_m, self.neck_length_m, SEGMENTS, bottom=False), x_neck),
            along(prim.cylinder(self.head_radius_m, self.head_length_m, SEGMENTS), L - self.head_length_m),
        ]
        xs = np.linspace(self.tail_length_m + 0.05, x_neck - 0.05 - self.lobe_width_m, self.lobes)
        rl = r + self.lobe_lift_m / 2
        for x0, phi in zip(xs, lobe_phases):
            e = self.lobe_lift_m / 2  # an offset circle: max radius r + lift, min radius r
            lobe = prim.cylinder(rl, self.lobe_width_m, SEGMENTS).transformed(
                make_transform(None, [e * math.cos(phi), e * math.sin(phi), 0.0]))
            parts.append(along(lobe, float(x0)))
        if self.journals:
            xj = np.linspace(xs[0], xs[-1] + self.lobe_width_m - self.journal_width_m, self.journals + 2)[1:-1]
            for x0 in xj:
                parts.append(along(prim.cylinder(r + self.journal_lift_m, self.journal_width_m, SEGMENTS), float(x0)))
        return prim.Mesh.concat(parts)

    def to_dict(self) -> dict[str, Any]:
        d = {k: round(float(v), 6) if isinstance(v, float) else v for k, v in self.__dict__.items()}
        if not self.journals:  # the default product's gt.json stays as it was
            for k in ("journals", "journal_width_m", "journal_lift_m"):
                d.pop(k)
        return d


@dataclass(frozen=True)
class PalletConfig:
    """Scene randomisation and camera set-up (ranges inclusive). Defaults follow the issue and the paper."""

    length_class: str = "medium"
    layers: tuple[int, int] = (8, 12)
    top_remaining: tuple[int, int] = (1, 16)  # shafts left on the (partially emptied) top layer
    rows: int = 16  # shafts per layer
    row_pitch_m: float = 0.075  # 1200 mm / 16
    layer_pitch_m: float = 0.060  # flange diameter 64 mm rests partly in the gap: assumed
    jitter_mm: float = 3.0  # uniform +- of each shaft's position, x and y
    yaw_jitter_deg: float = 1.0
    diameter_m: tuple[float, float] = (0.042, 0.045)
    pallet_size_m: float = 1.2
    pallet_height_m: float = 0.144  # EUR-pallet height
    camera_height_m: float = 0.8  # above the top layer's top surface
    stations_y_m: tuple[float, ...] = (-0.3, 0.3)  # gantry stations along world y
    camera_tilt_deg: float = 0.5  # uniform +- mount tilt about x and y (drawn once per scene)
    sensor: str = "fm811"
    #: "default" (the scenes above), "randomised" (training) or "shifted" (held out): pallet_variation.py
    variation: str = "default"
    image_scale: float = 1.0  # < 1 renders a smaller image with the same field of view (tests)
    render: RenderConfig = field(default_factory=lambda: RenderConfig(
        exposure_jitter=0.08, wb_jitter=0.02, blur_sigma_px=0.5, read_noise=0.004, shot_noise=0.0005))


@dataclass
class Part:
    """A camshaft on the pallet: ``T_world_part`` in the shaft frame of ``CamshaftSpec``; ``id`` is its instance id."""

    id: int
    layer: int
    row: int
    T_world_part: np.ndarray
    lobe_phases: np.ndarray

    def head_dir_world(self) -> np.ndarray:
        return self.T_world_part[:3, 0].copy()

    def axis_point_world(self, s_m: float) -> np.ndarray:
        return self.T_world_part[:3, 3] + s_m * self.T_world_part[:3, 0]


@dataclass
class PalletScene:
    """The whole stack plus the set of shafts still ``present``; ``remove`` them as the robot picks."""

    seed: int
    index: int
    config: PalletConfig
    spec: CamshaftSpec
    n_layers: int
    parts: dict[int, Part]
    present: set[int]
    T_world_robot: np.ndarray
    R_mount: np.ndarray  # camera mount rotation (world <- camera), tilt included
    _meshes: dict[int, prim.Mesh] = field(default_factory=dict, repr=False)
    look: PalletLook | None = None  # the drawn variation (None: the default scene)

    # ---- geometry -------------------------------------------------------------------------------------------
    def axis_z(self, layer: int) -> float:
        return self.spec.head_radius_m + layer * self.config.layer_pitch_m

    def top_z(self) -> float:
        """Height (m) of the highest present shaft's body top; the deck (0) when empty."""
        layers = [self.parts[i].layer for i in self.present]
        return self.axis_z(max(layers)) + self.spec.radius_m if layers else 0.0

    def grasp_world(self, pid: int) -> np.ndarray:
        """Ground-truth grasp point: centre of the full tail-to-head box, on the body's top surface."""
        return self.parts[pid].axis_point_world(self.spec.length_m / 2) + np.array([0.0, 0.0, self.spec.radius_m])

    def covered(self, pid: int) -> bool:
        """True when a present shaft of a higher layer overlaps this one's footprint (lobes included)."""
        p, reach = self.parts[pid], 2 * (self.spec.radius_m + self.spec.lobe_lift_m)
        s = np.linspace(0, self.spec.length_m, 24)
        pts = p.T_world_part[:3, 3][None, :2] + s[:, None] * p.T_world_part[:3, 0][None, :2]
        for q in (self.parts[i] for i in self.present):
            if q.layer <= p.layer:
                continue
            o, a = q.T_world_part[:3, 3][:2], q.T_world_part[:3, 0][:2]
            t = np.clip((pts - o) @ a, 0, self.spec.length_m)
            if np.min(np.linalg.norm(pts - (o + t[:, None] * a), axis=1)) < reach:
                return True
        return False

    def meshed_layers(self) -> list[int]:
        """Top non-empty layer down to the first full layer (what the camera can see)."""
        per = {k: 0 for k in range(self.n_layers)}
        for i in self.present:
            per[self.parts[i].layer] += 1
        top = max((k for k, n in per.items() if n), default=-1)
        out = []
        for k in range(top, -1, -1):
            out.append(k)
            if per[k] == self.config.rows:
                break
        return out

    def remove(self, pid: int) -> None:
        self.present.discard(pid)

    # ---- rendering ------------------------------------------------------------------------------------------
    def part_mesh(self, pid: int) -> prim.Mesh:
        if pid not in self._meshes:
            self._meshes[pid] = self.spec.mesh(self.parts[pid].lobe_phases)
        return self._meshes[pid]

    def build_scene(self) -> Scene:
        c, look = self.config, self.look
        amb = (0.22, 0.22, 0.23) if look is None else (look.ambient, look.ambient, look.ambient * 1.045)
        scene = Scene(ambient=amb)
        wood = Material((0.42, 0.30, 0.18), specular=0.05, roughness=0.8, texture="wood", texture_scale_m=0.01,
                        texture_strength=0.2, texture_seed=self.seed)
        if look is not None:
            alb, spec, rough, tex, strength = DECKS[look.deck]
            wood = Material(alb, specular=spec, roughness=rough, texture=tex, texture_scale_m=0.01,
                            texture_strength=strength, texture_seed=self.seed)
        scene.add(Body("pallet", prim.box((c.pallet_size_m, c.pallet_size_m, c.pallet_height_m)),
                       make_transform(None, [0, 0, -c.pallet_height_m / 2]), wood, 1, PALLET_ID))
        layers = self.meshed_layers()
        if layers and layers[-1] > 0:  # the unseen lower layers as one block of the stack's footprint
            h = self.axis_z(layers[-1]) - c.layer_pitch_m / 2
            size = (self.spec.length_m + 0.02, c.rows * c.row_pitch_m, h)
            scene.add(Body("stack", prim.box(size), make_transform(None, [0, 0, h / 2]),
                           Material((0.25, 0.25, 0.26), specular=0.2, roughness=0.5), 2, STACK_ID))
        steel = Material((0.56, 0.57, 0.58), specular=0.6, roughness=0.35, metallic=True, texture="brushed",
                         texture_scale_m=0.001, texture_strength=0.1, texture_seed=self.seed + 1)
        if look is not None:
            steel = Material(look.albedo, specular=look.specular, roughness=look.roughness, metallic=True,
                             texture=look.texture, texture_scale_m=0.001 if look.texture == "brushed" else 0.003,
                             texture_strength=look.texture_strength, texture_seed=self.seed + 1)
            self._add_separators(scene, layers)
        for pid in sorted(self.present):
            if self.parts[pid].layer in layers:
                scene.add(Body("camshaft", self.part_mesh(pid), self.parts[pid].T_world_part, steel, 3, pid))
        top = self.top_z()
        if look is not None:
            for lamp in look.lights:
                p = np.array([lamp["offset_m"][0], lamp["offset_m"][1], top + lamp["offset_m"][2]])
                scene.lights.append(Light("point", tuple(p), intensity=lamp["level"] * float(np.sum(
                    (p - [0, 0, top]) ** 2)), color=tuple(lamp["color"])))
            return scene
        # Two hall lights, off the camera axis so the specular highlight of a shaft falls beside its top line.
        for x, y in ((1.2, 0.9), (-1.0, -1.1)):
            p = np.array([x, y, top + 2.2])
            scene.lights.append(Light("point", tuple(p), intensity=0.55 * float(np.sum((p - [0, 0, top]) ** 2))))
        return scene

    def _add_separators(self, scene: Scene, layers: list[int]) -> None:
        """Thin sheets (class "stack") on every meshed layer that carries another: seen where the top layer is
        partly emptied, instead of the shafts below."""
        t = self.look.separator_m if self.look is not None else 0.0
        top = max((self.parts[i].layer for i in self.present), default=-1)
        if t <= 0:
            return
        s, c = self.spec, self.config
        size = (s.length_m + 0.04, c.rows * c.row_pitch_m + 0.02, t)
        board = Material(self.look.separator_color, specular=0.05, roughness=0.9, texture="grain",
                         texture_scale_m=0.004, texture_strength=0.1, texture_seed=self.seed + 2)
        for k in layers:
            if k < top:
                z = self.axis_z(k) + s.radius_m + max(s.lobe_lift_m, s.journal_lift_m) + 0.002 + t / 2
                scene.add(Body("separator", prim.box(size), make_transform(None, [0, 0, z]), board, 2, STACK_ID))

    def sensor(self) -> Any:
        """The sensor model of ``config.sensor``, its depth noise scaled by the variation's ``noise_scale``."""
        sensor = get_sensor(self.config.sensor)
        k = 1.0 if self.look is None else self.look.noise_scale
        if k != 1.0 and hasattr(sensor, "s1_m"):
            sensor = replace(sensor, s1_m=sensor.s1_m * k, s2_m=sensor.s2_m * k)
        elif k != 1.0 and hasattr(sensor, "subpixel_sigma"):
            sensor = replace(sensor, subpixel_sigma=sensor.subpixel_sigma * k)
        return sensor

    def intrinsics(self) -> Any:
        K = get_sensor(self.config.sensor).default_intrinsics()
        return K if self.config.image_scale == 1.0 else K.scaled(self.config.image_scale)

    def view(self, station: int, top_z_m: float | None = None) -> View:
        """Camera at gantry ``station``, ``camera_height_m`` above the current top layer (or above ``top_z_m``, world
        z, where the lift was set from a measurement), looking down."""
        c = self.config
        if not 0 <= station < len(c.stations_y_m):
            raise UsageError(f"station {station} does not exist (0..{len(c.stations_y_m) - 1})")
        top = self.top_z() if top_z_m is None else top_z_m
        T = make_transform(self.R_mount, [0.0, c.stations_y_m[station], top + c.camera_height_m])
        return View(f"station{station}", self.intrinsics(), T)

    def T_robot_camera(self, view: View) -> np.ndarray:
        """The true hand-eye transform of a view (robot base <- camera)."""
        return invert(self.T_world_robot) @ view.T_world_camera

    # ---- ground truth ---------------------------------------------------------------------------------------
    def ground_truth(self) -> dict[str, Any]:
        parts = []
        for pid in sorted(self.present):
            p = self.parts[pid]
            parts.append({
                "id": pid, "layer": p.layer, "row": p.row, "T_world_part": np.round(p.T_world_part, 9).tolist(),
                "head_dir_world": _r(p.head_dir_world()), "grasp_world_m": _r(self.grasp_world(pid)),
                "covered": self.covered(pid), "top_layer": p.layer == max(self.parts[i].layer for i in self.present),
            })
        return {
            "format": "cellsight-pallet-gt/1", "seed": self.seed, "scene_index": self.index,
            "length_class": self.config.length_class, "camshaft": self.spec.to_dict(), "layers": self.n_layers,
            "rows": self.config.rows, "meshed_layers": self.meshed_layers(),
            "T_world_robot": np.round(self.T_world_robot, 9).tolist(), "parts": parts,
            "classes": {str(k): v for k, v in CLASSES.items()},
            **({} if self.look is None else {"variation": self.look.to_dict()}),
        }

    def view_ground_truth(self, view: View, instance_ids: np.ndarray) -> dict[str, Any]:
        """Per view: T_world_camera, T_robot_camera and per shaft its grasp point in the camera frame, visible pixels
        and visible fraction (visible pixels / pixels of its unoccluded silhouette, image border included)."""
        T_cw, K = invert(view.T_world_camera), view.intrinsics
        counts = np.bincount(instance_ids.ravel(), minlength=max(self.present, default=0) + 1)
        per = {}
        for pid in sorted(self.present):
            g = T_cw[:3, :3] @ self.grasp_world(pid) + T_cw[:3, 3]
            vis = int(counts[pid]) if pid < len(counts) else 0
            full = self._silhouette_px(pid, T_cw, K) if vis else 0.0
            per[str(pid)] = {"grasp_camera_m": _r(g), "grasp_px": _r(project_points(g, K)[0][0]),
                             "visible_px": vis, "visible_fraction": round(min(vis / full, 1.0), 4) if full else 0.0}
        return {"T_world_camera": np.round(view.T_world_camera, 9).tolist(),
                "T_robot_camera": np.round(self.T_robot_camera(view), 9).tolist(), "parts": per}

    def _silhouette_px(self, pid: int, T_cw: np.ndarray, K: Any, scale: float = 0.5) -> float:
        """Unoccluded silhouette area (full-resolution pixels), rasterised at ``scale`` on a canvas twice the
        image size so that the part outside the image counts too."""
        m = self.part_mesh(pid)
        P = (m.vertices @ self.parts[pid].T_world_part[:3, :3].T + self.parts[pid].T_world_part[:3, 3])
        P = P @ T_cw[:3, :3].T + T_cw[:3, 3]
        # Image pixels shifted by half the image size: the image sits in the middle of the canvas.
        uv = project_points(P, K)[0] + np.array([K.width / 2, K.height / 2])
        canvas = np.zeros((int(2 * K.height * scale), int(2 * K.width * scale)), np.uint8)
        tri = np.round(uv[m.triangles] * scale * 4).astype(np.int32)  # 2 fractional bits
        cv2.fillPoly(canvas, list(tri), 1, shift=2)
        return float(canvas.sum()) / scale**2


def _r(v: Any) -> list[float]:
    return [round(float(x), 7) for x in np.asarray(v).ravel()]


def make_pallet_scene(seed: int, index: int, config: PalletConfig | None = None) -> PalletScene:
    """Build pallet ``index`` of a run seeded ``seed`` (same result whatever the run's length)."""
    c = config or PalletConfig()
    if c.length_class not in LENGTH_CLASSES:
        raise UsageError(f"unknown length class {c.length_class!r}; choose one of {', '.join(LENGTH_CLASSES)}")
    get_variation(c.variation)
    look = draw_look(c.variation, seed, index, c.length_class)
    c = c if look is None else _apply_look(c, look)
    if not (0 <= c.layers[0] <= c.layers[1] and 0 <= c.top_remaining[0] <= c.top_remaining[1] <= c.rows):
        raise UsageError(f"bad layer/top_remaining ranges {c.layers} / {c.top_remaining} (rows {c.rows})")
    rng = np.random.default_rng([seed, index, _SCENE])
    lo, hi = LENGTH_CLASSES[c.length_class]
    spec = CamshaftSpec(round(float(rng.uniform(lo, hi)), 4), round(float(rng.uniform(*c.diameter_m)), 5),
                        round(float(rng.uniform(*MASS_KG[c.length_class])), 2))
    if look is not None:  # the look's shaft: its length, a diameter inside its line's range, mass ~ length
        spec = replace(spec, length_m=look.length_m, diameter_m=round(sum(look.diameter_range_m) / 2, 5),
                       mass_kg=round(spec.mass_kg * look.length_m / ((lo + hi) / 2), 2), **look.shaft)
    n_layers = int(rng.integers(c.layers[0], c.layers[1] + 1))
    n_top = int(rng.integers(c.top_remaining[0], c.top_remaining[1] + 1))
    top_rows = set(rng.choice(c.rows, n_top, replace=False).tolist()) if n_layers else set()
    parts: dict[int, Part] = {}
    L, j = spec.length_m, c.jitter_mm / 1000
    for k in range(n_layers):
        lr = np.random.default_rng([seed, index, _LAYER, k])
        for row in range(c.rows):
            d = lr.uniform(-j, j, 2)
            yaw = math.radians(lr.uniform(-c.yaw_jitter_deg, c.yaw_jitter_deg))
            phases = lr.uniform(0, 2 * math.pi, spec.lobes)
            head = 1 if (row + k) % 2 == 0 else -1  # neighbours (and layers) alternate head-to-tail
            R = rotation_about("z", yaw + (0.0 if head > 0 else math.pi))
            centre = np.array([d[0], (row - (c.rows - 1) / 2) * c.row_pitch_m + d[1], 0.0])
            if look is not None:  # every other layer offset across the rows: neighbours of the next overlap
                centre[1] += (k % 2) * look.layer_offset_m
            origin = centre - R[:, 0] * L / 2
            origin[2] = spec.head_radius_m + k * c.layer_pitch_m
            pid = FIRST_PART_ID + k * c.rows + row
            parts[pid] = Part(pid, k, row, make_transform(R, origin), phases)
    present = {pid for pid, p in parts.items() if p.layer < n_layers - 1 or p.row in top_rows}
    vr = np.random.default_rng([seed, index, _VIEW])
    tilt = np.radians(vr.uniform(-c.camera_tilt_deg, c.camera_tilt_deg, 2))
    R_mount = np.diag([1.0, -1.0, -1.0]) @ rotation_about("x", tilt[0]) @ rotation_about("y", tilt[1])
    # Robot base beside the pallet (in front of it along -y), turned to face it.
    T_world_robot = make_transform(rotation_about("z", math.pi / 2), [0.0, -1.05, 0.0])
    return PalletScene(seed, index, c, spec, n_layers, parts, present, T_world_robot, R_mount, look=look)


def _apply_look(c: PalletConfig, look: PalletLook) -> PalletConfig:
    """The config a varied pallet really has (rows, pitches, jitter, the line's diameter range, mount tilt), so that
    every reader of ``PalletScene.config`` (the pick loop, the benchmarks) sees the drawn stack."""
    s = look.shaft
    lift = max(s["lobe_lift_m"], s["journal_lift_m"])
    r = sum(look.diameter_range_m) / 4
    pitch = 2 * (r + lift) + look.separator_m + 0.004  # lobes of two layers never interpenetrate
    return replace(c, rows=look.rows, row_pitch_m=look.row_pitch_m, layer_pitch_m=round(pitch, 5),
                   jitter_mm=look.jitter_mm, yaw_jitter_deg=look.yaw_jitter_deg, diameter_m=look.diameter_range_m,
                   camera_tilt_deg=look.tilt_deg,
                   pallet_size_m=max(c.pallet_size_m, look.rows * look.row_pitch_m + 0.05),
                   top_remaining=(min(c.top_remaining[0], look.rows), min(c.top_remaining[1], look.rows)))


def sensor_rng(scene: PalletScene, capture_index: int) -> np.random.Generator:
    return np.random.default_rng([scene.seed, scene.index, _SENSOR, capture_index])


def write_pallet_scene(out_dir: str | Path, seed: int, index: int, config: PalletConfig | None = None) -> Path:
    """Render pallet ``index`` from every station and write ``station{k}/`` frame folders (with instances.png,
    classes.png and the view's GT in meta.json) plus ``gt.json``. Returns the folder."""
    from cellsight.sim.capture import capture, write_capture, write_json
    from cellsight.sim.render import Renderer

    ps = make_pallet_scene(seed, index, config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renderer, sensor = Renderer(ps.build_scene()), ps.sensor()
    gt = ps.ground_truth()
    gt["views"] = {}
    for k in range(len(ps.config.stations_y_m)):
        view = ps.view(k)
        cap = capture(renderer, view, sensor, ps.config.render, sensor_rng(ps, k))
        vgt = ps.view_ground_truth(view, cap.instance_ids)
        write_capture(cap, out / view.name, {"scene_index": index, "seed": seed,
                                             "T_robot_camera": vgt["T_robot_camera"]})
        gt["views"][view.name] = vgt
    write_json(out / "gt.json", gt)
    return out


def with_overrides(config: PalletConfig, **kw: Any) -> PalletConfig:
    """``dataclasses.replace`` for callers that build configs from CLI options."""
    return replace(config, **kw)
