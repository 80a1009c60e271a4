"""`cellsight disassembly screws` and `cellsight bench disassembly-screws` through the CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cellsight.bench.disassembly_screws import EVAL_SEED, FULL
from cellsight.cells.disassembly.screw_centers import get_center_model
from cellsight.cells.disassembly.screws import ScrewConfig, Screws
from cellsight.cli.main import main
from cellsight.segment.metrics import circle_precision_recall
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene
from cellsight.train.screw_data import load_top


def run(capsys, argv):
    rc = main(argv)
    o, e = capsys.readouterr()
    return rc, o, e


@pytest.fixture(scope="module")
def lid_on(tmp_path_factory):
    return write_hdd_scene(tmp_path_factory.mktemp("scr") / "s", EVAL_SEED + 11, 0,
                           HddConfig(stages=("lid_on",), table_states=("flat",), damaged_p=0.0))


def _score(scene, doc):
    _, _, gts = load_top(scene)
    s = doc["screws"]
    det = Screws.from_circles(np.array([d["center_px"] for d in s], np.float32).reshape(-1, 2),
                              np.array([d["radius_px"] for d in s], np.float32),
                              np.array([d["score"] for d in s], np.float32))
    return circle_precision_recall([gts], [det]), len(gts)


def test_screws_on_a_frame_folder(lid_on, tmp_path, capsys):
    out, ov = tmp_path / "screws.json", tmp_path / "ov.png"
    rc, o, e = run(capsys, ["disassembly", "screws", str(lid_on / "top"), "--out", str(out), "--overlay", str(ov)])
    assert rc == 0, e
    doc = json.loads(out.read_text())
    assert doc["status"] == "ok" and {"center_px", "radius_px", "score", "box_xyxy"} <= set(doc["screws"][0])
    (p, r, *_), n = _score(lid_on, doc)
    assert n >= 4 and p >= 0.8 and r >= 0.8
    assert cv2.imread(str(ov)).shape[:2] == (768, 1024)


def test_screws_on_a_plain_photo(lid_on, tmp_path, capsys):
    img = tmp_path / "photo.png"
    cv2.imwrite(str(img), cv2.imread(str(lid_on / "top" / "rgb.png")))
    out = tmp_path / "s.json"
    rc, o, e = run(capsys, ["disassembly", "screws", str(img), "--out", str(out)])
    assert rc == 0, e
    doc = json.loads(out.read_text())
    # no camera: the scale comes from the drive's outline, and with it the head-size range and sizes in mm
    assert doc["status"] == "ok" and doc["scale_source"] == "drive_outline" and doc["drive"]["found"]
    assert 3.0 <= doc["scale_px_per_mm"] <= 3.6  # 1098 px focal length at 0.336 m from the lid
    assert doc["screws"] and all(3.0 <= s["diameter_mm"] <= 8.0 for s in doc["screws"])
    (p, r, *_), _ = _score(lid_on, doc)
    assert p >= 0.8 and r >= 0.8


def test_screws_on_a_photo_without_a_drive(tmp_path, capsys):
    img = tmp_path / "grey.png"
    cv2.imwrite(str(img), np.full((300, 400, 3), 128, np.uint8))
    out = tmp_path / "s.json"
    rc, o, e = run(capsys, ["disassembly", "screws", str(img), "--out", str(out)])
    assert rc == 0, e
    doc = json.loads(out.read_text())
    assert doc["status"] == "no_drive" and doc["scale_px_per_mm"] is None and not doc["drive"]["found"]
    assert "no drive outline" in o


def _png_header_only(path, width, height):
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b""))
    return path


@pytest.fixture
def bad_sources(lid_on, tmp_path):
    import shutil

    ok, buf = cv2.imencode(".jpg", cv2.imread(str(lid_on / "top" / "rgb.png")))
    (tmp_path / "trunc.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    cv2.imwrite(str(tmp_path / "one.png"), np.zeros((1, 1, 3), np.uint8))
    frames = {}
    for name in ("zero_depth", "absurd_scale"):
        frames[name] = tmp_path / name
        shutil.copytree(lid_on / "rgbd", frames[name])
    d = cv2.imread(str(lid_on / "rgbd" / "depth.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(frames["zero_depth"] / "depth.png"), np.zeros_like(d))
    cam = json.loads((lid_on / "rgbd" / "camera.json").read_text())
    (frames["absurd_scale"] / "camera.json").write_text(json.dumps({**cam, "depth_scale": 1000.0}))
    return {"truncated": tmp_path / "trunc.jpg", "one_pixel": tmp_path / "one.png",
            "huge": _png_header_only(tmp_path / "huge.png", 10000, 10000), "photo": lid_on / "top" / "rgb.png",
            **frames}


@pytest.mark.parametrize("case, extra, code, msg", [
    ("truncated", [], 3, "truncated"), ("one_pixel", [], 3, "too small"), ("huge", [], 3, "size limit"),
    ("zero_depth", [], 3, "every depth pixel is 0"), ("absurd_scale", [], 3, "implausible"),
    ("photo", ["--distance-m", "-1"], 2, "--distance-m"), ("photo", ["--distance-m", "0"], 2, "--distance-m"),
    ("photo", ["--distance-m", "nan"], 2, "--distance-m"), ("photo", ["--distance-m", "1e9"], 2, "--distance-m"),
    ("photo", ["--form-factor", "1.8"], 2, "--form-factor"),
])
def test_screws_hostile_input(bad_sources, tmp_path, capsys, case, extra, code, msg):
    out = tmp_path / "x.json"
    rc, o, e = run(capsys, ["disassembly", "screws", str(bad_sources[case]), "--out", str(out), *extra])
    lines = [ln for ln in (o + e).splitlines() if ln.startswith("error:")]
    assert rc == code and len(lines) == 1 and msg in lines[0] and "Traceback" not in o + e, o + e
    assert not out.exists()


@pytest.mark.parametrize("argv, code, msg", [
    (["missing_dir"], 3, "no such frame"),
    (["--sources", "magic"], 2, "--sources"),
])
def test_screws_bad_input(lid_on, tmp_path, capsys, argv, code, msg):
    args = ["disassembly", "screws", str(lid_on / "top"), "--out", str(tmp_path / "x.json")]
    if argv[0] == "missing_dir":
        args[2] = str(tmp_path / "missing_dir")
    else:
        args += argv
    rc, o, e = run(capsys, args)
    assert rc == code and msg in e and "Traceback" not in e


def test_screws_rejects_a_corrupt_image(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    rc, o, e = run(capsys, ["disassembly", "screws", str(bad), "--out", str(tmp_path / "x.json")])
    assert rc == 3 and "not a readable image" in e and "Traceback" not in e


def test_bench_screws_quick(tmp_path, capsys):
    rc, o, e = run(capsys, ["bench", "disassembly-screws", "--quick", "--n", "2", "--out", str(tmp_path)])
    assert rc == 0, e
    s = json.loads((tmp_path / "summary.json").read_text())
    assert {"ap50", "precision", "recall", "variants", "ms_1200x900_median"} <= set(s) and s["drives"] == 2
    assert 0.0 <= s["ap50"] <= 1.0 and FULL in s["variants"] and s["variants"][FULL]["ap50"] == s["ap50"]
    with_centers = get_center_model(ScrewConfig().model_dir) is not None
    assert len(s["variants"]) == (5 if with_centers else 4)
