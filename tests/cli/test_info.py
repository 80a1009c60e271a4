"""``cellsight info``: human and JSON output, --out, --version, and one-line errors with exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cellsight
from cellsight.cli.main import main


def _expected_depth(ff):
    valid = ff.depth_raw > 0
    d = ff.depth_raw[valid].astype(np.float32) * np.float32(ff.cam["depth_scale"])
    return valid, d


def test_info_human_output(make_frame_dir, capsys):
    ff = make_frame_dir()
    assert main(["info", str(ff.path)]) == 0
    out = " ".join(capsys.readouterr().out.split())  # rich may wrap long lines
    valid, d = _expected_depth(ff)
    assert "32x24 rgb + depth" in out
    assert "fx=30.00 fy=31.00 cx=15.50 cy=11.50" in out
    assert f"HFOV {np.degrees(2 * np.arctan2(16, 30.0)):.1f} deg" in out
    assert f"depth: {100 * valid.mean():.1f} % valid, min {d.min():.4f} m, median {np.median(d):.4f} m" in out
    assert f"max {d.max():.4f} m (scale 0.001)" in out


def test_info_json_matches_numpy(make_frame_dir, capsys):
    ff = make_frame_dir(T_world_camera=np.eye(4).tolist())
    assert main(["info", str(ff.path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    valid, d = _expected_depth(ff)
    assert s["depth"]["valid_fraction"] == pytest.approx(valid.mean(), abs=1e-12)
    assert s["depth"]["min_m"] == pytest.approx(float(d.min()), rel=1e-6)
    assert s["depth"]["median_m"] == pytest.approx(float(np.median(d)), rel=1e-6)
    assert s["depth"]["max_m"] == pytest.approx(float(d.max()), rel=1e-6)
    assert (s["width"], s["height"], s["has_rgb"], s["has_depth"], s["has_pose"]) == (32, 24, True, True, True)
    assert s["intrinsics"] == {k: ff.cam[k] for k in ("width", "height", "fx", "fy", "cx", "cy")}
    assert s["hfov_deg"] == pytest.approx(np.degrees(2 * np.arctan2(16, 30.0)))
    assert s["vfov_deg"] == pytest.approx(np.degrees(2 * np.arctan2(12, 31.0)))
    assert s["rgb_mean"] == ff.rgb.reshape(-1, 3).mean(axis=0).round(1).tolist()
    assert s["T_world_camera"] == np.eye(4).tolist() and s["path"] == str(ff.path)


def test_info_rgb_only_json(make_frame_dir, capsys):
    ff = make_frame_dir(depth=False)
    assert main(["info", str(ff.path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert "depth" not in s and s["has_depth"] is False and s["has_pose"] is False


def test_info_out_file(make_frame_dir, tmp_path, capsys):
    ff = make_frame_dir()
    out = tmp_path / "nested" / "dir" / "f.json"
    assert main(["info", str(ff.path), "--out", str(out)]) == 0
    human = capsys.readouterr().out
    assert "32x24" in human and not human.lstrip().startswith("{")
    written = json.loads(out.read_text())
    assert main(["info", str(ff.path), "--json"]) == 0
    assert written == json.loads(capsys.readouterr().out)


def test_quiet_suppresses_human_output(make_frame_dir, capsys):
    ff = make_frame_dir()
    assert main(["-q", "info", str(ff.path)]) == 0
    assert capsys.readouterr().out == ""
    assert main(["info", str(ff.path)]) == 0  # the flag does not stick
    assert "32x24" in capsys.readouterr().out


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"cellsight {cellsight.__version__}"


def test_errors_are_one_line_with_exit_code_3(bad_frame, request, capsys):
    bad_frame.xfail_if_known_bug(request, raises=False)  # today: "internal error", exit code 1
    rc = main(["info", str(bad_frame.path)])
    out, err = capsys.readouterr()
    assert rc == 3, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert bad_frame.fragment in lines[0] and "Traceback" not in err and out == ""


def test_out_file_unwritable(make_frame_dir, tmp_path, capsys):
    ff = make_frame_dir()
    (tmp_path / "blocker").write_text("")
    assert main(["info", str(ff.path), "--out", str(tmp_path / "blocker" / "f.json")]) == 3
    assert capsys.readouterr().err.startswith("error: ")


@pytest.mark.parametrize("argv", [["info", "{dir}", "--bogus"], ["info"], ["nosuchcommand"]])
def test_usage_errors_exit_2(make_frame_dir, capsys, argv):
    ff = make_frame_dir()
    rc = main([a.format(dir=ff.path) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2 and "internal error" not in err and "Traceback" not in err


def test_unknown_option_is_rejected(make_frame_dir, capsys):
    ff = make_frame_dir()
    assert main(["info", str(ff.path), "--bogus"]) != 0
    err = capsys.readouterr().err
    assert "--bogus" in err and "Traceback" not in err


@pytest.mark.parametrize("name", ["cam[/bold]", "cam[left]"])
def test_path_with_brackets(make_frame_dir, capsys, name):
    ff = make_frame_dir(name)
    assert main(["info", str(ff.path)]) == 0
    assert name in capsys.readouterr().out


def test_console_script_bad_dir(tmp_path):
    exe = Path(sys.executable).parent / "cellsight"
    r = subprocess.run([str(exe), "info", str(tmp_path / "nope")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3
    assert r.stderr.startswith("error: ") and "no such frame folder" in r.stderr
    assert "Traceback" not in r.stderr + r.stdout and len(r.stderr.splitlines()) == 1
