"""Appearance of the simulated hard drives (``HddConfig.appearance``, issue #22 item 3): ``classic`` is the look
the shipped models were trained on (byte-identical renders); ``randomised`` (the training default of `train parts`
and `train screws`) draws materials, backgrounds, lights and camera response from wide ranges; ``shifted`` is the
held-out look of the benchmarks' shifted row: background families, a lighting model and camera responses that
``randomised`` never uses.

The look of scene i is drawn from its own random stream, so the drive, its parts, poses, screws, gaps and every
mask are the same whatever the appearance (only the pixels of ``rgb.png`` and the stereo depth noise change).

======================  =======================================  ===========================================
setting                 randomised (training)                    shifted (held out)
======================  =======================================  ===========================================
background family       wood, cloth, mat, metal, laminate         terrazzo, tiles
lighting model          1-3 point lamps 50-85 deg up, hard or     a low "window" (directional, 15-35 deg up)
                        soft (a cluster of up to 4 points)        + a weak overhead fill lamp
lamp colour             4800-7500 K                               2700-4300 K or 9000-12000 K
ambient                 0.10-0.32, tint +-5 %                     0.04-0.09 or 0.34-0.45, tint 8-15 %
exposure (gain)         0.75-1.3                                  0.55-0.72 or 1.35-1.6
camera colour cast      R, B |log gain| 0-0.08 vs G               0.10-0.22
tone curve              gamma 2.0-2.4                             gamma 1.7-1.9 or 2.5-2.8 + S-curve 0.15-0.4
vignette (corner loss)  0-0.25                                    0.35-0.6
JPEG                    p 0.7, quality 60-95                      always, quality 30-50
blur, noise             0.3-1.2 px, read 0.002-0.01               the same
materials               the same draw in both: silver or black parts, brushed / cast metal with dirt and
                        scratches, labels with text and barcodes, mirror platters with a room baked in,
                        Torx / Phillips / hex heads, some with thread-lock paint, empty holes on lids and clamps
======================  =======================================  ===========================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cellsight.sim.appearance import kelvin_rgb  # the black-body fit shared with the tube-rack looks
from cellsight.sim.render import RenderConfig
from cellsight.sim.scene import Light, Material, Scene
from cellsight.sim.scenes import hdd_textures as tx
from cellsight.sim.scenes.tuberack import srgb_to_linear

APPEARANCES = ("classic", "randomised", "shifted")
Ranges = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class HddAppearance:
    """Ranges (min, max) of one look; a tuple of ranges picks one range at random, then a value in it."""

    name: str
    backgrounds: tuple[str, ...]
    lighting: str                   # "lamps" | "window"
    lamp_kelvin: Ranges
    ambient: Ranges
    ambient_tint: tuple[float, float]
    exposure: Ranges
    wb_error: tuple[float, float]   # |log gain| of red and blue relative to green
    gamma: Ranges
    s_curve: tuple[float, float]
    vignette: tuple[float, float]
    jpeg_p: float
    jpeg_quality: tuple[int, int]
    blur_px: tuple[float, float] = (0.3, 1.2)
    read_noise: tuple[float, float] = (0.002, 0.01)


RANDOMISED = HddAppearance(
    "randomised", tx.TRAIN_BACKGROUNDS, "lamps", lamp_kelvin=((4800.0, 7500.0),), ambient=((0.10, 0.32),),
    ambient_tint=(0.0, 0.05), exposure=((0.75, 1.3),), wb_error=(0.0, 0.08), gamma=((2.0, 2.4),), s_curve=(0.0, 0.0),
    vignette=(0.0, 0.25), jpeg_p=0.7, jpeg_quality=(60, 95))
SHIFTED = HddAppearance(
    "shifted", tx.SHIFTED_BACKGROUNDS, "window", lamp_kelvin=((2700.0, 4300.0), (9000.0, 12000.0)),
    ambient=((0.04, 0.09), (0.34, 0.45)), ambient_tint=(0.08, 0.15), exposure=((0.55, 0.72), (1.35, 1.6)),
    wb_error=(0.10, 0.22), gamma=((1.7, 1.9), (2.5, 2.8)), s_curve=(0.15, 0.4), vignette=(0.35, 0.6), jpeg_p=1.0,
    jpeg_quality=(30, 50))
PRESETS: dict[str, HddAppearance | None] = {"classic": None, "randomised": RANDOMISED, "shifted": SHIFTED}


@dataclass(frozen=True)
class Look:
    """One scene's drawn appearance: the preset name, background family, lights, ambient, camera settings and the
    seed of the material / texture draws."""

    name: str
    background: str
    lights: tuple[Light, ...]
    ambient: tuple[float, float, float]
    exposure: float
    white_balance: tuple[float, float, float]
    gamma: float
    s_curve: float
    vignette: float
    jpeg_quality: int | None
    blur_px: float
    read_noise: float
    material_seed: int

    def summary(self) -> dict[str, Any]:
        """JSON-ready record of the draw (gt.json ``appearance``)."""
        return {"name": self.name, "background": self.background, "lights": len(self.lights),
                "exposure": round(self.exposure, 4), "white_balance": [round(v, 4) for v in self.white_balance],
                "gamma": round(self.gamma, 3), "s_curve": round(self.s_curve, 3), "vignette": round(self.vignette, 3),
                "jpeg_quality": self.jpeg_quality}


def _pick(rng: np.random.Generator, ranges: Ranges) -> float:
    lo, hi = ranges[int(rng.integers(len(ranges)))]
    return float(rng.uniform(lo, hi))


def _t3(v: Any) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _lights(a: HddAppearance, rng: np.random.Generator) -> list[Light]:
    """Lamps whose irradiance at the table centre (a normal facing up) totals about 0.7-1.2, as the classic two."""
    out = []
    if a.lighting == "lamps":
        n = int(rng.integers(1, 4))
        for level in rng.dirichlet(np.ones(n)) * rng.uniform(0.7, 1.2):
            col = _t3(kelvin_rgb(_pick(rng, a.lamp_kelvin)))
            el, az, dist = math.radians(rng.uniform(50, 85)), rng.uniform(0, 2 * math.pi), rng.uniform(0.6, 1.2)
            pos = dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            k = 4 // n if rng.random() < 0.5 else 1  # soft: an area lamp as a cluster of points (<= 4 lights)
            spread = rng.uniform(0.05, 0.2)
            for _ in range(k):
                p = pos + (rng.uniform(-spread, spread, 3) * [1, 1, 0.2] if k > 1 else 0)
                out.append(Light("point", _t3(p), intensity=float(level / k * (p @ p) / math.sin(el)), color=col))
    elif a.lighting == "window":
        el, az = math.radians(rng.uniform(15, 35)), rng.uniform(0, 2 * math.pi)
        d = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        level = rng.uniform(0.6, 1.0) / math.sin(el)
        out.append(Light("directional", direction=_t3(d), intensity=float(level),
                         color=_t3(kelvin_rgb(_pick(rng, a.lamp_kelvin)))))
        p = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.8, 1.2)])
        out.append(Light("point", _t3(p), intensity=float(rng.uniform(0.1, 0.3) * (p @ p)),
                         color=_t3(kelvin_rgb(_pick(rng, a.lamp_kelvin)))))
    else:
        raise ValueError(f"unknown lighting model {a.lighting!r}")
    return out


def draw_look(a: HddAppearance, rng: np.random.Generator) -> Look:
    """One scene's look drawn from ``a``'s ranges."""
    bg = a.backgrounds[int(rng.integers(len(a.backgrounds)))]
    lights = tuple(_lights(a, rng))
    tint = 1 + rng.choice([-1.0, 1.0], 3) * rng.uniform(*a.ambient_tint, 3)
    amb = _pick(rng, a.ambient) * tint
    exposure = _pick(rng, a.exposure)
    wb = np.exp(rng.choice([-1.0, 1.0], 2) * rng.uniform(*a.wb_error, 2))
    gamma, s_curve = _pick(rng, a.gamma), float(rng.uniform(*a.s_curve))
    vignette = float(rng.uniform(*a.vignette))
    jpeg = int(rng.integers(a.jpeg_quality[0], a.jpeg_quality[1] + 1)) if rng.random() < a.jpeg_p else None
    blur, read = float(rng.uniform(*a.blur_px)), float(rng.uniform(*a.read_noise))
    return Look(a.name, bg, lights, _t3(amb), exposure, (float(wb[0]), 1.0, float(wb[1])), gamma, s_curve, vignette,
                jpeg, blur, read, int(rng.integers(1 << 30)))


def render_config(look: Look, base: RenderConfig) -> RenderConfig:
    """The renderer's camera settings under ``look`` (gamma, colour cast, vignette and JPEG come after:
    ``camera_response``)."""
    return replace(base, exposure=base.exposure * look.exposure, blur_sigma_px=look.blur_px,
                   read_noise=look.read_noise)


def camera_response(rgb: np.ndarray, look: Look, render_gamma: float = 2.2) -> np.ndarray:
    """(H, W, 3) uint8 as rendered (gamma ``render_gamma``) -> the look's camera: colour cast, vignette, tone curve
    (gamma + S-curve), then JPEG compression (decoded again: frames are PNG)."""
    import cv2

    lin = (rgb.astype(np.float32) / 255.0) ** render_gamma
    h, w = rgb.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    lin = lin * np.asarray(look.white_balance, np.float32) * (1 - look.vignette * r2)[..., None]
    g = np.clip(lin, 0, 1) ** (1 / look.gamma)
    g = (1 - look.s_curve) * g + look.s_curve * (3 * g**2 - 2 * g**3)
    out = (g * 255 + 0.5).astype(np.uint8)
    if look.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out


def _metal(rng: np.random.Generator, black_p: float = 0.25) -> np.ndarray:
    """sRGB of a part: silver (light to mid grey, slightly warm or cool) or black-coated with p ``black_p``."""
    if rng.random() < black_p:
        return np.full(3, rng.uniform(30, 70)) * (1 + rng.uniform(-0.05, 0.05, 3))
    return np.full(3, rng.uniform(120, 220)) * (1 + rng.uniform(-0.04, 0.04, 3))


def _img_mat(img: np.ndarray, size_mm: tuple[float, float], **kw: Any) -> Material:
    return Material((0.5, 0.5, 0.5), image=img, image_size_m=(size_mm[0] / 1000, size_mm[1] / 1000), **kw)


def _col(rgb: np.ndarray, **kw: Any) -> Material:
    return Material(srgb_to_linear(tuple(np.clip(rgb, 0, 255))), **kw)


def _xy_extent_mm(mesh: Any) -> tuple[float, float]:
    v = np.abs(np.asarray(mesh.vertices)[:, :2]).max(0) * 2000
    return float(v[0]), float(v[1])


def restyle(scene: Scene, parts: list[Any], look: Look, platter_xy_mm: tuple[float, float]) -> None:
    """Replace the table's and every part body's material (and the lights and ambient) with ``look``'s, in place.
    ``parts`` (hdd.Part) give each instance's class and screw head size; geometry and ids are untouched."""
    rng = np.random.default_rng([look.material_seed, 1])
    scene.lights = list(look.lights)
    scene.ambient = look.ambient
    table = tx.background(look.background, rng, n=768)  # 0.8 mm a texel: the table is out of focus anyway
    shine = {"metal": (0.5, 0.3), "tiles": (0.45, 0.15), "terrazzo": (0.25, 0.3)}.get(look.background, (0.05, 0.6))
    by_id = {p.instance_id: p for p in parts}
    seen: dict[int, int] = {}
    heads: dict[int, Material] = {}  # screw instance -> its head's material (head and recess share it)
    for body in scene.bodies:
        k = seen[body.instance_id] = seen.get(body.instance_id, -1) + 1
        if body.name == "table":
            body.material = _img_mat(table, (600.0, 600.0), specular=shine[0], roughness=shine[1])
            continue
        part = by_id[body.instance_id]
        m = _part_material(part, k, body, rng, platter_xy_mm, heads)
        if m is not None:
            body.material = m


def _part_material(part: Any, k: int, body: Any, rng: np.random.Generator, platter_xy: tuple[float, float],
                   heads: dict[int, Material]) -> Material | None:
    """The new material of body ``k`` of ``part`` (None: keep the classic one)."""
    name, size = part.name, _xy_extent_mm(body.mesh)
    spec = dict(specular=float(rng.uniform(0.3, 0.7)), roughness=float(rng.uniform(0.15, 0.4)), metallic=True)
    if name == "screw":
        if part.instance_id not in heads:  # the recess body gets the head's material: the drive is drawn in it
            img = tx.screw_head(rng, _metal(rng, 0.35), tx.SCREW_DRIVES[int(rng.integers(3))],
                                tx.PAINTS[int(rng.integers(5))] if rng.random() < 0.25 else None)
            d = part.head_d_mm
            heads[part.instance_id] = _img_mat(img, (d, d), specular=float(rng.uniform(0.4, 0.8)), roughness=0.2,
                                               metallic=True)
        return heads[part.instance_id]
    if name == "lid" and k == 0:
        img = tx.brushed(rng, _metal(rng, 0.2), size, 5.0, float(rng.uniform(0.03, 0.25)),
                         float(rng.uniform(0, 0.35)), int(rng.integers(0, 30)), holes=int(rng.integers(0, 4)))
        return _img_mat(img, size, **spec)
    if name == "lid" and k == 1:
        return _img_mat(tx.label(rng, size), size, specular=float(rng.uniform(0.02, 0.3)), roughness=0.5)
    if name == "base" and k == 0:
        rings = platter_xy if rng.random() < 0.7 else None
        img = tx.cast(rng, _metal(rng, 0.3), size, 4.0, rings, float(rng.uniform(0, 0.4)))
        return _img_mat(img, size, specular=float(rng.uniform(0.15, 0.5)), roughness=float(rng.uniform(0.3, 0.6)),
                        metallic=True)
    if name == "platter":
        img = tx.platter(rng, max(size) / 2)
        return _img_mat(img, (max(size), max(size)), specular=0.9, roughness=float(rng.uniform(0.04, 0.1)),
                        metallic=True)
    if name in ("clamp", "spindle_hub"):
        holes = int(rng.integers(6, 11)) if name == "clamp" and rng.random() < 0.6 else 0
        img = tx.ring(rng, _metal(rng, 0.2), max(size) / 2, holes=holes, hole_r_mm=min(10.0, max(size) / 2 - 1.5))
        return _img_mat(img, (max(size), max(size)), **spec)
    if name in ("head_stack", "actuator_magnet") and k < 2:
        return _col(_metal(rng, 0.5), texture="brushed", texture_strength=float(rng.uniform(0.02, 0.2)),
                    texture_scale_m=0.0006, **spec)
    if name == "flex_cable":
        amber = np.array([rng.uniform(190, 235), rng.uniform(95, 150), rng.uniform(20, 60)])
        return _col(amber, specular=float(rng.uniform(0.2, 0.5)), roughness=0.3, texture="grain",
                    texture_strength=float(rng.uniform(0.05, 0.2)))
    if name in ("parking_ramp", "connector"):
        return _col(np.full(3, rng.uniform(18, 90)), specular=float(rng.uniform(0.05, 0.3)), roughness=0.5)
    if name == "air_filter":
        return _col(np.full(3, rng.uniform(170, 240)), specular=0.05, texture="grain", texture_strength=0.25)
    if name == "pcb" and k == 0:
        mask = [(30, 110, 60), (20, 60, 140), (25, 25, 30), (150, 40, 40)][int(rng.integers(4))]
        return _col(np.asarray(mask) * (1 + rng.uniform(-0.15, 0.15, 3)), specular=float(rng.uniform(0.1, 0.4)),
                    roughness=0.4, texture="speckle", texture_strength=float(rng.uniform(0.05, 0.25)))
    return None
