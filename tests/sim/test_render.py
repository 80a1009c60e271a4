"""Ray-cast renderer against closed-form projections: plane depth, projected areas, normals, shading, shadows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.frame import RGBDFrame, load_frame, save_frame
from cellsight.core.transforms import look_at, make_transform, rotation_about
from cellsight.sim import primitives as prim
from cellsight.sim.render import RenderConfig, Renderer, camera_model
from cellsight.sim.scene import Body, Light, Material, Scene, View

K = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
LUM_W = np.array([0.2126, 0.7152, 0.0722])
FLAT = Material((0.5, 0.5, 0.5), specular=0.0)


def world_rays(K: CameraIntrinsics, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) camera-frame directions with z = 1, the same in world, and the camera origin (float64)."""
    u, v = np.meshgrid(np.arange(K.width, dtype=float), np.arange(K.height, dtype=float))
    d_c = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    return d_c, d_c @ T[:3, :3].T, T[:3, 3]


def table_scene(*bodies: Body, lights=(), ambient=(0.2, 0.2, 0.2), albedo=(0.5, 0.5, 0.5), **mat) -> Scene:
    s = Scene(lights=list(lights), ambient=ambient)
    s.add(Body("table", prim.plane(3.0, 3.0), np.eye(4), Material(albedo, **{"specular": 0.0, **mat}), 1, 1))
    for b in bodies:
        s.add(b)
    return s


TILTED = look_at((0.12, -0.25, 0.45), (0.02, 0.03, 0.0), up=(0.0, 0.0, 1.0))


def plane_depth(T: np.ndarray) -> np.ndarray:
    _, d_w, o = world_rays(K, T)
    return -o[2] / d_w[..., 2]


def test_tilted_camera_sees_the_plane_at_the_analytic_depth():
    out = Renderer(table_scene()).render(View("v", K, TILTED))
    t = plane_depth(TILTED)
    assert out.depth_m.dtype == np.float32 and out.depth_m.shape == (K.height, K.width)
    assert np.isfinite(out.depth_m).all()
    # The camera is strongly tilted (depth varies by mm per pixel), so a half-pixel offset would fail this.
    assert np.ptp(t) > 0.1
    assert np.abs(out.depth_m - t).max() < 1e-4
    assert (out.instance_ids == 1).all() and (out.class_ids == 1).all()


def test_plane_depth_survives_save_and_load(tmp_path):
    out = Renderer(table_scene()).render(View("v", K, TILTED))
    frame = RGBDFrame(K, out.rgb, out.depth_m, TILTED, {}, 1e-4)
    back = load_frame(save_frame(frame, tmp_path / "f"))
    assert back.depth_scale == pytest.approx(1e-4) and back.intrinsics == K
    assert np.allclose(back.T_world_camera, TILTED, atol=1e-12)
    assert np.isfinite(back.depth_m).all()
    assert np.abs(back.depth_m - plane_depth(TILTED)).max() < 1e-4
    assert np.array_equal(back.rgb, out.rgb)


def test_off_centre_disk_projects_to_the_analytic_circle():
    X, Y, Z, r = 0.05, -0.03, 0.3, 0.04
    disk = prim.cylinder(r, 1e-5, segments=256).transformed(make_transform(rotation_about("x", math.pi), [0, 0, 0]))
    s = Scene(bodies=[Body("disk", disk, make_transform(None, [X, Y, Z]), FLAT, 2, 5)])
    out = Renderer(s).render(View("v", K, np.eye(4)))  # camera at the origin looking along +z
    mask = out.instance_ids == 5
    uc, vc, R_px = K.fx * X / Z + K.cx, K.fy * Y / Z + K.cy, K.fx * r / Z
    assert mask.sum() == pytest.approx(math.pi * R_px**2, rel=0.03)
    # Pixel by pixel: only pixel centres within a hair of the circle may disagree with it.
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    dist = np.hypot(u - uc, v - vc)
    assert (mask == (dist < R_px))[np.abs(dist - R_px) > 0.05].all()
    assert np.allclose(out.depth_m[mask], Z, atol=2e-5)


def test_box_top_seen_from_above_projects_to_the_analytic_rectangle():
    a, b, c, H = 0.1, 0.068, 0.02, 0.32
    box = Body("box", prim.box((a, b, c)), make_transform(None, [0, 0, c / 2]), FLAT, 2, 7)
    T = look_at((0, 0, H), (0, 0, 0), up=(0, 1, 0))
    out = Renderer(table_scene(box)).render(View("v", K, T))
    mask = out.instance_ids == 7
    z = H - c
    wa, wb = K.fx * a / z, K.fy * b / z  # 50 x 34 px, edges between pixel centres
    assert mask.sum() == pytest.approx(wa * wb, rel=0.03)
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    expect = (np.abs(u - K.cx) < wa / 2) & (np.abs(v - K.cy) < wb / 2)
    assert np.array_equal(mask, expect)
    assert np.abs(out.depth_m[mask] - z).max() < 1e-5
    assert np.abs(out.depth_m[~mask] - H).max() < 1e-5
    assert np.allclose(out.normals[mask], [0, 0, -1], atol=1e-6)


@pytest.mark.parametrize("below", [False, True])
def test_plane_normals_in_camera_frame_face_the_camera(below):
    T = TILTED.copy()
    if below:  # mirror the camera under the table: it now sees the plane's back, whose normal points down
        T = look_at((0.12, -0.25, -0.45), (0.02, 0.03, 0.0), up=(0.0, 0.0, 1.0))
    out = Renderer(table_scene()).render(View("v", K, T))
    n_expect = T[:3, :3].T @ np.array([0.0, 0.0, -1.0 if below else 1.0])
    assert np.isfinite(out.depth_m).all()
    assert np.abs(out.normals - n_expect).max() < 1e-5
    d_c, _, _ = world_rays(K, T)
    assert (np.einsum("hwk,hwk->hw", out.normals, d_c) < 0).all()
    assert np.allclose(np.linalg.norm(out.normals, axis=-1), 1, atol=1e-5)
    cos_true = np.abs(d_c @ n_expect) / np.linalg.norm(d_c, axis=-1)
    assert np.abs(out.cos_incidence - cos_true).max() < 1e-5


def test_cylinder_side_normals_are_interpolated_radially():
    r, h, seg = 0.03, 0.1, 48
    cyl = Body("cyl", prim.cylinder(r, h, seg), np.eye(4), FLAT, 2, 3)
    T = look_at((0.3, 0.05, 0.05), (0, 0, 0.05), up=(0, 0, 1))
    out = Renderer(Scene(bodies=[cyl])).render(View("v", K, T))
    d_c, d_w, o = world_rays(K, T)
    p = o + d_w * out.depth_m[..., None]
    side = (out.instance_ids == 3) & (p[..., 2] > 0.002) & (p[..., 2] < h - 0.002)
    assert side.sum() > 500
    n_w = out.normals[side] @ T[:3, :3].T
    radial = p[side][:, :2] / np.linalg.norm(p[side][:, :2], axis=1, keepdims=True)
    assert np.abs(n_w[:, 2]).max() < 1e-5
    # Interpolating radial vertex normals along a chord stays parallel to the interpolated position, so a smooth
    # normal is radial at the hit point; a flat facet normal would be up to pi/48 (3.75 deg) off.
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", n_w[:, :2], radial), -1, 1))
    assert angle.max() < 2e-3


def test_shadow_of_a_floating_box_under_a_light_straight_down():
    half, zc = 0.02, 0.1
    box = Body("box", prim.box((2 * half, 2 * half, 0.02)), make_transform(None, [0, 0, zc]),
               Material((0.3, 0.6, 0.2), specular=0.0), 2, 2)
    light = Light("directional", direction=(0.0, 0.0, -1.0), intensity=1.0)
    scene = table_scene(box, lights=[light])
    T = look_at((0.35, 0.1, 0.3), (0, 0, 0), up=(0, 0, 1))  # oblique: the table under the box is visible
    r = Renderer(scene)
    _, d_w, o = world_rays(K, T)
    lums = {}
    for shadows in (True, False):
        out = r.render(View("v", K, T), RenderConfig(shadows=shadows))
        table = out.instance_ids == 1
        p = o + d_w * out.depth_m[..., None]
        m = 0.0015
        under = table & (np.abs(p[..., 0]) < half - m) & (np.abs(p[..., 1]) < half - m)
        clear = table & (np.maximum(np.abs(p[..., 0]), np.abs(p[..., 1])) > half + m)
        assert under.sum() > 30 and clear.sum() > 1000
        lums[shadows] = out.lum[under], out.lum[clear]
        assert np.abs(out.lum[clear] - 0.5 * (0.2 + 1.0)).max() < 1e-5  # ambient + Lambert, n.l = 1
    shadowed, lit = lums[True]
    assert np.abs(shadowed - 0.5 * 0.2).max() < 1e-5  # ambient only
    assert shadowed.max() < lit.min()
    unshadowed, lit2 = lums[False]
    assert np.abs(unshadowed - 0.6).max() < 1e-5 and unshadowed.min() >= lit2.min() - 1e-6


def test_point_light_lambert_and_blinn_phong_match_closed_form():
    I, pos = 0.16, np.array([0.05, -0.02, 0.4])
    mat = dict(specular=0.3, roughness=0.5)
    scene = table_scene(lights=[Light("point", tuple(pos), intensity=I)], **mat)
    out = Renderer(scene).render(View("v", K, TILTED))
    _, d_w, o = world_rays(K, TILTED)
    p = o + d_w * plane_depth(TILTED)[..., None]
    L = pos - p
    dist = np.linalg.norm(L, axis=-1)
    l = L / dist[..., None]
    E = I / dist**2
    view = d_w / np.linalg.norm(d_w, axis=-1, keepdims=True)
    h = l - view
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    shin = 2 / 0.5**2 - 2 + 1  # Material.shininess
    assert Material(**mat).shininess == pytest.approx(shin)
    spec = 0.3 * np.clip(h[..., 2], 0, 1) ** shin * E
    expect = 0.5 * (0.2 + l[..., 2] * E) + spec
    assert np.abs(out.specular - spec).max() < 1e-5
    assert np.abs(out.lum - expect).max() < 1e-5
    assert np.ptp(spec) > 0.01  # the highlight is actually in view


def test_rgb_is_the_camera_model_of_the_linear_image():
    light = Light("directional", direction=(0.0, 0.0, -1.0), intensity=1.0)
    out = Renderer(table_scene(lights=[light], albedo=(0.2, 0.4, 0.6))).render(View("v", K, TILTED))
    lin = np.array([0.2, 0.4, 0.6]) * 1.2
    expect = np.round((np.round(lin * 4095) / 4095) ** (1 / 2.2) * 255).astype(np.uint8)
    assert out.rgb.dtype == np.uint8 and out.rgb.shape == (K.height, K.width, 3)
    assert (out.rgb == expect).all()
    assert np.allclose(out.albedo_lum, LUM_W @ [0.2, 0.4, 0.6], atol=1e-6)
    img = np.full((2, 2, 3), 0.5, np.float32)
    assert np.array_equal(camera_model(img, RenderConfig(exposure=2.0), None), np.full((2, 2, 3), 255))


def multi_body_scene() -> Scene:
    knob = prim.cylinder(0.004, 0.003).transformed(make_transform(None, [0, 0, 0.02]))
    return table_scene(
        Body("box", prim.box((0.05, 0.04, 0.03)), make_transform(None, [-0.05, 0.02, 0.015]),
             Material((0.8, 0.2, 0.2), specular=0.3, texture="grain"), 2, 300),
        Body("cap", prim.cylinder(0.012, 0.02), make_transform(None, [0.04, -0.02, 0]),
             Material((0.2, 0.2, 0.8), texture="brushed"), 4, 11),
        Body("cap_knob", knob, make_transform(None, [0.04, -0.02, 0]), Material((0.2, 0.8, 0.2)), 4, 11),
        Body("tube", prim.cylinder(0.006, 0.06), make_transform(None, [0.0, 0.05, 0]), Material(), 3, 9),
        lights=[Light("point", (0.1, 0.1, 0.8), intensity=0.7), Light("directional", direction=(0.3, 0.2, -1))],
        texture="wood",
    )


def test_rendering_twice_is_identical():
    scene = multi_body_scene()
    T = look_at((0.05, -0.15, 0.3), (0, 0, 0), up=(0, 0, 1))
    cfg = RenderConfig(exposure_jitter=0.1, wb_jitter=0.03, blur_sigma_px=0.6, read_noise=0.004, shot_noise=0.001)
    outs = [Renderer(scene).render(View("v", K, T), cfg, np.random.default_rng(7)) for _ in range(2)]
    r = Renderer(scene)
    outs += [r.render(View("v", K, T), cfg, np.random.default_rng(7))]
    for name in ("depth_m", "normals", "instance_ids", "class_ids", "rgb", "albedo_lum", "specular", "lum",
                 "cos_incidence"):
        a = getattr(outs[0], name)
        for o in outs[1:]:
            assert np.array_equal(a, getattr(o, name), equal_nan=a.dtype.kind == "f"), name
    other = r.render(View("v", K, T), cfg, np.random.default_rng(8)).rgb
    assert not np.array_equal(other, outs[0].rgb)  # the noise really depends on the generator


def test_ids_are_the_bodies_ids():
    scene = multi_body_scene()
    T = look_at((0.05, -0.15, 0.3), (0, 0, 0), up=(0, 0, 1))
    out = Renderer(scene).render(View("v", K, T))
    assert out.instance_ids.dtype == np.uint16 and out.class_ids.dtype == np.uint16
    cls_of = {b.instance_id: b.class_id for b in scene.bodies}
    assert set(np.unique(out.instance_ids).tolist()) == set(cls_of)  # every body is in view, nothing else
    for inst, cls in cls_of.items():
        assert (out.class_ids[out.instance_ids == inst] == cls).all()
    assert (out.instance_ids == 300).sum() > 100  # ids above 255 survive (uint16)
    # Two bodies sharing instance 11 (cap + knob) are one instance; the knob's top is nearer than the cap's.
    cap = out.instance_ids == 11
    assert np.nanmin(out.depth_m[cap]) < np.nanmax(out.depth_m[cap]) - 0.002


def test_missed_rays_give_nan_depth_and_id_zero():
    s = Scene(bodies=[Body("box", prim.box((0.02, 0.02, 0.02)), make_transform(None, [0, 0, 0.5]), FLAT, 3, 4)],
              background=(0.1, 0.1, 0.1))
    out = Renderer(s).render(View("v", K, np.eye(4)))
    hit = out.instance_ids == 4
    assert 0 < hit.sum() < 0.1 * hit.size
    miss = ~hit
    assert np.isnan(out.depth_m[miss]).all() and np.isfinite(out.depth_m[hit]).all()
    assert (out.instance_ids[miss] == 0).all() and (out.class_ids[miss] == 0).all()
    assert (out.normals[miss] == 0).all() and (out.cos_incidence[miss] == 0).all()
    assert (out.albedo_lum[miss] == 0).all() and np.allclose(out.lum[miss], 0.1)
    bg = camera_model(np.full((1, 1, 3), 0.1, np.float32), RenderConfig(), None)[0, 0]
    assert (out.rgb[miss] == bg).all()


def test_empty_scene_renders_background():
    out = Renderer(Scene()).render(View("v", K, np.eye(4)))
    assert np.isnan(out.depth_m).all() and (out.instance_ids == 0).all()
