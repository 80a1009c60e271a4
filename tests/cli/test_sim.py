"""``cellsight sim tuberack`` and ``cellsight bench sim``: output layout, reproducibility, one-line errors."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from cellsight.cli.main import main

BASE = ["--seed", "5", "--tubes", "3:5", "--types", "1:2", "--sensor", "ideal"]
VIEW_FILES = {"rgb.png", "depth.png", "camera.json", "instances.png", "classes.png"}


def hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def run_ok(argv: list[str]) -> None:
    assert main(argv) == 0, argv


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "run"
    run_ok(["sim", "tuberack", "--n", "2", "--out", str(out), *BASE])
    return out


def test_tuberack_writes_scene_folders(base_run):
    assert sorted(p.name for p in base_run.iterdir()) == ["scene_00000", "scene_00001"]
    for scene in base_run.iterdir():
        assert {p.name for p in scene.iterdir()} == {"global", "rack.yaml", "gt.json"}
        assert VIEW_FILES <= {p.name for p in (scene / "global").iterdir()}
        gt = json.loads((scene / "gt.json").read_text())
        assert gt["seed"] == 5 and gt["scene_index"] == int(scene.name[-5:]) and gt["sensor"] == "ideal"
        n = sum(map(sum, gt["occupancy"]))
        assert 3 <= n <= 5 and 1 <= len(gt["types_present"]) <= 2
        assert list(gt["views"]) == ["global"]
        assert json.loads((scene / "global" / "camera.json").read_text())["depth_scale"] == pytest.approx(1e-4)


def test_tuberack_output_message(tmp_path, capsys):
    run_ok(["sim", "tuberack", "--n", "1", "--out", str(tmp_path / "o"), *BASE])
    out = " ".join(capsys.readouterr().out.split())
    assert "wrote 1 tube-rack scan(s)" in out and "sensor ideal" in out


def test_local_views_for_every_occupied_slot(tmp_path, base_run):
    out = tmp_path / "lv"
    run_ok(["sim", "tuberack", "--n", "1", "--out", str(out), "--local-views", *BASE])
    scene = out / "scene_00000"
    gt = json.loads((scene / "gt.json").read_text())
    occ = {f"r{r}_c{c}" for r, row in enumerate(gt["occupancy"]) for c, v in enumerate(row) if v}
    assert occ and {p.name for p in (scene / "local").iterdir()} == occ
    for name in occ:
        assert VIEW_FILES <= {p.name for p in (scene / "local" / name).iterdir()}
    assert set(gt["views"]) == {"global"} | {f"local/{n}" for n in occ}
    # Local views leave the global view untouched.
    ref = hashes(base_run / "scene_00000" / "global")
    assert hashes(scene / "global") == ref


def test_workers_2_is_byte_identical_to_workers_1(tmp_path, base_run):
    out = tmp_path / "w2"
    run_ok(["sim", "tuberack", "--n", "2", "--out", str(out), "--workers", "2", *BASE])
    assert hashes(out) == hashes(base_run)


def test_start_reproduces_a_later_scene(tmp_path, base_run):
    out = tmp_path / "s1"
    run_ok(["sim", "tuberack", "--n", "1", "--start", "1", "--out", str(out), *BASE])
    assert [p.name for p in out.iterdir()] == ["scene_00001"]
    assert hashes(out / "scene_00001") == hashes(base_run / "scene_00001")


@pytest.mark.parametrize("extra, fragment", [
    (["--tubes", "9:3"], "--tubes"),
    (["--tubes", "abc"], "--tubes"),
    (["--tubes", "0:51"], "--tubes"),
    (["--sensor", "nope"], "unknown sensor 'nope'"),
    (["--type-names", "not_a_type"], "not_a_type"),
    (["--types", "3:3", "--type-names", "serum_red_13x100"], "--types"),
    (["--types", "0"], "--types"),
])
def test_bad_inputs_exit_2_with_one_line(tmp_path, capsys, extra, fragment):
    out = tmp_path / "bad"
    rc = main(["sim", "tuberack", "--n", "1", "--out", str(out), *BASE, *extra])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2, captured.err
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], captured.err
    assert "Traceback" not in captured.err + captured.out
    assert not out.exists()  # nothing is written before the arguments are checked


def test_types_beyond_catalogue_is_a_usage_error(tmp_path, capsys):
    rc = main(["sim", "tuberack", "--n", "1", "--out", str(tmp_path / "o"), "--sensor", "ideal", "--types", "13"])
    assert rc == 2, capsys.readouterr().err


def test_click_range_errors_exit_2(tmp_path, capsys):
    assert main(["sim", "tuberack", "--n", "0", "--out", str(tmp_path / "o")]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_missing_rack_file_exits_3(tmp_path, capsys):
    rc = main(["sim", "tuberack", "--n", "1", "--out", str(tmp_path / "o"), "--rack", str(tmp_path / "missing.yaml"),
               *BASE])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 3 and len(lines) == 1 and lines[0].startswith("error: ") and "missing.yaml" in lines[0], err
    assert "Traceback" not in err


def test_custom_rack_file(tmp_path):
    rack = tmp_path / "rack.yaml"
    rack.write_text("name: small\nrows: 2\ncols: 3\npitch_mm: [20.5, 21.0]\nslot_diameter_mm: 17.0\n"
                    "top_height_mm: 52.0\nsize_mm: [70.0, 50.0, 56.0]\n")
    out = tmp_path / "o"
    run_ok(["sim", "tuberack", "--n", "1", "--out", str(out), "--rack", str(rack), "--sensor", "ideal",
            "--tubes", "6", "--types", "1"])
    gt = json.loads((out / "scene_00000" / "gt.json").read_text())
    assert (gt["rows"], gt["cols"], gt["rack"]) == (2, 3, "small") and gt["occupancy"] == [[1, 1, 1], [1, 1, 1]]


def test_bench_sim_quick(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "sim", "--quick", "--frames", "1", "--runs", "1", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["benchmark"] == "sim" and s["fps"] > 0 and s["ms_per_frame"] > 0
    assert set(s["modes"]) == {"full", "no_shadows", "depth_labels_only"}
    for m in s["modes"].values():
        assert m["fps"] > 0 and len(m["runs_ms"]) == 1
    assert s["fps"] == s["modes"]["full"]["fps"] and s["resolution"] == [640, 480] and s["triangles"] > 0
    assert "fps" in capsys.readouterr().out
