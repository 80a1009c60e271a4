"""Hard-drive scenes: the height-field solid, determinism, gap ground truth against the casting's exact geometry,
label images, screw centres and the part taxonomy."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from cellsight.core import classes
from cellsight.core.errors import UsageError
from cellsight.core.frame import load_frame
from cellsight.core.geometry import transform_points
from cellsight.sim import primitives as prim
from cellsight.sim.scenes import hdd_parts as hp
from cellsight.sim.scenes.hdd import GT_CELL_MM, GT_MIN_VOLUME_CM3, HddConfig, make_hdd_scene, write_hdd_scene

SMALL = HddConfig(image_size=(512, 384), sensor="ideal", damaged_p=0.0, misplaced_p=0.0)


def small(**kw) -> HddConfig:
    return HddConfig(**{**SMALL.__dict__, **kw})


def read_u16(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint16 and img.ndim == 2, path
    return img


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def lid_on(tmp_path_factory) -> Path:
    """A closed drive (lid screws on top), tilted table."""
    return write_hdd_scene(tmp_path_factory.mktemp("hdd") / "lid_on", 5, 2, small(stages=("lid_on",),
                                                                                      table_states=("tilted",)))


@pytest.fixture(scope="module")
def lid_off(tmp_path_factory) -> Path:
    """Lid off: every internal part, clamp screws, flat table (the 45-degree camera sees the drive obliquely)."""
    return write_hdd_scene(tmp_path_factory.mktemp("hdd") / "lid_off", 5, 3, small(stages=("lid_off",),
                                                                                       table_states=("flat",)))


def gt_of(scene: Path) -> dict:
    return json.loads((scene / "gt.json").read_text())


# --------------------------------------------------------------------------------------------- heightfield

def raycast_scene(m: prim.Mesh):
    import open3d as o3d
    import open3d.core as o3c

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3c.Tensor(m.vertices.astype(np.float32)), o3c.Tensor(m.triangles.astype(np.uint32)))
    return rc


@pytest.fixture(scope="module")
def block():
    cell = 0.002
    h = np.full((15, 22), 0.010)
    h[4:9, 5:14] = 0.004     # a pocket
    h[6, 8] = 0.007          # a boss standing in it
    h[10:13, 16:20] = 0.013  # a raised block
    h[0, 0] = 0.001          # a thin column at the corner
    return h, cell, prim.heightfield(h, cell)


def test_heightfield_heights_by_raycasting_down(block):
    import open3d.core as o3c

    h, cell, m = block
    ny, nx = h.shape
    rng = np.random.default_rng(0)
    iy, ix = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    # A random point inside every cell (away from its edges); row iy runs along +y, column ix along +x.
    X = -nx * cell / 2 + (ix + rng.uniform(0.05, 0.95, ix.shape)) * cell
    Y = -ny * cell / 2 + (iy + rng.uniform(0.05, 0.95, iy.shape)) * cell
    rays = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 0.1), *np.zeros((2, X.size)), -np.ones(X.size)], 1)
    ans = raycast_scene(m).cast_rays(o3c.Tensor(rays.astype(np.float32)))
    t = ans["t_hit"].numpy()
    assert np.isfinite(t).all()
    assert np.abs((0.1 - t) - h.ravel()).max() < 1e-6
    n = ans["primitive_normals"].numpy()
    assert np.allclose(n, [0, 0, 1], atol=1e-6)  # tops face up
    # Volume from the heights equals the closed mesh's signed volume (outward winding).
    v = m.vertices[m.triangles]
    signed = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
    assert signed == pytest.approx(h.sum() * cell * cell, rel=1e-9)
    # Every triangle's stored normal agrees with its winding.
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (np.einsum("ij,ij->i", fn, m.normals[m.triangles[:, 0]]) > 0).all()


def test_heightfield_is_a_closed_solid(block):
    """Occupancy by ray parity (Open3D) is exactly 'below the column top' everywhere: no holes in the walls."""
    import open3d.core as o3c

    h, cell, m = block
    ny, nx = h.shape
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-nx * cell / 2, nx * cell / 2, 20000),
                         rng.uniform(-ny * cell / 2, ny * cell / 2, 20000), rng.uniform(-0.002, 0.016, 20000)])
    occ = raycast_scene(m).compute_occupancy(o3c.Tensor(P.astype(np.float32))).numpy().astype(bool)
    iy = np.floor((P[:, 1] + ny * cell / 2) / cell).astype(int)
    ix = np.floor((P[:, 0] + nx * cell / 2) / cell).astype(int)
    inside = (P[:, 2] > 0) & (P[:, 2] < h[iy, ix])
    assert (occ == inside).all()


def test_heightfield_walls_stand_on_the_cell_edges(block):
    """Every intersection of a horizontal ray (along +x through a row, along +y through a column) is a wall where
    'below the column top' flips, at that cell edge."""
    import open3d.core as o3c

    h, cell, m = block
    ny, nx = h.shape
    x0, y0, back = -nx * cell / 2, -ny * cell / 2, 0.01
    rays, expected = [], []
    for z in (0.0005, 0.002, 0.0055, 0.0085, 0.0115):
        for axis, n in ((0, ny), (1, nx)):
            for k in range(n):
                line = h[k] if axis == 0 else h[:, k]
                solid = np.r_[False, line > z, False]
                expected.append(back + np.flatnonzero(solid[1:] != solid[:-1]) * cell)
                across = (k + 0.5) * cell
                rays.append([x0 - back, y0 + across, z, 1, 0, 0] if axis == 0 else [x0 + across, y0 - back, z, 0, 1, 0])
    ans = raycast_scene(m).list_intersections(o3c.Tensor(np.array(rays, np.float32)))
    splits, t = ans["ray_splits"].numpy(), ans["t_hit"].numpy()
    for k, e in enumerate(expected):
        got = np.sort(t[splits[k]:splits[k + 1]])
        assert len(got) == len(e) and np.allclose(got, e, rtol=0, atol=1e-6), (rays[k], got, e)


def test_heightfield_merges_equal_runs():
    m = prim.heightfield(np.full((3, 50), 0.01), 0.001)
    tops = m.normals[m.triangles[:, 0], 2] > 0.5
    assert tops.sum() == 2 * 3  # one quad (two triangles) per row
    assert m.vertices[:, 0].min() == pytest.approx(-0.025) and m.vertices[:, 1].max() == pytest.approx(0.0015)


def test_base_casting_mesh_matches_its_height_grid():
    b = hp.BRANDS[0]
    h, xs, ys = hp.base_heights_mm(b)
    assert h.shape == (len(ys), len(xs)) and h.max() == b.rim_mm
    m = hp.base_mesh(b)
    v = m.vertices[m.triangles]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
    assert vol * 1e9 == pytest.approx(h.sum() * hp.CELL_MM**2, rel=1e-9)


# ------------------------------------------------------------------------------------------------ determinism

def test_scene_depends_only_on_seed_and_index():
    cfg = HddConfig()
    alone = make_hdd_scene(3, 4, cfg)
    for i in range(3):
        make_hdd_scene(3, i, cfg)
    again = make_hdd_scene(3, 4, cfg)
    assert json.dumps(alone.ground_truth()) == json.dumps(again.ground_truth())
    assert [v.T_world_camera.tolist() for v in alone.views()] == [v.T_world_camera.tolist() for v in again.views()]
    assert len(alone.scene.bodies) == len(again.scene.bodies)
    for a, b in zip(alone.scene.bodies, again.scene.bodies):
        assert a.material == b.material and np.array_equal(a.T_world_body, b.T_world_body)
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert alone.scene.lights == again.scene.lights
    others = [make_hdd_scene(3, 5, cfg), make_hdd_scene(4, 4, cfg)]
    assert all(not np.array_equal(o.T_world_drive, alone.T_world_drive) for o in others)


def test_write_twice_is_byte_identical(lid_on, tmp_path):
    again = write_hdd_scene(tmp_path / "again", 5, 2, small(stages=("lid_on",), table_states=("tilted",)))
    ha, hb = tree_hashes(lid_on), tree_hashes(again)
    assert ha == hb and "top/rgb.png" in ha and "rgbd/depth.png" in ha
    other = write_hdd_scene(tmp_path / "other", 6, 2, small(stages=("lid_on",), table_states=("tilted",)))
    assert tree_hashes(other)["top/rgb.png"] != ha["top/rgb.png"]


def test_scene_folder_layout(lid_on):
    assert {p.name for p in lid_on.iterdir()} == {"top", "rgbd", "gt.json", "gaps.png"}
    assert {p.name for p in (lid_on / "top").iterdir()} == {"rgb.png", "camera.json", "meta.json", "depth_gt.png",
                                                           "instances.png", "classes.png"}
    assert {"rgb.png", "depth.png", "camera.json", "instances.png", "classes.png"} <= {
        p.name for p in (lid_on / "rgbd").iterdir()}
    top = load_frame(lid_on / "top", check_depth=False)
    rgbd = load_frame(lid_on / "rgbd")
    assert not top.has_depth and top.has_rgb and rgbd.has_depth and top.shape == rgbd.shape == (384, 512)
    gt = gt_of(lid_on)
    for name, f in (("top", top), ("rgbd", rgbd)):
        assert np.allclose(f.T_world_camera, gt["views"][name]["T_world_camera"], atol=1e-8)
    # The top camera looks straight down; the RGB-D camera at 45 degrees.
    assert top.T_world_camera[:3, 2] @ [0, 0, -1] > 0.999
    assert rgbd.T_world_camera[:3, 2] @ [0, 0, -1] == pytest.approx(np.cos(np.radians(45)), abs=0.03)
    # depth_gt.png is the top camera's exact z in 0.1 mm units: the drive lies 0.31 .. 0.36 m below it.
    d = read_u16(lid_on / "top" / "depth_gt.png").astype(float) * 1e-4
    cls = read_u16(lid_on / "top" / "classes.png")
    drive = (cls >= 1) & (cls <= classes.SCREW_CLASS)
    assert drive.sum() > 1000 and 0.3 < np.median(d[drive]) < 0.36


# --------------------------------------------------------------------------------------- gap ground truth

def grid_components(b: hp.Brand) -> list[float]:
    """Volumes (cm^3) of the casting's recesses straight from its height grid (8-connected, > 2 mm deep)."""
    h, _, _ = hp.base_heights_mm(b)
    lab, n = ndimage.label(h < b.rim_mm - 2.0, structure=np.ones((3, 3)))
    return sorted(float((b.rim_mm - h[lab == k]).sum() * hp.CELL_MM**2 / 1000) for k in range(1, n + 1))


@pytest.mark.parametrize("brand", hp.BRAND_NAMES)
def test_bay_gt_gaps_are_the_castings_recesses(brand):
    hs = make_hdd_scene(0, 0, HddConfig(stages=("bay",), brands=(brand,), misplaced_p=0.0))
    assert hs.stage == "bay" and [p.name for p in hs.parts] == ["base"]
    gaps, ignore, grid = hs.gaps()
    b = hs.brand
    assert hs.surface_mm == b.rim_mm
    # Every recess of the grid, and nothing else, with its exact volume.
    gt = sorted(g["volume_cm3"] for g in gaps + ignore)
    assert np.allclose(gt, grid_components(b), rtol=1e-4, atol=1e-5)
    assert all(g["volume_cm3"] >= GT_MIN_VOLUME_CM3 for g in gaps)
    assert all(g["volume_cm3"] < GT_MIN_VOLUME_CM3 for g in ignore)
    assert {int(v) for v in np.unique(grid)} == {0} | {g["id"] for g in gaps + ignore}
    # Each pocket: its analytic volume (area x depth), depth and centre.
    h, xs, ys = hp.base_heights_mm(b)
    X, Y = np.meshgrid(xs, ys)
    for kind, x, y, a, bb, depth in b.pockets:
        g = min(gaps + ignore, key=lambda g: np.hypot(g["center_drive_mm"][0] - x, g["center_drive_mm"][1] - y))
        cells = ((X - x) ** 2 + (Y - y) ** 2 < a * a) if kind == "circle" else (np.abs(X - x) < a / 2) & (
            np.abs(Y - y) < bb / 2)
        merged = g["volume_cm3"] - cells.sum() * hp.CELL_MM**2 * depth / 1000  # a lid-screw hole it touches
        alone = merged == pytest.approx(0, abs=1e-4)
        assert alone or merged == pytest.approx(0.022, abs=2e-3), (kind, x, y)
        nominal = (np.pi * a * a if kind == "circle" else a * bb) * depth / 1000
        assert g["volume_cm3"] == pytest.approx(nominal, rel=0.07)  # the 0.5 mm grid loses at most a cell row
        assert g["depth_max_mm"] == pytest.approx(depth, abs=0.01)
        assert np.hypot(g["center_drive_mm"][0] - x, g["center_drive_mm"][1] - y) < (0.3 if alone else 2.0)
    # The platter/actuator cavity: rim minus floor deep, the largest.
    big = max(gaps, key=lambda g: g["volume_cm3"])
    assert big["volume_cm3"] > 100 and big["depth_max_mm"] == pytest.approx(b.rim_mm - b.floor_mm, abs=0.01)
    assert big["area_mm2"] == pytest.approx(1000 * big["volume_cm3"] / (b.rim_mm - b.floor_mm), rel=0.15)


def test_gt_gap_cells_match_the_drive_height_map():
    hs = make_hdd_scene(0, 1, HddConfig(stages=("bay",), brands=("brand_a",), misplaced_p=0.0))
    h, (x0, y0) = hs.drive_height_map()
    gaps, ignore, grid = hs.gaps()
    assert grid.shape == h.shape == (round(hp.WIDTH_MM / GT_CELL_MM), round(hp.LENGTH_MM / GT_CELL_MM))
    for g in gaps + ignore:
        m = grid == g["id"]
        assert m.sum() * GT_CELL_MM**2 == pytest.approx(g["area_mm2"], abs=1e-3)
        assert (hs.surface_mm - h[m]).sum() * GT_CELL_MM**2 / 1000 == pytest.approx(g["volume_cm3"], abs=1e-5)


def test_world_fields_follow_T_world_drive():
    hs = make_hdd_scene(2, 0, HddConfig(stages=("bay",), table_states=("tilted",), misplaced_p=0.0))
    gt = hs.ground_truth()
    T = np.array(gt["T_world_drive"])
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-8)
    assert T[:3, 2] @ [0, 0, 1] == pytest.approx(np.cos(np.radians(45.0)), abs=1e-6)  # the tilted table
    for g in gt["gaps"]:
        c = transform_points(T, np.array([g["center_drive_mm"]]) / 1000)[0]
        assert np.allclose(c, g["center_world_m"], atol=1e-6)
        lo, hi = np.array(g["bounds_world_m"])
        assert np.all(lo <= c + 1e-6) and np.all(c <= hi + 1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_lid_on_has_no_gaps(seed):
    hs = make_hdd_scene(seed, 0, HddConfig(stages=("lid_on",), damaged_p=0.0))
    gaps, ignore, grid = hs.gaps()
    assert gaps == [] and ignore == [] and not grid.any()
    assert hs.surface_mm == pytest.approx(hs.brand.rim_mm + hp.LID_MM)


def test_lid_off_gt_counts_what_lies_in_the_cavity():
    """Parts standing in the cavity reduce the gap's volume; the pockets are unchanged."""
    bay = make_hdd_scene(0, 0, HddConfig(stages=("bay",), brands=("brand_c",), misplaced_p=0.0)).gaps()[0]
    off = make_hdd_scene(0, 0, HddConfig(stages=("lid_off",), brands=("brand_c",), damaged_p=0.0)).gaps()[0]
    vb, vo = sorted(g["volume_cm3"] for g in bay), sorted(g["volume_cm3"] for g in off)
    assert len(vb) == len(vo) and np.allclose(vb[:-1], vo[:-1], rtol=1e-4)
    assert 0.3 * vb[-1] < vo[-1] < 0.9 * vb[-1]


# --------------------------------------------------------------------------------------- labels and screws

def check_labels(scene: Path) -> None:
    gt = gt_of(scene)
    inst_class = {i["id"]: classes.CLASS_ID[i["class"]] for i in gt["instances"]}
    assert set(gt["classes"]) == {str(k) for k in classes.CLASSES}
    for view in ("top", "rgbd"):
        cls, inst = read_u16(scene / view / "classes.png"), read_u16(scene / view / "instances.png")
        assert set(np.unique(cls).tolist()) <= set(classes.CLASSES)
        ids = set(np.unique(inst).tolist()) - {0}
        assert ids <= set(inst_class)
        for i in ids:  # each instance's pixels carry its class
            assert set(np.unique(cls[inst == i]).tolist()) == {inst_class[i]}
        assert not cls[inst == 0].any()
        seen = {k: v for k, v in gt["views"][view]["visible_px"].items()}
        assert seen == {str(i): int((inst == i).sum()) for i in ids}


def test_label_images_use_the_taxonomy(lid_on, lid_off):
    check_labels(lid_on)
    check_labels(lid_off)
    cls = read_u16(lid_off / "top" / "classes.png")
    assert {classes.CLASS_ID[n] for n in ("base", "platter", "clamp", "head_stack", "screw", "table")} <= set(
        np.unique(cls).tolist())


@pytest.mark.parametrize("which", ["lid_on", "lid_off"])
def test_screw_centres_project_onto_their_instance(which, request):
    scene = request.getfixturevalue(which)
    gt = gt_of(scene)
    top = load_frame(scene / "top", check_depth=False)
    inst = read_u16(scene / "top" / "instances.png")
    K = top.intrinsics
    screws = gt["screws"]
    assert {s["id"] for s in screws} == {i["id"] for i in gt["instances"] if i["class"] == "screw"}
    visible = gt["views"]["top"]["visible_px"]
    shown = [s for s in screws if visible.get(str(s["id"]), 0) > 0]
    assert len(shown) >= (4 if which == "lid_on" else 1)
    hits = 0
    for s in shown:
        pc = transform_points(np.linalg.inv(top.T_world_camera), np.array([s["center_world_m"]]))[0]
        u, v = round(K.fx * pc[0] / pc[2] + K.cx), round(K.fy * pc[1] / pc[2] + K.cy)
        assert 0 <= u < K.width and 0 <= v < K.height
        hits += inst[v, u] == s["id"]
        assert 3.0 <= s["head_diameter_mm"] <= 6.0
    assert hits >= 0.9 * len(shown)
    if which == "lid_on":  # the lid screws (some may be out) sit on the lid: nothing hides them
        assert len(shown) == len(screws) <= len(hp.BRANDS[hp.BRAND_NAMES.index(gt["brand"])].lid_screws) + 2


def test_every_gt_screw_is_visible_from_the_top(lid_off):
    gt = gt_of(lid_off)
    visible = gt["views"]["top"]["visible_px"]
    assert all(visible.get(str(s["id"]), 0) > 0 for s in gt["screws"])


# ------------------------------------------------------------------------------------------------ taxonomy

def test_taxonomy_is_complete_and_every_class_is_built():
    assert sorted(classes.PART_CLASSES) == list(range(1, 13)) and len(set(classes.PART_CLASSES.values())) == 12
    assert (classes.SCREW_CLASS, classes.TABLE_CLASS) == (13, 14)
    assert classes.CLASSES == {0: "background", **classes.PART_CLASSES, 13: "screw", 14: "table"}
    assert all(classes.CLASS_ID[v] == k for k, v in classes.CLASSES.items())
    assert len(hp.BRANDS) == 7 and len(set(hp.BRAND_NAMES)) == 7
    built: set[int] = set()
    for stage in hp.STAGES:
        hs = make_hdd_scene(0, 0, HddConfig(stages=(stage,), damaged_p=0.0, misplaced_p=0.0))
        built |= {p.class_id for p in hs.parts}
        assert hs.ground_truth()["stage"] == stage
    assert built == set(range(1, 14))  # all 12 part classes, and screws


def test_stages_remove_parts_in_order():
    names = []
    for stage in hp.STAGES[2:]:
        hs = make_hdd_scene(0, 0, HddConfig(stages=(stage,), brands=("brand_a",), damaged_p=0.0, misplaced_p=0.0))
        names.append({p.name for p in hs.parts} - {"screw"})
    assert all(a >= b for a, b in zip(names, names[1:])) and names[-1] == {"base"}


def test_misplaced_and_damaged_parts_are_flagged():
    cfg = HddConfig(stages=("no_platters",), damaged_p=0.0, misplaced_p=1.0)
    gt = make_hdd_scene(0, 0, cfg).ground_truth()
    assert sum(i["misplaced"] for i in gt["instances"][1:]) == 1
    bent = make_hdd_scene(0, 0, HddConfig(stages=("lid_on",), damaged_p=1.0))
    assert bent.damaged == "bent_lid" and not [p for p in bent.parts if p.name == "screw"]


@pytest.mark.parametrize("kw", [{"stages": ("lid",)}, {"brands": ("brand_z",)}, {"table_states": ("wobbly",)},
                                {"stages": ()}])
def test_unknown_config_values(kw):
    with pytest.raises(UsageError, match="unknown"):
        HddConfig(**kw)
