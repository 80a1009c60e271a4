"""Tube-rack scenes: a rack from rack.yaml on a table, 0-50 leaning tubes of 1-4 types, a global view from above
the rack and local views from an in-hand camera above any slot, with exact ground truth.

Randomness is split into independent streams seeded from (seed, index, stream, ...), so scene i of seed S is the
same whatever N is, and adding local views does not change the global view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import UsageError
from cellsight.core.geometry import project_points
from cellsight.core.rack import RackModel
from cellsight.core.transforms import invert, make_transform
from cellsight.sim import primitives as prim
from cellsight.sim.appearance import APPEARANCES, DrawnAppearance, draw_appearance
from cellsight.sim.render import RenderConfig
from cellsight.sim.scene import Body, Light, Material, Scene, View
from cellsight.sim.scenes.tube_types import TubeType, get_types
from cellsight.sim.sensors import get_sensor

CLASSES = {0: "background", 1: "table", 2: "rack", 3: "tube", 4: "cap"}
CLASS_ID = {v: k for k, v in CLASSES.items()}
TABLE_ID, RACK_ID = 1, 2
# Random streams (see module docstring).
_SCENE, _GLOBAL_VIEW, _LOCAL_VIEW, _SENSOR, _EXPOSURE, _APPEARANCE = 0, 1, 2, 3, 4, 5

RACK_COLORS = {
    "white": (236, 236, 232), "grey": (150, 152, 158), "blue": (54, 88, 168), "green": (64, 146, 92),
    "yellow": (228, 196, 58), "black": (40, 40, 44),
}
TABLES = [
    dict(albedo=(150, 112, 76), texture="wood", texture_scale_m=0.004, texture_strength=0.25, specular=0.05),
    dict(albedo=(118, 118, 124), texture="speckle", texture_scale_m=0.003, texture_strength=0.15, specular=0.1),
    dict(albedo=(48, 60, 54), texture="grain", texture_scale_m=0.002, texture_strength=0.2, specular=0.02),
    dict(albedo=(206, 206, 200), texture="speckle", texture_scale_m=0.002, texture_strength=0.08, specular=0.15),
    dict(albedo=(150, 150, 156), texture="brushed", texture_scale_m=0.001, texture_strength=0.12, specular=0.4,
         roughness=0.3, metallic=True),
]


def srgb_to_linear(c: tuple[int, int, int] | tuple[float, ...]) -> tuple[float, float, float]:
    """8-bit sRGB colour -> linear reflectance in [0, 1] (the renderer works in linear light)."""
    x = np.asarray(c, float) / 255.0
    lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    return tuple(float(v) for v in lin)  # type: ignore[return-value]


@dataclass(frozen=True)
class TubeRackConfig:
    """Scene randomisation. Ranges are inclusive (min, max)."""

    tubes: tuple[int, int] = (10, 50)
    types: tuple[int, int] = (1, 4)
    type_names: tuple[str, ...] | None = None
    sensor: str = "d405"
    rack_offset_mm: float = 10.0  # uniform +- on the table, each axis (the paper's localisation error)
    rack_yaw_deg: float = 4.0
    camera_tilt_deg: float = 2.0  # uniform +- about the camera's x and y axes (positioning error)
    camera_offset_mm: float = 2.0
    global_height_m: float = 0.32  # camera above the table for the global view
    local_height_m: float = 0.21  # in-hand camera above the table for local views
    lean_probability: float = 0.4  # share of tubes resting against the slot wall at maximum tilt
    image_size: tuple[int, int] | None = None  # (width, height); None = the sensor's default. Same field of view.
    rack_colors: tuple[str, ...] | None = None  # restrict the rack colours drawn (names of RACK_COLORS)
    # The cell's exposure: a white surface at the rack's top images at this linear level (uniform in the range, per
    # scene; the camera's exposure jitter comes on top). None keeps the raw light intensities.
    white_level: tuple[float, float] | None = (0.75, 0.95)
    render: RenderConfig = field(default_factory=lambda: RenderConfig(
        exposure_jitter=0.12, wb_jitter=0.03, blur_sigma_px=0.6, read_noise=0.004, shot_noise=0.0006))
    # "default", or "shifted": light colour, direction and level, exposure, white balance, tone curve and rack
    # colours outside the default ranges (``cellsight.sim.appearance``); the geometry and ground truth stay the same.
    appearance: str = "default"


@dataclass
class PlacedTube:
    """A tube in its slot: pose in the rack frame, its instance ids, and geometry for ground truth."""

    row: int
    col: int
    type: TubeType
    T_rack_tube: np.ndarray  # tube frame: origin at the bottom centre, z along the axis toward the cap
    tilt_deg: float
    tube_id: int
    cap_id: int

    @property
    def axis_rack(self) -> np.ndarray:
        return self.T_rack_tube[:3, 2].copy()

    @property
    def cap_center_rack(self) -> np.ndarray:
        return self.T_rack_tube[:3, 3] + self.axis_rack * self.type.cap_top_mm / 1000.0


def _rng(seed: int, index: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, index, *stream])


def _tilt_pose(rack: RackModel, t: TubeType, row: int, col: int, tilt: float, phi: float, frac: float) -> np.ndarray:
    """Tube pose leaning by ``tilt`` (rad) toward azimuth ``phi``; ``frac`` in [0, 1] picks the bottom position
    within the feasible range along the lean direction (1 = against the wall at the floor)."""
    R_hole, r_t, H = rack.slot_diameter_mm / 2000, t.diameter_mm / 2000, rack.well_depth_m
    half = r_t / math.cos(tilt)
    lo, hi = -R_hole + half, R_hole - half - H * math.tan(tilt)
    x0 = hi + (lo - hi) * frac if hi >= lo else (lo + hi) / 2
    u = np.array([math.cos(phi), math.sin(phi)])
    xy = rack.slot_xy(row, col) + x0 * u
    z = rack.base_height_mm / 1000 + r_t * math.sin(tilt)
    R = Rotation.from_rotvec(tilt * np.array([-math.sin(phi), math.cos(phi), 0.0])).as_matrix()
    return make_transform(R, [xy[0], xy[1], z])


def _place_tubes(rack: RackModel, slots: list[tuple[int, int]], types: list[TubeType], rng: np.random.Generator,
                 lean_p: float) -> list[tuple[TubeType, np.ndarray, float]]:
    params = []
    for (r, c), t in zip(slots, types):
        tmax = math.radians(rack.max_tilt_deg(t.diameter_mm))
        lean = rng.random() < lean_p
        tilt = tmax if lean else tmax * rng.random()
        params.append([tilt, rng.uniform(0, 2 * math.pi), 1.0 if lean else rng.random()])
    # Caps of tubes leaning toward each other must not intersect: halve both tilts until they are clear.
    for _ in range(30):
        poses = [_tilt_pose(rack, t, r, c, *p) for (r, c), t, p in zip(slots, types, params)]
        tops = np.array([P[:3, 3] + P[:3, 2] * t.cap_top_mm / 1000 for P, t in zip(poses, types)]).reshape(-1, 3)
        radii = np.array([t.cap_diameter_mm / 2000 for t in types])
        clash = False
        for i in range(len(slots)):
            d = np.linalg.norm(tops[:, :2] - tops[i, :2], axis=1)
            near = np.flatnonzero((d < radii + radii[i] + 0.0005) & (np.arange(len(slots)) != i))
            for j in near:
                clash = True
                for k in (i, j):
                    params[k][0] *= 0.5
                    params[k][2] = 0.5
        if not clash:
            break
    return [(t, _tilt_pose(rack, t, r, c, *p), math.degrees(p[0])) for (r, c), t, p in zip(slots, types, params)]


def _cap_bodies(t: TubeType, T_world_tube: np.ndarray, cap_id: int, rng: np.random.Generator) -> list[Body]:
    rc, hc = t.cap_diameter_mm / 2000, t.cap_height_mm / 1000
    z0 = (t.length_mm - t.cap_overlap_mm) / 1000
    T_cap = T_world_tube @ make_transform(None, [0, 0, z0])
    mat = Material(srgb_to_linear(t.cap_color), specular=0.25, roughness=0.35, texture="grain",
                   texture_scale_m=0.0008, texture_strength=0.04, texture_seed=int(rng.integers(1 << 30)))
    cid = CLASS_ID["cap"]
    if t.cap_style == "screw":
        bodies = [Body("cap", prim.ridged_cylinder(rc, hc), T_cap, mat, cid, cap_id)]
    else:
        bodies = [Body("cap", prim.cylinder(rc, hc, bottom=False), T_cap, mat, cid, cap_id)]
    if t.cap_style == "raised":
        knob = prim.cylinder(t.knob_diameter_mm / 2000, t.knob_height_mm / 1000, bottom=False)
        bodies.append(Body("cap_knob", knob, T_cap @ make_transform(None, [0, 0, hc]), mat, cid, cap_id))
    if t.cap_style == "ring" and t.ring_color is not None:
        ring_mat = Material(srgb_to_linear(t.ring_color), specular=0.25, roughness=0.35)
        ring = prim.annulus(0.62 * rc, rc, 0.0006)
        bodies.append(Body("cap_ring", ring, T_cap @ make_transform(None, [0, 0, hc]), ring_mat, cid, cap_id))
    return bodies


def _rack_bodies(rack: RackModel, T_world_rack: np.ndarray, color: tuple[int, int, int], seed: int) -> list[Body]:
    sx, sy, sz = (s / 1000 for s in rack.size_mm)
    top, base = rack.top_height_mm / 1000, rack.base_height_mm / 1000
    px, py = (p / 1000 for p in rack.pitch_mm)
    mat = Material(srgb_to_linear(color), specular=0.15, roughness=0.45, texture="grain", texture_scale_m=0.001,
                   texture_strength=0.05, texture_seed=seed)
    plate = prim.plate_with_holes(sx, sy, px, py, rack.cols, rack.rows, rack.slot_diameter_mm / 2000, top, top - base)
    parts = [plate]
    w = 0.002  # rim wall thickness
    for cx, cy, lx, ly in ((0, sy / 2 - w / 2, sx, w), (0, -sy / 2 + w / 2, sx, w),
                           (sx / 2 - w / 2, 0, w, sy), (-sx / 2 + w / 2, 0, w, sy)):
        parts.append(prim.box((lx, ly, sz)).transformed(make_transform(None, [cx, cy, sz / 2])))
    return [Body("rack", prim.Mesh.concat(parts), T_world_rack, mat, CLASS_ID["rack"], RACK_ID)]


@dataclass
class TubeRackScene:
    """One simulated rack scene. ``views`` are built on demand: ``global_view()``, ``local_view(row, col)``."""

    seed: int
    index: int
    rack: RackModel
    config: TubeRackConfig
    scene: Scene
    T_world_rack: np.ndarray
    tubes: list[PlacedTube]
    intrinsics: CameraIntrinsics
    meta: dict[str, Any]

    def _down_camera(self, xy: np.ndarray, height: float, rng: np.random.Generator) -> np.ndarray:
        c = self.config
        off = rng.uniform(-c.camera_offset_mm, c.camera_offset_mm, 2) / 1000
        tilt = np.radians(rng.uniform(-c.camera_tilt_deg, c.camera_tilt_deg, 2))
        # Looking straight down: camera x = world x, camera y = world -y, camera z = world -z.
        R_down = np.diag([1.0, -1.0, -1.0])
        R = R_down @ Rotation.from_euler("xy", tilt).as_matrix()
        return make_transform(R, [xy[0] + off[0], xy[1] + off[1], height])

    def global_view(self) -> View:
        """Camera above the nominal rack centre (where the robot believes the rack is: the world origin)."""
        T = self._down_camera(np.zeros(2), self.config.global_height_m, _rng(self.seed, self.index, _GLOBAL_VIEW))
        return View("global", self.intrinsics, T)

    def local_view(self, row: int, col: int, T_world_rack_estimate: np.ndarray | None = None,
                   height_m: float | None = None) -> View:
        """In-hand camera above slot (row, col) of the rack where it is believed to be (default: nominal pose)."""
        T_est = np.eye(4) if T_world_rack_estimate is None else np.asarray(T_world_rack_estimate, float)
        xy = (T_est @ np.array([*self.rack.slot_xy(row, col), 0.0, 1.0]))[:2]
        rng = _rng(self.seed, self.index, _LOCAL_VIEW, row, col)
        T = self._down_camera(xy, height_m or self.config.local_height_m, rng)
        return View(f"local/r{row}_c{col}", self.intrinsics, T)

    def view_at(self, xy_rack: np.ndarray, name: str, key: int, T_world_rack_estimate: np.ndarray | None = None,
                height_m: float | None = None) -> View:
        """In-hand camera above an arbitrary rack-frame point (e.g. a planned view between slots); ``key`` picks
        its positioning-noise stream."""
        T_est = np.eye(4) if T_world_rack_estimate is None else np.asarray(T_world_rack_estimate, float)
        xy = (T_est @ np.array([xy_rack[0], xy_rack[1], 0.0, 1.0]))[:2]
        rng = _rng(self.seed, self.index, _LOCAL_VIEW, 1000 + key)
        return View(name, self.intrinsics, self._down_camera(xy, height_m or self.config.local_height_m, rng))

    def occupancy(self) -> np.ndarray:
        occ = np.zeros(self.rack.shape, bool)
        for t in self.tubes:
            occ[t.row, t.col] = True
        return occ

    def ground_truth(self) -> dict[str, Any]:
        """The scan's gt.json body without per-view entries (see docs/simulator.md)."""
        R, C = self.rack.shape
        grid: dict[str, list[list[Any]]] = {
            k: [[None] * C for _ in range(R)]
            for k in ("types", "cap_center_world_m", "tube_axis_world_m", "tube_tilt_deg", "tube_bottom_world_m",
                      "cap_diameter_mm", "cap_instance_id", "tube_instance_id")
        }
        occ = [[0] * C for _ in range(R)]
        Tw = self.T_world_rack
        instances = [{"id": TABLE_ID, "class": "table"}, {"id": RACK_ID, "class": "rack"}]
        for t in self.tubes:
            r, c = t.row, t.col
            occ[r][c] = 1
            grid["types"][r][c] = t.type.name
            grid["cap_center_world_m"][r][c] = _r6(Tw[:3, :3] @ t.cap_center_rack + Tw[:3, 3])
            grid["tube_axis_world_m"][r][c] = _r6(Tw[:3, :3] @ t.axis_rack)
            grid["tube_bottom_world_m"][r][c] = _r6(Tw[:3, :3] @ t.T_rack_tube[:3, 3] + Tw[:3, 3])
            grid["tube_tilt_deg"][r][c] = round(t.tilt_deg, 4)
            grid["cap_diameter_mm"][r][c] = t.type.cap_diameter_mm
            grid["cap_instance_id"][r][c] = t.cap_id
            grid["tube_instance_id"][r][c] = t.tube_id
            instances += [{"id": t.tube_id, "class": "tube", "slot": [r, c], "type": t.type.name},
                          {"id": t.cap_id, "class": "cap", "slot": [r, c], "type": t.type.name}]
        types_used = sorted({t.type.name for t in self.tubes})
        return {
            "format": "cellsight-tuberack-gt/1",
            "seed": self.seed,
            "scene_index": self.index,
            "rack": self.rack.name,
            "rows": R,
            "cols": C,
            "T_world_rack": np.round(Tw, 9).tolist(),
            "occupancy": occ,
            **grid,
            "type_catalogue": {n: next(t.type.to_dict() for t in self.tubes if t.type.name == n) for n in types_used},
            "classes": {str(k): v for k, v in CLASSES.items()},
            "instances": instances,
            **self.meta,
        }

    def view_ground_truth(self, view: View, instance_ids: np.ndarray) -> dict[str, Any]:
        """Per-view GT: T_world_camera, projected cap centres (u, v) and whether that pixel shows the cap."""
        R, C = self.rack.shape
        T_cam_world = invert(view.T_world_camera)
        K = view.intrinsics
        px: list[list[Any]] = [[None] * C for _ in range(R)]
        vis: list[list[Any]] = [[None] * C for _ in range(R)]
        Tw = self.T_world_rack
        for t in self.tubes:
            p = T_cam_world @ np.append(Tw[:3, :3] @ t.cap_center_rack + Tw[:3, 3], 1.0)
            if p[2] <= 0:
                continue
            uv, _ = project_points(p[None, :3], K)
            u, v = uv[0]
            px[t.row][t.col] = [round(float(u), 3), round(float(v), 3)]
            iu, iv = int(round(u)), int(round(v))
            inside = 0 <= iu < K.width and 0 <= iv < K.height
            vis[t.row][t.col] = bool(inside and instance_ids[iv, iu] == t.cap_id)
        return {"T_world_camera": np.round(view.T_world_camera, 9).tolist(), "cap_center_px": px, "cap_visible": vis}


def _r6(v: np.ndarray) -> list[float]:
    return [round(float(x), 7) for x in v]


def _set_exposure(scene: Scene, p_world: np.ndarray, white: float) -> None:
    """Scale every light and the ambient term so that a white, upward-facing surface at ``p_world`` images at
    ``white`` (linear, before the camera's own exposure jitter): the exposure an integrator sets once per cell so
    the rack's white parts do not clip. Scaling the lights is the same as scaling the camera gain in a linear
    renderer. Without it, bright caps clipped in some scenes (a yellow's red and green both at 1 reads as hue 60
    instead of ~47 degrees) and not in others."""
    e = float(np.mean(scene.ambient))
    for li in scene.lights:
        if li.kind == "point":
            L = np.asarray(li.position, float) - p_world
            d = float(np.linalg.norm(L))
            e += li.intensity * max(0.0, L[2] / d) / d**2
        else:
            e += li.intensity * max(0.0, -float(li.direction[2]) / float(np.linalg.norm(li.direction)))
    k = white / max(e, 1e-6)
    scene.lights = [replace(li, intensity=li.intensity * k) for li in scene.lights]
    scene.ambient = tuple(a * k for a in scene.ambient)


def _add_lights(scene: Scene, rng: np.random.Generator, look: DrawnAppearance | None) -> None:
    """A ceiling lamp somewhere above, sometimes a second oblique light, a tinted ambient term (drawn from ``rng``
    in this order whatever ``look``); ``look`` (a shifted appearance) then sets their colours, the lamp's position
    (same intensity at the rack) and the ambient."""
    lamp = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.9, 1.5)])
    k_lamp = float(rng.uniform(0.55, 0.9))
    if look is not None:
        lamp = np.array(look.lamp_xyz_m)
    scene.lights.append(Light("point", tuple(lamp), intensity=float(k_lamp * lamp @ lamp),
                              color=(1.0, 1.0, 1.0) if look is None else look.lamp_color))
    if rng.random() < 0.5:
        d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.6, 1.5)])
        scene.lights.append(Light("directional", direction=tuple(d / np.linalg.norm(d)),
                                  intensity=float(rng.uniform(0.15, 0.35)),
                                  color=(1.0, 1.0, 1.0) if look is None else look.light2_color))
    amb = rng.uniform(0.15, 0.32)
    tint = 1 + rng.uniform(-0.06, 0.06, 3)
    scene.ambient = tuple(float(x) for x in amb * tint) if look is None else look.ambient


def _appearance(config: TubeRackConfig, seed: int, index: int) -> DrawnAppearance | None:
    if config.appearance not in APPEARANCES:
        raise UsageError(f"unknown appearance {config.appearance!r}; choose {' or '.join(APPEARANCES)}")
    a = APPEARANCES[config.appearance]
    return None if a is None else draw_appearance(a, _rng(seed, index, _APPEARANCE))


def make_tuberack_scene(seed: int, index: int, config: TubeRackConfig | None = None,
                        rack: RackModel | None = None) -> TubeRackScene:
    """Build scene ``index`` of a run seeded ``seed`` (same result whatever the run's length)."""
    config = config or TubeRackConfig()
    look = _appearance(config, seed, index)
    rack = rack or RackModel.standard()
    rng = _rng(seed, index, _SCENE)
    catalogue = get_types(list(config.type_names) if config.type_names else None)
    n_slots = rack.rows * rack.cols
    hi = min(config.tubes[1], n_slots)  # a small rack holds fewer tubes than the default 10..50
    n_tubes = int(rng.integers(min(config.tubes[0], hi), hi + 1))
    if config.types[0] > len(catalogue):
        raise UsageError(f"asked for at least {config.types[0]} tube types but only {len(catalogue)} are available")
    n_types = int(rng.integers(config.types[0], min(config.types[1], len(catalogue)) + 1))
    n_types = min(n_types, n_tubes)  # a rack with k tubes holds at most k types
    chosen = [catalogue[i] for i in sorted(rng.choice(len(catalogue), n_types, replace=False))]
    slot_idx = np.sort(rng.choice(n_slots, n_tubes, replace=False))
    slots = [(int(i // rack.cols), int(i % rack.cols)) for i in slot_idx]
    # Every chosen type appears at least once; the remaining tubes draw their type at random.
    type_idx = np.concatenate([np.arange(n_types), rng.integers(0, max(n_types, 1), n_tubes - n_types)])
    types = [chosen[int(j)] for j in rng.permutation(type_idx)]

    dxy = rng.uniform(-config.rack_offset_mm, config.rack_offset_mm, 2) / 1000
    yaw = math.radians(rng.uniform(-config.rack_yaw_deg, config.rack_yaw_deg))
    T_world_rack = make_transform(Rotation.from_euler("z", yaw).as_matrix(), [dxy[0], dxy[1], 0.0])

    scene = Scene()
    tspec = dict(TABLES[int(rng.integers(len(TABLES)))])
    tspec["albedo"] = srgb_to_linear(tspec["albedo"])
    table_axis = (math.cos(a := rng.uniform(0, math.pi)), math.sin(a), 0.0)
    scene.add(Body("table", prim.plane(1.5, 1.5), np.eye(4),
                   Material(**tspec, texture_axis=table_axis, texture_seed=int(rng.integers(1 << 30))),
                   CLASS_ID["table"], TABLE_ID))
    colors = list(RACK_COLORS)
    rack_color_name = colors[int(rng.integers(len(colors)))]
    if config.rack_colors:  # drawn after the default draw so the other random streams are unchanged
        bad = [c for c in config.rack_colors if c not in RACK_COLORS]
        if bad:
            raise UsageError(f"unknown rack colour(s) {', '.join(bad)}; known: {', '.join(RACK_COLORS)}")
        rack_color_name = config.rack_colors[int(_rng(seed, index, _SCENE, 1).integers(len(config.rack_colors)))]
    rack_rgb = RACK_COLORS[rack_color_name]
    if look is not None and not config.rack_colors:  # a shifted appearance's own rack colours (none of ours)
        rack_color_name = look.rack_color
        rack_rgb = APPEARANCES[config.appearance].rack_colors[rack_color_name]  # type: ignore[union-attr]
    scene.bodies += _rack_bodies(rack, T_world_rack, rack_rgb, int(rng.integers(1 << 30)))

    tubes: list[PlacedTube] = []
    glass = Material((0.78, 0.8, 0.82), specular=0.5, roughness=0.12)
    for k, (t, T_rack_tube, tilt) in enumerate(_place_tubes(rack, slots, types, rng, config.lean_probability)):
        r, c = slots[k]
        tube_id, cap_id = 3 + 2 * k, 4 + 2 * k
        T_wt = T_world_rack @ T_rack_tube
        body_len = (t.length_mm - t.cap_overlap_mm + 1.0) / 1000
        scene.add(Body("tube", prim.cylinder(t.diameter_mm / 2000, body_len, top=False), T_wt, glass,
                       CLASS_ID["tube"], tube_id))
        scene.bodies += _cap_bodies(t, T_wt, cap_id, rng)
        tubes.append(PlacedTube(r, c, t, T_rack_tube, tilt, tube_id, cap_id))

    _add_lights(scene, rng, look)
    if config.white_level is not None:
        white = float(_rng(seed, index, _EXPOSURE).uniform(*config.white_level)) if look is None else look.white_level
        _set_exposure(scene, T_world_rack[:3, 3] + [0.0, 0.0, rack.top_height_mm / 1000], white)
    if look is not None:  # the camera's fixed white balance and tone curve travel with the scene's config
        config = replace(config, render=replace(config.render, white_balance=look.white_balance, gamma=look.gamma,
                                                s_curve=look.s_curve))

    sensor = get_sensor(config.sensor)
    meta = {"rack_color": rack_color_name, "table_texture": tspec["texture"], "n_lights": len(scene.lights),
            "sensor": sensor.name, "types_present": sorted({t.name for t in types})}
    K = sensor.default_intrinsics()
    if config.image_size is not None:
        w, h = config.image_size
        K = CameraIntrinsics.from_fov(w, h, math.degrees(2 * math.atan2(K.width / 2, K.fx)))
    return TubeRackScene(seed, index, rack, config, scene, T_world_rack, tubes, K, meta)


def write_tuberack_scan(out_dir: str | Path, seed: int, index: int, config: TubeRackConfig | None = None,
                        rack: RackModel | None = None, local_views: bool = False) -> Path:
    """Render scene ``index`` and write a scan folder: ``global/``, ``local/r{row}_c{col}/`` (one per occupied
    slot when ``local_views``), ``rack.yaml`` and ``gt.json``. Returns the folder."""
    from cellsight.sim.capture import capture, write_capture, write_json
    from cellsight.sim.render import Renderer

    trs = make_tuberack_scene(seed, index, config, rack)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(trs.scene)
    sensor = get_sensor(trs.config.sensor)
    gt = trs.ground_truth()
    views = [trs.global_view()]
    if local_views:
        views += [trs.local_view(t.row, t.col) for t in trs.tubes]
    gt["views"] = {}
    for k, view in enumerate(views):
        cap = capture(renderer, view, sensor, trs.config.render, _rng(seed, index, _SENSOR, k))
        vgt = trs.view_ground_truth(view, cap.instance_ids)
        write_capture(cap, out / view.name, {"scene_index": index, "seed": seed})  # ground truth: gt.json only
        gt["views"][view.name] = vgt
    trs.rack.to_yaml(out / "rack.yaml")
    write_json(out / "gt.json", gt)
    return out

