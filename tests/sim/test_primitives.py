"""Mesh primitives against closed-form geometry: areas, volumes, normals, winding and coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellsight.core.transforms import make_transform
from cellsight.sim import primitives as prim
from cellsight.sim.primitives import Mesh


def ngon_area(r: float, n: int) -> float:
    """Area of a regular n-gon inscribed in a circle of radius r."""
    return 0.5 * n * r * r * math.sin(2 * math.pi / n)


def ngon_perimeter(r: float, n: int) -> float:
    return 2 * n * r * math.sin(math.pi / n)


def face_normals(m: Mesh) -> np.ndarray:
    v = m.vertices[m.triangles]
    return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def signed_volume(m: Mesh) -> float:
    v = m.vertices[m.triangles]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6)


def directed_edges_pair_up(m: Mesh, decimals: int = 9) -> bool:
    """Watertight and consistently wound: merging vertices by position, every directed edge appears exactly once
    and its reverse exactly once."""
    _, key = np.unique(np.round(m.vertices, decimals), axis=0, return_inverse=True)
    t = key.reshape(-1)[m.triangles]
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    edges = edges[edges[:, 0] != edges[:, 1]]
    fwd = {tuple(e) for e in edges.tolist()}
    if len(fwd) != len(edges):
        return False
    return all((b, a) in fwd for a, b in fwd)


def area_where(m: Mesh, mask: np.ndarray) -> float:
    return float(np.linalg.norm(face_normals(m)[mask], axis=1).sum() / 2)


ALL = {
    "box": lambda: prim.box((0.03, 0.05, 0.07)),
    "plane": lambda: prim.plane(0.4, 0.3),
    "cylinder": lambda: prim.cylinder(0.008, 0.09),
    "cylinder_open": lambda: prim.cylinder(0.008, 0.09, top=False, bottom=False),
    "ridged": lambda: prim.ridged_cylinder(0.009, 0.011),
    "annulus": lambda: prim.annulus(0.004, 0.009, 0.0006),
    "capsule": lambda: prim.capsule(0.01, 0.05),
    "plate": lambda: prim.plate_with_holes(0.1, 0.06, 0.02, 0.021, 4, 2, 0.0085, 0.052, 0.049),
}


def test_box_area_volume_and_topology():
    a, b, c = 0.03, 0.05, 0.07
    m = prim.box((a, b, c))
    assert m.area == pytest.approx(2 * (a * b + b * c + c * a), rel=1e-12)
    assert signed_volume(m) == pytest.approx(a * b * c, rel=1e-12)  # positive: outward winding
    assert np.allclose(m.vertices.min(0), [-a / 2, -b / 2, -c / 2])
    assert np.allclose(m.vertices.max(0), [a / 2, b / 2, c / 2])
    assert directed_edges_pair_up(m)


def test_plane_area_and_facing():
    m = prim.plane(0.4, 0.3)
    assert m.area == pytest.approx(0.12, rel=1e-12)
    assert np.allclose(m.vertices[:, 2], 0) and np.allclose(m.normals, [0, 0, 1])
    assert (face_normals(m)[:, 2] > 0).all()


@pytest.mark.parametrize("segments", [12, 48])
def test_cylinder_area_exact_polygon_and_near_analytic(segments):
    r, h = 0.008, 0.09
    m = prim.cylinder(r, h, segments=segments)
    exact = ngon_perimeter(r, segments) * h + 2 * ngon_area(r, segments)
    assert m.area == pytest.approx(exact, rel=1e-12)
    assert signed_volume(m) == pytest.approx(ngon_area(r, segments) * h, rel=1e-12)
    assert directed_edges_pair_up(m)
    assert m.vertices[:, 2].min() == pytest.approx(0) and m.vertices[:, 2].max() == pytest.approx(h)
    if segments == 48:
        assert m.area == pytest.approx(2 * math.pi * r * h + 2 * math.pi * r * r, rel=5e-3)
    # Without caps: the side alone; with one cap: one polygon more.
    assert prim.cylinder(r, h, segments, top=False, bottom=False).area == pytest.approx(ngon_perimeter(r, segments) * h)
    assert prim.cylinder(r, h, segments, bottom=False).area == pytest.approx(
        ngon_perimeter(r, segments) * h + ngon_area(r, segments))


def test_cylinder_side_normals_are_radial():
    m = prim.cylinder(0.01, 0.05, segments=24, top=False, bottom=False)
    radial = m.vertices[:, :2] / np.linalg.norm(m.vertices[:, :2], axis=1, keepdims=True)
    assert np.allclose(m.normals[:, :2], radial, atol=1e-12) and np.allclose(m.normals[:, 2], 0)


def test_annulus_area():
    r_in, r_out, h, n = 0.004, 0.009, 0.0006, 48
    m = prim.annulus(r_in, r_out, h, segments=n)
    exact = (ngon_perimeter(r_out, n) + ngon_perimeter(r_in, n)) * h + ngon_area(r_out, n) - ngon_area(r_in, n)
    assert m.area == pytest.approx(exact, rel=1e-12)
    analytic = 2 * math.pi * (r_out + r_in) * h + math.pi * (r_out**2 - r_in**2)
    assert m.area == pytest.approx(analytic, rel=5e-3)
    top = np.all(np.isclose(m.vertices[m.triangles][..., 2], h), axis=1)
    assert area_where(m, top) == pytest.approx(ngon_area(r_out, n) - ngon_area(r_in, n), rel=1e-12)
    # Inner wall normals point toward the axis, outer ones away from it.
    side = np.abs(m.normals[:, 2]) < 1e-12
    rad = np.linalg.norm(m.vertices[:, :2], axis=1)
    dot = np.einsum("ij,ij->i", m.normals[:, :2], m.vertices[:, :2])
    assert (dot[side & np.isclose(rad, r_in)] < 0).all() and (dot[side & np.isclose(rad, r_out)] > 0).all()


def test_capsule_area_and_volume():
    r, L = 0.01, 0.05
    m = prim.capsule(r, L, segments=64, rings=16)
    assert m.vertices[:, 2].min() == pytest.approx(0, abs=1e-12) and m.vertices[:, 2].max() == pytest.approx(L)
    cyl = L - 2 * r
    assert m.area == pytest.approx(4 * math.pi * r * r + 2 * math.pi * r * cyl, rel=5e-3)
    assert signed_volume(m) == pytest.approx(4 / 3 * math.pi * r**3 + math.pi * r * r * cyl, rel=1e-2)
    # Vertex normals of the hemispheres point from their centres.
    for zc in (r, L - r):
        sel = np.isclose(np.linalg.norm(m.vertices - [0, 0, zc], axis=1), r) & (np.abs(m.vertices[:, 2] - zc) > 1e-9)
        sel &= (m.vertices[:, 2] > L - r) if zc > r else (m.vertices[:, 2] < r)
        assert sel.sum() > 100
        assert np.allclose(m.normals[sel], (m.vertices[sel] - [0, 0, zc]) / r, atol=1e-9)


def test_ridged_cylinder_geometry():
    r, h, ridges, depth = 0.009, 0.011, 36, 0.0004
    m = prim.ridged_cylinder(r, h, ridges=ridges, depth=depth)
    rad = np.linalg.norm(m.vertices[:, :2], axis=1)
    rim = rad > 1e-9
    assert set(np.round(rad[rim], 9)) == {round(r, 9), round(r - depth, 9)}
    top = np.all(np.isclose(m.vertices[m.triangles][..., 2], h), axis=1)
    top_area = area_where(m, top)
    assert ngon_area(r - depth, 4 * ridges) < top_area < ngon_area(r, 4 * ridges)
    assert (face_normals(m)[top][:, 2] > 0).all()


def plate_hole_polygon_area(pitch_x, pitch_y, r, segments):
    """The hole is the polygon through the uniform angles plus the directions of the cell's four corners."""
    c = math.atan2(pitch_y / 2, pitch_x / 2)
    ang = np.unique(np.concatenate([np.linspace(0, 2 * np.pi, segments, endpoint=False),
                                    [c, np.pi - c, np.pi + c, 2 * np.pi - c]]) % (2 * np.pi))
    d = np.diff(np.append(ang, ang[0] + 2 * np.pi))
    return 0.5 * r * r * np.sin(d).sum()


@pytest.mark.parametrize("dims", [
    (0.1, 0.06, 0.02, 0.021, 4, 2, 0.0085, 0.052, 0.049),  # margins on every side
    (0.222, 0.118, 0.0205, 0.021, 10, 5, 0.0085, 0.052, 0.049),  # the standard 5x10 rack
    (0.06, 0.042, 0.02, 0.021, 3, 2, 0.006, 0.03, 0.02),  # no margin: the grid fills the plate
])
def test_plate_with_holes_areas(dims):
    sx, sy, px, py, cols, rows, rh, top_z, depth = dims
    m = prim.plate_with_holes(sx, sy, px, py, cols, rows, rh, top_z, depth)
    hole = plate_hole_polygon_area(px, py, rh, 32)
    assert math.pi * rh * rh * 0.99 < hole < math.pi * rh * rh
    z = m.vertices[m.triangles][..., 2]
    top, bottom = np.all(np.isclose(z, top_z), axis=1), np.all(np.isclose(z, top_z - depth), axis=1)
    fn = face_normals(m)
    assert (fn[top][:, 2] > 0).all() and (fn[bottom][:, 2] > 0).all()
    assert area_where(m, top) == pytest.approx(sx * sy - rows * cols * hole, rel=1e-9)
    assert area_where(m, bottom) == pytest.approx(rows * cols * hole, rel=1e-9)
    assert m.vertices[:, 0].max() == pytest.approx(sx / 2) and m.vertices[:, 1].min() == pytest.approx(-sy / 2)


def test_plate_top_covers_plate_once_and_holes_never():
    sx, sy, px, py, cols, rows, rh = 0.1, 0.06, 0.02, 0.021, 4, 2, 0.0085
    m = prim.plate_with_holes(sx, sy, px, py, cols, rows, rh, 0.05, 0.04, hole_bottom=False)
    v = m.vertices[m.triangles]
    v = v[np.all(np.isclose(v[..., 2], 0.05), axis=1)][..., :2]  # (F, 3, 2) top triangles
    rng = np.random.default_rng(0)
    pts = rng.uniform([-sx / 2, -sy / 2], [sx / 2, sy / 2], (3000, 2)) * 0.999

    def cross(a, b, p):
        return (b[:, None, 0] - a[:, None, 0]) * (p[None, :, 1] - a[:, None, 1]) - \
               (b[:, None, 1] - a[:, None, 1]) * (p[None, :, 0] - a[:, None, 0])

    c0, c1, c2 = cross(v[:, 0], v[:, 1], pts), cross(v[:, 1], v[:, 2], pts), cross(v[:, 2], v[:, 0], pts)
    inside = ((c0 > 0) & (c1 > 0) & (c2 > 0)) | ((c0 < 0) & (c1 < 0) & (c2 < 0))
    count = inside.sum(axis=0)
    cx = (np.arange(cols) - (cols - 1) / 2) * px
    cy = (np.arange(rows) - (rows - 1) / 2) * py
    centres = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
    dist = np.linalg.norm(pts[:, None] - centres[None], axis=2).min(axis=1)
    assert (count[dist > rh * 1.0001] == 1).all()  # solid plate: covered exactly once
    assert (count[dist < rh * math.cos(math.pi / 32) * 0.999] == 0).all()  # inside the hole polygon: open
    # Hole walls face the hole's axis.
    wall = np.abs(m.normals[:, 2]) < 1e-12
    rel = m.vertices[wall, :2] - centres[np.argmin(np.linalg.norm(m.vertices[wall, None, :2] - centres, axis=2), 1)]
    assert (np.einsum("ij,ij->i", m.normals[wall, :2], rel) < 0).all()


@pytest.mark.parametrize("name", list(ALL))
def test_normals_are_unit_length(name):
    m = ALL[name]()
    assert m.vertices.shape == m.normals.shape and m.triangles.dtype.kind == "i"
    assert m.triangles.min() >= 0 and m.triangles.max() < len(m.vertices)
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-9)


@pytest.mark.parametrize("name", list(ALL))
def test_winding_matches_normals(name):
    m = ALL[name]()
    fn = face_normals(m)
    ok = np.linalg.norm(fn, axis=1) > 1e-14  # the capsule's pole triangles are degenerate
    vn = m.normals[m.triangles].mean(axis=1)
    assert (np.einsum("ij,ij->i", fn[ok], vn[ok]) > 0).all()  # counter-clockwise seen from outside


@pytest.mark.parametrize("name", list(ALL))
def test_transformed_preserves_area_and_rotates_normals(name):
    m = ALL[name]()
    R = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    t = np.array([0.5, -0.2, 1.3])
    mt = m.transformed(make_transform(R, t))
    assert mt.area == pytest.approx(m.area, rel=1e-12)
    assert np.allclose(mt.vertices, m.vertices @ R.T + t) and np.allclose(mt.normals, m.normals @ R.T)
    assert np.allclose(np.linalg.norm(mt.normals, axis=1), 1.0)
    assert np.array_equal(mt.triangles, m.triangles) and mt.triangles is not m.triangles
    if name in ("box", "cylinder"):
        assert signed_volume(mt) == pytest.approx(signed_volume(m), rel=1e-9)


def test_concat_offsets_triangles():
    a = prim.box((0.01, 0.02, 0.03))
    b = prim.cylinder(0.01, 0.02, 16).transformed(make_transform(None, [1, 2, 3]))
    c = Mesh.concat([a, b])
    assert c.area == pytest.approx(a.area + b.area)
    assert np.array_equal(c.vertices[c.triangles], np.concatenate([a.vertices[a.triangles], b.vertices[b.triangles]]))
    e = Mesh.concat([])
    assert e.vertices.shape == (0, 3) and e.triangles.shape == (0, 3) and e.area == 0
