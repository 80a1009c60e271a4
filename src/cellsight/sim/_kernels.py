"""Compiled per-pixel kernels of the renderer (Numba, single-threaded, cached on disk).

The renderer's math is a handful of dot products per pixel; as NumPy expressions over 300 k pixels each one is a
pass through memory, and the frame cost was ~100 ms of such passes around a ~20 ms ray cast. These kernels fuse
them into one loop per stage. Each kernel works on the rows [lo, hi) and releases the GIL, so ``run`` splits a
frame over a few Python threads (Numba's own parallel layer is avoided: its default work queue aborts when two
threads call it at once, and OpenMP is not fork-safe for the simulator's worker processes).

Layouts: per-pixel vectors are (N, 3) float32 (row = pixel), the layout Open3D returns and the image layout
(H, W, 3) of the outputs, so no transposes are needed.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit

#: LLVM fast-math flags that keep NaN/inf semantics (the kernels test for misses with isfinite).
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _forget_pool() -> None:  # a forked child inherits the pool object but none of its threads
    global _POOL
    _POOL = None


os.register_at_fork(after_in_child=_forget_pool)
_F0 = np.float32(0.0)
_F1 = np.float32(1.0)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def primary_rays(lo, hi, origin, R, dirs_c, rays):
    """rays (N, 6) = [origin, R @ d] for the camera-frame directions dirs_c (N, 3) (z = 1)."""
    for i in range(lo, hi):
        x, y, z = dirs_c[i, 0], dirs_c[i, 1], dirs_c[i, 2]
        rays[i, 0] = origin[0]
        rays[i, 1] = origin[1]
        rays[i, 2] = origin[2]
        for k in range(3):
            rays[i, 3 + k] = R[k, 0] * x + R[k, 1] * y + R[k, 2] * z


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def quad_hit(ox, oy, oz, dx, dy, dz, quads, q):
    """Ray parameter t of the hit of ray o + t d with parallelogram q of ``quads`` (corner, normal, duals), or
    inf when it misses (parallel, or outside the parallelogram)."""
    nx, ny, nz = quads[q, 1, 0], quads[q, 1, 1], quads[q, 1, 2]
    den = dx * nx + dy * ny + dz * nz
    if den == 0:
        return np.inf
    wx, wy, wz = quads[q, 0, 0] - ox, quads[q, 0, 1] - oy, quads[q, 0, 2] - oz
    t = (wx * nx + wy * ny + wz * nz) / den
    rx, ry, rz = dx * t - wx, dy * t - wy, dz * t - wz  # hit point relative to the corner
    s1 = rx * quads[q, 2, 0] + ry * quads[q, 2, 1] + rz * quads[q, 2, 2]
    s2 = rx * quads[q, 3, 0] + ry * quads[q, 3, 1] + rz * quads[q, 3, 2]
    if s1 < 0 or s1 > 1 or s2 < 0 or s2 > 1:
        return np.inf
    return t


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def surface(lo, hi, t_hit, prim, uvs, geo_n, rays, inv_len, R, tri_body, tri_smooth, tri_normals, quads, quad_body,
            nb,
            albedo_tab, tex_kind, tex_a, tex_b, tex_inv_scale, tex_strength, tex_off, tiles, tex_res, inst_tab,
            cls_tab, body, depth, n_out, geo_out, p_out, vdir, albedo, normals_cam, cos_inc, inst, cls):
    """Per pixel: hit body (``nb`` = nothing; the nearer of the ray cast's triangle and the analytic ``quads``),
    z-depth (NaN on a miss), shading normal facing the viewer (smooth triangles interpolate their vertex normals),
    geometric normal, hit point, unit view direction, albedo with its procedural texture, the normal in the camera
    frame, |n . view| and the body's instance and class ids. Returns the number of hits."""
    hits = 0
    mask = tiles.shape[1] - 1  # tiles are square with a power-of-two side
    for i in range(lo, hi):
        t = t_hit[i]
        s = inv_len[i]
        vx, vy, vz = rays[i, 3] * s, rays[i, 4] * s, rays[i, 5] * s
        vdir[i, 0], vdir[i, 1], vdir[i, 2] = vx, vy, vz
        hit_quad = -1
        for q in range(quads.shape[0]):
            tq = quad_hit(rays[i, 0], rays[i, 1], rays[i, 2], rays[i, 3], rays[i, 4], rays[i, 5], quads, q)
            if tq > 0 and tq < t:  # NaN-free: a miss of the ray cast is inf
                t, hit_quad = tq, q
        if not np.isfinite(t):
            body[i] = nb
            depth[i] = np.nan
            inst[i] = 0
            cls[i] = 0
            for k in range(3):
                n_out[i, k] = _F0
                geo_out[i, k] = _F0
                p_out[i, k] = rays[i, k]
                albedo[i, k] = _F0
                normals_cam[i, k] = _F0
            cos_inc[i] = _F0
            continue
        hits += 1
        if hit_quad >= 0:
            b = quad_body[hit_quad]
            gx, gy, gz = quads[hit_quad, 1, 0], quads[hit_quad, 1, 1], quads[hit_quad, 1, 2]
            f, smooth = 0, False
        else:
            f = prim[i]
            b = tri_body[f]
            gx, gy, gz = geo_n[i, 0], geo_n[i, 1], geo_n[i, 2]
            smooth = tri_smooth[f]
        body[i] = b
        depth[i] = t
        inst[i] = inst_tab[b]
        cls[i] = cls_tab[b]
        if gx * vx + gy * vy + gz * vz > 0:
            gx, gy, gz = -gx, -gy, -gz
        geo_out[i, 0], geo_out[i, 1], geo_out[i, 2] = gx, gy, gz
        nx, ny, nz = gx, gy, gz
        if smooth:
            # Embree's barycentrics: p = (1 - u - v) v0 + u v1 + v v2.
            u, v = uvs[i, 0], uvs[i, 1]
            w0 = _F1 - u - v
            nx = w0 * tri_normals[f, 0, 0] + u * tri_normals[f, 1, 0] + v * tri_normals[f, 2, 0]
            ny = w0 * tri_normals[f, 0, 1] + u * tri_normals[f, 1, 1] + v * tri_normals[f, 2, 1]
            nz = w0 * tri_normals[f, 0, 2] + u * tri_normals[f, 1, 2] + v * tri_normals[f, 2, 2]
            ln = np.sqrt(nx * nx + ny * ny + nz * nz)
            ln = max(ln, np.float32(1e-12))
            nx, ny, nz = nx / ln, ny / ln, nz / ln
            if nx * vx + ny * vy + nz * vz > 0:
                nx, ny, nz = -nx, -ny, -nz
        n_out[i, 0], n_out[i, 1], n_out[i, 2] = nx, ny, nz
        cos_inc[i] = abs(nx * vx + ny * vy + nz * vz)
        for k in range(3):  # world -> camera: R^T n
            normals_cam[i, k] = R[0, k] * nx + R[1, k] * ny + R[2, k] * nz
        px = rays[i, 0] + rays[i, 3] * t
        py = rays[i, 1] + rays[i, 4] * t
        pz = rays[i, 2] + rays[i, 5] * t
        p_out[i, 0], p_out[i, 1], p_out[i, 2] = px, py, pz
        factor = _F1
        kind = tex_kind[b]
        if kind >= 0:
            inv_s = tex_inv_scale[b]
            pa = (px * tex_a[b, 0] + py * tex_a[b, 1] + pz * tex_a[b, 2]) * inv_s + tex_off[b, 0]
            pb = (px * tex_b[b, 0] + py * tex_b[b, 1] + pz * tex_b[b, 2]) * inv_s + tex_off[b, 1]
            ia = np.int32(pa * tex_res) & mask
            ib = np.int32(pb * tex_res) & mask
            factor = _F1 + tex_strength[b] * (np.float32(2.0 / 255.0) * np.float32(tiles[kind, ib, ia]) - _F1)
        for k in range(3):
            a = albedo_tab[b, k] * factor
            albedo[i, k] = min(max(a, _F0), _F1)
    return hits


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _to_light(i, p, light_pos, is_point):
    if is_point:
        return light_pos[0] - p[i, 0], light_pos[1] - p[i, 1], light_pos[2] - p[i, 2]
    return light_pos[0] * np.float32(100.0), light_pos[1] * np.float32(100.0), light_pos[2] * np.float32(100.0)


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def _put_ray(m, i, p, geo_n, l, eps, rays, index):
    rays[m, 0] = p[i, 0] + geo_n[i, 0] * eps
    rays[m, 1] = p[i, 1] + geo_n[i, 1] * eps
    rays[m, 2] = p[i, 2] + geo_n[i, 2] * eps
    rays[m, 3], rays[m, 4], rays[m, 5] = l[0], l[1], l[2]
    index[m] = i


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def shadow_rays(lo, hi, width, step, body, nb, n, geo_n, p, light_pos, is_point, eps, rays, index):
    """Image rows [lo, hi): shadow rays for the pixels on the ``step`` grid (row and column multiples of ``step``)
    that face the light: origin p + eps * geo_n, direction = the vector to the light (its length the distance, so
    an occlusion test over t in [0, 1]); a directional light (``is_point`` False, ``light_pos`` the unit vector
    toward it) is placed 100 m away. Rays are packed into ``rays`` / ``index`` from row lo * width on; returns
    how many."""
    m0 = m = lo * width
    for r in range(lo - lo % step + (step if lo % step else 0), hi, step):
        for i in range(r * width, (r + 1) * width, step):
            if body[i] == nb:
                continue
            l = _to_light(i, p, light_pos, is_point)
            if n[i, 0] * l[0] + n[i, 1] * l[1] + n[i, 2] * l[2] > 0:
                _put_ray(m, i, p, geo_n, l, eps, rays, index)
                m += 1
    return m - m0


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def shadow_refine(lo, hi, width, step, body, nb, n, geo_n, p, light_pos, is_point, eps, state, rays, index):
    """Image rows [lo, hi), the pixels between the ``step`` grid: a pixel takes the shadow state of the grid pixels
    around it when they all lie on its body, were all tested and agree; every other pixel that faces the light gets
    its own shadow ray (packed as in ``shadow_rays``; the count is returned). ``state``: 0 untested, 1 lit,
    2 occluded; only grid pixels are read, only others written, so row chunks can run at once."""
    height = body.shape[0] // width
    m0 = m = lo * width
    for r in range(lo, hi):
        r0 = r - r % step
        r1 = r0 + step if r % step and r0 + step < height else r0
        for c in range(width):
            i = r * width + c
            b = body[i]
            c0 = c - c % step
            if b == nb or (r == r0 and c == c0):
                continue
            l = _to_light(i, p, light_pos, is_point)
            if n[i, 0] * l[0] + n[i, 1] * l[1] + n[i, 2] * l[2] <= 0:
                continue
            c1 = c0 + step if c % step and c0 + step < width else c0
            k00, k01, k10, k11 = r0 * width + c0, r0 * width + c1, r1 * width + c0, r1 * width + c1
            s = state[k00]
            agree = s != 0 and body[k00] == b and body[k01] == b and body[k10] == b and body[k11] == b
            agree = agree and state[k01] == s and state[k10] == s and state[k11] == s
            if agree:
                state[i] = s
            else:
                _put_ray(m, i, p, geo_n, l, eps, rays, index)
                m += 1
    return m - m0


@njit(cache=True, nogil=True, error_model="numpy")
def scatter_occlusion(occluded, index, rays, quads, state):
    """state[index[k]] = 2 where shadow ray k is occluded (by the ray cast's triangles, ``occluded[k]``, or by one
    of the analytic ``quads`` at t in (0, 1)), else 1 (lit)."""
    for k in range(index.shape[0]):
        occ = occluded[k]
        for q in range(quads.shape[0]):
            if occ:
                break
            t = quad_hit(rays[k, 0], rays[k, 1], rays[k, 2], rays[k, 3], rays[k, 4], rays[k, 5], quads, q)
            occ = t > 0 and t < 1
        state[index[k]] = 2 if occ else 1


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def shade(lo, hi, body, nb, n, p, vdir, albedo, spec_tab, shin_tab, spec_cut, metal_tab, ambient, background,
          light_pos, light_point, light_col, shadowed, lin, spec_total, lum, albedo_lum):
    """Ambient + per light Lambert and Blinn-Phong (metals tint the highlight with their albedo), with the
    per-light shadow states ``shadowed`` (L, N) (2 = occluded). ``spec_cut`` per body: the n . h below which
    the highlight is under 1e-4 of its peak and is skipped. Writes linear RGB ``lin`` (N, 3), the summed highlight
    strength, and the Rec. 709 luminance of the image and of the albedo."""
    w0, w1, w2 = np.float32(0.2126), np.float32(0.7152), np.float32(0.0722)
    n_lights = light_pos.shape[0]
    for i in range(lo, hi):
        b = body[i]
        if b == nb:
            for k in range(3):
                lin[i, k] = background[k]
            spec_total[i] = _F0
            albedo_lum[i] = _F0
            lum[i] = w0 * background[0] + w1 * background[1] + w2 * background[2]
            continue
        a0, a1, a2 = albedo[i, 0], albedo[i, 1], albedo[i, 2]
        r, g, bl = a0 * ambient[0], a1 * ambient[1], a2 * ambient[2]
        nx, ny, nz = n[i, 0], n[i, 1], n[i, 2]
        st = _F0
        metal = metal_tab[b]
        gain, shin, cut = spec_tab[b], shin_tab[b], spec_cut[b]
        for j in range(n_lights):
            if light_point[j]:
                lx, ly, lz = light_pos[j, 0] - p[i, 0], light_pos[j, 1] - p[i, 1], light_pos[j, 2] - p[i, 2]
                d = max(np.sqrt(lx * lx + ly * ly + lz * lz), np.float32(1e-6))
                lx, ly, lz = lx / d, ly / d, lz / d
                e = _F1 / (d * d)
            else:
                lx, ly, lz = light_pos[j, 0], light_pos[j, 1], light_pos[j, 2]
                e = _F1
            ndl = nx * lx + ny * ly + nz * lz
            if ndl <= 0 or shadowed[j, i] == 2:
                continue
            hx, hy, hz = lx - vdir[i, 0], ly - vdir[i, 1], lz - vdir[i, 2]
            hl = max(np.sqrt(hx * hx + hy * hy + hz * hz), np.float32(1e-12))
            ndh = min((nx * hx + ny * hy + nz * hz) / hl, _F1)
            s = gain * ndh ** shin * e if ndh > cut else _F0
            c0, c1, c2 = light_col[j, 0], light_col[j, 1], light_col[j, 2]
            st += s * (c0 + c1 + c2) / np.float32(3.0)
            dif = ndl * e
            if metal:
                r += (a0 * dif + a0 * s) * c0
                g += (a1 * dif + a1 * s) * c1
                bl += (a2 * dif + a2 * s) * c2
            else:
                r += (a0 * dif + s) * c0
                g += (a1 * dif + s) * c1
                bl += (a2 * dif + s) * c2
        lin[i, 0], lin[i, 1], lin[i, 2] = r, g, bl
        spec_total[i] = st
        albedo_lum[i] = w0 * a0 + w1 * a1 + w2 * a2
        lum[i] = w0 * r + w1 * g + w2 * bl


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)
def expose(lo, hi, img, gain, read_var, shot, noise, levels, lut, out):
    """Camera response of a linear image (N, 3): gain, shot + read noise (``noise`` standard normal, or empty for
    none), clip to [0, 1], quantise to ``levels`` + 1 steps and map through the gamma table ``lut``."""
    noisy = noise.shape[0] > 0
    for i in range(lo, hi):
        for k in range(3):
            x = img[i, k] * gain[k]
            if noisy:
                x += noise[i, k] * np.sqrt(read_var + shot * max(x, _F0))
            x = min(max(x, _F0), _F1)
            out[i, k] = lut[np.int32(x * levels + np.float32(0.5))]


@njit(cache=True, nogil=True, error_model="numpy")
def stereo_occlusion(lo, hi, z, fx_baseline, out):
    """Rows [lo, hi) of the second-view occlusion mask: pixel u of a row is hidden when some pixel further right
    lands at or left of it in the second image (x' = u - f B / z) and so covers it. Misses (NaN) map to x' = u."""
    w = z.shape[1]
    for r in range(lo, hi):
        right_min = np.inf
        for u in range(w - 1, -1, -1):
            zu = z[r, u]
            finite = np.isfinite(zu)
            xr = u - fx_baseline / zu if finite and zu > 0 else float(u)
            out[r, u] = finite and right_min < xr - 0.5
            right_min = min(right_min, xr)


@njit(cache=True, nogil=True, error_model="numpy")
def depth_edge(z, r, c, rel_jump):
    """Whether the 3 x 3 neighbourhood of (r, c) spans a depth jump above ``rel_jump`` x z (misses count as 0)."""
    h, w = z.shape
    lo_z, hi_z = np.inf, -np.inf
    for rr in range(max(r - 1, 0), min(r + 2, h)):
        for cc in range(max(c - 1, 0), min(c + 2, w)):
            v = z[rr, cc]
            v = v if np.isfinite(v) else 0.0
            lo_z, hi_z = min(lo_z, v), max(hi_z, v)
    zc = z[r, c]
    zc = zc if np.isfinite(zc) else 0.0
    return hi_z - lo_z > rel_jump * max(zc, 1e-3)


@njit(cache=True, nogil=True, error_model="numpy")
def stereo_depth(lo, hi, z, noise, u, edge_jump, albedo_lum, specular, cos_inc, fx_baseline, subpixel_sigma, step,
                 z_min, z_max, edge_dropout, dark_albedo, dark_dropout, specular_saturation, grazing_cos, out):
    """Rows [lo, hi) of a stereo sensor's depth: disparity f B / z plus ``subpixel_sigma`` x ``noise``, rounded to
    the disparity ``step``, back to depth; NaN where the pixel is a miss, out of range, hidden from the second view,
    on a depth edge (a jump above ``edge_jump`` x z next to it; with probability ``edge_dropout``, drawn from the
    uniform ``u``), dark (``dark_dropout``),
    saturated by a highlight, or seen at a grazing angle."""
    w = z.shape[1]
    occluded = np.empty((1, w), np.bool_)
    for r in range(lo, hi):
        stereo_occlusion(0, 1, z[r:r + 1], fx_baseline, occluded)
        for c in range(w):
            zc = z[r, c]
            d = fx_baseline / zc + noise[r, c] * subpixel_sigma
            d = np.floor(d / step + 0.5) * step
            zn = fx_baseline / d
            bad = not np.isfinite(zc) or not d > 0 or zn < z_min or zn > z_max or occluded[0, c]
            uc = u[r, c]
            bad = bad or (uc < edge_dropout and depth_edge(z, r, c, edge_jump))
            bad = bad or (albedo_lum[r, c] < dark_albedo and uc < dark_dropout)
            bad = bad or specular[r, c] > specular_saturation or cos_inc[r, c] < grazing_cos
            out[r, c] = np.nan if bad else zn


def chunk_bounds(n: int, min_split: int = 65536) -> np.ndarray:
    """Row bounds of the chunks ``run`` splits n rows into: two per core (at most 8 cores; smaller chunks balance
    better), or one below ``min_split``."""
    k = min(os.cpu_count() or 1, 8)
    if k == 1 or n < min_split:
        return np.array([0, n], np.int64)
    return np.linspace(0, n, 2 * k + 1).astype(np.int64)


def run(kernel, n: int, *args, min_split: int = 65536) -> list:
    """``kernel(lo, hi, *args)`` over the chunks of [0, n) in a small thread pool; each chunk's result in order.
    ``min_split``: the fewest rows worth splitting (pixels for per-pixel kernels, image rows for per-row ones)."""
    global _POOL
    bounds = chunk_bounds(n, min_split)
    if len(bounds) == 2:
        return [kernel(0, n, *args)]
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(min(os.cpu_count() or 1, 8), thread_name_prefix="cellsight-render")
    futures = [_POOL.submit(kernel, int(lo), int(hi), *args) for lo, hi in zip(bounds[:-1], bounds[1:])]
    return [f.result() for f in futures]
