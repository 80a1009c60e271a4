"""Ray-cast RGB-D rendering with Open3D's RaycastingScene (CPU, Embree).

Per pixel it returns z-depth (metres along the camera's optical axis), the surface normal, the instance and class id,
and a shaded RGB image: ambient + Lambert + Blinn-Phong per light, hard shadows from shadow rays, procedural
textures, then a camera model (exposure and white-balance jitter, blur, shot/read noise, gamma, 8-bit quantisation).
Pixel (u, v) is the ray through the pixel centre at integer (u, v) (OpenCV convention).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.sim import _kernels, textures
from cellsight.sim.primitives import Mesh
from cellsight.sim.scene import Scene, View
from cellsight.sim.textures import KINDS

#: At most this many of the largest flat rectangles in a scene are intersected analytically (each costs every ray).
MAX_QUADS = 4
#: Shadow-ray origin offset along the normal (metres): well above float32 precision at 1 m, far below any feature.
SHADOW_EPS = 2e-5


@dataclass(frozen=True)
class RenderConfig:
    """What to render and the camera's imaging model (defaults: a clean image, no jitter)."""

    rgb: bool = True
    shadows: bool = True
    # Shadow rays on every shadow_step-th pixel; pixels between them whose surrounding samples lie on the same body
    # and agree take their state, all others get their own ray. 1 = a ray per pixel. With 2, only a shadow (or a
    # gap in one) narrower than 2 px that falls between samples on one body can be lost.
    shadow_step: int = 2
    exposure: float = 1.0
    exposure_jitter: float = 0.0  # std of log-gain
    wb_jitter: float = 0.0  # std of per-channel log-gain (green fixed)
    blur_sigma_px: float = 0.0
    read_noise: float = 0.0  # std in linear units [0, 1]
    shot_noise: float = 0.0  # variance per unit linear intensity
    gamma: float = 2.2
    # The camera's fixed white balance (per-channel gains, applied with the exposure) and an S-shaped tone curve
    # blended into the gamma curve (0 = pure gamma): the tube rack's "shifted" appearance sets both per scene.
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    s_curve: float = 0.0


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
    d = pixel_directions(K)  # (N, 3)
    return d, (1.0 / np.sqrt((d * d).sum(axis=1))).astype(np.float32)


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
        # Large rectangles (tables, pallet decks, boards) are intersected analytically: in the ray-casting
        # structure their huge triangles overlap every other node, and most pixels of a scene are table.
        found = [(q, i) for i, q in enumerate(map(_quad, world)) if q is not None]
        quads = sorted(found, key=lambda qi: -qi[0][1])[:MAX_QUADS]  # the largest ones
        quad_ids = {i for _, i in quads}
        self._quad = np.array([q[0] for q, _ in quads] or np.zeros((0, 4, 3)), np.float32).reshape(-1, 4, 3)
        self._quad_body = np.array([i for _, i in quads], np.int32)
        meshes = [(i, m) for i, m in enumerate(world) if i not in quad_ids]
        merged = Mesh.concat([m for _, m in meshes])
        # One extra entry so that index 0 exists even for an empty scene (misses are masked anyway).
        self._tri_body = np.concatenate(
            [np.full(len(m.triangles), i, np.int32) for i, m in meshes] + [np.array([len(world)], np.int32)]
        )
        self._tri_normals = merged.normals[merged.triangles].astype(np.float32)  # (F, 3, 3)
        self._rc = o3d.t.geometry.RaycastingScene(nthreads=0)
        if len(merged.triangles):
            self._rc.add_triangles(
                o3c.Tensor(merged.vertices.astype(np.float32)), o3c.Tensor(merged.triangles.astype(np.uint32))
            )
        self._o3c = o3c
        self._local = threading.local()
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
        self._images = [(i, b) for i, b in enumerate(scene.bodies) if b.material.image is not None]
        self._image_lin = {i: _srgb_to_linear_u8(b.material.image) for i, b in self._images}
        # Tiles as 8-bit (256 kB each, they stay in cache); the 1/255 step is far below the texture contrast.
        self._tiles = np.stack([np.round(textures.tile(k) * 255).astype(np.uint8) for k in KINDS])
        # Highlights below 1e-4 of their peak are skipped: n.h below 1e-4 ** (1 / shininess).
        self._spec_cut = np.where(self._spec > 0, np.float32(1e-4) ** (1 / self._shin), 2).astype(np.float32)
        self._tri_normals = np.ascontiguousarray(self._tri_normals)

    def _shadow_pass(self, counts: list[int], width: int, rays: np.ndarray, index: np.ndarray, state: np.ndarray
                     ) -> None:
        """Cast the shadow rays packed per row chunk (``counts`` from ``_kernels.run``; chunk k starts at its first
        row x width) and record lit (1) / occluded (2) in ``state``."""
        starts = _kernels.chunk_bounds(len(state) // width, 64)[:-1] * width
        for a, m in zip(starts, counts):
            if m:
                occ = self._rc.test_occlusions(self._o3c.Tensor.from_numpy(rays[a:a + m]), tnear=0.0, tfar=1.0)
                _kernels.scatter_occlusion(occ.numpy(), index[a:a + m], rays[a:a + m], self._quad, state)

    def _workspace(self, n: int, lights: int) -> dict[str, np.ndarray]:
        """Scratch arrays for an n-pixel frame, kept between renders: touching freshly allocated pages costs more
        than the kernels that fill them. One set per thread, so concurrent renders do not share them (~150 bytes
        a pixel each, 45 MB at 640 x 480, freed with the renderer)."""
        ws = getattr(self._local, "ws", None)
        if ws is None or len(ws["body"]) != n or len(ws["shadowed"]) != lights:
            ws = {"rays": np.empty((n, 6), np.float32), "shadow_rays": np.empty((n, 6), np.float32),
                  "body": np.empty(n, np.int32), "index": np.empty(n, np.int64),
                  "shadowed": np.empty((lights, n), np.uint8), "blur": np.empty((n, 3), np.float32),
                  **{k: np.empty((n, 3), np.float32) for k in ("n", "geo_n", "p", "vdir", "albedo", "lin")}}
            self._local.ws = ws
        return ws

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
        # One ray cast, one compiled pass for the surface (normals, hit points, textured albedo), one shadow-ray
        # cast per light, one compiled shading pass; per-pixel arrays are (N, 3) rows, the image layout.
        K, T = view.intrinsics, np.asarray(view.T_world_camera, float)
        H, W = K.height, K.width
        N = H * W
        R = np.ascontiguousarray(T[:3, :3], np.float32)
        dirs_c, inv_len = _pixel_directions_cached(K)
        ws = self._workspace(N, len(self.scene.lights))
        rays = ws["rays"]
        _kernels.run(_kernels.primary_rays, N, T[:3, 3].astype(np.float32), R, dirs_c, rays)
        ans = self._rc.cast_rays(self._o3c.Tensor.from_numpy(rays))
        body, n, geo_n, p, vdir, albedo = (ws[k] for k in ("body", "n", "geo_n", "p", "vdir", "albedo"))
        depth, cos_inc, normals = np.empty(N, np.float32), np.empty(N, np.float32), np.empty((N, 3), np.float32)
        inst, cls = np.empty(N, np.uint16), np.empty(N, np.uint16)
        hits = sum(_kernels.run(
            _kernels.surface, N, ans["t_hit"].numpy(), ans["primitive_ids"].numpy(), ans["primitive_uvs"].numpy(),
            ans["primitive_normals"].numpy(), rays, inv_len, R, self._tri_body, self._tri_smooth, self._tri_normals,
            self._quad, self._quad_body,
            self._nb, self._albedo, self._tex_kind, self._tex_a, self._tex_b, self._tex_inv_scale,
            self._tex_strength, self._tex_off, self._tiles, np.float32(textures.RES), self._inst, self._cls,
            body, depth, n, geo_n, p, vdir, albedo, normals, cos_inc, inst, cls))
        for i, b in self._images:
            sel = np.flatnonzero(body == i)
            if len(sel):
                albedo[sel] = self._sample_image(i, b, p[sel].T).T
        lights = self.scene.lights
        light_pos = np.zeros((len(lights), 3), np.float32)
        light_point = np.array([li.kind == "point" for li in lights], np.bool_)
        light_col = np.array([np.asarray(li.color, np.float32) * np.float32(li.intensity) for li in lights],
                             np.float32).reshape(-1, 3)
        for j, li in enumerate(lights):
            if li.kind == "point":
                light_pos[j] = li.position
            else:
                d = -np.asarray(li.direction, np.float64)
                light_pos[j] = d / np.linalg.norm(d)
        shadowed = ws["shadowed"]
        shadowed[:] = 0
        if config.shadows and hits:
            srays, index = ws["shadow_rays"], ws["index"]
            step = max(1, int(config.shadow_step))
            for j in range(len(lights)):
                args = (W, step, body, self._nb, n, geo_n, p, light_pos[j], bool(light_point[j]),
                        np.float32(SHADOW_EPS))
                self._shadow_pass(_kernels.run(_kernels.shadow_rays, H, *args, srays, index, min_split=64),
                                  W, srays, index, shadowed[j])
                if step > 1:
                    counts = _kernels.run(_kernels.shadow_refine, H, *args, shadowed[j], srays, index, min_split=64)
                    self._shadow_pass(counts, W, srays, index, shadowed[j])
        lin = ws["lin"]
        spec_total, lum, albedo_lum = (np.empty(N, np.float32) for _ in range(3))
        _kernels.run(_kernels.shade, N, body, self._nb, n, p, vdir, albedo, self._spec, self._shin, self._spec_cut,
                     self._metal,
                     np.asarray(self.scene.ambient, np.float32), np.asarray(self.scene.background, np.float32),
                     light_pos, light_point, light_col, shadowed, lin, spec_total, lum, albedo_lum)
        rgb = camera_model(lin.reshape(H, W, 3), config, rng, ws) if config.rgb else None
        return RenderOutput(
            depth.reshape(H, W), normals.reshape(H, W, 3), inst.reshape(H, W), cls.reshape(H, W), rgb,
            albedo_lum.reshape(H, W), spec_total.reshape(H, W), lum.reshape(H, W), cos_inc.reshape(H, W),
        )


def _quad(mesh: Mesh) -> tuple[np.ndarray, float] | None:
    """A mesh that is one flat parallelogram (4 vertices, 2 triangles meeting on a diagonal, one normal) as
    ((4, 3) [corner, unit normal, dual edge vectors f1, f2], area), else None. A point q lies on it when
    0 <= (q - corner) . f_k <= 1 for both k."""
    v, tri = mesh.vertices, mesh.triangles
    if len(v) != 4 or len(tri) != 2 or np.abs(mesh.normals - mesh.normals[0]).max() > 1e-9:
        return None
    far = int(np.argmax(np.linalg.norm(v - v[0], axis=1)))
    a, b = (k for k in range(1, 4) if k != far)
    e1, e2 = v[a] - v[0], v[b] - v[0]
    size = max(np.linalg.norm(e1), np.linalg.norm(e2))
    nrm = np.cross(e1, e2)
    area = float(np.linalg.norm(nrm))
    shared = set(tri[0]) & set(tri[1])
    if (area < 1e-12 or np.linalg.norm(v[far] - v[a] - v[b] + v[0]) > 1e-9 * max(size, 1.0)
            or shared not in ({0, far}, {a, b}) or abs(np.dot(nrm / area, mesh.normals[0])) < 1 - 1e-9):
        return None
    g = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    gi = np.linalg.inv(g)
    f1, f2 = gi[0, 0] * e1 + gi[0, 1] * e2, gi[1, 0] * e1 + gi[1, 1] * e2
    return np.stack([v[0], nrm / area, f1, f2]), area


def _srgb_to_linear_u8(img: np.ndarray) -> np.ndarray:
    x = np.asarray(img, np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...], out: np.ndarray | None = None) -> np.ndarray:
    """float32 N(0, 1) samples, seeded from ``rng``: OpenCV's generator, ~5x faster than NumPy's normal here."""
    import cv2

    out = np.empty(shape, np.float32) if out is None else out.reshape(shape)
    cv2.setRNGSeed(int(rng.integers(1 << 31)))
    cv2.randn(out, 0.0, 1.0)
    return out


def camera_model(linear: np.ndarray, config: RenderConfig, rng: np.random.Generator | None,
                 workspace: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Linear RGB (H, W, 3) -> 8-bit sRGB-like image: gain and white balance, blur, noise, gamma, quantisation.
    ``workspace`` (the renderer's scratch arrays) only saves allocations."""
    import cv2

    rng = rng or np.random.default_rng(0)
    gain = np.full(3, config.exposure, np.float32)
    if config.exposure_jitter > 0:
        gain *= np.float32(np.exp(rng.normal(0, config.exposure_jitter)))
    if config.wb_jitter > 0:
        wb = np.exp(rng.normal(0, config.wb_jitter, 3)).astype(np.float32)
        gain *= wb / wb[1]
    if tuple(config.white_balance) != (1.0, 1.0, 1.0):
        gain *= np.asarray(config.white_balance, np.float32)
    # The blur is linear and per channel, so it commutes with the gain, which the compiled pass applies.
    img = linear
    if config.blur_sigma_px > 0:
        dst = workspace["blur"].reshape(linear.shape) if workspace is not None else None
        img = cv2.GaussianBlur(img, (0, 0), config.blur_sigma_px, dst=dst)
    flat = np.ascontiguousarray(img, np.float32).reshape(-1, 3)
    noise = np.empty((0, 3), np.float32)
    if config.read_noise > 0 or config.shot_noise > 0:
        noise = standard_normal(rng, flat.shape, workspace["n"] if workspace is not None else None)
    out = np.empty(flat.shape, np.uint8)
    _kernels.run(_kernels.expose, len(flat), flat, gain, np.float32(config.read_noise**2),
                 np.float32(config.shot_noise), noise, np.float32(_GAMMA_LEVELS - 1),
                 _tone_lut(config.gamma, config.s_curve), out)
    return out.reshape(linear.shape)


_GAMMA_LEVELS = 4096


@lru_cache(maxsize=4)
def _gamma_lut(gamma: float) -> np.ndarray:
    """Linear [0, 1] quantised to 4096 levels -> 8-bit gamma-encoded value."""
    x = np.linspace(0.0, 1.0, _GAMMA_LEVELS)
    return (x ** (1.0 / gamma) * 255.0 + 0.5).astype(np.uint8)


@lru_cache(maxsize=64)
def _tone_lut(gamma: float, s_curve: float = 0.0) -> np.ndarray:
    """``_gamma_lut`` with a smoothstep S-curve blended in: y = (1 - s) g + s (3 g^2 - 2 g^3), g the gamma-encoded
    value in [0, 1] (s = 0: the gamma table itself)."""
    if s_curve == 0.0:
        return _gamma_lut(gamma)
    g = np.linspace(0.0, 1.0, _GAMMA_LEVELS) ** (1.0 / gamma)
    y = (1.0 - s_curve) * g + s_curve * (3.0 * g**2 - 2.0 * g**3)
    return (y * 255.0 + 0.5).astype(np.uint8)
