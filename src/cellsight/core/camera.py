"""Pinhole camera intrinsics (OpenCV convention: x right, y down, z forward; pixel centres at integer u, v)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellsight.core.errors import ConfigError, read_float, read_int

#: Largest image side we accept; larger sizes are almost certainly a corrupt header.
MAX_IMAGE_SIDE = 16384
#: Plausible focal lengths (pixels): a 1 px wide fisheye has f ~ 0.3 px, a 16384 px telephoto image ~ 1e6 px; values
#: outside this range are unit mix-ups or garbage (fx = 1e300 overflows every projection, 1e-300 divides by ~0).
FOCAL_RANGE_PX = (1e-3, 1e7)
#: The principal point may lie outside the image (crops), but not further than this from pixel 0.
MAX_PRINCIPAL_POINT_PX = 4 * MAX_IMAGE_SIDE
#: Largest |coefficient| of OpenCV's distortion models in real calibrations is far below this.
MAX_ABS_DISTORTION = 1e6


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    ``fx, fy`` focal lengths and ``cx, cy`` principal point in pixels; ``distortion`` is OpenCV's
    ``[k1, k2, p1, p2, k3]`` (or None for an undistorted image).

    >>> K = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    >>> K.matrix[0, 0]
    600.0
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        check_intrinsics(self)

    @property
    def matrix(self) -> np.ndarray:
        """3x3 camera matrix K (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """True when ``distortion`` has a non-zero coefficient (projection then follows OpenCV's model)."""
        return self.distortion is not None and any(d != 0.0 for d in self.distortion)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape as (height, width)."""
        return (self.height, self.width)

    @classmethod
    def from_matrix(
        cls, K: np.ndarray | Sequence[Sequence[float]], width: int, height: int,
        distortion: Sequence[float] | None = None,
    ) -> CameraIntrinsics:
        K = np.asarray(K, dtype=float).reshape(3, 3)
        dist = None if distortion is None or len(distortion) == 0 else tuple(float(d) for d in distortion)
        return cls(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), dist)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
        """Square pixels, centred principal point, horizontal field of view ``hfov_deg``."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    def scaled(self, factor: float) -> CameraIntrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention preserved)."""
        w, h = round(self.width * factor), round(self.height * factor)
        sx, sy = w / self.width, h / self.height
        return CameraIntrinsics(
            w, h, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.distortion
        )

    def to_dict(self) -> dict[str, Any]:
        """The camera.json fields (without depth_scale / T_world_camera)."""
        d: dict[str, Any] = {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }
        if self.distortion is not None:
            d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "camera.json") -> CameraIntrinsics:
        """Intrinsics from camera.json fields; ConfigError "<source>: <field> ..." for anything but plain numbers
        (strings, bools, NaN/Infinity, fractional sizes) or values check_intrinsics refuses."""
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise ConfigError(f"{source}: missing field(s) {', '.join(missing)}")
        w, h = (read_int(d[k], k, source) for k in ("width", "height"))
        fx, fy, cx, cy = (read_float(d[k], k, source) for k in ("fx", "fy", "cx", "cy"))
        dist = d.get("distortion")
        if dist is not None and not isinstance(dist, list | tuple):
            raise ConfigError(f"{source}: distortion must be a list of numbers, got {type(dist).__name__}")
        coeffs = None if not dist else tuple(read_float(x, f"distortion[{i}]", source) for i, x in enumerate(dist))
        try:
            return cls(w, h, fx, fy, cx, cy, coeffs)
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None


def check_intrinsics(K: CameraIntrinsics) -> None:
    """Raise ConfigError unless sizes are positive integers up to MAX_IMAGE_SIDE, fx, fy are finite within
    FOCAL_RANGE_PX and cx, cy finite within MAX_PRINCIPAL_POINT_PX."""
    for name in ("width", "height"):
        v = getattr(K, name)
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
            raise ConfigError(f"camera {name} must be a positive integer, got {v!r}")
        if v > MAX_IMAGE_SIDE:
            raise ConfigError(f"camera {name} {v} exceeds the limit of {MAX_IMAGE_SIDE} pixels")
    for name in ("fx", "fy", "cx", "cy"):
        v = getattr(K, name)
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            raise ConfigError(f"camera {name} must be a number, got {v!r}")
        if not math.isfinite(v):
            raise ConfigError(f"camera {name} must be finite, got {v}")
    if K.fx <= 0 or K.fy <= 0:
        raise ConfigError(f"camera focal lengths must be positive, got fx={K.fx}, fy={K.fy}")
    lo, hi = FOCAL_RANGE_PX
    for name in ("fx", "fy"):
        if not lo <= getattr(K, name) <= hi:
            raise ConfigError(f"camera {name} {getattr(K, name):g} px is outside the plausible {lo:g}-{hi:g} px")
    for name in ("cx", "cy"):
        if abs(getattr(K, name)) > MAX_PRINCIPAL_POINT_PX:
            raise ConfigError(f"camera {name} {getattr(K, name):g} px is further than {MAX_PRINCIPAL_POINT_PX} px "
                              "from the image")
    if K.distortion is not None:
        if len(K.distortion) not in (4, 5, 8, 12, 14):
            raise ConfigError(f"distortion must have 4, 5, 8, 12 or 14 OpenCV coefficients, got {len(K.distortion)}")
        if not all(math.isfinite(x) for x in K.distortion):
            raise ConfigError("distortion coefficients must be finite")
        if max(abs(x) for x in K.distortion) > MAX_ABS_DISTORTION:
            raise ConfigError(f"distortion coefficients must be within +-{MAX_ABS_DISTORTION:g}")
