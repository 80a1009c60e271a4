"""``cellsight sim hdd``, ``disassembly gaps`` / ``analyze`` and ``bench disassembly-gaps``: output layout, round
trips, reproducibility, exit codes and one-line errors."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.bench.disassembly_gaps import match_gaps
from cellsight.cells.disassembly.gaps import detect_gaps
from cellsight.cli.main import main
from cellsight.core.frame import load_frame
from cellsight.core.rle import decode_mask
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

SEED = 2026  # the benchmark's default seed: the scenes rendered by `sim hdd` are the ones the bench reads


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def error_lines(out: str, err: str) -> list[str]:
    return [ln for ln in (out + err).splitlines() if ln.startswith("error:")]


def hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory) -> tuple[Path, Path]:
    """`sim hdd --n 2` (defaults, D405) into a benchmark folder's scenes/, and scene 1 alone via --start 1."""
    root = tmp_path_factory.mktemp("sim_hdd")
    both, alone = root / "bench" / "scenes", root / "alone"
    assert main(["sim", "hdd", "--n", "2", "--seed", str(SEED), "--out", str(both)]) == 0
    assert main(["sim", "hdd", "--n", "1", "--start", "1", "--seed", str(SEED), "--out", str(alone)]) == 0
    return both, alone


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A small ideal-sensor drive: the bare casting on the tilted table (three GT gaps)."""
    cfg = HddConfig(image_size=(512, 384), sensor="ideal", stages=("bay",), brands=("brand_a",),
                    table_states=("tilted",), damaged_p=0.0, misplaced_p=0.0)
    return write_hdd_scene(tmp_path_factory.mktemp("cli_hdd") / "scene", 1, 0, cfg)


# ----------------------------------------------------------------------------------------------------- sim hdd

def test_sim_hdd_writes_the_folder_layout(sim_runs):
    both, _ = sim_runs
    assert sorted(p.name for p in both.iterdir()) == ["scene_00000", "scene_00001"]
    for s in both.iterdir():
        assert {p.name for p in s.iterdir()} == {"top", "rgbd", "gt.json", "gaps.png"}
        assert {"rgb.png", "camera.json", "depth_gt.png", "instances.png", "classes.png"} <= {
            p.name for p in (s / "top").iterdir()}
        assert "depth.png" not in {p.name for p in (s / "top").iterdir()}
        assert {"rgb.png", "depth.png", "camera.json", "instances.png", "classes.png"} <= {
            p.name for p in (s / "rgbd").iterdir()}
        gt = json.loads((s / "gt.json").read_text())
        assert gt["format"] == "cellsight-hdd-gt/1"
        assert (gt["seed"], gt["scene_index"]) == (SEED, int(s.name[-5:]))
        assert set(gt["views"]) == {"top", "rgbd"}
        grid = cv2.imread(str(s / "gaps.png"), cv2.IMREAD_UNCHANGED)
        assert grid.dtype == np.uint16 and grid.shape == (406, 588)
        assert {int(v) for v in np.unique(grid)} == {0} | {g["id"] for g in gt["gaps"] + gt["ignore_gaps"]}
        f = load_frame(s / "rgbd")
        assert f.shape == (768, 1024) and f.meta["sensor"] == "d405"


def test_sim_hdd_scene_i_does_not_depend_on_the_run(sim_runs):
    both, alone = sim_runs
    assert [p.name for p in alone.iterdir()] == ["scene_00001"]
    h1, h2 = hashes(both / "scene_00001"), hashes(alone / "scene_00001")
    assert h1 == h2 and "rgbd/rgb.png" in h1
    assert hashes(both / "scene_00000")["rgbd/rgb.png"] != h1["rgbd/rgb.png"]


def test_sim_hdd_options(tmp_path, capsys):
    out = tmp_path / "o"
    rc, o, e = run(capsys, ["sim", "hdd", "--out", str(out), "--seed", "3", "--stages", "bay", "--brands", "brand_c",
                            "--table", "tilted", "--sensor", "ideal"])
    assert rc == 0, o + e
    assert "wrote 1 drive scene(s)" in " ".join(o.split())
    gt = json.loads((out / "scene_00000" / "gt.json").read_text())
    assert (gt["stage"], gt["brand"], gt["table_state"]) == ("bay", "brand_c", "tilted")
    assert load_frame(out / "scene_00000" / "rgbd").meta["sensor"] == "ideal"


@pytest.mark.parametrize("argv, word", [(["--stages", "lid,bay"], "lid"), (["--brands", "acme"], "acme"),
                                        (["--table", "sideways"], "sideways"), (["--sensor", "kinect9"], "kinect9")])
def test_sim_hdd_bad_options_exit_2(tmp_path, capsys, argv, word):
    rc, out, err = run(capsys, ["sim", "hdd", "--out", str(tmp_path / "o"), *argv])
    lines = error_lines(out, err)
    assert rc == 2 and len(lines) == 1 and word in lines[0], out + err
    assert not (tmp_path / "o" / "scene_00000").exists()


def test_sim_hdd_n_zero_is_a_usage_error(tmp_path, capsys):
    rc, out, err = run(capsys, ["sim", "hdd", "--n", "0", "--out", str(tmp_path / "o")])
    assert rc == 2 and "--n" in out + err


# ------------------------------------------------------------------------------------------- disassembly gaps

def gaps_cli(capsys, source: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    return run(capsys, ["disassembly", "gaps", str(source), "--out", str(out), *extra])


def test_gaps_json_contract_and_accuracy(scene, tmp_path, capsys):
    out = tmp_path / "gaps.json"
    rc, o, e = gaps_cli(capsys, scene / "rgbd", out)
    assert rc == 0, o + e
    doc = json.loads(out.read_text())
    assert doc["status"] == "ok" and doc["gaps"] and "surface_height_m" in doc and "total" in doc["timing_ms"]
    assert f"{len(doc['gaps'])} gap(s)" in o and "wrote" in o
    frame = load_frame(scene / "rgbd")
    lib = detect_gaps(frame)
    assert [g["volume_cm3"] for g in doc["gaps"]] == [round(g.volume_cm3, 4) for g in lib.gaps]
    n, off = np.array(doc["support_plane"]["normal_camera"]), doc["support_plane"]["offset_m"]
    assert np.isclose(np.linalg.norm(n), 1, atol=1e-5) and np.allclose(n, lib.plane_normal, atol=1e-6)
    assert abs(off - lib.plane_d) < 1e-6
    import cv2

    from cellsight.core.classes import TABLE_CLASS

    table = cv2.imread(str(scene / "rgbd" / "classes.png"), cv2.IMREAD_UNCHANGED) == TABLE_CLASS
    P = frame.xyz()[table & frame.valid_depth()]
    assert np.median(np.abs(P @ n + off)) < 0.002  # the support plane is the table the drive lies on
    for g in doc["gaps"]:
        assert len(g["center_camera_m"]) == 3 and np.array(g["bounds_camera_m"]).shape == (2, 3)
        (lo, hi), c = np.array(g["bounds_camera_m"]), np.array(g["center_camera_m"])
        assert np.all(lo <= c + 1e-6) and np.all(c <= hi + 1e-6)
        assert g["volume_cm3"] > 0 and {"center_world_m", "bounds_world_m"} <= set(g)
    # World centres -> drive frame: every GT gap found, the big cavity's volume within 5 %.
    gt = json.loads((scene / "gt.json").read_text())
    T_drive_world = np.linalg.inv(np.array(gt["T_world_drive"]))
    c = np.array([g["center_world_m"] for g in doc["gaps"]])
    det = (c @ T_drive_world[:3, :3].T + T_drive_world[:3, 3]) * 1000
    matches, fp, missed = match_gaps(det, gt["gaps"], gt["ignore_gaps"])
    assert not missed and not fp
    big = int(np.argmax([g["volume_cm3"] for g in gt["gaps"]]))
    i = next(i for i, j in matches if j == big)
    assert doc["gaps"][i]["volume_cm3"] == pytest.approx(gt["gaps"][big]["volume_cm3"], rel=0.05)


def test_gaps_overlay(scene, tmp_path, capsys):
    out = tmp_path / "r" / "gaps.json"
    rc, o, e = gaps_cli(capsys, scene / "rgbd", out, "--overlay")
    assert rc == 0, o + e
    img = cv2.imread(str(tmp_path / "r" / "gaps_overlay.png"), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (384, 512, 3)
    rgb = cv2.imread(str(scene / "rgbd" / "rgb.png"), cv2.IMREAD_COLOR)
    assert (np.abs(img.astype(int) - rgb).sum(2) > 30).mean() > 0.01  # the gaps are drawn on the image
    custom = tmp_path / "elsewhere" / "o.png"
    rc, o, e = gaps_cli(capsys, scene / "rgbd", tmp_path / "g2.json", "--overlay-path", str(custom))
    assert rc == 0 and cv2.imread(str(custom)).shape == (384, 512, 3), o + e


def test_gaps_from_a_point_cloud(scene, tmp_path, capsys):
    import open3d as o3d

    f = load_frame(scene / "rgbd")
    ply = tmp_path / "cloud.ply"
    o3d.io.write_point_cloud(str(ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(f.xyz()[f.valid_depth()])))
    out = tmp_path / "gaps.json"
    rc, o, e = gaps_cli(capsys, ply, out)
    assert rc == 0, o + e
    doc = json.loads(out.read_text())
    assert doc["status"] == "ok" and len(doc["gaps"]) >= 2
    assert all("center_world_m" not in g for g in doc["gaps"])  # a bare cloud has no pose
    rc, o, e = gaps_cli(capsys, ply, out, "--overlay")
    lines = error_lines(o, e)
    assert rc == 3 and len(lines) == 1 and "overlay" in lines[0], o + e


def test_gaps_paper_variant_and_hdbscan_run(scene, tmp_path, capsys):
    out = tmp_path / "gaps.json"
    rc, o, e = gaps_cli(capsys, scene / "rgbd", out, "--clusterer", "hdbscan", "--threshold", "otsu",
                        "--volume", "hull")
    assert rc == 0 and json.loads(out.read_text())["status"] == "ok", o + e


def test_gaps_roi(scene, tmp_path, capsys):
    out = tmp_path / "gaps.json"
    rc, o, e = gaps_cli(capsys, scene / "rgbd", out, "--roi", "-1,1,-1,1,0,2")  # everything in front of the camera
    assert rc == 0, o + e
    rc, o, e = gaps_cli(capsys, scene / "rgbd", out, "--roi", "5,6,5,6,5,6")  # nothing there
    lines = error_lines(o, e)
    assert rc == 3 and len(lines) == 1 and "region of interest" in lines[0], o + e


@pytest.fixture
def broken_frames(scene, tmp_path) -> dict[str, Path]:
    out = {}
    for name in ("depth8", "zero_depth"):
        shutil.copytree(scene / "rgbd", tmp_path / name)
        out[name] = tmp_path / name
    d = cv2.imread(str(scene / "rgbd" / "depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(out["depth8"] / "depth.png"), (d // 256).astype(np.uint8))
    cv2.imwrite(str(out["zero_depth"] / "depth.png"), np.zeros_like(d))
    out["no_depth"] = scene / "top"
    return out


@pytest.mark.parametrize("case, word", [("missing", "no such frame"), ("missing_ply", "no such point-cloud file"),
                                        ("depth8", "8-bit"), ("no_depth", "needs depth"),
                                        ("zero_depth", "every depth pixel is 0")])
def test_gaps_bad_input_exits_3(broken_frames, tmp_path, capsys, case, word):
    src = {"missing": tmp_path / "nope", "missing_ply": tmp_path / "nope.ply"}.get(case) or broken_frames[case]
    out = tmp_path / "gaps.json"
    rc, o, e = gaps_cli(capsys, src, out)
    lines = error_lines(o, e)
    assert rc == 3 and len(lines) == 1 and word in lines[0], o + e
    assert not out.exists()


@pytest.mark.parametrize("argv, code, word", [
    (["--roi", "1,2,3"], 2, "--roi"), (["--roi", "a,b,c,d,e,f"], 2, "--roi"), (["--roi", "1,0,0,1,0,1"], 2, "--roi"),
    (["--roi", "0,1,0,1,0,nan"], 2, "--roi"),
    (["--clusterer", "kmeans"], 2, "kmeans"), (["--threshold", "mean"], 2, "mean"), (["--volume", "voxel"], 2, "voxel"),
])
def test_gaps_bad_options(scene, tmp_path, capsys, argv, code, word):
    rc, o, e = gaps_cli(capsys, scene / "rgbd", tmp_path / "gaps.json", *argv)
    lines = error_lines(o, e)
    assert rc == code and len(lines) == 1 and word in lines[0], o + e


def test_gaps_needs_out(scene, capsys):
    rc, o, e = run(capsys, ["disassembly", "gaps", str(scene / "rgbd")])
    assert rc == 2 and "--out" in o + e


# ---------------------------------------------------------------------------------------- disassembly analyze

def test_analyze_round_trip(scene, tmp_path, capsys):
    out = tmp_path / "predicates.json"
    rc, o, e = run(capsys, ["disassembly", "analyze", str(scene), "--out", str(out), "--no-parts"])
    assert rc == 0, o + e
    doc = json.loads(out.read_text())
    assert doc["format"] == "cellsight-hdd-predicates/1" and doc["version"] == 1 and doc["status"] == "ok"
    assert doc["absent"] == ["parts"] and set(doc["frames"]) == {"rgbd", "top"} and "screws" in doc
    assert len(doc["gaps"]) >= 3 and doc["pixel_map"]["points"] > 0
    for g in doc["gaps"]:
        assert decode_mask(g["mask_rgbd"]).shape == (384, 512)
        u, v = g["center_px_top"]
        assert 0 <= u < 512 and 0 <= v < 384
    assert "predicates:" in o and "not yet detected: parts;" in " ".join(o.split())
    # A plain frame folder works too (no top camera).
    rc, o, e = run(capsys, ["disassembly", "analyze", str(scene / "rgbd"), "--out", str(out)])
    assert rc == 0 and set(json.loads(out.read_text())["frames"]) == {"rgbd"}, o + e


@pytest.mark.parametrize("case, code, word", [("missing", 3, "no such scene"), ("empty", 3, "expected a scene"),
                                              ("clusterer", 2, "kmeans")])
def test_analyze_bad_input(scene, tmp_path, capsys, case, code, word):
    (tmp_path / "empty").mkdir()
    src = {"missing": tmp_path / "missing", "empty": tmp_path / "empty", "clusterer": scene}[case]
    extra = ["--clusterer", "kmeans"] if case == "clusterer" else []
    rc, o, e = run(capsys, ["disassembly", "analyze", str(src), "--out", str(tmp_path / "p.json"), *extra])
    lines = error_lines(o, e)
    assert rc == code and len(lines) == 1 and word in lines[0], o + e


# ---------------------------------------------------------------------------------- bench disassembly-gaps

def test_bench_quick(sim_runs, tmp_path, capsys):
    both, _ = sim_runs
    bench = both.parent  # its scenes/ already holds scenes 0 and 1 of seed 2026 (rendering is skipped)
    rc, o, e = run(capsys, ["bench", "disassembly-gaps", "--quick", "--n", "2", "--out", str(bench),
                            "--realdata", str(tmp_path / "no_realdata")])
    assert rc == 0, o + e
    s = json.loads((bench / "summary.json").read_text())
    assert s["benchmark"] == "disassembly-gaps" and s["scenes"] == 2 and s["seed"] == SEED
    assert s["realdata"] is None
    assert set(s["variants"]) == {"paper (otsu + dbscan + hull)", "paper + hdbscan",
                                  "ours (surface + dbscan + footprint)", "ours + hdbscan"}
    for entry in s["variants"].values():
        for view in ("all", "45deg", "top_down"):
            assert {"gt_gaps", "found", "false_positives", "precision", "recall", "volume_error_mean"} <= set(
                entry[view])
        assert entry["all"]["gt_gaps"] == entry["45deg"]["gt_gaps"] + entry["top_down"]["gt_gaps"]
    ours = s["variants"]["ours (surface + dbscan + footprint)"]
    assert (s["precision"], s["recall"], s["volume_error_mean"]) == (
        ours["all"]["precision"], ours["all"]["recall"], ours["all"]["volume_error_mean"])
    assert [r["scene"] for r in ours["per_scene"]] == ["scene_00000", "scene_00001"]
    gts = [json.loads((both / n / "gt.json").read_text()) for n in ("scene_00000", "scene_00001")]
    assert ours["all"]["gt_gaps"] == sum(len(g["gaps"]) for g in gts) > 0
    assert s["precision"] >= 0.75 and s["recall"] >= 0.75, s["variants"]
    assert s["volume_error_mean"] is not None and s["volume_error_mean"] <= 0.35
    assert "ours (surface + dbscan + footprint)" in o and "summary in" in o


# ------------------------------------------------------------------------------------------ disassembly parts

def png_header_only(path: Path, width: int, height: int) -> Path:
    """A valid PNG header announcing ``width`` x ``height`` RGB with almost no pixel data: the size check must
    refuse it before any decoding."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 16))
                     + chunk(b"IEND", b""))
    return path


@pytest.fixture(scope="module")
def flat_drive(tmp_path_factory) -> Path:
    """A drive with its lid off on the flat table (full size: the shipped parts model's training look)."""
    cfg = HddConfig(stages=("lid_off",), brands=("brand_b",), table_states=("flat",), damaged_p=0.0,
                    misplaced_p=0.0)
    return write_hdd_scene(tmp_path_factory.mktemp("parts_cli") / "s", 3, 0, cfg)


def parts_cli(capsys, src: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    return run(capsys, ["disassembly", "parts", str(src), "--out", str(out), *extra])


def check_parts_doc(doc: dict, size: tuple[int, int]) -> None:
    from cellsight.core.classes import PART_CLASSES

    assert doc["image"] == {"width": size[0], "height": size[1]}
    for k, p in enumerate(doc["parts"]):
        assert p["id"] == k and PART_CLASSES[p["class_id"]] == p["class"] and 0 < p["score"] <= 1
        assert len(p["box_xyxy"]) == 4 and len(p["center_px"]) == 2
        assert p["mask"]["size"] == [size[1], size[0]] and isinstance(p["mask"]["counts"], str)
        m = decode_mask(p["mask"])
        assert m.shape == (size[1], size[0]) and m.sum() == p["area_px"] > 0


def top_view_truth(scene: Path) -> tuple[np.ndarray, float]:
    """(top RGB, true px per mm): the drive's top rectangle projected into the top camera (as in
    tests/cells/disassembly/test_localize.py)."""
    from cellsight.core.geometry import project_points, transform_points

    gt = json.loads((scene / "gt.json").read_text())
    f = load_frame(scene / "top", check_depth=False)
    c = np.array([[-147, -101.6, 0], [147, -101.6, 0], [147, 101.6, 0], [-147, 101.6, 0]]) / 2000
    c[:, 2] = gt["surface_height_mm"] / 1000
    uv, _ = project_points(transform_points(np.linalg.inv(f.T_world_camera) @ np.array(gt["T_world_drive"]), c),
                           f.intrinsics)
    sides = np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1)
    return f.rgb, float((sides[[0, 2]].mean() / 147 + sides[[1, 3]].mean() / 101.6) / 2)


def test_parts_on_a_plain_photo(flat_drive, tmp_path, capsys):
    rgb, scale = top_view_truth(flat_drive)
    photo, out, ov = tmp_path / "photo.jpg", tmp_path / "parts.json", tmp_path / "ov.png"
    cv2.imwrite(str(photo), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    rc, o, e = parts_cli(capsys, photo, out, "--overlay", str(ov))
    assert rc == 0, o + e
    doc = json.loads(out.read_text())
    assert doc["status"] == "ok" and doc["source"] == "photo" and doc["scale_source"] == "drive_outline"
    assert abs(doc["scale_px_per_mm"] / scale - 1) <= 0.03 and doc["drive"]["form_factor"] == "3.5"
    check_parts_doc(doc, (1024, 768))
    assert {"base", "platter"} <= {p["class"] for p in doc["parts"]}, [p["class"] for p in doc["parts"]]
    assert cv2.imread(str(ov)).shape == (768, 1024, 3) and "px/mm (drive_outline)" in o
    # Another aspect ratio and size: padded for the model, masks at the photo's resolution, the same parts.
    crop = tmp_path / "crop.png"
    cv2.imwrite(str(crop), cv2.cvtColor(cv2.resize(rgb[40:728, 60:964], (1130, 860)), cv2.COLOR_RGB2BGR))
    rc, o, e = parts_cli(capsys, crop, tmp_path / "crop.json")
    assert rc == 0, o + e
    doc2 = json.loads((tmp_path / "crop.json").read_text())
    check_parts_doc(doc2, (1130, 860))
    assert {"base", "platter"} <= {p["class"] for p in doc2["parts"]}
    assert abs(doc2["scale_px_per_mm"] / (scale * 1130 / 904) - 1) <= 0.03


def test_parts_on_scene_and_frame_folders(flat_drive, tmp_path, capsys):
    rc, o, e = parts_cli(capsys, flat_drive, tmp_path / "a.json")
    assert rc == 0, o + e
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["source"] == "scene" and doc["status"] == "ok" and doc["scale_source"] == "drive_outline"
    assert all(p["image"] == "top" for p in doc["parts"]) and doc["parts"]
    check_parts_doc(doc, (1024, 768))
    rc, o, e = parts_cli(capsys, flat_drive / "rgbd", tmp_path / "b.json")  # the 45-degree RGB-D frame
    assert rc == 0, o + e
    doc = json.loads((tmp_path / "b.json").read_text())
    assert doc["source"] == "frame" and doc["scale_source"] == "depth" and doc["scale_px_per_mm"] > 0


def test_parts_no_drive_is_a_status(tmp_path, capsys):
    img = tmp_path / "noise.png"
    cv2.imwrite(str(img), np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8))
    rc, o, e = parts_cli(capsys, img, tmp_path / "p.json")
    assert rc == 0, o + e
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["status"] == "no_drive" and doc["scale_px_per_mm"] is None and doc["scale_source"] is None
    assert doc["drive"]["found"] is False and doc["drive"]["reason"] and "no scale" in o


@pytest.fixture
def bad_photos(flat_drive, tmp_path) -> dict[str, Path]:
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(flat_drive / "top" / "rgb.png")))
    (tmp_path / "trunc.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    cv2.imwrite(str(tmp_path / "one.png"), np.zeros((1, 1, 3), np.uint8))
    (tmp_path / "garbage.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (tmp_path / "no_camera").mkdir()
    return {"truncated": tmp_path / "trunc.jpg", "one_pixel": tmp_path / "one.png", "garbage": tmp_path /
            "garbage.jpg", "huge": png_header_only(tmp_path / "huge.png", 10000, 10000), "missing": tmp_path /
            "nope.png", "no_camera": tmp_path / "no_camera"}


@pytest.mark.parametrize("case, word", [("truncated", "truncated"), ("one_pixel", "too small"),
                                        ("garbage", "not a readable image"), ("huge", "size limit"),
                                        ("missing", "no such"), ("no_camera", "expected a photo")])
def test_parts_bad_input_exits_3(bad_photos, tmp_path, capsys, case, word):
    out = tmp_path / "p.json"
    rc, o, e = parts_cli(capsys, bad_photos[case], out)
    lines = error_lines(o, e)
    assert rc == 3 and len(lines) == 1 and word in lines[0], o + e
    assert not out.exists()


@pytest.mark.parametrize("argv, code, word", [(["--form-factor", "5.25"], 2, "--form-factor"),
                                              (["--model", "/nonexistent/model"], 3, "no such parts model")])
def test_parts_bad_options(flat_drive, tmp_path, capsys, argv, code, word):
    rc, o, e = parts_cli(capsys, flat_drive / "top" / "rgb.png", tmp_path / "p.json", *argv)
    lines = error_lines(o, e)
    assert rc == code and len(lines) == 1 and word in lines[0], o + e


def test_parts_rgbxyz_model_needs_depth(flat_drive, tmp_path, capsys):
    from cellsight.cells.disassembly.parts import MODELS_DIR

    if not (MODELS_DIR / "parts_rgbxyz" / "masknet.onnx").is_file():
        pytest.skip("no shipped rgbxyz parts model")
    rc, o, e = parts_cli(capsys, flat_drive / "top" / "rgb.png", tmp_path / "p.json", "--model",
                         str(MODELS_DIR / "parts_rgbxyz"))
    lines = error_lines(o, e)
    assert rc == 3 and len(lines) == 1 and "needs depth" in lines[0], o + e
