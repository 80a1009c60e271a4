"""Hard-drive scenes for the disassembly cell: a 3.5" drive of one of seven brands at one of six disassembly
stages on a tilting table, seen by a top-down monocular RGB camera (``top/``) and a stereo RGB-D camera at 45 deg
(``rgbd/``), with exact ground truth: part and screw instance masks, screw centres, and gaps (recesses below the
drive's reference surface) with volumes and extents.

Gap ground truth is measured, not declared: an orthographic height map of the drive (0.25 mm cells, cast straight
down the drive's z axis) is compared with the reference surface (the lid top with the lid on, else the rim of the
base casting); every 8-connected region deeper than ``GT_MIN_DEPTH_MM`` is a gap, its volume the integral of the
depth below the surface. Regions under ``GT_MIN_VOLUME_CM3`` are listed as ``ignore`` (neither hit nor miss).

World frame: the table centre at rest, z up. Scene i of seed S is the same whatever N is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.classes import CLASS_ID, CLASSES
from cellsight.core.errors import UsageError
from cellsight.core.files import write_image
from cellsight.core.transforms import look_at, make_transform
from cellsight.sim import primitives as prim
from cellsight.sim.render import RenderConfig
from cellsight.sim.scene import Body, Light, Material, Scene, View
from cellsight.sim.scenes import hdd_appearance as ha
from cellsight.sim.scenes import hdd_parts as hp
from cellsight.sim.scenes.hdd_parts import LENGTH_MM, LID_MM, STAGES, WIDTH_MM
from cellsight.sim.scenes.tuberack import srgb_to_linear

GT_CELL_MM = 0.25
GT_MIN_DEPTH_MM = 2.0
GT_MIN_VOLUME_CM3 = 0.2
TABLE_STATES = ("flat", "tilted")
_SCENE, _VIEW, _SENSOR, _LOOK = 0, 1, 2, 3


@dataclass(frozen=True)
class HddConfig:
    """What scenes to draw. ``stages``/``brands``/``table_states`` are drawn uniformly from the given lists.
    ``appearance`` (``hdd_appearance.APPEARANCES``): ``classic`` (the shipped models' training look),
    ``randomised`` (domain randomisation: the training default of `train parts` / `train screws`) or ``shifted``
    (held-out looks for the benchmarks); it changes pixels only, never the drive or its ground truth."""

    stages: tuple[str, ...] = STAGES
    brands: tuple[str, ...] = hp.BRAND_NAMES
    table_states: tuple[str, ...] = TABLE_STATES
    tilt_deg: float = 45.0          # tilted table: turns the drive to face the 45-degree RGB-D camera
    damaged_p: float = 0.15         # bent lid (lid_on) or a missing part
    misplaced_p: float = 0.15       # a removed part left lying on top (stages after lid_off)
    sensor: str = "d405"
    image_size: tuple[int, int] = (1024, 768)
    top_height_m: float = 0.36
    rgbd_distance_m: float = 0.34
    render: RenderConfig = field(default_factory=lambda: RenderConfig(
        exposure_jitter=0.1, wb_jitter=0.03, blur_sigma_px=0.5, read_noise=0.004, shot_noise=0.002))
    appearance: str = "classic"

    def __post_init__(self) -> None:
        for name, vals, known in (("stage", self.stages, STAGES), ("brand", self.brands, hp.BRAND_NAMES),
                                  ("table state", self.table_states, TABLE_STATES)):
            bad = [v for v in vals if v not in known]
            if bad or not vals:
                raise UsageError(f"unknown {name}(s) {', '.join(bad) or '(none given)'}; known: {', '.join(known)}")
        if self.appearance not in ha.APPEARANCES:
            raise UsageError(f"unknown appearance {self.appearance!r}; known: {', '.join(ha.APPEARANCES)}")


@dataclass
class Part:
    """One part instance: bodies in the drive frame (mesh, T_drive_body, material)."""

    name: str
    class_id: int
    instance_id: int
    bodies: list[tuple[prim.Mesh, np.ndarray, Material]]
    misplaced: bool = False
    head_d_mm: float | None = None
    xy_mm: tuple[float, float] | None = None
    top_mm: float | None = None


def _mat(rgb: tuple[int, int, int], **kw: Any) -> Material:
    return Material(srgb_to_linear(rgb), **kw)


def _T(xyz_mm: tuple[float, float, float], yaw_deg: float = 0.0) -> np.ndarray:
    return make_transform(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), np.array(xyz_mm) / 1000)


class _Builder:
    def __init__(self, brand: hp.Brand, rng: np.random.Generator):
        self.brand, self.rng, self.parts, self.next_id = brand, rng, [], 2
        self.L = hp.layout(brand)
        self.metal = _mat((200, 202, 206), specular=0.6, roughness=0.25, metallic=True, texture="brushed",
                          texture_scale_m=0.0006, texture_strength=0.1)

    def add(self, name: str, bodies: list[tuple[prim.Mesh, np.ndarray, Material]], **kw: Any) -> Part:
        p = Part(name, CLASS_ID[name], self.next_id, bodies, **kw)
        self.next_id += 1
        self.parts.append(p)
        return p

    def screw(self, xy: tuple[float, float], z0: float, head_d: float | None = None) -> Part:
        d = head_d or float(self.rng.uniform(4.0, 6.0))
        steel = _mat((150, 152, 158) if self.rng.random() < 0.6 else (50, 52, 56), specular=0.7, roughness=0.2,
                     metallic=True)
        T = _T((xy[0], xy[1], z0), float(self.rng.uniform(0, 60)))
        return self.add("screw", [(hp.torx_screw(d), T, steel), (hp.torx_recess(d), T, _mat((12, 12, 14)))],
                        head_d_mm=d, xy_mm=xy, top_mm=z0 + 0.9)


def _build_parts(brand: hp.Brand, stage: str, rng: np.random.Generator, damaged: str | None,
                 misplaced: bool) -> tuple[list[Part], float]:
    """Parts present at ``stage`` and the reference surface height (mm, drive frame)."""
    b = _Builder(brand, rng)
    base_mat = _mat(brand.base_rgb, specular=0.25, roughness=0.45, metallic=True, texture="grain",
                    texture_scale_m=0.0008, texture_strength=0.12)
    if stage == "pcb":
        return _pcb_parts(b, base_mat), brand.rim_mm
    b.add("base", [(hp.base_mesh(brand), np.eye(4), base_mat)])
    if stage == "lid_on":
        return _lid_on_parts(b, damaged), brand.rim_mm + LID_MM
    _open_parts(b, stage_parts(stage, damaged, rng))
    if misplaced and stage != "lid_off":
        _misplaced_part(b)
    return b.parts, brand.rim_mm


def _pcb_parts(b: _Builder, base_mat: Material) -> list[Part]:
    """The drive upside down: the casting's flat bottom with the board flush in its recess, connector, 4 screws."""
    brand, rim = b.brand, b.brand.rim_mm
    b.add("base", [(prim.box((LENGTH_MM / 1000, WIDTH_MM / 1000, rim / 1000)), _T((0, 0, rim / 2)), base_mat)])
    board = _mat(brand.pcb_rgb, specular=0.2, roughness=0.4, texture="speckle", texture_strength=0.1)
    chips = [(prim.box((w / 1000, h / 1000, 0.0012)), _T((x, y, rim + 0.6)), _mat((22, 22, 26), specular=0.1))
             for x, y, w, h in ((-20, 10, 14, 14), (10, -12, 10, 8), (25, 15, 8, 12))]
    b.add("pcb", [(prim.box((0.100, 0.072, 0.0016)), _T((-6, 0, rim - 0.8)), board), *chips])
    m, T = hp.box_at((6.0, 32.0, 7.0), (LENGTH_MM / 2 - 4, -8), rim)
    b.add("connector", [(m, T, _mat((25, 25, 28), specular=0.15))])
    for xy in ((-52, -31), (-52, 31), (40, -31), (40, 31)):
        b.screw(xy, rim)
    return b.parts


def lid_pose(rim_mm: float, bent_deg: float | None = None) -> np.ndarray:
    """T_drive_lid (lid centre) of a lid resting on the rim, or hinged up about its -x edge by ``bent_deg``."""
    if bent_deg is None:
        return _T((0, 0, rim_mm + LID_MM / 2))
    a = math.radians(bent_deg)
    Ry = make_transform(Rotation.from_euler("y", -a).as_matrix())
    return _T((-LENGTH_MM / 2, 0, rim_mm)) @ Ry @ _T((LENGTH_MM / 2, 0, LID_MM / 2))


def _lid_on_parts(b: _Builder, damaged: str | None) -> list[Part]:
    """The closed drive: the lid (label, screw-like artefacts) and its screws."""
    brand, rng, rim = b.brand, b.rng, b.brand.rim_mm
    lid_mat = _mat(brand.lid_rgb, specular=0.5, roughness=0.25, metallic=True, texture="brushed",
                   texture_scale_m=0.0005, texture_strength=0.08)
    T_lid = lid_pose(rim, float(rng.uniform(3, 6)) if damaged == "bent_lid" else None)
    label = (prim.box((0.07, 0.045, 0.0001)), T_lid @ _T((8, 4, LID_MM / 2)), _mat(brand.label_rgb, specular=0.05))
    lid_bodies = [(prim.box((LENGTH_MM / 1000, WIDTH_MM / 1000, LID_MM / 1000)), T_lid, lid_mat), label]
    # Screw-like artefacts for the screw detector: empty screw holes (a screw already out) and round stickers.
    art = np.random.default_rng([int(rng.integers(1 << 30)), 1])  # own stream: other draws stay unchanged
    screws = []
    if damaged != "bent_lid":
        for xy in (*brand.lid_screws, b.L.platter_xy, b.L.pivot_xy):
            if art.random() < 0.85:
                screws.append(xy)
            else:
                lid_bodies.append((prim.cylinder(0.0013, 0.00005, segments=20, bottom=False),
                                   T_lid @ _T((xy[0], xy[1], LID_MM / 2)), _mat((14, 14, 16))))
    for _ in range(int(art.integers(0, 3))):
        r = float(art.uniform(2.0, 3.5))
        xy = (float(art.uniform(-60, 60)), float(art.uniform(-40, 40)))
        lid_bodies.append((prim.cylinder(r / 1000, 0.00008, segments=32, bottom=False),
                           T_lid @ _T((xy[0], xy[1], LID_MM / 2)),
                           _mat(tuple(int(v) for v in art.integers(20, 240, 3)), specular=0.1)))
    b.add("lid", lid_bodies)
    for xy in screws:
        b.screw(xy, rim + LID_MM)
    return b.parts


#: Parts inside the open drive at each stage after the lid is off.
_OPEN_STAGE_PARTS = {
    "lid_off": frozenset({"platter", "spindle_hub", "clamp", "head_stack", "actuator_magnet", "flex_cable",
                          "parking_ramp", "air_filter"}),
    "no_platters": frozenset({"spindle_hub", "head_stack", "actuator_magnet", "flex_cable", "parking_ramp",
                              "air_filter"}),
    "no_head_stack": frozenset({"spindle_hub", "parking_ramp", "air_filter"}), "bay": frozenset(),
}


def stage_parts(stage: str, damaged: str | None, rng: np.random.Generator) -> set[str]:
    """Part names inside the open drive at ``stage``; ``damaged == "missing"`` drops one of them (drawn)."""
    keep = set(_OPEN_STAGE_PARTS[stage])
    if damaged == "missing" and keep:
        keep = keep - {sorted(keep)[int(rng.integers(len(keep)))]}
    return keep


def _open_parts(b: _Builder, keep: set[str]) -> None:
    """The open drive's parts named in ``keep``, stacked on the base casting."""
    brand, L = b.brand, b.L
    (px, py), (qx, qy) = L.platter_xy, L.pivot_xy
    top = L.platter_top(brand.platters - 1)
    if "platter" in keep:
        mirror = _mat((190, 192, 196), specular=0.9, roughness=0.06, metallic=True)
        for k in range(brand.platters):
            b.add("platter", [(prim.annulus(0.0125, L.platter_r / 1000, L.platter_t / 1000, segments=96),
                               _T((px, py, L.platter_top(k) - L.platter_t)), mirror)])
    hub_top = top + 2.0 if "platter" in keep else L.platter_z0 + 3.0
    if "spindle_hub" in keep:
        b.add("spindle_hub", [(prim.cylinder(0.0125, (hub_top - L.platter_z0) / 1000, segments=48),
                               _T((px, py, L.platter_z0)), b.metal)])
    if "clamp" in keep and "platter" in keep:
        b.add("clamp", [(prim.annulus(0.005, 0.015, 0.0012, segments=48), _T((px, py, hub_top)), b.metal)])
        n = brand.clamp_screws
        pts = [(px + 10 * math.cos(2 * math.pi * i / n), py + 10 * math.sin(2 * math.pi * i / n)) for i in range(n)]
        for xy in pts or [(px, py)]:
            b.screw(xy, hub_top + 1.2, 3.5 if n else 5.0)
    arm_z = (top + 1.0) if "platter" in keep else L.platter_z0 + 6.0
    if "head_stack" in keep:
        _head_stack(b, arm_z)
    if "actuator_magnet" in keep:
        mx, my = brand.magnet_mm
        # Beside the pivot (its screw stays visible), over the coil, inside the actuator bay.
        m, T = hp.box_at((mx, my, 3.0), (qx + 3.5 + mx / 2, min(qy + 2, WIDTH_MM / 2 - 4 - my / 2)), arm_z + 0.5)
        b.add("actuator_magnet", [(m, T, _mat((120, 122, 128), specular=0.6, roughness=0.2, metallic=True))])
    if "flex_cable" in keep:
        m, T = hp.box_at((34.0, 9.0, 0.3), (qx - 2, 12.0), brand.floor_mm + 4.0, -20.0)
        b.add("flex_cable", [(m, T, _mat((206, 120, 40), specular=0.35, roughness=0.3))])
    if "parking_ramp" in keep:
        ang = math.radians(-40)
        xy = (px + (L.platter_r + 1) * math.cos(ang), py + (L.platter_r + 1) * math.sin(ang))
        m, T = hp.box_at((8.0, 5.0, top + 3 - brand.floor_mm), xy, brand.floor_mm, -40.0)
        b.add("parking_ramp", [(m, T, _mat((30, 30, 34), specular=0.2))])
    if "air_filter" in keep:
        m, T = hp.box_at((5.0, 14.0, 6.0), (LENGTH_MM / 2 - 9.0, 13.0), brand.floor_mm + 4.0)  # actuator bay corner
        b.add("air_filter", [(m, T, _mat((232, 232, 226), specular=0.05, texture="grain", texture_strength=0.2))])


def _head_stack(b: _Builder, arm_z: float) -> None:
    """The actuator arm (pointing from the pivot over the platter at a drawn yaw), pivot, coil and pivot screw."""
    brand, (qx, qy) = b.brand, b.L.pivot_xy
    yaw = float(b.rng.uniform(195, 215))  # arm pointing from the pivot over the platter
    dark = _mat((90, 92, 98), specular=0.5, roughness=0.3, metallic=True)
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    arm_len = brand.arm_len_mm
    arm = (prim.box((arm_len / 1000, 0.008, 0.0015)), _T((qx + c * arm_len / 2, qy + s * arm_len / 2, arm_z), yaw),
           dark)
    pivot = (prim.cylinder(0.006, (arm_z + 2.5 - brand.floor_mm - 8.0) / 1000, segments=32),
             _T((qx, qy, brand.floor_mm + 8.0)), b.metal)
    coil = (prim.box((0.016, 0.02, 0.003)), _T((qx - c * 12, qy - s * 12, arm_z - 1.5), yaw),
            _mat((170, 110, 50), specular=0.3, roughness=0.3))
    b.add("head_stack", [arm, pivot, coil])
    b.screw((qx, qy), arm_z + 2.5, 4.0)


def _misplaced_part(b: _Builder) -> None:
    """A removed part (platter, clamp or magnet, drawn) left lying on top, tilted on whatever is below it."""
    brand, rng, L = b.brand, b.rng, b.L
    kind = ["platter", "clamp", "actuator_magnet"][int(rng.integers(3))]
    xy = (float(rng.uniform(-45, 45)), float(rng.uniform(-30, 30)))
    axis = rng.normal(size=2)
    tilt = Rotation.from_rotvec(np.r_[axis / np.linalg.norm(axis), 0] * math.radians(2.0)).as_matrix()
    if kind == "platter":
        mesh = prim.annulus(0.0125, L.platter_r / 1000, L.platter_t / 1000, segments=96)
        mat = _mat((190, 192, 196), specular=0.9, roughness=0.06, metallic=True)
    elif kind == "clamp":
        mesh, mat = prim.annulus(0.005, 0.015, 0.0012, segments=48), b.metal
    else:
        mesh = prim.box((brand.magnet_mm[0] / 1000, brand.magnet_mm[1] / 1000, 0.003)).transformed(_T((0, 0, 1.5)))
        mat = _mat((120, 122, 128), specular=0.6, roughness=0.2, metallic=True)
    T = _T((xy[0], xy[1], brand.rim_mm + 2.0)) @ make_transform(tilt)
    b.add(kind, [(mesh, T, mat)], misplaced=True)


def _rng(seed: int, index: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, index, *stream])


@dataclass
class HddScene:
    """One drive on the table; ``views()`` gives the top and the 45-degree cameras."""

    seed: int
    index: int
    config: HddConfig
    brand: hp.Brand
    stage: str
    table_state: str
    damaged: str | None
    parts: list[Part]
    surface_mm: float
    T_world_drive: np.ndarray
    scene: Scene
    intrinsics: CameraIntrinsics
    look: ha.Look | None = None  # None: the classic look

    def views(self) -> list[View]:
        rng = _rng(self.seed, self.index, _VIEW)
        c = self.config
        target = self.T_world_drive[:3, 3] + self.T_world_drive[:3, 2] * 0.013
        jitter = rng.uniform(-0.004, 0.004, (2, 3))
        top = look_at([0.0, 0.0, c.top_height_m] + jitter[0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
        a = math.radians(45.0)
        eye = np.array([0.0, -math.sin(a), math.cos(a)]) * c.rgbd_distance_m + jitter[1]
        side = look_at(eye, target, up=(0.0, 1.0, 0.0))
        return [View("top", self.intrinsics, top), View("rgbd", self.intrinsics, side)]

    def drive_height_map(self) -> tuple[np.ndarray, tuple[float, float]]:
        """(ny, nx) heights (mm, drive frame) of the top-most drive surface seen straight down the drive's z axis
        on GT_CELL_MM cells over the footprint, and the (x, y) of cell (0, 0)'s centre in mm."""
        import open3d as o3d
        import open3d.core as o3c

        meshes = [b.mesh.transformed(b.T_world_body) for b in self.scene.bodies if b.class_id != CLASS_ID["table"]]
        m = prim.Mesh.concat(meshes).transformed(np.linalg.inv(self.T_world_drive))
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3c.Tensor(m.vertices.astype(np.float32)), o3c.Tensor(m.triangles.astype(np.uint32)))
        nx, ny = round(LENGTH_MM / GT_CELL_MM), round(WIDTH_MM / GT_CELL_MM)
        x0, y0 = -LENGTH_MM / 2 + GT_CELL_MM / 2, -WIDTH_MM / 2 + GT_CELL_MM / 2
        X, Y = np.meshgrid(x0 + np.arange(nx) * GT_CELL_MM, y0 + np.arange(ny) * GT_CELL_MM)
        z_top = 200.0
        rays = np.stack([X.ravel() / 1000, Y.ravel() / 1000, np.full(X.size, z_top / 1000),
                         *np.zeros((2, X.size)), -np.ones(X.size)], 1).astype(np.float32)
        t = rc.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
        h = np.where(np.isfinite(t), z_top - t * 1000, 0.0).reshape(ny, nx)
        return h, (x0, y0)

    def gaps(self) -> tuple[list[dict[str, Any]], list[dict[str, Any]], np.ndarray]:
        """Ground-truth gaps (volume >= GT_MIN_VOLUME_CM3), ignored small recesses, and the label grid (uint16,
        GT_CELL_MM cells, row = y) whose values are the gap ids (ignored ones included)."""
        h, (x0, y0) = self.drive_height_map()
        s = self.surface_mm
        inner = np.zeros(h.shape, bool)
        edge = round(1.0 / GT_CELL_MM)
        inner[edge:-edge, edge:-edge] = True
        lab, n = ndimage.label((h < s - GT_MIN_DEPTH_MM) & inner, structure=np.ones((3, 3)))
        gaps, ignore = [], []
        a = GT_CELL_MM**2
        R, t = self.T_world_drive[:3, :3], self.T_world_drive[:3, 3]
        for k, sl in enumerate(ndimage.find_objects(lab), start=1):
            m = lab[sl] == k
            depth = (s - h[sl])[m]
            vol = float(depth.sum() * a / 1000)
            iy, ix = np.nonzero(m)
            xs, ys = x0 + (ix + sl[1].start) * GT_CELL_MM, y0 + (iy + sl[0].start) * GT_CELL_MM
            lo = np.array([xs.min() - GT_CELL_MM / 2, ys.min() - GT_CELL_MM / 2, s - depth.max()])
            hi = np.array([xs.max() + GT_CELL_MM / 2, ys.max() + GT_CELL_MM / 2, s])
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            cw = corners / 1000 @ R.T + t
            g = {"id": k, "volume_cm3": round(vol, 5), "area_mm2": round(float(m.sum() * a), 3),
                 "depth_max_mm": round(float(depth.max()), 3),
                 "center_drive_mm": [round(float(v), 4) for v in (lo + hi) / 2],
                 "bounds_drive_mm": [[round(float(v), 4) for v in lo], [round(float(v), 4) for v in hi]],
                 "center_world_m": [round(float(v), 7) for v in R @ ((lo + hi) / 2000) + t],
                 "bounds_world_m": [[round(float(v), 7) for v in cw.min(0)], [round(float(v), 7) for v in cw.max(0)]]}
            (gaps if vol >= GT_MIN_VOLUME_CM3 else ignore).append(g)
        return gaps, ignore, lab.astype(np.uint16)

    def ground_truth(self) -> dict[str, Any]:
        gaps, ignore, _ = self.gaps()
        R, t = self.T_world_drive[:3, :3], self.T_world_drive[:3, 3]
        instances = [{"id": 1, "class": "table"}]
        screws = []
        for p in self.parts:
            instances.append({"id": p.instance_id, "class": CLASSES[p.class_id], "misplaced": p.misplaced})
            if p.head_d_mm is not None:
                c = R @ (np.array([*p.xy_mm, p.top_mm]) / 1000) + t
                screws.append({"id": p.instance_id, "center_world_m": [round(float(v), 7) for v in c],
                               "head_diameter_mm": round(p.head_d_mm, 3)})
        return {"format": "cellsight-hdd-gt/1", "seed": self.seed, "scene_index": self.index,
                "brand": self.brand.name, "stage": self.stage, "table_state": self.table_state,
                "damaged": self.damaged, "surface_height_mm": self.surface_mm,
                "T_world_drive": np.round(self.T_world_drive, 9).tolist(),
                "classes": {str(k): v for k, v in CLASSES.items()}, "instances": instances, "screws": screws,
                "gaps": gaps, "ignore_gaps": ignore,
                "gap_grid": {"file": "gaps.png", "cell_mm": GT_CELL_MM,
                             "origin_drive_mm": [-LENGTH_MM / 2 + GT_CELL_MM / 2, -WIDTH_MM / 2 + GT_CELL_MM / 2]}}


def make_hdd_scene(seed: int, index: int, config: HddConfig | None = None) -> HddScene:
    """Build scene ``index`` of a run seeded ``seed``."""
    config = config or HddConfig()
    rng = _rng(seed, index, _SCENE)
    brand = hp.BRANDS[hp.BRAND_NAMES.index(config.brands[int(rng.integers(len(config.brands)))])]
    stage = config.stages[int(rng.integers(len(config.stages)))]
    table_state = config.table_states[int(rng.integers(len(config.table_states)))]
    damaged = None
    if rng.random() < config.damaged_p:
        damaged = "bent_lid" if stage == "lid_on" else "missing" if stage in STAGES[2:-1] else None
    misplaced = bool(rng.random() < config.misplaced_p) and STAGES.index(stage) > STAGES.index("lid_off")
    parts, surface = _build_parts(brand, stage, rng, damaged, misplaced)

    tilt = math.radians(config.tilt_deg if table_state == "tilted" else 0.0)
    T_world_table = make_transform(Rotation.from_euler("x", tilt).as_matrix())  # hinge through the table centre
    yaw = float(rng.uniform(-6, 6)) + (180.0 if rng.random() < 0.5 else 0.0)
    T_table_drive = _T((float(rng.uniform(-8, 8)), float(rng.uniform(-8, 8)), 0.0), yaw)
    T_world_drive = T_world_table @ T_table_drive

    scene = Scene()
    table = _mat(tuple(int(v) for v in rng.integers(60, 200, 3)), specular=0.05, texture="speckle",
                 texture_scale_m=0.002, texture_strength=0.15, texture_seed=int(rng.integers(1 << 30)))
    scene.add(Body("table", prim.plane(0.6, 0.6), T_world_table, table, CLASS_ID["table"], 1))
    for p in parts:
        for mesh, T, mat in p.bodies:
            scene.add(Body(p.name, mesh, T_world_drive @ T, mat, p.class_id, p.instance_id))
    for _ in range(2):
        pos = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.6, 1.0)])
        scene.lights.append(Light("point", tuple(pos), intensity=float(rng.uniform(0.35, 0.55) * pos @ pos)))
    scene.ambient = tuple(float(v) for v in rng.uniform(0.18, 0.28) * (1 + rng.uniform(-0.05, 0.05, 3)))
    K = CameraIntrinsics.from_fov(*config.image_size, 50.0)
    preset, look = ha.PRESETS[config.appearance], None
    if preset is not None:  # drawn from its own stream: everything above is the same in every appearance
        look = ha.draw_look(preset, _rng(seed, index, _LOOK))
        ha.restyle(scene, parts, look, hp.layout(brand).platter_xy)
    return HddScene(seed, index, config, brand, stage, table_state, damaged, parts, surface, T_world_drive, scene, K,
                    look)


def write_hdd_scene(out_dir: str | Path, seed: int, index: int, config: HddConfig | None = None,
                    views: tuple[str, ...] = ("top", "rgbd")) -> Path:
    """Render scene ``index`` and write ``top/`` (monocular RGB; its exact depth as ``depth_gt.png``), ``rgbd/``
    (RGB-D frame from the 45-degree stereo camera), ``gt.json`` and ``gaps.png``. Returns the folder. ``views``
    picks the cameras to render (a view left out is simply absent; the scene and its GT do not change)."""
    from cellsight.core.frame import RGBDFrame
    from cellsight.sim.capture import Capture, capture, write_capture, write_json
    from cellsight.sim.render import Renderer
    from cellsight.sim.sensors import get_sensor

    hs = make_hdd_scene(seed, index, config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(hs.scene)
    sensor = get_sensor(hs.config.sensor)
    gt = hs.ground_truth()
    if hs.look is not None:
        gt["appearance"] = hs.look.summary()
    gt["views"] = {}
    rcfg = hs.config.render if hs.look is None else ha.render_config(hs.look, hs.config.render)
    for k, view in enumerate(hs.views()):
        if view.name not in views:
            continue
        cap = capture(renderer, view, sensor, rcfg, _rng(seed, index, _SENSOR, k))
        meta = {"scene_index": index, "seed": seed, "stage": hs.stage, "brand": hs.brand.name}
        f = cap.frame
        if hs.look is not None:  # the look's camera response (colour cast, vignette, tone curve, JPEG)
            meta["appearance"] = hs.look.name
            f = replace(f, rgb=ha.camera_response(f.rgb, hs.look, rcfg.gamma))
            cap = Capture(f, cap.render)
        if view.name == "top":  # a monocular camera: no depth in the frame, the exact depth kept as ground truth
            cap = Capture(RGBDFrame(f.intrinsics, f.rgb, None, f.T_world_camera, {**f.meta, "sensor": "mono"},
                                    f.depth_scale), cap.render)
        p = write_capture(cap, out / view.name, meta)
        if view.name == "top":
            d = np.nan_to_num(cap.render.depth_m / 0.0001, nan=0).clip(0, 65535).astype(np.uint16)
            write_image(p / "depth_gt.png", d)
        ids, counts = np.unique(cap.instance_ids, return_counts=True)
        gt["views"][view.name] = {"T_world_camera": np.round(view.T_world_camera, 9).tolist(),
                                  "visible_px": {str(int(i)): int(c) for i, c in zip(ids, counts) if i}}
    _, _, grid = hs.gaps()
    write_image(out / "gaps.png", grid)
    write_json(out / "gt.json", gt)
    return out
