"""``cellsight tuberack occupancy``: results, rack.yaml lookup, exit codes and one-line errors.

(Named test_tuberack_cli.py: tests/ has no __init__.py files, so a second test_tuberack.py beside
tests/sim/test_tuberack.py would not be collectable.)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.cli.main import main
from cellsight.core.frame import save_frame
from cellsight.sim.capture import capture
from cellsight.sim.render import Renderer
from cellsight.sim.scene import Scene
from cellsight.sim.scenes.tuberack import make_tuberack_scene, write_tuberack_scan
from cellsight.sim.sensors import get_sensor


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Path:
    """Scene 0 of seed 4242, default config (D405)."""
    return write_tuberack_scan(tmp_path_factory.mktemp("cli_tuberack") / "scan", 4242, 0)


@pytest.fixture(scope="module")
def table_frame(tmp_path_factory) -> Path:
    """A frame folder of the bare table (rack and tubes removed from scene 0)."""
    trs = make_tuberack_scene(4242, 0)
    s = trs.scene
    table = Scene([b for b in s.bodies if b.name == "table"], s.lights, s.ambient, s.background)
    cap = capture(Renderer(table), trs.global_view(), get_sensor(trs.config.sensor), trs.config.render,
                  np.random.default_rng(3))
    return save_frame(cap.frame, tmp_path_factory.mktemp("cli_table") / "table")


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(["tuberack", "occupancy", *argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def error_lines(out: str, err: str) -> list[str]:
    return [ln for ln in (out + err).splitlines() if ln.startswith("error:")]


def test_occupancy_json_and_overlay(scan, tmp_path, capsys):
    gt = json.loads((scan / "gt.json").read_text())
    r, o = tmp_path / "out" / "r.json", tmp_path / "out" / "o.png"
    rc, out, err = run(capsys, [str(scan / "global"), "--out", str(r), "--overlay", str(o)])
    assert rc == 0, out + err
    data = json.loads(r.read_text())
    assert data["status"] == "ok" and data["method"] == "geometric"
    assert data["occupancy"] == gt["occupancy"]
    assert data["rack"] == gt["rack"] and data["frame"] == str(scan / "global")
    assert len(data["slots"]) == 50 and np.array(data["rack_pose_camera"]).shape == (4, 4)
    img = cv2.imread(str(o), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480, 640, 3)
    n = sum(map(sum, gt["occupancy"]))
    assert f"{n}/50 slots occupied" in " ".join(out.split())
    rows = [ln.split()[2:] for ln in out.splitlines() if ln.strip().startswith("row ")]
    assert [[x == "#" for x in row] for row in rows] == [[bool(v) for v in row] for row in gt["occupancy"]]


def test_rack_yaml_is_found_in_the_scan_folder(scan, tmp_path, capsys):
    copy = tmp_path / "scan"
    shutil.copytree(scan, copy)
    y = copy / "rack.yaml"
    y.write_text(y.read_text().replace("name: rack_5x10", "name: my_rack"))
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(copy / "global"), "--out", str(r)])
    assert rc == 0, out + err
    assert json.loads(r.read_text())["rack"] == "my_rack"
    # ... and it really is read: a broken one is reported.
    y.write_text("rows: 5\n")
    rc, out, err = run(capsys, [str(copy / "global")])
    assert rc == 3 and len(error_lines(out, err)) == 1 and "rack.yaml" in err, out + err


def test_explicit_rack_overrides_the_scan(scan, tmp_path, capsys):
    other = tmp_path / "other.yaml"
    other.write_text((scan / "rack.yaml").read_text().replace("name: rack_5x10", "name: explicit"))
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(scan / "global"), "--rack", str(other), "--out", str(r)])
    assert rc == 0, out + err
    assert json.loads(r.read_text())["rack"] == "explicit"


def test_missing_rack_file_exits_3(scan, tmp_path, capsys):
    rc, out, err = run(capsys, [str(scan / "global"), "--rack", str(tmp_path / "missing.yaml")])
    lines = error_lines(out, err)
    assert rc == 3 and len(lines) == 1 and "missing.yaml" in lines[0], out + err


def test_unknown_method_exits_2(scan, capsys):
    rc, out, err = run(capsys, [str(scan / "global"), "--method", "nope"])
    lines = error_lines(out, err)
    assert rc == 2 and len(lines) == 1 and "nope" in lines[0], out + err


def test_learned_method_runs_the_shipped_cnn(scan, tmp_path, capsys):
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(scan / "global"), "--method", "learned", "--out", str(r)])
    d = json.loads(r.read_text())
    assert rc == 0 and d["status"] == "ok" and d["method"] == "learned", out + err
    assert len(d["rack_pose_camera"]) == 4  # the slot model runs on the localised rack


def test_learned_on_rgb_only_without_depth_anything_exits_3(scan, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("CELLSIGHT_DEPTH_ANYTHING", raising=False)
    frame = tmp_path / "rgb_only"
    shutil.copytree(scan / "global", frame)
    (frame / "depth.png").unlink()
    rc, out, err = run(capsys, [str(frame), "--method", "learned"])
    assert rc == 3 and len(error_lines(out, err)) == 1 and "Depth Anything" in out + err


@pytest.mark.parametrize("method", ["auto", "geometric"])
def test_frame_without_depth_exits_3(scan, tmp_path, capsys, method):
    frame = tmp_path / "rgb_only"
    shutil.copytree(scan / "global", frame)
    (frame / "depth.png").unlink()
    rc, out, err = run(capsys, [str(frame), "--method", method])
    assert rc == 3 and len(error_lines(out, err)) == 1, out + err


def test_missing_frame_folder_exits_3(tmp_path, capsys):
    rc, out, err = run(capsys, [str(tmp_path / "nowhere")])
    lines = error_lines(out, err)
    assert rc == 3 and len(lines) == 1 and "nowhere" in lines[0], out + err


def test_no_rack_frame_exits_3(table_frame, tmp_path, capsys):
    r, o = tmp_path / "r.json", tmp_path / "o.png"
    rc, out, err = run(capsys, [str(table_frame), "--out", str(r), "--overlay", str(o)])
    assert rc == 3, out + err  # a result that cannot be trusted is not a success (issue 23)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("no_rack: "), out + err
    data = json.loads(r.read_text())
    assert data["status"] == "no_rack" and not any(map(any, data["occupancy"]))
    assert o.is_file()


# ------------------------------------------------------------------------------------- other racks (issue 23)


@pytest.fixture(scope="module")
def scan_2x4(tmp_path_factory) -> Path:
    """A 2 x 4 rack (the shipped rack_2x4.yaml) with 5 tubes; the scan folder holds its rack.yaml."""
    from cellsight.core.rack import RackModel
    from cellsight.sim.scenes.tuberack import TubeRackConfig

    return write_tuberack_scan(tmp_path_factory.mktemp("cli_2x4") / "scan", 4242, 3, TubeRackConfig(tubes=(5, 5)),
                               RackModel.standard("rack_2x4"))


@pytest.mark.parametrize("method", ["geometric", "learned"])
def test_occupancy_on_a_2x4_rack(scan_2x4, tmp_path, capsys, method):
    gt = json.loads((scan_2x4 / "gt.json").read_text())
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(scan_2x4 / "global"), "--method", method, "--out", str(r)])
    assert rc == 0, out + err
    d = json.loads(r.read_text())
    assert d["status"] == "ok" and (d["rows"], d["cols"]) == (2, 4) and len(d["slots"]) == 8
    assert d["occupancy"] == gt["occupancy"] and "5/8 slots occupied" in " ".join(out.split())


def test_whole_frame_method_on_a_2x4_rack_is_a_usage_error(scan_2x4, tmp_path, capsys):
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(scan_2x4 / "global"), "--rack", str(scan_2x4 / "rack.yaml"), "--method", "frame",
                                "--out", str(r)])
    lines = [ln for ln in (out + err).splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:"), out + err
    assert "2 x 4" in lines[0] and "5 x 10" in lines[0]
    assert not r.exists()


def test_whole_frame_method_runs_on_the_5x10_rack(scan, tmp_path, capsys):
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(scan / "global"), "--method", "frame", "--out", str(r)])
    d = json.loads(r.read_text())
    assert rc == 0 and d["status"] == "ok" and d["method"] == "frame", out + err
    assert len(d["rack_pose_camera"]) == 4  # localised first, so a frame without a rack is no_rack


def test_whole_frame_method_without_a_rack_is_no_rack(table_frame, tmp_path, capsys):
    r = tmp_path / "r.json"
    rc, out, err = run(capsys, [str(table_frame), "--method", "frame", "--out", str(r)])
    d = json.loads(r.read_text())
    assert rc == 3 and d["status"] == "no_rack" and not any(map(any, d["occupancy"])), out + err


# ------------------------------------------------------------------ analyze: honest status, no library writes


@pytest.fixture(scope="module")
def no_rack_scan(scan, table_frame, tmp_path_factory) -> Path:
    """A scan folder whose global view shows only the table (and the scan's rack.yaml)."""
    root = tmp_path_factory.mktemp("cli_norack") / "scan"
    shutil.copytree(table_frame, root / "global")
    shutil.copy(scan / "rack.yaml", root / "rack.yaml")
    return root


def analyze(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(["tuberack", "analyze", *argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def test_analyze_without_a_rack_fails_and_creates_no_library(no_rack_scan, tmp_path, capsys):
    lib, r = tmp_path / "lib" / "types.sqlite", tmp_path / "r.json"
    rc, out, err = analyze(capsys, [str(no_rack_scan), "--library", str(lib), "--out", str(r)])
    assert rc == 3, out + err
    assert json.loads(r.read_text())["status"] == "no_rack"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("no_rack: ")
    assert not lib.exists() and not lib.parent.exists()


def test_analyze_without_a_rack_leaves_an_existing_library_as_it_was(scan, no_rack_scan, tmp_path, capsys):
    lib = tmp_path / "types.sqlite"
    rc, out, err = analyze(capsys, [str(scan / "global"), "--library", str(lib)])
    assert rc == 0 and lib.is_file(), out + err  # a real library: the types of a good scan
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    rc, out, err = analyze(capsys, [str(no_rack_scan), "--library", str(lib)])
    assert rc == 3, out + err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
