"""Ray-cast RGB-D rendering with Open3D's RaycastingScene (CPU, Embree).

Per pixel it returns z-depth (metres along the camera's optical axis), the surface normal, the instance and class id,
and a shaded RGB image: ambient + Lambert + Blinn-Phong per light, hard shadows from shadow rays, procedural
textures, then a camera model (exposure and white-balance jitter, blur, shot/read noise, gamma, 8-bit quantisation).
Pixel (u, v) is the ray through the pixel centre at integer (u, v) (OpenCV convention).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.sim import textures
from cellsight.sim.primitives import Mesh
from cellsight.sim.scene import Scene, View
from cellsight.sim.textures import KINDS

#: Shadow-ray origin offset along the normal (metres): well above float32 precision at 1 m, far below any feature.
SHADOW_EPS = 2e-5


@dataclass(frozen=True)
class RenderConfig:
    """What to render and the camera's imaging model (defaults: a clean image, no jitter)."""

    rgb: bool = True
    shadows: bool = True
    exposure: float = 1.0
    exposure_jitter: float = 0.0  # std of log-gain
    wb_jitter: float = 0.0  # std of per-channel log-gain (green fixed)
    blur_sigma_px: float = 0.0
    read_noise: float = 0.0  # std in linear units [0, 1]
    shot_noise: float = 0.0  # variance per unit linear intensity
    gamma: float = 2.2


@dataclass
class RenderOutput:
    """depth_m (H, W) float32 NaN where no surface; normals (H, W, 3) float32 camera frame (facing the camera);
    instance_ids / class_ids (H, W) uint16 (0 = nothing); rgb (H, W, 3) uint8 or None; and for sensor models:
    albedo_lum (H, W) float32 surface reflectance, specular (H, W) float32 highlight strength, lum (H, W) float32
    linear image intensity before the camera model; cos_incidence (H, W) float32 = n . view direction."""

    depth_m: np.ndarray
    normals: np.ndarray
    instance_ids: np.ndarray
    class_ids: np.ndarray
    rgb: np.ndarray | None
    albedo_lum: np.ndarray
    specular: np.ndarray
    lum: np.ndarray
    cos_incidence: np.ndarray


@lru_cache(maxsize=16)
def _pixel_directions_cached(K: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    d = np.ascontiguousarray(pixel_directions(K).T)  # (3, N)
    return d, (1.0 / np.sqrt((d * d).sum(axis=0))).astype(np.float32)


def pixel_directions(K: CameraIntrinsics) -> np.ndarray:
    """(H*W, 3) float32 camera-frame ray directions with z = 1, so the ray parameter equals z-depth."""
    u = (np.arange(K.width, dtype=np.float32) - np.float32(K.cx)) / np.float32(K.fx)
    v = (np.arange(K.height, dtype=np.float32) - np.float32(K.cy)) / np.float32(K.fy)
    d = np.empty((K.height, K.width, 3), np.float32)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d.reshape(-1, 3)


class Renderer:
    """Builds the ray-casting structure of a scene once; ``render(view)`` is then cheap (embed once, query many)."""

    def __init__(self, scene: Scene):
        import open3d as o3d
        import open3d.core as o3c

        self.scene = scene
        world = [b.mesh.transformed(np.asarray(b.T_world_body, float)) for b in scene.bodies]
        merged = Mesh.concat(world)
        # One extra entry so that index 0 exists even for an empty scene (misses are masked anyway).
        self._tri_body = np.concatenate(
            [np.full(len(m.triangles), i, np.int32) for i, m in enumerate(world)] + [np.array([len(world)], np.int32)]
        )
        self._tri_normals = merged.normals[merged.triangles].astype(np.float32)  # (F, 3, 3)
        self._rc = o3d.t.geometry.RaycastingScene(nthreads=0)
        if len(merged.triangles):
            self._rc.add_triangles(
                o3c.Tensor(merged.vertices.astype(np.float32)), o3c.Tensor(merged.triangles.astype(np.uint32))
            )
        self._o3c = o3c
        mats = [b.material for b in scene.bodies]
        self._albedo = np.array([m.albedo for m in mats] or np.zeros((0, 3)), np.float32).reshape(-1, 3)
        self._spec = np.array([m.specular for m in mats], np.float32)
        self._shin = np.array([m.shininess for m in mats], np.float32)
        self._metal = np.array([m.metallic for m in mats], bool)
        # Per-body tables get one extra sentinel row for "no hit" (background), so gathers need no masking.
        self._nb = len(scene.bodies)
        self._albedo = np.concatenate([self._albedo, np.zeros((1, 3), np.float32)])
        self._spec = np.append(self._spec, np.float32(0))
        self._shin = np.append(self._shin, np.float32(1))
        self._metal = np.append(self._metal, False)
        self._inst = np.array([b.instance_id for b in scene.bodies] + [0], np.uint16)
        self._cls = np.array([b.class_id for b in scene.bodies] + [0], np.uint16)
        # Triangles whose three vertex normals differ need interpolation; flat ones use the face normal.
        tn = self._tri_normals
        self._tri_smooth = np.append(np.any(np.abs(tn - tn[:, :1]) > 1e-6, axis=(1, 2)), False)
        # Texture parameters per body (axis in world coordinates, lattice offset from the material's seed).
        nb = len(scene.bodies) + 1
        self._tex_kind = np.full(nb, -1, np.int8)
        self._tex_a, self._tex_b = np.zeros((nb, 3), np.float32), np.zeros((nb, 3), np.float32)
        self._tex_inv_scale, self._tex_strength = np.ones(nb, np.float32), np.zeros(nb, np.float32)
        self._tex_off = np.zeros((nb, 2), np.float32)
        for i, b in enumerate(scene.bodies):
            m = b.material
            if m.texture is None:
                continue
            self._tex_kind[i] = KINDS.index(m.texture)
            a, bb = textures.texture_axes(np.asarray(b.T_world_body, float)[:3, :3] @ np.asarray(m.texture_axis))
            self._tex_a[i], self._tex_b[i] = a, bb
            self._tex_inv_scale[i], self._tex_strength[i] = 1.0 / m.texture_scale_m, m.texture_strength
            self._tex_off[i] = np.random.default_rng([m.texture_seed, i]).uniform(0, textures.PERIOD, 2)
        self._textured = bool((self._tex_kind >= 0).any())
        self._albedo_T = np.ascontiguousarray(self._albedo.T)
        self._images = [(i, b) for i, b in enumerate(scene.bodies) if b.material.image is not None]
        self._image_lin = {i: _srgb_to_linear_u8(b.material.image) for i, b in self._images}
        self._tex_a_T, self._tex_b_T = np.ascontiguousarray(self._tex_a.T), np.ascontiguousarray(self._tex_b.T)

    def _rays(self, origins: np.ndarray, dirs: np.ndarray) -> object:
        """Open3D ray tensor (M, 6) from SoA origins (3,) or (3, M) and directions (3, M)."""
        rays = np.empty((dirs.shape[1], 6), np.float32)
        rays[:, :3] = origins.T if origins.ndim == 2 else origins
        rays[:, 3:] = dirs.T
        return self._o3c.Tensor(rays)

    def _occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Shadow rays: True where something lies between origin and origin + dir (dir length = distance)."""
        return self._rc.test_occlusions(self._rays(origins, dirs), tnear=0.0, tfar=1.0).numpy().astype(bool)

    def _sample_image(self, i: int, body: object, p_world: np.ndarray) -> np.ndarray:
        """Linear albedo (3, M) of an image-textured body at world points (3, M): bilinear lookup in the image
        laid on the body's z = 0 plane (columns along +x, rows along -y, centred)."""
        import cv2

        T = np.asarray(body.T_world_body, float)
        pb = T[:3, :3].T @ (p_world - T[:3, 3:4])
        img = self._image_lin[i]
        h, w = img.shape[:2]
        sx, sy = body.material.image_size_m
        u = ((pb[0] / sx + 0.5) * w - 0.5).astype(np.float32)
        v = ((0.5 - pb[1] / sy) * h - 0.5).astype(np.float32)
        m = len(u)
        cols = 1024  # remap maps must stay below 32767 a side: fold the M samples into rows of 1024
        pad = (-m) % cols
        mu = np.pad(u, (0, pad)).reshape(-1, cols)
        mv = np.pad(v, (0, pad)).reshape(-1, cols)
        out = cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)[:m]
        return np.ascontiguousarray(out.T)

    def render(self, view: View, config: RenderConfig = RenderConfig(), rng: np.random.Generator | None = None
               ) -> RenderOutput:
        # Arrays are laid out (3, N) (structure of arrays): row-wise arithmetic on contiguous rows is several
        # times faster than on (N, 3) columns.
        K, T = view.intrinsics, np.asarray(view.T_world_camera, float)
        H, W = K.height, K.width
        R = T[:3, :3].astype(np.float32)
        dirs_c, inv_len = _pixel_directions_cached(K)
        dirs_w = R @ dirs_c
        origin = T[:3, 3].astype(np.float32)
        ans = self._rc.cast_rays(self._rays(origin, dirs_w))
        t = ans["t_hit"].numpy()
        ok = np.isfinite(t)
        depth = np.where(ok, t, np.nan).astype(np.float32).reshape(H, W)
        t0 = np.where(ok, t, 0.0).astype(np.float32)
        prim = np.where(ok, ans["primitive_ids"].numpy(), 0).astype(np.int64)
        body = np.where(ok, np.take(self._tri_body, prim), self._nb)  # sentinel row = background
        inst, cls = np.take(self._inst, body), np.take(self._cls, body)

        view_dir = dirs_w * inv_len
        geo_n = np.ascontiguousarray(ans["primitive_normals"].numpy().T)
        geo_n *= np.where(_dot(geo_n, view_dir) > 0, np.float32(-1), np.float32(1))
        n = geo_n.copy()
        smooth = np.flatnonzero(ok & np.take(self._tri_smooth, prim))
        if len(smooth):
            # Interpolated normals from the barycentric coordinates (Embree's: p = (1-u-v) v0 + u v1 + v v2).
            uv = ans["primitive_uvs"].numpy()[smooth]
            bary = np.empty((len(smooth), 3), np.float32)
            bary[:, 1:] = uv
            bary[:, 0] = 1.0 - uv[:, 0] - uv[:, 1]
            ns = np.einsum("ijk,ij->ki", self._tri_normals[prim[smooth]], bary)
            ns *= 1.0 / np.maximum(np.sqrt(_dot(ns, ns)), 1e-12)
            ns *= np.where(_dot(ns, view_dir[:, smooth]) > 0, np.float32(-1), np.float32(1))  # seen from behind
            n[:, smooth] = ns
        cos_inc = np.abs(_dot(n, view_dir))
        normals = R.T @ n  # world -> camera frame
        normals[:, ~ok] = 0
        p = origin[:, None] + dirs_w * t0

        albedo = np.take(self._albedo_T, body, axis=1)
        if self._textured:
            kind = np.take(self._tex_kind, body)
            factor = np.ones(len(t), np.float32)
            for k_i, k_name in enumerate(KINDS):
                sel = np.flatnonzero(kind == k_i)
                if len(sel) == 0:
                    continue
                b = body[sel]
                ps = p[:, sel]
                inv_s = np.take(self._tex_inv_scale, b)
                pa = _dot(ps, np.take(self._tex_a_T, b, axis=1)) * inv_s + np.take(self._tex_off[:, 0], b)
                pb = _dot(ps, np.take(self._tex_b_T, b, axis=1)) * inv_s + np.take(self._tex_off[:, 1], b)
                factor[sel] = 1.0 + np.take(self._tex_strength, b) * (2.0 * textures.sample(k_name, pa, pb) - 1.0)
            albedo *= factor
            np.clip(albedo, 0.0, 1.0, out=albedo)

        for i, b in self._images:
            sel = np.flatnonzero(body == i)
            if len(sel):
                albedo[:, sel] = self._sample_image(i, b, p[:, sel])
        lin = albedo * np.asarray(self.scene.ambient, np.float32)[:, None]
        spec_total = np.zeros(len(t), np.float32)
        spec_gain, shin = np.take(self._spec, body), np.take(self._shin, body)
        metal = np.take(self._metal, body)
        spec_color = np.where(metal, albedo, np.float32(1.0)) if metal.any() else None
        for light in self.scene.lights:
            col = np.asarray(light.color, np.float32) * np.float32(light.intensity)
            if light.kind == "point":
                L = np.asarray(light.position, np.float32)[:, None] - p
                inv_d = 1.0 / np.maximum(np.sqrt(_dot(L, L)), 1e-6)
                l = L * inv_d
                E = inv_d * inv_d
            else:
                dvec = -np.asarray(light.direction, np.float32)
                dvec /= np.linalg.norm(dvec)
                l = np.repeat(dvec[:, None], len(t), axis=1)
                L = l * np.float32(100.0)
                E = np.ones(len(t), np.float32)
            ndl = _dot(n, l)
            lit = (ndl > 0) & ok
            if config.shadows and lit.any():
                if lit.mean() > 0.6:  # cheaper to cast every pixel's shadow ray than to gather the lit ones
                    lit &= ~self._occluded(p + geo_n * np.float32(SHADOW_EPS), L)
                else:
                    li = np.flatnonzero(lit)
                    occ = self._occluded(p[:, li] + geo_n[:, li] * np.float32(SHADOW_EPS), L[:, li])
                    lit[li[occ]] = False
            E = np.where(lit, E, np.float32(0.0))
            h = l - view_dir
            h *= 1.0 / np.maximum(np.sqrt(_dot(h, h)), 1e-12)
            ndh = np.clip(_dot(n, h), 0.0, 1.0)
            s = spec_gain * np.power(ndh, shin) * E
            spec_total += s * float(col.mean())
            diffuse = np.maximum(ndl, 0) * E
            shade = albedo * diffuse + (s if spec_color is None else spec_color * s)
            lin += shade * col[:, None]
        lin[:, ~ok] = np.asarray(self.scene.background, np.float32)[:, None]
        w = np.array([0.2126, 0.7152, 0.0722], np.float32)
        albedo_lum = w @ albedo
        albedo_lum[~ok] = 0
        lum = (w @ lin).reshape(H, W)
        rgb = camera_model(np.ascontiguousarray(lin.T).reshape(H, W, 3), config, rng) if config.rgb else None
        return RenderOutput(
            depth, np.ascontiguousarray(normals.T).reshape(H, W, 3), inst.reshape(H, W), cls.reshape(H, W), rgb,
            albedo_lum.reshape(H, W), spec_total.reshape(H, W), lum, np.where(ok, cos_inc, 0).reshape(H, W),
        )


def _srgb_to_linear_u8(img: np.ndarray) -> np.ndarray:
    x = np.asarray(img, np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column-wise dot product of two (3, N) arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def camera_model(linear: np.ndarray, config: RenderConfig, rng: np.random.Generator | None) -> np.ndarray:
    """Linear RGB (H, W, 3) -> 8-bit sRGB-like image: gain and white balance, blur, noise, gamma, quantisation."""
    import cv2

    rng = rng or np.random.default_rng(0)
    gain = np.full(3, config.exposure, np.float32)
    if config.exposure_jitter > 0:
        gain *= np.float32(np.exp(rng.normal(0, config.exposure_jitter)))
    if config.wb_jitter > 0:
        wb = np.exp(rng.normal(0, config.wb_jitter, 3)).astype(np.float32)
        gain *= wb / wb[1]
    img = linear * gain
    if config.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), config.blur_sigma_px)
    if config.read_noise > 0 or config.shot_noise > 0:
        sigma = np.sqrt(np.float32(config.read_noise**2) + np.float32(config.shot_noise) * np.maximum(img, 0))
        noise = np.empty(img.shape, np.float32)
        cv2.setRNGSeed(int(rng.integers(1 << 31)))  # cv2.randn is ~5x faster than NumPy's normal here
        cv2.randn(noise, 0.0, 1.0)
        img = img + noise * sigma
    levels = _GAMMA_LEVELS - 1
    q = (np.clip(img, 0.0, 1.0) * levels + 0.5).astype(np.uint16)
    return _gamma_lut(config.gamma)[q]


_GAMMA_LEVELS = 4096


@lru_cache(maxsize=4)
def _gamma_lut(gamma: float) -> np.ndarray:
    """Linear [0, 1] quantised to 4096 levels -> 8-bit gamma-encoded value."""
    x = np.linspace(0.0, 1.0, _GAMMA_LEVELS)
    return (x ** (1.0 / gamma) * 255.0 + 0.5).astype(np.uint8)
