"""``--rerun FILE.rrd`` on the cell commands and the simulated loops: each recording read back with rerun's own reader
(entity paths, pinhole, depth, the counts of slots / caps / grasps / screws / gaps / parts against the JSON written
beside it), ``rerun rrd verify``, bad paths and a missing rerun (one line, exit 2)."""

from __future__ import annotations

import builtins
import hashlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rerun")

from cellsight.cli.main import main  # noqa: E402
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene  # noqa: E402


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def error_lines(out: str, err: str) -> list[str]:
    return [ln for ln in (out + err).splitlines() if ln.startswith("error:")]


def read(path: Path) -> dict[str, dict[str, list[Any]]]:
    """entity path (without the leading /) -> component column (and ``step``) -> one value per logged row."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[Any]]] = {}
    for ch in RrdReader(path).stream().to_chunks():
        rb = ch.to_record_batch()
        cols = out.setdefault(ch.entity_path.lstrip("/"), {})
        for name in rb.schema.names:
            if ":" in name or name == "step":
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    return out


def hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def last(rec: dict[str, dict[str, list[Any]]], entity: str, column: str) -> Any:
    return [v for v in rec[entity][column] if v is not None][-1]


def check_camera(rec: dict[str, dict[str, list[Any]]], frame_dir: Path, entity: str = "world/camera") -> None:
    cam = json.loads((frame_dir / "camera.json").read_text())
    m = np.array(last(rec, entity, "Pinhole:image_from_camera")[0]).reshape(3, 3).T
    assert np.allclose([m[0, 0], m[1, 1], m[0, 2], m[1, 2]], [cam["fx"], cam["fy"], cam["cx"], cam["cy"]])
    if f"{entity}/depth" in rec:
        fmt = last(rec, f"{entity}/depth", "DepthImage:format")[0]
        assert (fmt["width"], fmt["height"]) == (cam["width"], cam["height"])
        assert last(rec, f"{entity}/depth", "DepthImage:meter") == [1.0]


FRAME_PATHS = {"world", "world/camera", "world/camera/rgb", "world/camera/depth", "world/points", "result"}


@pytest.fixture(scope="module")
def tube_scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rr_tuberack")
    assert main(["-q", "sim", "tuberack", "--n", "1", "--seed", "3", "--tubes", "12", "--types", "2",
                 "--out", str(out)]) == 0
    return out / "scene_00000"


@pytest.fixture(scope="module")
def pallet(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rr_pallet")
    assert main(["-q", "sim", "pallet", "--n", "1", "--seed", "7400", "--out", str(out), "--layers", "2",
                 "--top", "5", "--scale", "0.5"]) == 0
    return out / "pallet_00000"


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    """brand_c with the lid off on the flat table (gaps, screws and parts in view), ideal sensor, 384 x 288."""
    cfg = HddConfig(image_size=(384, 288), sensor="ideal", stages=("lid_off",), brands=("brand_c",),
                    table_states=("flat",), damaged_p=0.0, misplaced_p=0.0)
    return write_hdd_scene(tmp_path_factory.mktemp("rr_hdd") / "scene", 3, 0, cfg)


# --------------------------------------------------------------------------------------------------- tube rack


def test_occupancy_recording_opens_and_matches_the_json(tube_scene, tmp_path, capsys):
    out, rrd = tmp_path / "occ.json", tmp_path / "rec" / "occ.rrd"
    rc, o, e = run(capsys, ["tuberack", "occupancy", str(tube_scene / "global"), "--out", str(out),
                            "--rerun", str(rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(out.read_text()), read(rrd)
    assert FRAME_PATHS | {"world/rack", "world/rack/plate", "world/rack/slots", "world/caps"} <= set(rec)
    check_camera(rec, tube_scene / "global")
    assert len(last(rec, "world/rack/slots", "Points3D:positions")) == len(doc["slots"]) == 50
    assert int(np.sum(doc["occupancy"])) == 12
    n_caps = sum(1 for s in doc["slots"] if s.get("cap_center_camera_m"))
    assert n_caps >= 3 and len(last(rec, "world/caps", "Points3D:positions")) == n_caps
    assert [p.name for p in rrd.parent.iterdir()] == ["occ.rrd"]  # no temp file left
    viewer = Path(sys.executable).with_name("rerun")
    if viewer.is_file():  # rerun's own loader accepts the file
        v = subprocess.run([str(viewer), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
        assert v.returncode == 0, v.stdout + v.stderr


def test_analyze_recording_labels_caps_with_type_ids(tube_scene, tmp_path, capsys):
    out, rrd = tmp_path / "an.json", tmp_path / "an.rrd"
    rc, o, e = run(capsys, ["tuberack", "analyze", str(tube_scene), "--library", str(tmp_path / "lib.sqlite"),
                            "--out", str(out), "--rerun", str(rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(out.read_text()), read(rrd)
    typed = [s for s in doc["slots"] if s.get("type_id") is not None]
    assert typed and len(last(rec, "world/caps", "Points3D:positions")) == doc["caps_found"]
    assert sorted(last(rec, "world/caps", "Points3D:class_ids")) == sorted(s["type_id"] for s in typed)
    assert sum(" type " in t for t in last(rec, "world/rack/slots", "Points3D:labels")) == len(typed)


def test_simulated_scan_logs_the_robot_over_time(tmp_path, capsys):
    out, rrd = tmp_path / "scan", tmp_path / "scan.rrd"
    rc, o, e = run(capsys, ["-q", "tuberack", "scan", "--sim", "--out", str(out), "--tubes", "3", "--seed", "1",
                            "--rerun", str(rrd)])
    assert rc == 0, o + e
    summary, rec = json.loads((out / "scan.json").read_text()), read(rrd)
    assert FRAME_PATHS | {"world/rack/slots", "world/robot/tcp", "world/robot/tcp/rgb", "world/robot/path",
                          "events"} <= set(rec)
    assert summary["views"] >= 1
    assert sorted(set(rec["world/robot/tcp"]["step"])) == list(range(summary["views"]))
    check_camera(rec, out / "local" / "v00", "world/robot/tcp")
    plain = tmp_path / "plain"  # the same scan without a recorder writes the same bytes
    assert main(["-q", "tuberack", "scan", "--sim", "--out", str(plain), "--tubes", "3", "--seed", "1"]) == 0
    assert hashes(out) == hashes(plain)


# ------------------------------------------------------------------------------------------------ depalletize


def test_plan_recording_has_masks_grasps_and_pick_order(pallet, tmp_path, capsys):
    out, rrd = tmp_path / "plan.json", tmp_path / "plan.rrd"
    rc, o, e = run(capsys, ["-q", "depalletize", "plan", str(pallet / "station0"), "--out", str(out),
                            "--rerun", str(rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(out.read_text()), read(rrd)
    assert FRAME_PATHS | {"world/camera/masks", "world/grasps", "world/grasps/axes"} <= set(rec)
    check_camera(rec, pallet / "station0")
    n = sum(1 for i in doc["instances"] if i["grasp_camera_m"] is not None)
    assert n >= 3 and len(last(rec, "world/grasps", "Points3D:positions")) == n
    labels = last(rec, "world/grasps", "Points3D:labels")
    assert sorted(f"#{k} id {i}" for k, i in enumerate(doc["pick_order"], 1)) == sorted(t for t in labels
                                                                                         if t.startswith("#"))
    assert len(last(rec, "world/camera/masks", "AnnotationContext:context")[0]) == len(doc["instances"])


def test_pick_loop_logs_every_attempt(tmp_path, capsys):
    out, rrd = tmp_path / "run", tmp_path / "run.rrd"
    rc, o, e = run(capsys, ["-q", "depalletize", "run", "--sim", "--out", str(out), "--layers", "1", "--top", "2",
                            "--scale", "0.2", "--rerun", str(rrd)])
    assert rc == 0, o + e
    picks = [json.loads(ln) for ln in (out / "picks.jsonl").read_text().splitlines()]
    rec = read(rrd)
    assert {"world/robot", "world/robot/tcp", "world/robot/path", "world/camera/rgb", "world/grasps",
            "events"} <= set(rec)
    assert picks and rec["world/robot/tcp"]["step"] == list(range(len(picks)))
    tcp = [v[0] for v in rec["world/robot/tcp"]["Transform3D:translation"]]
    assert np.allclose(tcp, [p["grasp_robot_m"] for p in picks], atol=1e-6)
    assert sorted(p.name for p in out.iterdir()) == ["picks.jsonl", "summary.json"]


# ------------------------------------------------------------------------------------------------ disassembly


def test_gaps_recording_has_one_box_per_gap(drive, tmp_path, capsys):
    out, rrd = tmp_path / "gaps.json", tmp_path / "gaps.rrd"
    rc, o, e = run(capsys, ["-q", "disassembly", "gaps", str(drive / "rgbd"), "--out", str(out), "--rerun", str(rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(out.read_text()), read(rrd)
    assert FRAME_PATHS | {"world/gaps"} <= set(rec)
    check_camera(rec, drive / "rgbd")
    assert doc["gaps"] and len(last(rec, "world/gaps", "Boxes3D:half_sizes")) == len(doc["gaps"])


def test_analyze_recording_has_both_cameras_and_every_detector(drive, tmp_path, capsys):
    out, rrd = tmp_path / "pred.json", tmp_path / "pred.rrd"
    rc, o, e = run(capsys, ["-q", "disassembly", "analyze", str(drive), "--out", str(out), "--rerun", str(rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(out.read_text()), read(rrd)
    assert FRAME_PATHS | {"world/top", "world/top/rgb", "world/gaps", "world/camera/gap_masks", "world/screws",
                          f"world/{doc['screws_image'] == 'top' and 'top' or 'camera'}/screws"} <= set(rec)
    check_camera(rec, drive / "rgbd")
    check_camera(rec, drive / "top", "world/top")
    cam = "world/top" if doc["screws_image"] == "top" else "world/camera"
    assert len(last(rec, f"{cam}/screws", "Boxes2D:half_sizes")) == len(doc["screws"])
    assert len(last(rec, "world/gaps", "Boxes3D:half_sizes")) == len(doc["gaps"])
    n_parts = sum(len(last(rec, f"{c}/masks", "AnnotationContext:context")[0])
                  for c in ("world/camera", "world/top") if f"{c}/masks" in rec)
    assert n_parts == len(doc["parts"])


def test_screws_and_parts_recordings(drive, tmp_path, capsys):
    s_out, s_rrd, p_out, p_rrd = (tmp_path / n for n in ("s.json", "s.rrd", "p.json", "p.rrd"))
    rc, o, e = run(capsys, ["-q", "disassembly", "screws", str(drive / "top"), "--out", str(s_out),
                            "--rerun", str(s_rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(s_out.read_text()), read(s_rrd)
    assert {"world/camera", "world/camera/rgb", "world/camera/screws"} <= set(rec)
    check_camera(rec, drive / "top")
    assert doc["screws"] and len(last(rec, "world/camera/screws", "Boxes2D:half_sizes")) == len(doc["screws"])
    rc, o, e = run(capsys, ["-q", "disassembly", "parts", str(drive), "--out", str(p_out), "--rerun", str(p_rrd)])
    assert rc == 0, o + e
    doc, rec = json.loads(p_out.read_text()), read(p_rrd)
    assert doc["parts"] and len(last(rec, "world/camera/masks", "AnnotationContext:context")[0]) == len(doc["parts"])


# ----------------------------------------------------------------------------------------------- bad requests


@pytest.mark.parametrize("case", ["folder", "input", "out"])
def test_bad_rerun_path_is_one_line_exit_2(case, tube_scene, tmp_path, capsys):
    frame = tube_scene / "global"
    rrd = {"folder": tmp_path, "input": frame, "out": tmp_path / "r.json"}[case]
    rc, o, e = run(capsys, ["tuberack", "occupancy", str(frame), "--out", str(tmp_path / "r.json"),
                            "--rerun", str(rrd)])
    assert rc == 2 and len(error_lines(o, e)) == 1, o + e
    assert not (tmp_path / "r.json").exists()


def test_bad_rerun_path_on_the_other_cells(drive, tmp_path, capsys):
    photo = drive / "top" / "rgb.png"
    for argv in (["disassembly", "parts", str(photo), "--out", str(tmp_path / "p.json"), "--rerun", str(photo)],
                 ["disassembly", "gaps", str(drive / "rgbd"), "--out", str(tmp_path / "g.json"),
                  "--rerun", str(tmp_path)],
                 ["tuberack", "scan", "--sim", "--out", str(tmp_path / "scan"), "--rerun", str(tmp_path / "scan")]):
        rc, o, e = run(capsys, argv)
        assert rc == 2 and len(error_lines(o, e)) == 1, argv
    assert list(tmp_path.iterdir()) == []


def test_missing_rerun_is_one_line_exit_2(tube_scene, tmp_path, capsys, monkeypatch):
    real = builtins.__import__

    def no_rerun(name, *a, **k):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    out = tmp_path / "occ.json"
    rc, o, e = run(capsys, ["tuberack", "occupancy", str(tube_scene / "global"), "--out", str(out),
                            "--rerun", str(tmp_path / "o.rrd")])
    assert rc == 2 and error_lines(o, e) == ["error: install the viz extra: pip install 'cellsight[viz]'"]
    assert list(tmp_path.iterdir()) == []  # refused before any work
