"""Scene appearance for robustness tests: light colour, direction and level, exposure, white balance and the camera's
tone curve, drawn outside the ranges our scenes (and every threshold calibrated on them) use.

``APPEARANCES["default"]`` is None: a scene renders exactly as without this module. ``"shifted"`` (``SHIFTED``)
draws, per scene, from its own random stream (so the geometry, the tubes and every other stream stay the same):

==========================  =================================  ===========================================
setting                     default scenes                     shifted
==========================  =================================  ===========================================
lamp colour                 white (linear sRGB 1, 1, 1)        black body 3300-5000 K or 8000-11000 K
second (oblique) light      white                              its own temperature from the same ranges
lamp position               xy +-0.5 m, 0.9-1.5 m high         xy 0.5-0.9 m off centre, 0.6-0.9 m high
ambient level (before exp.) 0.15-0.32                          0.06-0.13 or 0.35-0.5
ambient tint                +-6 % per channel                  +-(8-20) % per channel
exposure (white level)      0.75-0.95                          0.5-0.7 or 0.97-1.05
camera white balance        per-view jitter 3 % (log sd)       + a per-scene error, R and B 8-20 % off G
tone curve                  gamma 2.2                          gamma 1.8-2.0 or 2.4-2.7, S-curve 0-0.3
rack colours                RACK_COLORS (6)                    SHIFTED_RACK_COLORS (6 others)
==========================  =================================  ===========================================

Where a setting has two ranges, each scene picks one at random (both sides of the default)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Ranges = tuple[tuple[float, float], ...]

SHIFTED_RACK_COLORS = {
    "orange": (226, 122, 44), "light_blue": (128, 172, 218), "purple": (112, 72, 150), "teal": (38, 138, 136),
    "beige": (212, 192, 152), "dark_grey": (82, 82, 86),
}


@dataclass(frozen=True)
class Appearance:
    """Ranges (min, max) of a scene's appearance; a tuple of ranges picks one range at random, then a value."""

    name: str
    lamp_kelvin: Ranges
    lamp_offset_m: tuple[float, float]  # |x| and |y| of the ceiling lamp from the rack's centre
    lamp_height_m: tuple[float, float]
    ambient: Ranges
    ambient_tint: tuple[float, float]  # |per-channel deviation|
    white_level: Ranges
    wb_error: tuple[float, float]  # |log gain| of red and blue relative to green
    gamma: Ranges
    s_curve: tuple[float, float]
    rack_colors: dict[str, tuple[int, int, int]]


SHIFTED = Appearance(
    "shifted", lamp_kelvin=((3300.0, 5000.0), (8000.0, 11000.0)), lamp_offset_m=(0.5, 0.9), lamp_height_m=(0.6, 0.9),
    ambient=((0.06, 0.13), (0.35, 0.5)), ambient_tint=(0.08, 0.2), white_level=((0.5, 0.7), (0.97, 1.05)),
    wb_error=(0.08, 0.2), gamma=((1.8, 2.0), (2.4, 2.7)), s_curve=(0.0, 0.3), rack_colors=SHIFTED_RACK_COLORS)
APPEARANCES: dict[str, Appearance | None] = {"default": None, "shifted": SHIFTED}


@dataclass(frozen=True)
class DrawnAppearance:
    """One scene's draw: light colours (linear RGB, mean 1), lamp position (m, relative to the rack centre),
    ambient (linear RGB), white level, camera white-balance gains (G = 1), gamma, S-curve strength, rack colour."""

    lamp_color: tuple[float, float, float]
    light2_color: tuple[float, float, float]
    lamp_xyz_m: tuple[float, float, float]
    ambient: tuple[float, float, float]
    white_level: float
    white_balance: tuple[float, float, float]
    gamma: float
    s_curve: float
    rack_color: str


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """(3,) linear sRGB colour of a black body at ``kelvin`` (1667-25000 K; Kim et al.'s cubic fit of the Planckian
    locus in CIE xy), relative to the black body at 6504 K and scaled to mean 1: 6504 K is (1, 1, 1), lower
    temperatures are redder, higher ones bluer."""
    def rgb(t: float) -> np.ndarray:
        t = float(np.clip(t, 1667.0, 25000.0))
        if t <= 4000:
            x = -0.2661239e9 / t**3 - 0.2343589e6 / t**2 + 0.8776956e3 / t + 0.179910
        else:
            x = -3.0258469e9 / t**3 + 2.1070379e6 / t**2 + 0.2226347e3 / t + 0.240390
        if t <= 2222:
            y = -1.1063814 * x**3 - 1.34811020 * x**2 + 2.18555832 * x - 0.20219683
        elif t <= 4000:
            y = -0.9549476 * x**3 - 1.37418593 * x**2 + 2.09137015 * x - 0.16748867
        else:
            y = 3.0817580 * x**3 - 5.87338670 * x**2 + 3.75112997 * x - 0.37001483
        xyz = np.array([x / y, 1.0, (1.0 - x - y) / y])
        m = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
        return m @ xyz

    c = rgb(kelvin) / rgb(6504.0)
    return c / c.mean()


def _pick(rng: np.random.Generator, ranges: Ranges) -> float:
    lo, hi = ranges[int(rng.integers(len(ranges)))]
    return float(rng.uniform(lo, hi))


def _signed(rng: np.random.Generator, r: tuple[float, float], n: int) -> np.ndarray:
    return rng.choice([-1.0, 1.0], n) * rng.uniform(r[0], r[1], n)


def draw_appearance(a: Appearance, rng: np.random.Generator) -> DrawnAppearance:
    """One scene's settings drawn from ``a``'s ranges."""
    lamp = _pick(rng, a.lamp_kelvin)
    light2 = _pick(rng, a.lamp_kelvin)
    xy = _signed(rng, a.lamp_offset_m, 2)
    z = float(rng.uniform(*a.lamp_height_m))
    amb = _pick(rng, a.ambient) * (1.0 + _signed(rng, a.ambient_tint, 3))
    white = _pick(rng, a.white_level)
    wb = np.exp(_signed(rng, a.wb_error, 2))
    gamma = _pick(rng, a.gamma)
    s_curve = float(rng.uniform(*a.s_curve))
    names = sorted(a.rack_colors)
    rack = names[int(rng.integers(len(names)))]

    def t3(v: np.ndarray) -> tuple[float, float, float]:
        return (float(v[0]), float(v[1]), float(v[2]))

    return DrawnAppearance(t3(kelvin_rgb(lamp)), t3(kelvin_rgb(light2)), (float(xy[0]), float(xy[1]), z), t3(amb),
                           white, (float(wb[0]), 1.0, float(wb[1])), gamma, s_curve, rack)
