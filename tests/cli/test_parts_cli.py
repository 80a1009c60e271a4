"""``cellsight train parts``, ``disassembly analyze --parts-model`` and ``bench disassembly-parts``: outputs, exit
codes and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")

from cellsight.cli.main import main  # noqa: E402
from cellsight.segment.masknet.config import get_config  # noqa: E402
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene  # noqa: E402
from cellsight.train.parts import train  # noqa: E402

TINY = get_config("lite").with_(dim=32, depth=2, heads=2, taps=(1, 2), urd_channels=4, widths=(8, 16, 16, 32),
                                head_width=16, n_masks=8, dan_levels=(32,))


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def error_lines(out: str, err: str) -> list[str]:
    return [ln for ln in (out + err).splitlines() if ln.startswith("error:")]


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli_parts") / "parts_rgbxyz"
    train(out, "rgbxyz", drives=2, epochs=1, batch=1, input_size=(128, 96), time_limit_min=None, workers=1,
          model_config=TINY, log=lambda *a: None)
    meta = json.loads((out / "masknet.json").read_text())
    meta["decode"]["conf"] = 0.0  # untrained: keep every candidate
    (out / "masknet.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    cfg = HddConfig(stages=("no_platters",), brands=("brand_b",), image_size=(256, 192), sensor="ideal",
                    damaged_p=0.0, misplaced_p=0.0)
    return write_hdd_scene(tmp_path_factory.mktemp("cli_scene") / "s", 5, 0, cfg)


def test_analyze_with_parts_model(model, scene, tmp_path, capsys):
    out = tmp_path / "p.json"
    rc, o, e = run(capsys, ["disassembly", "analyze", str(scene), "--out", str(out), "--parts-model", str(model)])
    assert rc == 0, o + e
    doc = json.loads(out.read_text())
    assert doc["format"] == "cellsight-hdd-predicates/1" and "parts" not in doc["absent"] and doc["parts"]
    assert all("center_world_m" in p and p["image"] == "rgbd" for p in doc["parts"])
    assert "part(s) in the rgbd image" in " ".join(o.split())
    rc, o, e = run(capsys, ["disassembly", "analyze", str(scene), "--out", str(out), "--no-parts"])
    doc = json.loads(out.read_text())
    assert rc == 0 and "parts" in doc["absent"] and "parts" not in doc, o + e


def test_bench_quick_summary(model, tmp_path, capsys):
    out = tmp_path / "bench"
    rc, o, e = run(capsys, ["bench", "disassembly-parts", "--model", str(model), "--drives", "1", "--out", str(out),
                            "--conf", "0.05"])
    assert rc == 0, o + e
    s = json.loads((out / "summary.json").read_text())
    assert {"mask_ap", "ap50", "ap75", "ap_s", "ap_m", "ap_l", "per_class", "subsets"} <= set(s)
    assert s["variant"] == "rgbxyz" and s["image_size"] == [1024, 768] and 0 <= s["mask_ap"] <= 100
    assert s["conf"] == 0.05
    assert "ms per 1024x768 image" in o and "per class AP" in o


@pytest.mark.parametrize("case, code, word", [
    ("train_variant", 2, "--variant must be one of"),
    ("train_size", 2, "--size must be WxH"),
    ("train_size32", 2, "multiple of 32"),
    ("train_render_size", 2, "--render-size must be WxH"),
    ("analyze_missing_model", 3, "no such parts model folder"),
    ("analyze_not_a_model", 3, "not a parts model folder"),
    ("bench_missing_model", 3, "no such model folder"),
    ("bench_wrong_variant", 2, "is the rgbxyz variant"),
    ("bench_bad_variant", 2, "--variant must be one of"),
])
def test_bad_input_one_line_error(case, code, word, model, scene, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    t = str(tmp_path / "t")
    argv = {
        "train_variant": ["train", "parts", "--variant", "depth", "--out", t, "--drives", "2"],
        "train_size": ["train", "parts", "--size", "512", "--out", t, "--drives", "2"],
        "train_size32": ["train", "parts", "--size", "500x375", "--out", t, "--drives", "2"],
        "train_render_size": ["train", "parts", "--render-size", "big", "--out", t, "--drives", "2"],
        "analyze_missing_model": ["disassembly", "analyze", str(scene), "--out", str(tmp_path / "p.json"),
                                  "--parts-model", str(tmp_path / "nope")],
        "analyze_not_a_model": ["disassembly", "analyze", str(scene), "--out", str(tmp_path / "p.json"),
                                "--parts-model", str(tmp_path / "empty")],
        "bench_missing_model": ["bench", "disassembly-parts", "--model", str(tmp_path / "nope"), "--out", t],
        "bench_wrong_variant": ["bench", "disassembly-parts", "--model", str(model), "--variant", "rgb", "--out", t],
        "bench_bad_variant": ["bench", "disassembly-parts", "--variant", "xyz", "--out", t],
    }[case]
    rc, o, e = run(capsys, argv)
    lines = error_lines(o, e)
    assert rc == code and len(lines) == 1 and word in lines[0], o + e
    assert not (tmp_path / "t" / "data").exists()  # nothing rendered before the arguments were checked
