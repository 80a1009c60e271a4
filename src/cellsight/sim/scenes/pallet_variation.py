"""What a real camshaft stack varies, for training (``randomised``) and for held-out tests (``shifted``).

``PalletConfig.variation`` picks an entry of ``VARIATIONS``; ``"default"`` is None and the scene renders exactly as
without this module. Otherwise ``draw_look(variation, seed, index)`` draws one pallet's look from its own random
stream ``default_rng([seed, index, 4])`` (the geometry streams 0-3 of ``pallet.py`` keep their meaning):

=======================  ==================================  ==================================================
setting                  randomised (training)               shifted (held out)
=======================  ==================================  ==================================================
length (mm)              short 450-600, medium 600-700,      400-445 or 855-900 (short: 400-445, long:
                         long 700-850                        855-900, medium: either)
body diameter (mm)       40-48                               36-39.5 or 48.5-52
cam lobes                6-10, lift 4-8 mm, width 12-20 mm   4-5 or 11-12, lift 8.5-10 mm, width 22-26 mm
bearing journals         0-5, 2-3 mm above the body          0-5, 3.5-4.5 mm above the body
head flange radius (mm)  28-34 (default 32)                  34.5-37
tail radius (mm)         12-17                               10-11.5 or 17.5-19
finish                   oily or matte steel                 rusty (brown, speckled), or bright oily
rows per layer, pitch    13-16 rows, 72-82 mm                11-12 rows, 84-95 mm
layer pattern            aligned, +-0-10 mm layer offset     offset 12-22 mm (neighbours overlap slightly)
jitter xy / yaw          2-5 mm / 0.5-2 deg                  5.5-8 mm / 2.5-4 deg
separator sheets         none or 3-6 mm board                6.5-10 mm board of another colour
deck                     wood, 3 tones                       grey or blue plastic
light                    2 lamps, 4500-7500 K, 0.35-0.8      1 or 3 lamps, 3000-4200 K or 8000-10000 K, 0.2-0.3
                                                             or 0.9-1.2; ambient 0.08-0.14 or 0.3-0.4
ambient                  0.16-0.28                           (see light)
sensor noise (x fm811)   0.8-2.0                             2.5-4.0
camera mount tilt        +-0.5-1 deg                         +-1.2-2 deg
=======================  ==================================  ==================================================

Where a shifted setting has two ranges, each pallet picks one at random (both sides of the training range).
Everything is geometry the scene builder meshes and truth it renders: masks and instance ids come from the render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellsight.core.errors import UsageError

Ranges = tuple[tuple[float, float], ...]
_LOOK_STREAM = 4


@dataclass(frozen=True)
class Variation:
    """Ranges (min, max) of one family of pallets; a tuple of ranges picks one range at random, then a value."""

    name: str
    length_m: dict[str, Ranges]
    diameter_mm: Ranges
    lobes: tuple[tuple[int, int], ...]
    lobe_lift_mm: Ranges
    lobe_width_mm: Ranges
    journals: tuple[int, int]
    journal_lift_mm: Ranges
    head_radius_mm: Ranges
    tail_radius_mm: Ranges
    finishes: tuple[str, ...]
    rows: tuple[int, int]
    row_pitch_mm: Ranges
    layer_offset_mm: Ranges
    jitter_mm: Ranges
    yaw_jitter_deg: Ranges
    separator_mm: Ranges  # (0, 0) entries: no sheet
    separator_colors: tuple[tuple[float, float, float], ...]
    decks: tuple[str, ...]
    lamps: tuple[int, ...]
    lamp_kelvin: Ranges
    lamp_level: Ranges
    ambient: Ranges
    noise_scale: Ranges
    tilt_deg: Ranges


RANDOMISED = Variation(
    "randomised", length_m={"short": ((0.45, 0.60),), "medium": ((0.60, 0.70),), "long": ((0.70, 0.85),)},
    diameter_mm=((40.0, 48.0),), lobes=((6, 10),), lobe_lift_mm=((4.0, 8.0),), lobe_width_mm=((12.0, 20.0),),
    journals=(0, 5), journal_lift_mm=((2.0, 3.0),), head_radius_mm=((28.0, 34.0),), tail_radius_mm=((12.0, 17.0),),
    finishes=("oily", "matte"), rows=(13, 16), row_pitch_mm=((72.0, 82.0),), layer_offset_mm=((0.0, 10.0),),
    jitter_mm=((2.0, 5.0),), yaw_jitter_deg=((0.5, 2.0),), separator_mm=((0.0, 0.0), (3.0, 6.0)),
    separator_colors=((0.55, 0.45, 0.32), (0.62, 0.58, 0.50)), decks=("wood_light", "wood", "wood_dark"),
    lamps=(2,), lamp_kelvin=((4500.0, 7500.0),), lamp_level=((0.35, 0.8),), ambient=((0.16, 0.28),),
    noise_scale=((0.8, 2.0),), tilt_deg=((0.5, 1.0),))
SHIFTED = Variation(
    "shifted", length_m={"short": ((0.40, 0.445),), "medium": ((0.40, 0.445), (0.855, 0.90)),
                         "long": ((0.855, 0.90),)},
    diameter_mm=((36.0, 39.5), (48.5, 52.0)), lobes=((4, 5), (11, 12)), lobe_lift_mm=((8.5, 10.0),),
    lobe_width_mm=((22.0, 26.0),), journals=(0, 5), journal_lift_mm=((3.5, 4.5),), head_radius_mm=((34.5, 37.0),),
    tail_radius_mm=((10.0, 11.5), (17.5, 19.0)), finishes=("rusty", "bright"), rows=(11, 12),
    row_pitch_mm=((84.0, 95.0),), layer_offset_mm=((12.0, 22.0),), jitter_mm=((5.5, 8.0),),
    yaw_jitter_deg=((2.5, 4.0),), separator_mm=((6.5, 10.0),), separator_colors=((0.30, 0.34, 0.40),),
    decks=("plastic_grey", "plastic_blue"), lamps=(1, 3), lamp_kelvin=((3000.0, 4200.0), (8000.0, 10000.0)),
    lamp_level=((0.2, 0.3), (0.9, 1.2)), ambient=((0.08, 0.14), (0.3, 0.4)), noise_scale=((2.5, 4.0),),
    tilt_deg=((1.2, 2.0),))
VARIATIONS: dict[str, Variation | None] = {"default": None, "randomised": RANDOMISED, "shifted": SHIFTED}

#: Finishes: (albedo range per channel, specular, roughness, texture kind, texture strength).
FINISHES: dict[str, tuple[tuple[tuple[float, float], ...], tuple[float, float], tuple[float, float], str,
                          tuple[float, float]]] = {
    "oily": (((0.40, 0.55),) * 3, (0.7, 0.9), (0.15, 0.3), "brushed", (0.05, 0.12)),
    "matte": (((0.50, 0.66),) * 3, (0.15, 0.35), (0.55, 0.8), "grain", (0.08, 0.16)),
    "rusty": (((0.42, 0.55), (0.22, 0.32), (0.12, 0.2)), (0.05, 0.15), (0.7, 0.95), "speckle", (0.25, 0.4)),
    "bright": (((0.66, 0.75),) * 3, (0.85, 0.95), (0.08, 0.15), "brushed", (0.02, 0.06)),
}
#: Decks: (albedo, specular, roughness, texture kind, texture strength).
DECKS: dict[str, tuple[tuple[float, float, float], float, float, str, float]] = {
    "wood_light": ((0.58, 0.45, 0.30), 0.05, 0.8, "wood", 0.2), "wood": ((0.42, 0.30, 0.18), 0.05, 0.8, "wood", 0.2),
    "wood_dark": ((0.30, 0.21, 0.13), 0.05, 0.8, "wood", 0.25),
    "plastic_grey": ((0.35, 0.36, 0.38), 0.25, 0.5, "speckle", 0.06),
    "plastic_blue": ((0.12, 0.22, 0.45), 0.25, 0.5, "speckle", 0.06),
}


@dataclass(frozen=True)
class PalletLook:
    """One pallet's drawn settings (metres, degrees); ``shaft`` holds ``CamshaftSpec`` field overrides."""

    variation: str
    length_m: float
    diameter_range_m: tuple[float, float]  # the line's range (what product.yaml would say); the shaft is inside
    shaft: dict[str, Any]
    finish: str
    albedo: tuple[float, float, float]
    specular: float
    roughness: float
    texture: str
    texture_strength: float
    rows: int
    row_pitch_m: float
    layer_offset_m: float
    jitter_mm: float
    yaw_jitter_deg: float
    separator_m: float
    separator_color: tuple[float, float, float]
    deck: str
    lights: list[dict[str, Any]] = field(default_factory=list)  # position offset (m), colour, level
    ambient: float = 0.22
    noise_scale: float = 1.0
    tilt_deg: float = 0.5

    def to_dict(self) -> dict[str, Any]:
        def rnd(v: Any) -> Any:
            if isinstance(v, float):
                return round(v, 6)
            if isinstance(v, tuple | list):
                return [rnd(x) for x in v]
            if isinstance(v, dict):
                return {k: rnd(x) for k, x in v.items()}
            return v
        return {k: rnd(v) for k, v in self.__dict__.items()}


def get_variation(name: str) -> Variation | None:
    if name not in VARIATIONS:
        raise UsageError(f"unknown pallet variation {name!r}; choose one of {', '.join(VARIATIONS)}")
    return VARIATIONS[name]


def _pick(rng: np.random.Generator, ranges: Ranges) -> float:
    lo, hi = ranges[int(rng.integers(len(ranges)))]
    return float(rng.uniform(lo, hi))


def _shaft(v: Variation, rng: np.random.Generator, d_m: float) -> dict[str, Any]:
    lo, hi = v.lobes[int(rng.integers(len(v.lobes)))]
    r = d_m / 2
    return {"lobes": int(rng.integers(lo, hi + 1)), "lobe_lift_m": _pick(rng, v.lobe_lift_mm) / 1000,
            "lobe_width_m": _pick(rng, v.lobe_width_mm) / 1000,
            "journals": int(rng.integers(v.journals[0], v.journals[1] + 1)),
            "journal_lift_m": _pick(rng, v.journal_lift_mm) / 1000,
            "head_radius_m": _pick(rng, v.head_radius_mm) / 1000,
            "neck_radius_m": r - 0.002, "tail_radius_m": min(_pick(rng, v.tail_radius_mm) / 1000, r - 0.002)}


def lamp_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a lamp at ``kelvin``, mean 1: white at 6500 K, warm (reddish) at 3000 K, cool
    (bluish) at 10000 K, blended linearly in between (close enough to the black-body locus for a light's tint)."""
    warm, white, cool = np.array([1.25, 0.99, 0.76]), np.ones(3), np.array([0.82, 0.96, 1.22])
    t = float(np.clip(kelvin, 3000.0, 10000.0))
    c = warm + (white - warm) * (t - 3000) / 3500 if t <= 6500 else white + (cool - white) * (t - 6500) / 3500
    return tuple(float(x) for x in c / c.mean())


def _lights(v: Variation, rng: np.random.Generator) -> list[dict[str, Any]]:
    out = []
    for k in range(int(v.lamps[int(rng.integers(len(v.lamps)))])):
        ang = rng.uniform(0, 2 * math.pi)
        dist, height = rng.uniform(0.6, 1.8), rng.uniform(1.4, 2.8)
        out.append({"offset_m": (dist * math.cos(ang), dist * math.sin(ang), height),
                    "color": lamp_rgb(_pick(rng, v.lamp_kelvin)),
                    "level": _pick(rng, v.lamp_level)})
    return out


def draw_look(name: str, seed: int, index: int, length_class: str) -> PalletLook | None:
    """Pallet ``index`` of seed ``seed``: its look under variation ``name`` (None for ``"default"``)."""
    v = get_variation(name)
    if v is None:
        return None
    rng = np.random.default_rng([seed, index, _LOOK_STREAM])
    length = round(_pick(rng, v.length_m[length_class]), 4)
    d = _pick(rng, v.diameter_mm) / 1000
    shaft = _shaft(v, rng, d)
    finish = v.finishes[int(rng.integers(len(v.finishes)))]
    alb, spec, rough, tex, strength = FINISHES[finish]
    sep = _pick(rng, v.separator_mm) / 1000
    return PalletLook(
        name, length, (round(d - 0.0015, 5), round(d + 0.0015, 5)), shaft, finish,
        tuple(float(rng.uniform(*a)) for a in alb), float(rng.uniform(*spec)), float(rng.uniform(*rough)), tex,
        float(rng.uniform(*strength)), int(rng.integers(v.rows[0], v.rows[1] + 1)), _pick(rng, v.row_pitch_mm) / 1000,
        _pick(rng, v.layer_offset_mm) / 1000 * float(rng.choice([-1.0, 1.0])), _pick(rng, v.jitter_mm),
        _pick(rng, v.yaw_jitter_deg), sep, v.separator_colors[int(rng.integers(len(v.separator_colors)))],
        v.decks[int(rng.integers(len(v.decks)))], _lights(v, rng), _pick(rng, v.ambient), _pick(rng, v.noise_scale),
        _pick(rng, v.tilt_deg))
