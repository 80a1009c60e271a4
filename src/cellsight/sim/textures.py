"""Procedural albedo textures (hash-based, periodic value noise), baked once into tiles and sampled per pixel.

Textures are evaluated at world positions along a per-body axis, so they are consistent across every view of a
scene; each body gets its own offset into the tile so neighbouring parts don't share a pattern.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_M1, _M2 = np.uint32(0x27D4EB2D), np.uint32(0x165667B1)
#: Tile period in lattice units and texels per lattice unit.
PERIOD, RES = 64, 8
KINDS = ("grain", "speckle", "brushed", "wood")


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic integer hash of lattice points -> float32 in [0, 1)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint32) * _M1) ^ (iy.astype(np.uint32) * _M2) ^ np.uint32(seed * 0x9E3779B1 & 0xFFFFFFFF)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x85EBCA77)
        h ^= h >> np.uint32(13)
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def value_noise(x: np.ndarray, y: np.ndarray, seed: int = 0, period: int = PERIOD) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1), unit lattice spacing, periodic with ``period`` in both axes."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    tx, ty = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
    ix, iy = fx.astype(np.int64) % period, fy.astype(np.int64) % period
    jx, jy = (ix + 1) % period, (iy + 1) % period
    a, b = _hash2(ix, iy, seed), _hash2(jx, iy, seed)
    c, d = _hash2(ix, jy, seed), _hash2(jx, jy, seed)
    return (a + (b - a) * tx) * (1 - ty) + (c + (d - c) * tx) * ty


@lru_cache(maxsize=8)
def tile(kind: str) -> np.ndarray:
    """(PERIOD*RES, PERIOD*RES) float32 pattern in [0, 1] for ``kind``; axis 1 runs along the texture axis.

    grain: isotropic two-octave noise (moulded plastic); speckle: sparse bright flecks (laminate);
    brushed: streaks long along the axis, fine across it (brushed/turned metal); wood: warped bands across the axis.
    """
    n = PERIOD * RES
    pa, pb = np.meshgrid(np.arange(n) / RES, np.arange(n) / RES)
    if kind == "grain":
        t = 0.65 * value_noise(pa, pb, 1) + 0.35 * value_noise(pa * 4, pb * 4, 2)
    elif kind == "speckle":
        t = value_noise(pa * 4, pb * 4, 3)
        t = np.where(t > 0.78, 1.0, t * 0.5)
    elif kind == "brushed":
        t = 0.7 * value_noise(pa / 16, pb * 8, 4) + 0.3 * value_noise(pa / 4, pb * 32, 5)
    elif kind == "wood":
        warp = value_noise(pa / 4, pb / 16, 6)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (pb / 2 + 2 * warp))
    else:
        raise ValueError(f"unknown texture {kind!r}; choose one of {KINDS}")
    return np.asarray(t, np.float32)


def sample(kind: str, pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Pattern values at lattice coordinates (pa along the axis, pb across), nearest texel, wrapped."""
    t = tile(kind)
    n = t.shape[0]  # a power of two: wrap with a bit mask
    ia = (pa * RES).astype(np.int32) & (n - 1)
    ib = (pb * RES).astype(np.int32) & (n - 1)
    return t.ravel()[ib * n + ia]


def texture_axes(axis_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axis and a unit perpendicular used to lay a texture on a surface."""
    a = np.asarray(axis_world, dtype=float)
    a = a / np.linalg.norm(a)
    b = np.cross([0.0, 0.0, 1.0], a)
    if np.linalg.norm(b) < 1e-6:
        b = np.cross([1.0, 0.0, 0.0], a)
    return a, b / np.linalg.norm(b)
