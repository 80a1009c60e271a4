"""Depth-sensor models: turn a renderer's exact z-depth into what a real sensor would report.

Each model follows published datasheet figures (cited per class) and documents what is assumed where a datasheet
is silent. All are deterministic given the generator passed to ``apply``. Invalid pixels become NaN.

Stereo models perturb disparity, not depth: ``d = f B / z``, ``d' = d + N(0, sigma_d)``, ``z' = f B / d'`` so the
depth noise grows with z^2 as in real stereo (sigma_z = z^2 sigma_d / (f B)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import UsageError
from cellsight.sim import _kernels
from cellsight.sim.render import RenderOutput, standard_normal


def stereo_occlusion(depth_m: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
    """(H, W) bool: pixels of the left (reference) camera not visible from a second camera ``baseline_m`` to its
    right (+x): some pixel further right maps at or left of this one in the second image and is closer."""
    z = np.ascontiguousarray(depth_m, np.float64)
    out = np.empty(z.shape, bool)
    _kernels.run(_kernels.stereo_occlusion, z.shape[0], z, float(fx * baseline_m), out, min_split=64)
    return out


@dataclass(frozen=True)
class IdealSensor:
    """Exact z-depth, no invalid pixels: the test oracle."""

    name: str = "ideal"
    depth_scale: float = 0.0001

    def default_intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(640, 480, 382.0, 382.0, 319.5, 239.5)

    def apply(self, out: RenderOutput, K: CameraIntrinsics, rng: np.random.Generator) -> np.ndarray:
        return out.depth_m.copy()


@dataclass(frozen=True)
class StereoSensor:
    """Passive/active stereo depth with disparity noise, range limits, occlusion shadows, edge dropouts and
    failures on dark or specular surfaces.

    Defaults describe an Intel RealSense D405 (datasheet rev. 2022): baseline 18 mm, ideal range 7-50 cm, depth FOV
    87 x 58 deg, depth unit 0.1 mm; RMS error follows RealSense's formula sigma_z = z^2 * subpixel / (f * B) with
    subpixel 0.08 px (their typical figure), giving 0.5 mm at 20 cm and 3 mm at 50 cm at 640 px width, within the
    datasheet's +-2 % at 50 cm. The D405 has no projector, so low-texture dark surfaces fail to match (assumed:
    albedo below 0.04 drops with probability 0.85) and saturated highlights fail (assumed: specular above 0.6).
    """

    name: str = "d405"
    baseline_m: float = 0.018
    subpixel_sigma: float = 0.08
    disparity_step: float = 1 / 32  # D4xx subpixel resolution of the disparity search
    z_min_m: float = 0.07
    z_max_m: float = 0.50
    depth_scale: float = 0.0001
    dark_albedo: float = 0.04
    dark_dropout: float = 0.85
    specular_saturation: float = 0.6
    edge_dropout: float = 0.5
    edge_jump: float = 0.02  # a depth step above this fraction of z within 1 px counts as an edge
    grazing_cos: float = 0.12  # surfaces seen nearly edge-on do not match
    width: int = 640
    height: int = 480
    fx: float = 382.0

    def default_intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fx, (self.width - 1) / 2, (self.height - 1) / 2)

    def sigma_z(self, z_m: float | np.ndarray, fx: float) -> float | np.ndarray:
        """Depth RMS error (metres) at z for focal length fx (pixels)."""
        return np.asarray(z_m) ** 2 * self.subpixel_sigma / (fx * self.baseline_m)

    def apply(self, out: RenderOutput, K: CameraIntrinsics, rng: np.random.Generator) -> np.ndarray:
        z = np.ascontiguousarray(out.depth_m, np.float32)
        noise = standard_normal(rng, z.shape)
        u = rng.random(z.shape, dtype=np.float32)
        zn = np.empty(z.shape, np.float32)
        _kernels.run(_kernels.stereo_depth, z.shape[0], z, noise, u, np.float32(self.edge_jump), out.albedo_lum,
                     out.specular, out.cos_incidence, np.float32(K.fx * self.baseline_m),
                     np.float32(self.subpixel_sigma), np.float32(self.disparity_step), np.float32(self.z_min_m),
                     np.float32(self.z_max_m),
                     np.float32(self.edge_dropout), np.float32(self.dark_albedo), np.float32(self.dark_dropout),
                     np.float32(self.specular_saturation), np.float32(self.grazing_cos), zn, min_split=64)
        return zn


def nerian_like() -> StereoSensor:
    """Nerian-like industrial stereo (e.g. Scarlet with a 0.25 m baseline, 1.6 MP): 0.6 mm RMS at 0.35 m as
    quoted by Nerian; sigma_d is derived from that figure for the default 1440 x 1080, fx 1400 px optics (assumed).
    Active pattern projector: no dropout on dark surfaces."""
    fx, B, z, sz = 1400.0, 0.25, 0.35, 0.0006
    return StereoSensor(
        name="nerian", baseline_m=B, subpixel_sigma=sz * fx * B / z**2, z_min_m=0.25, z_max_m=5.0,
        dark_albedo=0.0, dark_dropout=0.0, width=1440, height=1080, fx=fx, depth_scale=0.0001,
    )


@dataclass(frozen=True)
class StructuredLightSensor:
    """Percipio FM811-like structured-light camera. Datasheet figures: Z accuracy 0.56 mm at 0.9 m and 3.14 mm at
    2.0 m; we fit sigma_z = a z^p through both points (p = 2.16). Assumed: working range 0.5-3.5 m, a projector
    offset 0.07 m from the imager (shadows beside occluding edges), 1280 x 960 depth, fx 1090 px (~ 61 deg HFOV),
    saturated specular highlights (metal) and near-black surfaces return nothing."""

    name: str = "fm811"
    z1_m: float = 0.9
    s1_m: float = 0.00056
    z2_m: float = 2.0
    s2_m: float = 0.00314
    projector_offset_m: float = 0.07
    z_min_m: float = 0.5
    z_max_m: float = 3.5
    depth_scale: float = 0.0001
    dark_albedo: float = 0.02
    specular_saturation: float = 0.8
    grazing_cos: float = 0.1
    width: int = 1280
    height: int = 960
    fx: float = 1090.0

    @property
    def exponent(self) -> float:
        return math.log(self.s2_m / self.s1_m) / math.log(self.z2_m / self.z1_m)

    def sigma_z(self, z_m: float | np.ndarray) -> float | np.ndarray:
        return self.s1_m * (np.asarray(z_m) / self.z1_m) ** self.exponent

    def default_intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fx, (self.width - 1) / 2, (self.height - 1) / 2)

    def apply(self, out: RenderOutput, K: CameraIntrinsics, rng: np.random.Generator) -> np.ndarray:
        z = out.depth_m
        sig = self.sigma_z(np.nan_to_num(z, nan=1.0)).astype(np.float32)
        zn = (z + rng.standard_normal(z.shape, dtype=np.float32) * sig).astype(np.float32)
        bad = ~np.isfinite(z) | (zn < self.z_min_m) | (zn > self.z_max_m)
        bad |= stereo_occlusion(z, K.fx, self.projector_offset_m)
        bad |= out.albedo_lum < self.dark_albedo
        bad |= out.specular > self.specular_saturation
        bad |= out.cos_incidence < self.grazing_cos
        zn[bad] = np.nan
        return zn


def fm811_table2() -> StructuredLightSensor:
    """The FM811 as the depalletizing paper measured it in its cell (Table 2): Z error 3.29 mm at 800 mm and 8.23 mm
    at 2000 mm, six times the datasheet's figure at 0.8 m; the realistic pick loop uses it."""
    return StructuredLightSensor(name="fm811_table2", z1_m=0.8, s1_m=0.00329, z2_m=2.0, s2_m=0.00823)


SENSORS = {
    "ideal": IdealSensor,
    "d405": StereoSensor,
    "nerian": nerian_like,
    "fm811": StructuredLightSensor,
    "fm811_table2": fm811_table2,
}


def get_sensor(name: str) -> IdealSensor | StereoSensor | StructuredLightSensor:
    """Sensor model by name (``SENSORS`` registry)."""
    try:
        return SENSORS[name]()
    except KeyError:
        raise UsageError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}") from None
