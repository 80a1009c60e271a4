"""The renderer's fast paths give the same images as the plain ones: analytic rectangles vs. triangles, the 2-px
shadow grid vs. a ray per pixel, any split of the frame over threads, and concurrent renders."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.transforms import look_at, make_transform
from cellsight.sim import _kernels
from cellsight.sim import primitives as prim
from cellsight.sim.primitives import Mesh
from cellsight.sim.render import RenderConfig, Renderer, _quad
from cellsight.sim.scene import Body, Light, Material, Scene, View
from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene

K_BIG = CameraIntrinsics(640, 480, 382.0, 382.0, 319.5, 239.5)
NOISY = RenderConfig(exposure_jitter=0.1, wb_jitter=0.03, blur_sigma_px=0.6, read_noise=0.004, shot_noise=0.001)
FIELDS = ("depth_m", "normals", "instance_ids", "class_ids", "rgb", "albedo_lum", "specular", "lum", "cos_incidence")


def assert_same(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


@pytest.fixture(scope="module")
def rack():
    trs = make_tuberack_scene(3, 0, TubeRackConfig(tubes=(50, 50)))
    return trs, Renderer(trs.scene)


def split_quad(m: Mesh) -> Mesh:
    """The same rectangle as four triangles around its centre: not a 'quad', so it goes into the ray-cast BVH."""
    v = np.concatenate([m.vertices, m.vertices.mean(axis=0, keepdims=True)])
    tri = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    return Mesh(v, tri, np.repeat(m.normals[:1], 5, axis=0))


def test_quad_detection():
    q = _quad(prim.plane(0.4, 0.2).transformed(make_transform(None, [0.1, 0.0, 0.3])))
    assert q is not None
    arr, area = q
    assert area == pytest.approx(0.08) and np.allclose(np.abs(arr[1]), [0, 0, 1])
    assert _quad(prim.box((0.1, 0.1, 0.1))) is None
    assert _quad(split_quad(prim.plane(0.4, 0.2))) is None
    kite = prim.plane(0.4, 0.2)
    kite = Mesh(kite.vertices + np.array([[0, 0, 0], [0.05, 0, 0], [0, 0, 0], [0, 0, 0]]), kite.triangles, kite.normals)
    assert _quad(kite) is None  # not a parallelogram


def test_analytic_rectangles_render_like_triangles():
    light = Light("point", position=(0.1, -0.1, 0.6), intensity=0.3)
    box = Body("box", prim.box((0.04, 0.05, 0.03)), make_transform(None, [0.01, 0.0, 0.1]),
               Material((0.3, 0.6, 0.2), specular=0.3), 2, 2)
    # A rectangle floating above the box casts a shadow on it: quads occlude shadow rays too.
    roof = prim.plane(0.03, 0.03).transformed(make_transform(None, [0.03, -0.02, 0.3]))
    scenes = []
    for as_quad in (True, False):
        table = prim.plane(1.0, 0.8)
        s = Scene(lights=[light], ambient=(0.2, 0.2, 0.2))
        s.add(Body("table", table if as_quad else split_quad(table), np.eye(4),
                   Material((0.5, 0.4, 0.3), specular=0.1, texture="grain"), 1, 1))
        s.add(box)
        s.add(Body("roof", roof if as_quad else split_quad(roof), np.eye(4), Material((0.9, 0.9, 0.9)), 3, 3))
        scenes.append(Renderer(s))
    assert len(scenes[0]._quad) == 2 and len(scenes[1]._quad) == 0
    view = View("v", K_BIG, look_at((0.12, -0.2, 0.45), (0.0, 0.0, 0.0), up=(0, 0, 1)))
    a, b = (r.render(view, RenderConfig(shadow_step=1)) for r in scenes)
    assert np.array_equal(a.instance_ids, b.instance_ids)
    assert np.nanmax(np.abs(a.depth_m - b.depth_m)) < 1e-6
    # Only where a texel boundary falls between the two (equally exact) hit points does the shade differ.
    assert (np.abs(a.lum - b.lum) > 1e-4).mean() < 2e-3
    unshadowed = scenes[0].render(view, RenderConfig(shadows=False))
    on_box = a.instance_ids == 2
    assert (a.lum[on_box] < unshadowed.lum[on_box] - 0.05).sum() > 50  # the roof's shadow falls on the box


def test_shadow_grid_matches_a_ray_per_pixel(rack):
    trs, r = rack
    view = trs.global_view()
    exact, grid = (r.render(view, RenderConfig(shadow_step=s)) for s in (1, 2))
    differ = np.abs(exact.lum - grid.lum) > 1e-6
    assert differ.mean() < 1e-3
    assert np.array_equal(exact.depth_m, grid.depth_m, equal_nan=True)


def test_result_does_not_depend_on_the_thread_split(rack, monkeypatch):
    trs, r = rack
    view = trs.global_view()
    outs = []
    for cores in (1, 2, 3):
        monkeypatch.setattr(_kernels.os, "cpu_count", lambda c=cores: c)
        outs.append(r.render(view, NOISY, np.random.default_rng(5)))
    assert len(_kernels.chunk_bounds(view.intrinsics.width * view.intrinsics.height)) == 7
    for o in outs[1:]:
        assert_same(outs[0], o)


def test_concurrent_renders_from_threads(rack):
    trs, r = rack
    views = [trs.global_view(), trs.local_view(2, 4)]
    ref = [r.render(v, NOISY, np.random.default_rng(i)) for i, v in enumerate(views)]
    with ThreadPoolExecutor(2) as ex:
        got = list(ex.map(lambda iv: r.render(iv[1], NOISY, np.random.default_rng(iv[0])), enumerate(views)))
    for a, b in zip(ref, got):
        assert_same(a, b)
