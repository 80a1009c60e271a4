"""Gap detector: accuracy floors on rendered drives, exact maths of each step, the point-cloud path, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellsight.bench.disassembly_gaps import match_gaps
from cellsight.cells.disassembly.gaps import (
    GapConfig,
    detect_gaps,
    footprint_volume,
    hull_volume,
    merge_by_opening,
    otsu_height,
    plane_axes,
    rim_band,
    surface_level,
    top_footprint,
)
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import NoDataError, UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.core.transforms import look_at
from cellsight.pointcloud.filters import read_cloud
from cellsight.sim import primitives as prim


def score(scene, gaps) -> tuple[list[tuple[int, int]], list[int], list[int], dict[int, float]]:
    """Match detections to the scene's GT like evaluate_scene; relative volume error per matched GT index."""
    det = scene.to_drive_mm(np.array([g.center_camera_m for g in gaps]))
    matches, fp, missed = match_gaps(det, scene.gt["gaps"], scene.gt["ignore_gaps"])
    errs = {j: abs(gaps[i].volume_cm3 - scene.gt["gaps"][j]["volume_cm3"]) / scene.gt["gaps"][j]["volume_cm3"]
            for i, j in matches}
    return matches, fp, missed, errs


def big(scene) -> int:
    return int(np.argmax([g["volume_cm3"] for g in scene.gt["gaps"]]))


# ------------------------------------------------------------------------------------------- rendered drives

@pytest.fixture(scope="module")
def ours(bay_tilted, lid_off_flat):
    return {s: detect_gaps(s.rgbd) for s in (bay_tilted, lid_off_flat)}


def test_finds_the_gt_gaps_with_accurate_volumes(bay_tilted, lid_off_flat, ours):
    tp = fp = n_gt = 0
    for scene, tol in ((bay_tilted, 0.05), (lid_off_flat, 0.10)):
        assert len(scene.gt["gaps"]) >= 3
        matches, fps, _, errs = score(scene, ours[scene].gaps)
        tp, fp, n_gt = tp + len(matches), fp + len(fps), n_gt + len(scene.gt["gaps"])
        # The platter/actuator cavity (> 100 cm^3) is always found, its volume within tol (top-down 5 %, 45 deg 10 %).
        assert big(scene) in errs and errs[big(scene)] <= tol, (scene.path.name, errs)
        assert ours[scene].gaps[0].volume_cm3 == max(g.volume_cm3 for g in ours[scene].gaps)  # sorted, largest first
    assert tp / n_gt >= 0.8 and tp / (tp + fp) >= 0.8, (tp, fp, n_gt)


def test_gap_fields_are_consistent(bay_tilted, ours):
    res = ours[bay_tilted]
    H, W = bay_tilted.rgbd.shape
    for g in res.gaps:
        lo, hi = g.bounds_camera_m
        assert np.all(lo <= g.center_camera_m) and np.all(g.center_camera_m <= hi)
        assert np.allclose(g.center_camera_m, (lo + hi) / 2)
        assert g.volume_cm3 >= GapConfig().min_volume_cm3 and g.area_mm2 > 0 and g.depth_mm > 2.0
        assert g.mask is not None and g.mask.shape == (H, W) and g.mask.sum() == g.n_points
        j = g.to_json(bay_tilted.rgbd.T_world_camera)
        assert set(j) >= {"center_camera_m", "volume_cm3", "bounds_camera_m", "center_world_m", "bounds_world_m"}
        T = bay_tilted.rgbd.T_world_camera
        assert np.allclose(j["center_world_m"], T[:3, :3] @ g.center_camera_m + T[:3, 3], atol=2e-6)
        assert np.all(np.array(j["bounds_world_m"][0]) <= np.array(j["center_world_m"]) + 1e-6)
        assert "center_world_m" not in g.to_json()
    # The surface is the casting's rim: its height above the table is the brand's rim height.
    assert res.surface_height_m * 1000 == pytest.approx(bay_tilted.gt["surface_height_mm"], abs=0.3)
    # The big cavity's depth is rim - floor of the platter cavity.
    assert res.gaps[0].depth_mm == pytest.approx(25.1 - 5.8, abs=0.5)


def test_hdbscan_finds_the_same_gaps(bay_tilted):
    res = detect_gaps(bay_tilted.rgbd, config=GapConfig(clusterer="hdbscan"))
    matches, fp, missed, errs = score(bay_tilted, res.gaps)
    assert not missed and not fp and errs[big(bay_tilted)] <= 0.05


def test_lid_on_surface_threshold_finds_nothing_where_otsu_invents_gaps(lid_on_d405):
    assert lid_on_d405.gt["gaps"] == []
    assert len(detect_gaps(lid_on_d405.rgbd).gaps) == 0
    # The paper's threshold splits a unimodal height distribution anyway (why "surface" is the default).
    assert len(detect_gaps(lid_on_d405.rgbd, config=GapConfig(threshold="otsu")).gaps) >= 1


def test_point_cloud_path(bay_tilted, tmp_path):
    import open3d as o3d

    pts = bay_tilted.rgbd.xyz()[bay_tilted.rgbd.valid_depth()]
    ply = tmp_path / "cloud.ply"
    assert o3d.io.write_point_cloud(str(ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    cloud = read_cloud(ply)
    assert cloud.shape == pts.shape
    res = detect_gaps(points=cloud)
    matches, fp, missed, errs = score(bay_tilted, res.gaps)
    assert len(matches) / len(bay_tilted.gt["gaps"]) >= 0.8 and not fp
    # Without an image the opening is the convex hull of the gap in the plane: it over-fills the non-convex
    # platter + actuator cavity by some 10 %, never under-fills it.
    v, v_gt = res.gaps[0].volume_cm3, bay_tilted.gt["gaps"][big(bay_tilted)]["volume_cm3"]
    assert big(bay_tilted) in errs and v_gt * 0.98 <= v <= v_gt * 1.15
    assert all(g.mask is None for g in res.gaps)


def test_explicit_roi(bay_tilted):
    """A passthrough box around the drive (from its GT bounds) gives the same gaps; a box around nothing fails."""
    T_cam_drive = np.linalg.inv(bay_tilted.rgbd.T_world_camera) @ np.array(bay_tilted.gt["T_world_drive"])
    corners = np.array([[x, y, z] for x in (-0.0735, 0.0735) for y in (-0.0508, 0.0508) for z in (0.003, 0.03)])
    c = corners @ T_cam_drive[:3, :3].T + T_cam_drive[:3, 3]
    box = tuple(float(v) for pair in zip(c.min(0), c.max(0)) for v in pair)
    res = detect_gaps(bay_tilted.rgbd, config=GapConfig(roi_camera_m=box))
    matches, fp, missed, errs = score(bay_tilted, res.gaps)
    assert big(bay_tilted) in errs and errs[big(bay_tilted)] <= 0.10 and len(matches) >= 2
    with pytest.raises(NoDataError, match="region of interest"):
        detect_gaps(bay_tilted.rgbd, config=GapConfig(roi_camera_m=(5, 6, 5, 6, 5, 6)))


# ------------------------------------------------------------------------------ synthetic block with a pocket

CELL = 0.001
POCKET = (30, 20, 8)  # mm: x, y, depth -> 4.8 cm^3


@pytest.fixture(scope="module")
def block_scene():
    """Open3D raycasting scene of a 140 x 100 x 20 mm block on a table (z = 0) with a 30 x 20 x 8 mm pocket
    centred at (-5, -10) mm and a 4 x 4 x 4 mm pit (0.064 cm^3, under the volume floor)."""
    import open3d as o3d
    import open3d.core as o3c

    h = np.zeros((240, 300))
    h[70:170, 80:220] = 0.020
    h[100:120, 130:160] = 0.012
    h[140:144, 190:194] = 0.016
    m = prim.heightfield(h, CELL)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3c.Tensor(m.vertices.astype(np.float32)), o3c.Tensor(m.triangles.astype(np.uint32)))
    flat = np.where(h > 0, 0.020, 0.0)
    rf = o3d.t.geometry.RaycastingScene()
    mf = prim.heightfield(flat, CELL)
    rf.add_triangles(o3c.Tensor(mf.vertices.astype(np.float32)), o3c.Tensor(mf.triangles.astype(np.uint32)))
    return rc, rf


def depth_frame(rc, eye) -> RGBDFrame:
    import open3d.core as o3c

    K = CameraIntrinsics.from_fov(320, 240, 55.0)
    T = look_at(eye, [0.0, 0.0, 0.01], up=(0.0, 1.0, 0.0))
    vv, uu = np.mgrid[0:K.height, 0:K.width]
    d = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones(uu.shape)], -1).reshape(-1, 3) @ T[:3, :3].T
    rays = np.hstack([np.broadcast_to(T[:3, 3], d.shape), d]).astype(np.float32)
    t = rc.cast_rays(o3c.Tensor(rays))["t_hit"].numpy().reshape(K.height, K.width)  # = z depth (d has z = 1)
    return RGBDFrame(K, None, np.where(np.isfinite(t), t, np.nan).astype(np.float32), T)


@pytest.mark.parametrize("eye", [(0.0, 0.0, 0.35), (0.0, -0.2, 0.3)], ids=["top_down", "45deg"])
def test_synthetic_pocket_volume_and_centre(block_scene, eye):
    f = depth_frame(block_scene[0], eye)
    res = detect_gaps(f)
    assert len(res.gaps) == 1  # the pit is under the 0.2 cm^3 floor
    g = res.gaps[0]
    assert g.volume_cm3 == pytest.approx(POCKET[0] * POCKET[1] * POCKET[2] / 1000, rel=0.08)
    assert g.depth_mm == pytest.approx(POCKET[2], abs=0.2)
    assert res.surface_height_m == pytest.approx(0.020, abs=2e-4)
    # Centre = mean of the camera-frame extrema (the paper's): exact square-on, a little off at 45 degrees.
    c = f.T_world_camera[:3, :3] @ g.center_camera_m + f.T_world_camera[:3, 3]
    assert np.allclose(c[:2], [-0.005, -0.010], atol=0.0015 if eye[1] == 0 else 0.003)
    # The paper's convex-hull volume misses the walls it cannot see: worse than the footprint volume.
    hull = detect_gaps(f, config=GapConfig(volume="hull")).gaps
    assert len(hull) == 1 and abs(hull[0].volume_cm3 - 4.8) > abs(g.volume_cm3 - 4.8)


def test_synthetic_block_without_pocket_has_no_gap(block_scene):
    assert len(detect_gaps(depth_frame(block_scene[1], (0.0, -0.05, 0.35))).gaps) == 0


# ------------------------------------------------------------------------------------------ step maths

def brute_otsu(q: np.ndarray) -> int:
    """Otsu on uint8 levels by exhaustive search (class 0 = levels <= t)."""
    hist = np.bincount(q, minlength=256).astype(float)
    p = hist / hist.sum()
    lv = np.arange(256)
    best, arg = -1.0, 0
    for t in range(255):
        w0, w1 = p[: t + 1].sum(), p[t + 1:].sum()
        if w0 == 0 or w1 == 0:
            continue
        m0, m1 = (p[: t + 1] * lv[: t + 1]).sum() / w0, (p[t + 1:] * lv[t + 1:]).sum() / w1
        if w0 * w1 * (m0 - m1) ** 2 > best + 1e-12:
            best, arg = w0 * w1 * (m0 - m1) ** 2, t
    return arg


def test_otsu_height_on_a_bimodal_sample():
    rng = np.random.default_rng(0)
    h = np.concatenate([rng.normal(0.008, 0.003, 5000), rng.normal(0.022, 0.003, 5000)])
    thr = otsu_height(h)
    assert thr == pytest.approx(0.015, abs=0.0005)  # equal weights and spreads: half way
    lo, hi = np.percentile(h, [0.5, 99.5])
    q = np.clip((h - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8)
    assert thr == pytest.approx(lo + (brute_otsu(q) + 0.5) / 255 * (hi - lo), abs=(hi - lo) / 255 * 1.01)
    # Unequal classes, well apart: the split lies between them.
    h2 = np.concatenate([rng.normal(0.006, 0.0004, 3000), rng.normal(0.024, 0.0004, 7000)])
    t2 = otsu_height(h2)
    assert (h2[:3000] < t2).mean() > 0.99 and (h2[3000:] > t2).all()
    assert otsu_height(np.full(50, 0.013)) == pytest.approx(0.013)  # constant input: no split


def test_surface_level_is_the_highest_level_with_enough_points():
    rng = np.random.default_rng(0)
    rim = rng.normal(0.0251, 0.00008, 2500)      # 25 %: the casting's rim
    platter = rng.normal(0.0193, 0.00008, 4500)  # 45 %: a platter in its cavity, lower but denser
    parts = rng.uniform(0.026, 0.040, 1000)      # 10 %, spread out: screws, a magnet above the rim
    floor = rng.normal(0.0058, 0.0001, 2000)
    h = np.concatenate([rim, platter, parts, floor])
    assert surface_level(h) == pytest.approx(0.0251, abs=1e-4)
    # Asking for more than the rim holds makes the platter the surface.
    assert surface_level(h, min_share=0.3) == pytest.approx(0.0193, abs=1e-4)
    # Nothing qualifies: the densest window.
    assert surface_level(h, min_share=0.9) == pytest.approx(0.0193, abs=1e-4)
    with pytest.raises(NoDataError):
        surface_level(np.zeros(0))


def test_rim_band_is_the_ring_inside_the_hull():
    rng = np.random.default_rng(0)
    ab = rng.uniform([-0.07, -0.05], [0.07, 0.05], (20000, 2))
    band = rim_band(ab)  # 1 .. 6 mm inside the hull
    edge = np.minimum(0.07 - np.abs(ab[:, 0]), 0.05 - np.abs(ab[:, 1]))
    assert band[(edge > 0.002) & (edge < 0.005)].all()
    assert not band[(edge < 0.0003) | (edge > 0.0075)].any()


@pytest.mark.parametrize("seed", [0, 1])
def test_hull_volume_of_a_box_pocket(seed):
    """Floor points of an a x b pocket, depth t below the surface, in any orientation: hull + lifted = a b t."""
    a, b, depth, surface = 0.03, 0.02, 0.008, 0.025
    g = np.stack(np.meshgrid(np.linspace(0, a, 16), np.linspace(0, b, 11)), -1).reshape(-1, 2)
    floor = np.column_stack([g, np.full(len(g), surface - depth)])
    R = Rotation.random(random_state=seed).as_matrix()
    off = np.array([0.1, -0.05, 0.4])
    pts = floor @ R.T + off
    normal = R[:, 2]
    d = -normal @ off  # height = normal . p + d = local z
    assert hull_volume(pts, normal, d, surface) == pytest.approx(a * b * depth, rel=1e-9)
    assert hull_volume(pts[:2], normal, d, surface) == 0.0  # degenerate: no hull


def test_footprint_volume_of_a_box_pocket():
    """Cloud path (no image): opening = convex hull of the floor in the plane; volume = depth x footprint.
    Coordinates are dyadic (raster 2^-11 m, points at cell centres) so every cell holds exactly one point."""
    c = 2.0**-11
    cfg = GapConfig(raster_m=c)
    nx, ny, depth, surface = 64, 40, 2.0**-7, 0.025
    g = np.stack(np.meshgrid((np.arange(nx) + 0.5) * c, (np.arange(ny) + 0.5) * c), -1).reshape(-1, 2)
    pts = np.column_stack([g, np.full(len(g), surface - depth)])
    normal = np.array([0.0, 0.0, 1.0])
    vol, area, rim = footprint_volume(pts, normal, 0.0, surface, cfg)
    assert area == pytest.approx(nx * ny * c * c, rel=1e-12)
    assert vol == pytest.approx(nx * ny * c * c * depth, rel=1e-9)
    assert len(rim) == nx * ny and np.allclose(rim[:, 2], surface)
    # Unseen floor cells inside the hull take their nearest seen neighbour's height: remove a stripe of points.
    keep = ~((g[:, 0] > 20 * c) & (g[:, 0] < 30 * c))
    vol2, area2, _ = footprint_volume(pts[keep], normal, 0.0, surface, cfg)
    assert area2 == pytest.approx(area, rel=1e-12) and vol2 == pytest.approx(vol, rel=1e-9)
    # A sloped floor, 4 .. 12 mm deep: the mean depth, 8 mm.
    sloped = pts.copy()
    sloped[:, 2] = surface - (0.004 + 0.008 * g[:, 0] / (nx * c))
    v3, _, _ = footprint_volume(sloped, normal, 0.0, surface, cfg)
    assert v3 == pytest.approx(nx * ny * c * c * 0.008, rel=1e-6)
    # A triangular floor: the hull adds at most a staircase of cells along the hypotenuse, in the right place.
    tri = (g[:, 0] / (nx * c) + g[:, 1] / (ny * c)) <= 1.0
    _, a4, _ = footprint_volume(pts[tri], normal, 0.0, surface, cfg)
    assert tri.sum() * c * c <= a4 <= (tri.sum() + nx + ny) * c * c


def test_plane_axes_are_orthonormal():
    for n in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.3, -0.5, 0.81]) / 1.0):
        n = n / np.linalg.norm(n)
        ax = plane_axes(n)
        assert np.allclose(ax @ ax.T, np.eye(2)) and np.allclose(ax @ n, 0)


def test_top_footprint_is_the_shrunk_hull_of_the_top_points():
    rng = np.random.default_rng(0)
    ab = rng.uniform(-0.05, 0.05, (4000, 2))
    top = np.all(np.abs(ab) < 0.03, axis=1)  # the surface points span a 60 mm square
    inside = top_footprint(ab, top, cell=0.001, margin_cells=3)
    assert inside[np.all(np.abs(ab) < 0.025, axis=1)].all()
    assert not inside[np.any(np.abs(ab) > 0.0285, axis=1)].any()
    assert top_footprint(ab, np.zeros(len(ab), bool)).all()  # no surface: nothing is excluded


def test_merge_by_opening():
    labels = np.array([0, 0, 1, 1, 2, -1, 3, 4, 4])
    region = np.array([1, 1, 1, 0, 2, 2, 0, 3, 1])
    out = merge_by_opening(labels, region)
    assert out[0] == out[1] == out[2] == out[3] == out[7] == out[8]  # 0, 1 share region 1; 4 also touches it
    assert out[5] == -1
    assert len({out[0], out[4], out[6]}) == 3
    assert np.array_equal(merge_by_opening(labels, np.zeros_like(region)), labels)
    assert np.array_equal(merge_by_opening(np.full(4, -1), np.ones(4, int)), np.full(4, -1))


# --------------------------------------------------------------------------------------------- bad input

def test_frame_without_depth(bay_tilted):
    assert not bay_tilted.top.has_depth
    with pytest.raises(NoDataError, match="needs depth"):
        detect_gaps(bay_tilted.top)


def test_all_nan_depth():
    K = CameraIntrinsics.from_fov(64, 48, 50.0)
    with pytest.raises(NoDataError, match="no valid pixel"):
        detect_gaps(RGBDFrame(K, None, np.full(K.shape, np.nan, np.float32)))


def test_empty_and_tiny_clouds():
    for pts in (np.zeros((0, 3)), np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0], [0.1, 0.0, 1.0]])):
        with pytest.raises(NoDataError, match="fewer than 3"):
            detect_gaps(points=pts)


def test_flat_cloud_has_no_gap():
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-0.1, 0.1, (5000, 2)), rng.normal(0.4, 0.0002, 5000)])
    assert len(detect_gaps(points=plane).gaps) == 0


@pytest.mark.parametrize("field, value", [("clusterer", "kmeans"), ("threshold", "mean"), ("volume", "voxels"),
                                          ("cluster_space", "4d")])
def test_unknown_options(field, value):
    with pytest.raises(UsageError, match=value):
        GapConfig(**{field: value})

