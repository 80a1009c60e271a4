"""Tube-rack scenes: determinism, ground truth against exact geometry and projection, label images, rack model."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.core.frame import load_frame
from cellsight.core.rack import RackModel
from cellsight.sim.scenes.tube_types import TUBE_TYPES
from cellsight.sim.scenes.tuberack import (
    CLASS_ID,
    TubeRackConfig,
    make_tuberack_scene,
    write_tuberack_scan,
)

RACK = RackModel.standard()
IDEAL = TubeRackConfig(sensor="ideal", tubes=(6, 8), types=(1, 3))
FULL = TubeRackConfig(sensor="ideal", tubes=(40, 50), types=(2, 4))


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def read_u16(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint16 and img.ndim == 2, path
    return img


@pytest.fixture(scope="module")
def local_scan(tmp_path_factory) -> Path:
    """Ideal-sensor scan with a local view above every tube."""
    return write_tuberack_scan(tmp_path_factory.mktemp("local") / "scan", 11, 1, IDEAL, local_views=True)


@pytest.fixture(scope="module")
def full_scans(tmp_path_factory) -> list[Path]:
    """Three nearly full racks (global view only), ideal sensor."""
    root = tmp_path_factory.mktemp("full")
    return [write_tuberack_scan(root / f"s{i}", 20 + i, i, FULL) for i in range(3)]


def gt_of(scan: Path) -> dict:
    return json.loads((scan / "gt.json").read_text())


def occupied(gt: dict) -> list[tuple[int, int]]:
    return [(r, c) for r in range(gt["rows"]) for c in range(gt["cols"]) if gt["occupancy"][r][c]]


# ---------------------------------------------------------------------------------------------------- determinism

def test_scene_depends_only_on_seed_and_index():
    alone = make_tuberack_scene(3, 2, IDEAL)
    for i in (0, 1):
        make_tuberack_scene(3, i, IDEAL)
    after = make_tuberack_scene(3, 2, IDEAL)
    assert json.dumps(alone.ground_truth()) == json.dumps(after.ground_truth())
    assert np.array_equal(alone.global_view().T_world_camera, after.global_view().T_world_camera)
    r, c = alone.tubes[0].row, alone.tubes[0].col
    assert np.array_equal(alone.local_view(r, c).T_world_camera, after.local_view(r, c).T_world_camera)
    assert len(alone.scene.bodies) == len(after.scene.bodies)
    for a, b in zip(alone.scene.bodies, after.scene.bodies):
        assert a.material == b.material and np.array_equal(a.T_world_body, b.T_world_body)
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert alone.scene.lights == after.scene.lights
    for other in (make_tuberack_scene(3, 1, IDEAL), make_tuberack_scene(4, 2, IDEAL)):
        assert json.dumps(other.ground_truth()) != json.dumps(alone.ground_truth())


def test_write_twice_is_byte_identical(tmp_path):
    cfg = TubeRackConfig(tubes=(3, 4), types=(1, 2))  # d405 and the noisy camera model: every random stream
    a = write_tuberack_scan(tmp_path / "a", 7, 3, cfg, local_views=True)
    b = write_tuberack_scan(tmp_path / "b", 7, 3, cfg, local_views=True)
    ha, hb = tree_hashes(a), tree_hashes(b)
    assert len(ha) == 2 + 6 * (1 + len(occupied(gt_of(a))))  # rack.yaml, gt.json, 6 files per view
    assert ha == hb
    # Local views do not change the global view.
    c = write_tuberack_scan(tmp_path / "c", 7, 3, cfg, local_views=False)
    hc = tree_hashes(c)
    assert {k: v for k, v in ha.items() if k.startswith("global/")} == {k: v for k, v in hc.items()
                                                                         if k.startswith("global/")}
    assert gt_of(a)["views"]["global"] == gt_of(c)["views"]["global"]
    # Different seeds really differ.
    d = write_tuberack_scan(tmp_path / "d", 8, 3, cfg)
    assert tree_hashes(d)["global/rgb.png"] != hc["global/rgb.png"]


# ---------------------------------------------------------------------------------------------------- counts, keys

@pytest.mark.parametrize("tubes, types", [((3, 5), (1, 2)), ((0, 2), (1, 4)), ((50, 50), (4, 4))])
def test_tube_count_and_types_within_range(tubes, types):
    cfg = TubeRackConfig(sensor="ideal", tubes=tubes, types=types)
    counts = []
    for i in range(25):
        trs = make_tuberack_scene(1, i, cfg)
        gt = trs.ground_truth()
        n = sum(map(sum, gt["occupancy"]))
        counts.append(n)
        assert tubes[0] <= n <= tubes[1] and n == len(trs.tubes)
        present = {t for row in gt["types"] for t in row if t is not None}
        assert present == set(gt["types_present"]) == set(gt["type_catalogue"])
        assert len(present) <= types[1] and (len(present) >= 1 or n == 0)
        assert all(t in TUBE_TYPES for t in present)
        ids = [x for row in gt["cap_instance_id"] for x in row if x is not None]
        ids += [x for row in gt["tube_instance_id"] for x in row if x is not None]
        assert len(set(ids)) == 2 * n and min(ids, default=3) >= 3
    assert len(set(counts)) > 1 or tubes[0] == tubes[1]


def test_types_present_reach_the_minimum():
    cfg = TubeRackConfig(sensor="ideal", tubes=(3, 5), types=(2, 2))
    assert all(len(make_tuberack_scene(0, i, cfg).ground_truth()["types_present"]) == 2 for i in range(20))


def test_type_names_restrict_the_catalogue():
    names = ("serum_red_13x100", "serum_red_16x100")
    cfg = TubeRackConfig(sensor="ideal", tubes=(20, 30), types=(1, 2), type_names=names)
    for i in range(5):
        assert set(make_tuberack_scene(2, i, cfg).ground_truth()["types_present"]) <= set(names)


def test_gt_json_layout(local_scan):
    gt = gt_of(local_scan)
    for key in ("occupancy", "types", "cap_center_world_m", "tube_axis_world_m", "tube_tilt_deg", "T_world_rack",
                "views", "tube_bottom_world_m", "cap_instance_id", "instances", "classes"):
        assert key in gt, key
    assert gt["format"] == "cellsight-tuberack-gt/1" and (gt["seed"], gt["scene_index"]) == (11, 1)
    assert (gt["rows"], gt["cols"]) == RACK.shape and np.array(gt["occupancy"]).shape == RACK.shape
    occ = occupied(gt)
    assert IDEAL.tubes[0] <= len(occ) <= IDEAL.tubes[1]
    assert set(gt["views"]) == {"global"} | {f"local/r{r}_c{c}" for r, c in occ}
    for name, v in gt["views"].items():
        assert set(v) >= {"T_world_camera", "cap_center_px", "cap_visible"}
        assert (local_scan / name / "camera.json").is_file()
    for r in range(gt["rows"]):
        for c in range(gt["cols"]):
            filled = [gt[k][r][c] is not None for k in ("types", "cap_center_world_m", "tube_axis_world_m",
                                                         "tube_tilt_deg", "cap_instance_id")]
            assert filled == [bool(gt["occupancy"][r][c])] * 5
            assert (gt["views"]["global"]["cap_center_px"][r][c] is not None) == bool(gt["occupancy"][r][c])
    assert RackModel.from_yaml(local_scan / "rack.yaml") == RACK
    T = np.array(gt["T_world_rack"])
    yaw = math.degrees(math.atan2(T[1, 0], T[0, 0]))
    assert abs(yaw) <= 4 + 1e-6 and np.abs(T[:2, 3]).max() <= 0.010 + 1e-9 and T[2, 3] == 0
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-8) and np.allclose(T[2, :3], [0, 0, 1])


# ---------------------------------------------------------------------------------------------------- projection

def project(K: dict, T_world_camera: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    p = np.linalg.inv(T_world_camera) @ np.append(p_world, 1.0)
    assert p[2] > 0
    return np.array([K["fx"] * p[0] / p[2] + K["cx"], K["fy"] * p[1] / p[2] + K["cy"]])


def check_view_projection(scan: Path, gt: dict, name: str, slots: list[tuple[int, int]]) -> list[bool]:
    cam = json.loads((scan / name / "camera.json").read_text())
    v = gt["views"][name]
    T = np.array(cam["T_world_camera"])
    assert np.allclose(T, v["T_world_camera"], atol=1e-8)
    inst = read_u16(scan / name / "instances.png")
    hits = []
    for r, c in slots:
        uv = project(cam, T, np.array(gt["cap_center_world_m"][r][c]))
        assert np.allclose(uv, v["cap_center_px"][r][c], atol=2e-3)
        iu, iv = (int(round(x)) for x in v["cap_center_px"][r][c])
        inside = 0 <= iu < cam["width"] and 0 <= iv < cam["height"]
        hit = bool(inside and inst[iv, iu] == gt["cap_instance_id"][r][c])
        assert v["cap_visible"][r][c] == hit
        hits.append(hit)
    return hits


def test_global_view_cap_centres_land_on_their_caps(full_scans):
    hits = []
    for scan in full_scans:
        gt = gt_of(scan)
        hits += check_view_projection(scan, gt, "global", occupied(gt))
    assert len(hits) >= 120
    assert np.mean(hits) >= 0.97


def test_local_view_target_cap_centre_lands_on_its_cap(local_scan):
    gt = gt_of(local_scan)
    K = json.loads((local_scan / "global" / "camera.json").read_text())
    assert check_view_projection(local_scan, gt, "global", occupied(gt))
    for r, c in occupied(gt):
        name = f"local/r{r}_c{c}"
        assert check_view_projection(local_scan, gt, name, [(r, c)]) == [True]
        T = np.array(gt["views"][name]["T_world_camera"])
        # Camera 0.21 m above the nominal slot centre (rack at the origin), within 2 mm and 2 deg per axis.
        assert np.abs(T[:2, 3] - RACK.slot_xy(r, c)).max() <= 0.002 + 1e-9 and T[2, 3] == pytest.approx(0.21)
        assert math.degrees(math.acos(-T[2, 2])) <= 2 * math.sqrt(2) + 1e-6
    T = np.array(gt["views"]["global"]["T_world_camera"])
    assert np.abs(T[:2, 3]).max() <= 0.002 + 1e-9 and T[2, 3] == pytest.approx(0.32)
    # Each view draws its own positioning error (its own random stream).
    errs = [np.array(gt["views"][f"local/r{r}_c{c}"]["T_world_camera"])[:2, 3] - RACK.slot_xy(r, c)
            for r, c in occupied(gt)] + [T[:2, 3]]
    assert len({tuple(np.round(e, 9)) for e in errs}) == len(errs)
    assert (K["width"], K["height"]) == (640, 480)


# ---------------------------------------------------------------------------------------------------- physics

def many_scenes(n: int = 8):
    cfg = TubeRackConfig(sensor="ideal", tubes=(50, 50), types=(4, 4), lean_probability=0.6)
    return [make_tuberack_scene(5, i, cfg) for i in range(n)]


@pytest.fixture(scope="module")
def scenes():
    return many_scenes()


def test_tilts_within_slot_limit_and_consistent_with_axes(scenes):
    at_max = 0
    for trs in scenes:
        gt = trs.ground_truth()
        R = trs.T_world_rack[:3, :3]
        for t in trs.tubes:
            tmax = trs.rack.max_tilt_deg(t.type.diameter_mm)
            assert t.tilt_deg <= tmax + 1e-6
            at_max += t.tilt_deg >= tmax - 1e-9
            a = t.axis_rack
            assert np.linalg.norm(a) == pytest.approx(1) and math.degrees(math.acos(a[2])) == pytest.approx(
                t.tilt_deg, abs=1e-7)
            assert gt["tube_tilt_deg"][t.row][t.col] <= tmax + 5e-5 + 1e-9
            assert np.allclose(gt["tube_axis_world_m"][t.row][t.col], R @ a, atol=1e-6)
            bottom = np.array(gt["tube_bottom_world_m"][t.row][t.col])
            cap = np.array(gt["cap_center_world_m"][t.row][t.col])
            axis = np.array(gt["tube_axis_world_m"][t.row][t.col])
            assert np.allclose(cap, bottom + axis * t.type.cap_top_mm / 1000, atol=1e-6)
            assert gt["cap_diameter_mm"][t.row][t.col] == t.type.cap_diameter_mm
    assert at_max > 20  # leaning tubes exist and rest at the limit


def test_tubes_fit_their_slots(scenes):
    rack = scenes[0].rack
    R_slot, base, top = rack.slot_diameter_mm / 2000, rack.base_height_mm / 1000, rack.top_height_mm / 1000
    theta = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    for trs in scenes:
        for t in trs.tubes:
            T = t.T_rack_tube
            a, b = T[:3, 2], T[:3, 3]
            s = rack.slot_xy(t.row, t.col)
            r = t.type.diameter_mm / 2000
            tilt = math.radians(t.tilt_deg)
            half = r / math.cos(tilt)
            # The model's cross-sections: ellipses of half-width r / cos(tilt) along the lean, centred on the axis
            # position at the floor (the bottom centre) and where the axis crosses the top plate.
            lean = a[:2] / np.linalg.norm(a[:2]) if tilt > 0 else np.array([1.0, 0.0])
            perp = np.array([-lean[1], lean[0]])
            c_top = b + a * (top - b[2]) / a[2]
            for c in (b, c_top):
                off = c[:2] - s
                assert abs(off @ perp) < 1e-9
                assert abs(off @ lean) + half <= R_slot + 1e-6
            # The exact surface: the bottom rim and the cylinder's section at the top plate stay inside the hole,
            # and the tube rests on the floor without going through it.
            rim = b + r * (np.cos(theta)[:, None] * T[:3, 0] + np.sin(theta)[:, None] * T[:3, 1])
            assert b[2] - r * math.hypot(T[2, 0], T[2, 1]) == pytest.approx(base, abs=1e-12)  # lowest rim point
            assert rim[:, 2].min() >= base - 1e-12 and rim[:, 2].max() < top
            at_top = rim + a * ((top - rim[:, 2]) / a[2])[:, None]
            for pts in (rim, at_top):
                assert np.linalg.norm(pts[:, :2] - s, axis=1).max() <= R_slot + 1e-6


def test_caps_do_not_overlap(scenes):
    for trs in scenes:
        gt = trs.ground_truth()
        xy = np.array([gt["cap_center_world_m"][t.row][t.col][:2] for t in trs.tubes])
        rad = np.array([t.type.cap_diameter_mm / 2000 for t in trs.tubes])
        d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
        need = rad[:, None] + rad[None]
        np.fill_diagonal(d, np.inf)
        assert (d >= need).all()


# ---------------------------------------------------------------------------------------------------- depth and labels

def world_points(scan: Path, view: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World hit points from depth.png, plus the world ray directions (camera z = 1), the origin and K."""
    f = load_frame(scan / view)
    K = f.intrinsics
    u, v = np.meshgrid(np.arange(K.width, dtype=float), np.arange(K.height, dtype=float))
    d_c = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    T = f.T_world_camera
    d_w = d_c @ T[:3, :3].T
    return T[:3, 3] + d_w * f.depth_m[..., None].astype(float), d_w, T[:3, 3], f.depth_m


@pytest.mark.parametrize("which", ["full", "local"])
def test_rack_top_plate_and_table_depth(which, full_scans, local_scan):
    scan = full_scans[0] if which == "full" else local_scan
    gt = gt_of(scan)
    views = ["global"] + ([f"local/r{r}_c{c}" for r, c in occupied(gt)[:2]] if which == "local" else [])
    Twr = np.array(gt["T_world_rack"])
    top = RACK.top_height_mm / 1000
    centres = RACK.slot_xy(*np.meshgrid(np.arange(RACK.rows), np.arange(RACK.cols), indexing="ij")).reshape(-1, 2)
    X, Y = RACK.size_mm[0] / 2000 - 0.005, RACK.size_mm[1] / 2000 - 0.005  # 2 mm rim wall + 3 mm margin
    for view in views:
        p, d_w, o, depth = world_points(scan, view)
        cls = read_u16(scan / view / "classes.png")
        # Where would each ray meet the plane of the top plate, and is that solid plate (not a hole, not the rim)?
        t_plane = (top - o[2]) / d_w[..., 2]
        q = o + d_w * t_plane[..., None]
        q_rack = (q - Twr[:3, 3]) @ Twr[:3, :3]
        solid = (np.abs(q_rack[..., 0]) < X) & (np.abs(q_rack[..., 1]) < Y)
        dist = np.linalg.norm(q_rack[..., None, :2] - centres, axis=-1).min(-1)
        solid &= dist > RACK.slot_diameter_mm / 2000 + 0.0005
        sel = solid & (cls == CLASS_ID["rack"])
        assert sel.sum() > 2000 and sel.sum() > 0.3 * solid.sum()  # caps hide the rest
        assert np.abs(depth[sel] - t_plane[sel]).max() < 2e-4
        assert np.abs(p[sel][:, 2] - top).max() < 2e-4
        # The brief's criterion as well: rack pixels on the top-plate surface read top_height.
        near = (cls == CLASS_ID["rack"]) & (np.abs(p[..., 2] - top) < 0.001) & solid
        assert np.abs(p[near][:, 2] - top).max() < 2e-4
        table = cls == CLASS_ID["table"]
        assert table.sum() > 1000 and np.abs(p[table][:, 2]).max() < 2e-4


def test_label_images_match_gt_instances(local_scan, full_scans):
    for scan in [local_scan, *full_scans]:
        gt = gt_of(scan)
        cls_id = {v: int(k) for k, v in gt["classes"].items()}
        inst_cls = {i["id"]: cls_id[i["class"]] for i in gt["instances"]}
        assert inst_cls[1] == CLASS_ID["table"] and inst_cls[2] == CLASS_ID["rack"]
        for r, c in occupied(gt):
            assert inst_cls[gt["cap_instance_id"][r][c]] == CLASS_ID["cap"]
            assert inst_cls[gt["tube_instance_id"][r][c]] == CLASS_ID["tube"]
        for view in gt["views"]:
            inst, cls = read_u16(scan / view / "instances.png"), read_u16(scan / view / "classes.png")
            ids = set(np.unique(inst).tolist())
            assert ids <= set(inst_cls) | {0}
            for i in ids - {0}:
                assert (cls[inst == i] == inst_cls[i]).all()
            assert ((inst == 0) == (cls == 0)).all()
            if view == "global":
                assert {1, 2} <= ids
                assert {gt["cap_instance_id"][r][c] for r, c in occupied(gt)} <= ids


# ---------------------------------------------------------------------------------------------------- rack model

@pytest.mark.parametrize("d", [6.0, 12.0, 13.0, 16.0, 16.9])
def test_max_tilt_solves_the_contact_equation(d):
    t = math.radians(RACK.max_tilt_deg(d))
    H, D = RACK.top_height_mm - RACK.base_height_mm, RACK.slot_diameter_mm
    assert t > 0 and H * math.tan(t) + d / math.cos(t) == pytest.approx(D, abs=1e-6)


def test_max_tilt_zero_when_the_tube_does_not_fit_loosely():
    assert RACK.max_tilt_deg(RACK.slot_diameter_mm) == 0.0
    assert RACK.max_tilt_deg(RACK.slot_diameter_mm + 1) == 0.0
    tilts = [RACK.max_tilt_deg(d) for d in (8, 10, 12, 14, 16)]
    assert all(a > b for a, b in zip(tilts, tilts[1:]))


def test_slot_xy_convention():
    px, py = (p / 1000 for p in RACK.pitch_mm)
    xy = RACK.slot_xy(*np.meshgrid(np.arange(RACK.rows), np.arange(RACK.cols), indexing="ij"))
    assert xy.shape == (RACK.rows, RACK.cols, 2)
    assert np.allclose(xy.reshape(-1, 2).mean(0), 0, atol=1e-12)  # centred on the rack frame's origin
    assert np.allclose(np.diff(xy[..., 0], axis=1), px) and np.allclose(np.diff(xy[..., 0], axis=0), 0)
    assert np.allclose(np.diff(xy[..., 1], axis=0), -py) and np.allclose(np.diff(xy[..., 1], axis=1), 0)
    assert xy[0, 0, 0] < 0 and xy[0, 0, 1] > 0  # row 0 at +y, col 0 at -x
    assert np.allclose(RACK.slot_xy(0, 0), [-(RACK.cols - 1) / 2 * px, (RACK.rows - 1) / 2 * py])
    centres = RACK.slot_centers()
    assert np.allclose(centres[..., :2], xy) and np.allclose(centres[..., 2], RACK.top_height_mm / 1000)


def test_ground_truth_is_only_in_gt_json(local_scan):
    """A view's meta.json is what a real capture would carry; the per-view truth is in gt.json alone."""
    import json

    for meta in sorted(local_scan.glob("**/meta.json")):
        keys = set(json.loads(meta.read_text()))
        assert not keys & {"cap_center_px", "cap_visible", "T_world_camera"}, meta


@pytest.mark.parametrize("name", ["rack_2x4", "rack_4x6", "rack_8x12"])
def test_shipped_racks_of_other_grids(name):
    """The default 10..50 tubes are capped at the rack's slots (a 2 x 4 rack holds at most 8); ground truth has the
    rack's grid and every tube stands in a slot of it."""
    rack = RackModel.standard(name)
    trs = make_tuberack_scene(5, 0, TubeRackConfig(), rack)
    n = rack.rows * rack.cols
    assert min(10, n) <= len(trs.tubes) <= n
    gt = trs.ground_truth()
    assert (gt["rows"], gt["cols"]) == rack.shape and np.array(gt["occupancy"]).shape == rack.shape
    assert np.array(gt["occupancy"]).sum() == len(trs.tubes)
    for t in trs.tubes:  # the tube's bottom lies inside its own slot's well
        assert np.linalg.norm(t.T_rack_tube[:2, 3] - rack.slot_xy(t.row, t.col)) < rack.slot_diameter_mm / 2000
