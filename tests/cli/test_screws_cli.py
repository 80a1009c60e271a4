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
from cellsight.sim.screw_data import load_top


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
    assert all("diameter_mm" not in s for s in doc["screws"])  # no scale -> no sizes in mm
    (p, r, *_), _ = _score(lid_on, doc)
    assert r >= 0.6  # the default radius range (4-16 px) still covers these heads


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
