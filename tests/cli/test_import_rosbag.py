"""``cellsight import rosbag``: frame folders read back exactly (MCAP, sqlite3, ROS 1), pairing options, and every
documented error as exit 3 (2 for usage) with one line on stderr and nothing written."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from cellsight.cli.main import main  # noqa: E402
from cellsight.core.frame import load_frame  # noqa: E402


def _bags():  # the bag writers of tests/io/test_rosbag.py (test folders are not packages)
    path = Path(__file__).parents[1] / "io" / "test_rosbag.py"
    spec = importlib.util.spec_from_file_location("_rosbag_bags", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


B = _bags()


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def fails(capsys, argv: list[str], match: str, code: int = 3) -> str:
    rc, out, err = run(capsys, argv)
    assert rc == code, err
    err = err.strip()  # (a progress bar on a non-terminal stderr leaves a blank line when it stops)
    assert err.startswith("error: ") and "\n" not in err, err
    assert match in err, err
    return err


def frame_dirs(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir()) if out.exists() else []


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_realsense_bag_to_frame_folders(tmp_path, capsys, storage):
    specs, (rgbs, depths) = B.realsense_specs(3)
    bag = B.write_bag(tmp_path / ("rec.bag" if storage == "ros1" else "rec"), specs, storage)
    out = tmp_path / "frames"
    rc, text, err = run(capsys, ["import", "rosbag", str(bag), "--out", str(out)])
    assert rc == 0, err
    assert text.count("\n") == 1 and "wrote 3 frame(s)" in text and B.RGB_T in text and B.DEPTH_T in text
    assert "skipped 0 colour and 0 depth" in text
    assert frame_dirs(out) == ["000000", "000001", "000002"]
    for i in range(3):
        f = load_frame(out / f"{i:06d}")
        assert (f.intrinsics.fx, f.intrinsics.fy, f.intrinsics.cx, f.intrinsics.cy) == B.K
        assert f.intrinsics.distortion == B.D and f.intrinsics.shape == (B.H, B.W) and f.depth_scale == 0.001
        np.testing.assert_array_equal(f.rgb, rgbs[i])
        np.testing.assert_array_equal(f.depth_m, B.expected_depth(depths[i]))
        meta = json.loads((out / f"{i:06d}" / "meta.json").read_text())
        t = B.T0 + i * B.FRAME_NS
        assert meta["stamp"] == {"sec": t // 10**9, "nanosec": t % 10**9, "seconds": t / 1e9}
        assert meta["rgb_stamp"] == meta["stamp"] and meta["depth_stamp"]["nanosec"] == (t + 10**6) % 10**9
        assert meta["dt_ms"] == 1.0 and meta["bag"] == str(bag.absolute())
        assert meta["topics"] == {"rgb": B.RGB_T, "depth": B.DEPTH_T, "info": B.INFO_T}


def test_pairing_5ms_pairs_50ms_does_not_every_2(tmp_path, capsys):
    out = tmp_path / "o5"
    specs, _ = B.realsense_specs(1, depth_offset_ns=5_000_000)
    rc, _, err = run(capsys, ["import", "rosbag", str(B.write_bag(tmp_path / "b5", specs)), "--out", str(out)])
    assert rc == 0, err
    assert json.loads((out / "000000" / "meta.json").read_text())["dt_ms"] == 5.0
    specs, _ = B.realsense_specs(1, depth_offset_ns=50_000_000)
    bag50 = B.write_bag(tmp_path / "b50", specs)
    fails(capsys, ["import", "rosbag", str(bag50), "--out", str(tmp_path / "o50")], "no colour/depth pair within 20 ms")
    assert not (tmp_path / "o50").exists()
    rc, _, err = run(capsys, ["import", "rosbag", str(bag50), "--out", str(tmp_path / "o60"), "--max-dt-ms", "60"])
    assert rc == 0 and frame_dirs(tmp_path / "o60") == ["000000"]
    specs, _ = B.realsense_specs(5)
    out = tmp_path / "every"
    rc, text, _ = run(capsys, ["import", "rosbag", str(B.write_bag(tmp_path / "b", specs)), "--out", str(out),
                               "--every", "2"])
    assert rc == 0 and frame_dirs(out) == ["000000", "000001", "000002"] and "2 pair(s) by --every 2" in text
    stamps = [json.loads((out / n / "meta.json").read_text())["stamp"]["nanosec"] for n in frame_dirs(out)]
    assert stamps == [(B.T0 + i * B.FRAME_NS) % 10**9 for i in (0, 2, 4)]


def test_ambiguous_topics_and_the_option_that_resolves_them(tmp_path, capsys):
    specs, _ = B.realsense_specs(1)
    rgbs, _ = B.scene(1, seed=1)
    specs.append(B.img("/camera/infra1/image_rect_raw", B.T0, rgbs[0][..., 0], "mono8"))
    bag = B.write_bag(tmp_path / "b", specs)
    err = fails(capsys, ["import", "rosbag", str(bag), "--out", str(tmp_path / "o")], "--rgb-topic")
    assert B.RGB_T in err and "/camera/infra1/image_rect_raw" in err and "several colour image topics" in err
    rc, _, err = run(capsys, ["import", "rosbag", str(bag), "--out", str(tmp_path / "o"), "--rgb-topic", B.RGB_T])
    assert rc == 0, err


def test_input_errors(tmp_path, capsys):
    rgbs, depths = B.scene(1)
    colour, depth = B.img(B.RGB_T, B.T0, rgbs[0], "rgb8"), B.img(B.DEPTH_T, B.T0, depths[0], "16UC1")
    cinfo = B.info(B.INFO_T, B.T0)
    half = B.img(B.DEPTH_T, B.T0, depths[0][:, :4], "16UC1")
    cases = {
        "only_info": ([cinfo], "no usable colour image topic"),
        "no_info": ([colour, depth], "no CameraInfo topic"),
        "sizes": ([colour, half, cinfo], "but depth /camera/aligned_depth_to_color/image_raw is 4x6"),
        "info_size": ([colour, depth, B.info(B.INFO_T, B.T0, w=16, h=12)], f"CameraInfo {B.INFO_T} is 16x12"),
        "yuv": ([B.img(B.RGB_T, B.T0, rgbs[0][..., :2], "yuv422"), depth, cinfo], "(yuv422)"),
    }
    for name, (specs, match) in cases.items():
        bag = B.write_bag(tmp_path / name, specs)
        fails(capsys, ["import", "rosbag", str(bag), "--out", str(tmp_path / f"out_{name}")], match)
        assert not (tmp_path / f"out_{name}").exists()
    fails(capsys, ["import", "rosbag", str(tmp_path / "yuv"), "--out", str(tmp_path / "o"), "--rgb-topic", B.RGB_T],
          "unknown colour encoding 'yuv422'")
    fails(capsys, ["import", "rosbag", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], "no such bag")
    fails(capsys, ["import", "rosbag", str(tmp_path), "--out", str(tmp_path / "o")], "no metadata.yaml")


@pytest.mark.parametrize("name", ["junk.mcap", "junk.db3", "junk.bag", "truncated.mcap", "bad_yaml"])
def test_corrupt_bags(tmp_path, capsys, name):
    specs, _ = B.realsense_specs(2)
    good = B.write_bag(tmp_path / "good", specs)
    bag = tmp_path / name
    if name == "truncated.mcap":
        data = next(good.glob("*.mcap")).read_bytes()
        bag.write_bytes(data[: len(data) // 2])
    elif name == "bad_yaml":
        bag.mkdir()
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    else:
        bag.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    fails(capsys, ["import", "rosbag", str(bag), "--out", str(tmp_path / "o")], "not a readable bag")
    assert not (tmp_path / "o").exists()


def test_nothing_half_written_and_no_clobbering(tmp_path, capsys):
    import cv2

    rgbs, depths = B.scene(3)
    specs = []
    for i in range(3):
        t = B.T0 + i * B.FRAME_NS
        png = cv2.imencode(".png", rgbs[i])[1].tobytes() if i < 2 else b"\x89PNG\r\n\x1a\n garbage"
        specs += [B.comp(B.RGB_T, t, "png", png), B.img(B.DEPTH_T, t, depths[i], "16UC1"), B.info(B.INFO_T, t)]
    bag = B.write_bag(tmp_path / "b", specs)
    out = tmp_path / "existing"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    fails(capsys, ["import", "rosbag", str(bag), "--out", str(out)], "/camera/color/image_raw: CompressedImage (png)")
    assert frame_dirs(out) == ["notes.txt"]  # frames 0 and 1 were decoded, but nothing stays
    good, _ = B.realsense_specs(1)
    good_bag = B.write_bag(tmp_path / "g", good)
    rc, _, _ = run(capsys, ["import", "rosbag", str(good_bag), "--out", str(out)])
    assert rc == 0 and frame_dirs(out) == ["000000", "notes.txt"]
    fails(capsys, ["import", "rosbag", str(good_bag), "--out", str(out)], "000000: exists already", code=2)
    fails(capsys, ["import", "rosbag", str(good_bag), "--out", str(good_bag)], "overwrite the input", code=2)
