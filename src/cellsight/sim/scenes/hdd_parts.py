"""Geometry of a 3.5-inch hard drive for the disassembly cell: the part taxonomy, seven "brand" variants and the
meshes of each part, in the drive frame (millimetres here, metres in the meshes; origin at the centre of the
drive's footprint on its resting face, x along the 147 mm length, y along the 101.6 mm width, z up).

The base casting is a height field (0.5 mm cells) so its cavities and pockets have exact volumes.
See docs/disassembly.md for the taxonomy with one picture per class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellsight.sim import primitives as prim
from cellsight.sim.primitives import Mesh

LENGTH_MM, WIDTH_MM, HEIGHT_MM = 147.0, 101.6, 26.1
LID_MM = 1.1
CELL_MM = 0.5
#: Stages of the disassembly sequence, in order (each removes parts the previous one still shows).
STAGES = ("pcb", "lid_on", "lid_off", "no_platters", "no_head_stack", "bay")


@dataclass(frozen=True)
class Brand:
    """Layout and appearance of one drive family (all lengths in mm, colours sRGB 0-255)."""

    name: str
    base_rgb: tuple[int, int, int]
    lid_rgb: tuple[int, int, int]
    label_rgb: tuple[int, int, int]
    pcb_rgb: tuple[int, int, int]
    rim_mm: float            # top of the base walls (lid seat) above the resting face
    cavity_dx_mm: float      # platter cavity centre offset along x from its nominal place
    floor_mm: float          # platter cavity floor height
    platters: int
    #: (kind, x, y, a, b, depth): a rect a x b or a circle of radius a, cut ``depth`` below the rim
    pockets: tuple[tuple[str, float, float, float, float, float], ...]
    lid_screws: tuple[tuple[float, float], ...]
    clamp_screws: int        # 0 = one centre screw
    arm_len_mm: float
    magnet_mm: tuple[float, float]


def _brand(i: int) -> Brand:
    rng = np.random.default_rng([7331, i])
    base = [(196, 198, 200), (120, 124, 130), (70, 72, 78), (172, 168, 160), (210, 206, 196), (96, 100, 96),
            (150, 152, 160)][i]
    lid = [(214, 216, 220), (186, 190, 196), (60, 62, 66), (200, 200, 204), (150, 154, 160), (224, 224, 228),
           (120, 124, 130)][i]
    label = [(235, 235, 230), (40, 70, 150), (200, 40, 40), (30, 30, 30), (240, 200, 40), (60, 140, 90),
             (230, 230, 230)][i]
    pcb = [(30, 110, 60), (20, 60, 140), (25, 25, 30), (40, 120, 70), (30, 90, 50), (20, 40, 100), (50, 50, 55)][i]
    corner_sets = [
        (("rect", 58.0, -36.0, 14.0, 12.0, 6.0), ("circle", -64.0, 41.0, 5.0, 0, 5.0)),
        (("rect", 52.0, -34.0, 18.0, 14.0, 5.0), ("rect", -62.0, -40.0, 10.0, 12.0, 4.0)),
        (("circle", 60.0, -38.0, 6.0, 0, 7.0), ("circle", -64.0, -41.0, 4.5, 0, 6.0),
         ("rect", 40.0, -40.0, 10.0, 8.0, 4.0)),
        (("rect", 56.0, -30.0, 16.0, 22.0, 8.0),),
        (("rect", 60.0, -40.0, 12.0, 10.0, 5.0), ("circle", -64.0, 41.0, 5.5, 0, 4.0),
         ("circle", -64.0, -41.0, 5.5, 0, 4.0)),
        (("rect", 48.0, -36.0, 24.0, 12.0, 6.0), ("rect", -63.0, 40.0, 9.0, 11.0, 5.0)),
        (("circle", 55.0, -35.0, 8.0, 0, 6.0),),
    ][i]
    x, y = LENGTH_MM / 2 - 5.0, WIDTH_MM / 2 - 5.0
    screw_sets = [
        ((-x, -y), (-x, y), (x, -y), (x, y), (0.0, -y), (0.0, y)),
        ((-x, -y), (-x, y), (x, -y), (x, y)),
        ((-x, -y), (-x, y), (x, -y), (x, y), (-x, 0.0), (x, 0.0)),
        ((-x, -y), (-x, y), (x, -y), (x, y), (-20.0, -y), (-20.0, y), (35.0, -y), (35.0, y)),
        ((-x, -y), (-x, y), (x, -y), (x, y), (0.0, y)),
        ((-x, -y), (-x, y), (x, -y), (x, y), (30.0, -y), (-30.0, y)),
        ((-x, -y + 8), (-x, y - 8), (x, -y + 8), (x, y - 8), (0.0, -y), (0.0, y)),
    ][i]
    return Brand(
        name=f"brand_{'abcdefg'[i]}", base_rgb=base, lid_rgb=lid, label_rgb=label, pcb_rgb=pcb,
        rim_mm=float(np.round(rng.uniform(24.4, 25.2), 1)), cavity_dx_mm=float(np.round(rng.uniform(-1.5, 1.5), 1)),
        floor_mm=float(np.round(rng.uniform(4.0, 6.0), 1)), platters=int(rng.integers(1, 4)), pockets=corner_sets,
        lid_screws=screw_sets, clamp_screws=[6, 0, 6, 8, 0, 6, 0][i], arm_len_mm=float(rng.uniform(44, 50)),
        magnet_mm=(float(rng.uniform(20, 26)), float(rng.uniform(20, 26))),
    )


BRANDS = tuple(_brand(i) for i in range(7))
BRAND_NAMES = tuple(b.name for b in BRANDS)


@dataclass(frozen=True)
class Layout:
    """Derived positions (mm, drive frame) shared by the parts."""

    platter_xy: tuple[float, float]
    cavity_r: float
    pivot_xy: tuple[float, float]
    platter_r: float = 47.5
    platter_t: float = 1.3
    platter_pitch: float = 3.0
    platter_z0: float = 12.0

    def platter_top(self, k: int) -> float:
        return self.platter_z0 + k * self.platter_pitch + self.platter_t


def layout(brand: Brand) -> Layout:
    r = 48.5
    px = -LENGTH_MM / 2 + 3.5 + r + brand.cavity_dx_mm
    return Layout((px, 0.0), r, (px + 60.0, 30.0))


def base_heights_mm(brand: Brand) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height field of the base casting (mm) on the CELL_MM grid, with the cell-centre x and y coordinates."""
    nx, ny = round(LENGTH_MM / CELL_MM), round(WIDTH_MM / CELL_MM)
    xs = (np.arange(nx) + 0.5) * CELL_MM - nx * CELL_MM / 2
    ys = (np.arange(ny) + 0.5) * CELL_MM - ny * CELL_MM / 2
    X, Y = np.meshgrid(xs, ys)
    L = layout(brand)
    h = np.full(X.shape, brand.rim_mm)
    (cx, cy), (qx, qy) = L.platter_xy, L.pivot_xy
    # Actuator cavity (arm sweep, coil and magnet), then the platter cavity, then the bosses standing in them.
    act = (X > cx + L.cavity_r - 14) & (X < LENGTH_MM / 2 - 3.5) & (Y > 4.0) & (Y < WIDTH_MM / 2 - 3.5)
    h[act] = brand.floor_mm + 4.0
    h[(X - cx) ** 2 + (Y - cy) ** 2 < L.cavity_r**2] = brand.floor_mm
    h[(X - cx) ** 2 + (Y - cy) ** 2 < 12.5**2] = L.platter_z0  # motor boss carrying the hub
    h[(X - qx) ** 2 + (Y - qy) ** 2 < 6.0**2] = brand.floor_mm + 8.0  # pivot boss
    for kind, x, y, a, b, depth in brand.pockets:
        if kind == "circle":
            m = (X - x) ** 2 + (Y - y) ** 2 < a**2
        else:
            m = (np.abs(X - x) < a / 2) & (np.abs(Y - y) < b / 2)
        h[m] = brand.rim_mm - depth
    for x, y in brand.lid_screws:  # threaded holes for the lid screws (tiny recesses, below any gap threshold)
        h[(X - x) ** 2 + (Y - y) ** 2 < 1.3**2] = brand.rim_mm - 4.0
    return h, xs, ys


def base_mesh(brand: Brand) -> Mesh:
    h, _, _ = base_heights_mm(brand)
    return prim.heightfield(h / 1000.0, CELL_MM / 1000.0)


def torx_screw(head_d_mm: float) -> Mesh:
    """A pan-head Torx screw standing on z = 0: head cylinder, with the six-lobe drive as a darker inset drawn
    separately (see ``torx_recess``)."""
    return prim.cylinder(head_d_mm / 2000, 0.0009, segments=24, bottom=False)


def torx_recess(head_d_mm: float) -> Mesh:
    """The six-lobe drive recess as a flat star just above the head top (z = 0.9 mm + 0.02 mm)."""
    k = 12
    ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
    r = np.where(np.arange(k) % 2 == 0, 0.36, 0.22) * head_d_mm / 1000
    ring = np.stack([r * np.cos(ang), r * np.sin(ang), np.full(k, 0.00092)], 1)
    pts = np.concatenate([[[0.0, 0.0, 0.00092]], ring])
    tris = np.array([[0, 1 + i, 1 + (i + 1) % k] for i in range(k)])
    return Mesh(pts, tris, np.tile([0.0, 0.0, 1.0], (k + 1, 1)))


def box_at(size_mm: tuple[float, float, float], xy_mm: tuple[float, float], z0_mm: float,
           yaw_deg: float = 0.0) -> tuple[Mesh, np.ndarray]:
    """A box of ``size_mm`` standing on z0 at xy (drive frame), rotated by yaw: mesh and T_drive_part (metres)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [xy_mm[0] / 1000, xy_mm[1] / 1000, (z0_mm + size_mm[2] / 2) / 1000]
    return prim.box(np.array(size_mm) / 1000), T
