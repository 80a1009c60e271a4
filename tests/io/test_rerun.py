"""``cellsight.io.rerun``: recordings read back with rerun's own reader (``rerun.chunk.RrdReader``): entity paths,
pinhole, depth, counts of the logged items, the empty cases, atomic writes and the missing-extra error."""

from __future__ import annotations

import builtins
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rerun")

from cellsight.core.camera import CameraIntrinsics  # noqa: E402
from cellsight.core.errors import UsageError  # noqa: E402
from cellsight.core.frame import RGBDFrame  # noqa: E402
from cellsight.core.rack import RackModel  # noqa: E402
from cellsight.core.rle import encode_mask  # noqa: E402
from cellsight.io import rerun as rio  # noqa: E402

K = CameraIntrinsics(width=32, height=24, fx=30.0, fy=31.0, cx=15.5, cy=11.5)


def read(path: Path) -> dict[str, dict[str, list[Any]]]:
    """entity path -> column (component columns and the step timeline) -> one value per logged row."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list[Any]]] = {}
    for ch in RrdReader(path).stream().to_chunks():
        rb = ch.to_record_batch()
        cols = out.setdefault(ch.entity_path, {})
        for name in rb.schema.names:
            if ":" in name or name == rio.STEP:
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    return out


def last(rec: dict[str, dict[str, list[Any]]], entity: str, column: str) -> Any:
    vals = [v for v in rec["/" + entity][column] if v is not None]
    return vals[-1]


@pytest.fixture
def frame() -> RGBDFrame:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.0, (24, 32)).astype(np.float32)
    depth[rng.random((24, 32)) < 0.2] = np.nan
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.9]
    return RGBDFrame(K, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), depth, T)


def test_frame_pinhole_depth_and_points(frame, tmp_path):
    path = tmp_path / "f.rrd"
    with rio.recording(path) as rec:
        rio.log_frame(rec, frame)
    r = read(path)
    assert {"/world", "/world/camera", "/world/camera/rgb", "/world/camera/depth", "/world/points"} <= set(r)
    m = np.array(last(r, "world/camera", "Pinhole:image_from_camera")[0]).reshape(3, 3).T  # column-major
    assert (m[0, 0], m[1, 1], m[0, 2], m[1, 2]) == (30.0, 31.0, 15.5, 11.5)
    assert last(r, "world/camera", "Pinhole:resolution")[0] == [32.0, 24.0]
    assert np.allclose(last(r, "world/camera", "Transform3D:translation")[0], [0.1, 0.2, 0.9])
    fmt = last(r, "world/camera/depth", "DepthImage:format")[0]
    assert (fmt["width"], fmt["height"]) == (32, 24) and last(r, "world/camera/depth", "DepthImage:meter") == [1.0]
    pts = np.array(last(r, "world/points", "Points3D:positions"))
    assert len(pts) == int(frame.valid_depth().sum())
    assert np.all(pts[:, 2] > 0.9 + 0.5 - 1e-6)  # translated into the world by T_world_camera
    assert not list(tmp_path.glob(".*tmp"))


def test_occupancy_slots_and_caps_counts(frame, tmp_path):
    rack = RackModel.standard()
    slots = [{"row": r, "col": c, "occupied": (r + c) % 3 == 0, "confidence": 1.0} for r in range(5) for c in range(10)]
    for s in slots:
        if s["occupied"]:
            s.update(cap_center_px=[10.0, 10.0], cap_center_camera_m=[0.0, 0.0, 0.3], type_id=2)
    doc = {"status": "ok", "slots": slots, "rack_pose_camera": np.eye(4).tolist()}
    path = tmp_path / "o.rrd"
    with rio.recording(path) as rec:
        rio.log_occupancy(rec, frame, doc, rack)
    r = read(path)
    assert len(last(r, "world/rack/slots", "Points3D:positions")) == 50
    labels = last(r, "world/rack/slots", "Points3D:labels")
    n_occ = sum(s["occupied"] for s in slots)
    assert sum("type 2" in t for t in labels) == n_occ
    assert len(last(r, "world/caps", "Points3D:positions")) == n_occ
    assert set(last(r, "world/caps", "Points3D:class_ids")) == {2}
    assert "/result" in r and "/world/rack/plate" in r


def test_no_rack_pose_logs_no_slots_and_no_caps(frame, tmp_path):
    doc = {"status": "no_rack", "slots": [{"row": 0, "col": 0, "occupied": False, "confidence": 0.0}],
           "rack_pose_camera": None}
    path = tmp_path / "n.rrd"
    with rio.recording(path) as rec:
        rio.log_occupancy(rec, frame, doc, RackModel.standard())
    r = read(path)
    assert "/world/rack/slots" not in r and last(r, "world/caps", "Points3D:positions") == []


def _box_mask(x0: int, x1: int) -> dict[str, Any]:
    m = np.zeros((24, 32), bool)
    m[5:15, x0:x1] = True
    return encode_mask(m)


def test_plan_masks_grasps_and_pick_order(frame, tmp_path):
    inst = [{"id": i + 1, "mask": _box_mask(2 + 8 * i, 8 + 8 * i), "grasp_camera_m": [0.01 * i, 0.0, 0.8],
             "axis_camera": [1.0, 0.0, 0.0], "full_length_m": 0.5, "pickable": i != 2, "reason": ""}
            for i in range(3)]
    inst.append({"id": 4, "mask": _box_mask(28, 31), "grasp_camera_m": None, "axis_camera": None})
    doc = {"status": "ok", "instances": inst, "pick_order": [2, 1]}
    path = tmp_path / "p.rrd"
    with rio.recording(path) as rec:
        n = rio.log_plan(rec, frame, doc)
    r = read(path)
    assert n == 3 and len(last(r, "world/grasps", "Points3D:positions")) == 3
    labels = last(r, "world/grasps", "Points3D:labels")
    assert "#2 id 1" in labels and "#1 id 2" in labels and labels[2].startswith("id 3")
    assert len(last(r, "world/grasps/axes", "Arrows3D:vectors")) == 3
    ann = last(r, "world/camera/masks", "AnnotationContext:context")[0]
    assert [a["class_id"] for a in ann] == [1, 2, 3, 4]


def test_gaps_screws_parts_and_the_empty_cases(frame, tmp_path):
    gaps = [{"volume_cm3": 1.5, "bounds_camera_m": [[0, 0, 0.3], [0.02, 0.01, 0.32]]}]
    screws = [{"box_xyxy": [1, 1, 5, 5], "score": 0.9}, {"box_xyxy": [9, 9, 12, 12], "score": 0.8,
                                                        "diameter_mm": 3.8}]
    path, empty = tmp_path / "g.rrd", tmp_path / "e.rrd"
    with rio.recording(path) as rec:
        rio.log_gaps(rec, frame, {"gaps": gaps})
        rio.log_screw_boxes(rec, screws)
        rio.log_parts(rec, None, frame.rgb, {"parts": [{"class": "lid", "score": 0.7, "mask": _box_mask(0, 4),
                                                         "center_world_m": [0, 0, 0]}]})
    r = read(path)
    assert len(last(r, "world/gaps", "Boxes3D:half_sizes")) == 1
    assert np.allclose(np.array(last(r, "world/gaps", "Boxes3D:half_sizes")[0]) * 2, [0.02, 0.01, 0.02], atol=1e-6)
    assert len(last(r, "world/camera/screws", "Boxes2D:half_sizes")) == 2
    assert len(last(r, "world/parts", "Points3D:positions")) == 1
    with rio.recording(empty) as rec:
        rio.log_gaps(rec, None, {"gaps": []}, np.zeros((0, 3)))
        rio.log_screw_boxes(rec, [])
        rio.log_parts(rec, None, frame.rgb, {"parts": []})
    r = read(empty)
    assert last(r, "world/gaps", "Boxes3D:half_sizes") == [] and "/world/parts" not in r


def test_loop_steps_over_time(frame, tmp_path):
    path = tmp_path / "l.rrd"
    with rio.recording(path) as rec:
        for k in range(3):
            rio.log_scan_view(rec, frame, f"local/v{k:02d}", 1.5 * k)
    r = read(path)
    assert r["/world/robot/tcp"][rio.STEP][-3:] == [0, 1, 2]
    assert len(last(r, "world/robot/path", "LineStrips3D:strips")[0]) == 3
    assert len([t for t in r["/events"]["TextLog:text"] if t]) == 3


def test_a_failed_command_leaves_no_file(frame, tmp_path):
    path = tmp_path / "x.rrd"
    with pytest.raises(RuntimeError), rio.recording(path) as rec:
        rio.log_frame(rec, frame)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_nothing_asked_nothing_written(tmp_path):
    with rio.recording(None) as rec:
        assert rec is None
    rio.write_recording(None, False, rio.log_frame)
    assert list(tmp_path.iterdir()) == []


def test_missing_rerun_is_one_usage_error(monkeypatch, tmp_path):
    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    rio.require_rerun(None, False)  # nothing asked: rerun is not needed
    with pytest.raises(UsageError, match=r"^install the viz extra: pip install 'cellsight\[viz\]'$"):
        rio.require_rerun(tmp_path / "a.rrd")
    assert list(tmp_path.iterdir()) == []


def test_spawn_without_a_display_is_a_note(frame, tmp_path, monkeypatch):
    monkeypatch.setattr(rio.sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    notes: list[str] = []
    path = tmp_path / "s.rrd"
    with rio.recording(path, spawn=True, note=notes.append) as rec:
        rio.log_frame(rec, frame)
    assert path.is_file() and len(notes) == 1 and "no display" in notes[0] and str(path) in notes[0]
