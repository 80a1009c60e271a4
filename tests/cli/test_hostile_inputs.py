"""Hostile inputs through the CLI (issue 28): every bad file gets one line on stderr naming the file and the field,
exit 3 (bad input) or 2 (usage); never a traceback, never "internal error", never a silent success."""

from __future__ import annotations

import io
import json
import os
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from cellsight.calib.points import apply
from cellsight.cli.main import main
from cellsight.core.errors import InputError
from cellsight.core.transforms import make_transform, to_xyz_quat

CAM = {"width": 32, "height": 24, "fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5, "depth_scale": 0.001}
PAIRS_HEADER = "camera_x,camera_y,camera_z,robot_x,robot_y,robot_z\n"


def run(capsys, argv: list[str], code: int, *fragments: str) -> str:
    """Run the CLI; assert the exit code and, on failure, one clean line on stderr holding every fragment."""
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "internal error" not in err, err
    assert rc == code, (rc, err)
    if code != 0:
        assert err.startswith("error: ") and err.count("\n") == 1, repr(err)
        for f in fragments:
            assert f in err, (f, err)
    return err


# -- 1. camera.json -------------------------------------------------------------------------------------------------

def _frame(tmp_path: Path, camera_text: str, name: str = "f") -> Path:
    p = tmp_path / name
    p.mkdir()
    (p / "camera.json").write_text(camera_text)
    depth = np.random.default_rng(0).integers(500, 1500, (24, 32)).astype(np.uint16)
    Image.fromarray(depth).save(p / "depth.png")
    return p


def _cam(**kw) -> str:
    return json.dumps({**CAM, **kw})


CAMERA_CASES = {
    "width_infinity": (_cam().replace('"width": 32', '"width": Infinity'), "width"),
    "width_nan": (_cam().replace('"width": 32', '"width": NaN'), "width"),
    "fx_nan": (_cam().replace('"fx": 30.0', '"fx": NaN'), "fx"),
    "fx_infinity": (_cam().replace('"fx": 30.0', '"fx": -Infinity'), "fx"),
    "width_string": (_cam(width="32"), "width"),
    "fx_string": (_cam(fx="30"), "fx"),
    "width_bool": (_cam(width=True), "width"),
    "fx_bool": (_cam(fx=True), "fx"),
    "width_fraction": (_cam(width=32.7), "width"),
    "width_negative": (_cam(width=-32), "width"),
    "width_zero": (_cam(width=0), "width"),
    "width_over_cap": (_cam(width=16385), "width"),
    "fx_1e300": (_cam(fx=1e300), "fx"),
    "fy_1e-300": (_cam(fy=1e-300), "fy"),
    "cx_1e300": (_cam(cx=1e300), "cx"),
    "cy_nan": (_cam().replace('"cy": 11.5', '"cy": NaN'), "cy"),
    "depth_scale_bool": (_cam(depth_scale=True), "depth_scale"),
    "distortion_string": (_cam(distortion="0 0 0 0 0"), "distortion"),
    "distortion_1e300": (_cam(distortion=[1e300, 0, 0, 0, 0]), "distortion"),
    "fx_list": (_cam(fx=[30.0]), "fx"),
    "fx_null": (_cam(fx=None), "fx"),
}


@pytest.mark.parametrize("case", list(CAMERA_CASES))
def test_bad_camera_json_is_one_line_naming_file_and_field(case, tmp_path, capsys):
    text, field = CAMERA_CASES[case]
    p = _frame(tmp_path, text)
    run(capsys, ["info", p], 3, str(p / "camera.json"), field)


def test_camera_json_with_bom_and_integral_float_size_loads(tmp_path, capsys):
    p = _frame(tmp_path, "\ufeff" + _cam(width=32.0))
    run(capsys, ["info", p], 0)


# -- 2. .npz frames -------------------------------------------------------------------------------------------------

def _depth_m() -> np.ndarray:
    return np.random.default_rng(0).uniform(0.5, 1.5, (24, 32)).astype(np.float32)


INTR = {"width": 32, "height": 24, "fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5}
NPZ_CASES = {
    "K_4_values": (dict(K=np.array([30.0, 31.0, 15.5, 11.5]), depth_m=_depth_m()), "K"),
    "K_with_skew": (dict(K=np.array([[30.0, 2, 15.5], [0, 31, 11.5], [0, 0, 1]]), depth_m=_depth_m()), "K"),
    "K_strings": (dict(K=np.array(list("abcdefghi")), depth_m=_depth_m()), "K"),
    "width_array": (dict(INTR, width=np.array([32, 32]), depth_m=_depth_m()), "width"),
    "fx_string": (dict(INTR, fx="thirty", depth_m=_depth_m()), "fx"),
    "depth_m_strings": (dict(INTR, depth_m=np.full((24, 32), "1.0")), "depth_m"),
    "depth_m_wrong_shape": (dict(INTR, depth_m=_depth_m()[:10]), "depth_m"),
    "depth_m_3d": (dict(INTR, depth_m=_depth_m()[None]), "depth_m"),
    "depth_m_1d": (dict(fx=30.0, fy=31.0, cx=15.5, cy=11.5, depth_m=_depth_m().ravel()), "depth_m"),
    "depth_m_int": (dict(INTR, depth_m=(_depth_m() * 1000).astype(np.int32)), "depth_m"),
    "depth_m_bool": (dict(INTR, depth_m=_depth_m() > 0), "depth_m"),
    "depth_m_complex": (dict(INTR, depth_m=_depth_m().astype(np.complex64)), "depth_m"),
    "depth_u16_3d": (dict(INTR, depth=np.full((24, 32, 2), 900, np.uint16)), "depth"),
    "rgb_1d": (dict(fx=30.0, fy=31.0, cx=15.5, cy=11.5, rgb=np.zeros(24, np.uint8)), "rgb"),
    "rgb_4_channels": (dict(INTR, rgb=np.zeros((24, 32, 4), np.uint8)), "rgb"),
    "camera_not_a_string": (dict(camera=np.array([1.0, 2.0]), depth_m=_depth_m()), "camera"),
    "meta_not_json": (dict(INTR, depth_m=_depth_m(), meta="{oops"), "meta"),
}


@pytest.mark.parametrize("case", list(NPZ_CASES))
def test_bad_npz_is_one_line_naming_file_and_field(case, tmp_path, capsys):
    arrays, field = NPZ_CASES[case]
    p = tmp_path / "f.npz"
    np.savez(p, **arrays)
    run(capsys, ["info", p], 3, str(p), field)


def test_npz_object_array_and_decompression_bomb_are_refused_unread(tmp_path, capsys):
    p = tmp_path / "obj.npz"
    np.savez(p, depth_m=np.array([None, 1.0], dtype=object), **INTR)
    run(capsys, ["info", p], 3, str(p), "depth_m", "Python objects")
    p = tmp_path / "bomb.npz"  # an .npy header claiming 16000 x 16000 x 3 (768 MB) over a few bytes
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "|u1", "fortran_order": False, "shape": (16000, 16000, 3)})
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("rgb.npy", header.getvalue() + b"\0" * 64)
    tracemalloc.start()
    try:
        run(capsys, ["info", p], 3, str(p), "rgb", "size limit")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6, peak


def test_valid_npz_with_K_loads(tmp_path, capsys):
    K = np.array([[30.0, 0, 15.5], [0, 31, 11.5], [0, 0, 1]])
    np.savez(tmp_path / "ok.npz", K=K, depth_m=_depth_m())
    run(capsys, ["info", tmp_path / "ok.npz"], 0)


# -- 3. rack.yaml ---------------------------------------------------------------------------------------------------

RACK = {"name": "r", "rows": "5", "cols": "10", "pitch_mm": "[20.5, 21.0]", "slot_diameter_mm": "17.0",
        "top_height_mm": "52.0", "size_mm": "[222.0, 118.0, 56.0]"}
RACK_CASES = {
    "pitch_nan": ({"pitch_mm": "[.nan, 21.0]"}, "pitch_mm"),
    "pitch_3_values": ({"pitch_mm": "[20.5, 21.0, 3]"}, "pitch_mm"),
    "size_2_values": ({"size_mm": "[222.0, 118.0]"}, "size_mm"),
    "size_4_values": ({"size_mm": "[222.0, 118.0, 56.0, 1.0]"}, "size_mm"),
    "rows_fraction": ({"rows": "2.7"}, "rows"),
    "rows_string": ({"rows": "'5'"}, "rows"),
    "rows_bool": ({"rows": "true"}, "rows"),
    "rows_over_cap": ({"rows": "65", "size_mm": "[222.0, 1500.0, 56.0]"}, "rows"),
    "size_22_m": ({"size_mm": "[22000.0, 118.0, 56.0]"}, "size_mm"),
    "pitch_tiny": ({"pitch_mm": "[0.5, 0.5]", "slot_diameter_mm": "0.4"}, "pitch_mm"),
    "pitch_huge": ({"pitch_mm": "[500, 21]"}, "pitch_mm"),
    "top_infinite": ({"top_height_mm": ".inf"}, "top_height_mm"),
    "top_above_rack": ({"top_height_mm": "80"}, "top_height_mm"),
    "slot_wider_than_pitch": ({"slot_diameter_mm": "25"}, "slot_diameter_mm"),
    "rows_missing": ({"rows": None}, "rows"),
}


def _rack(tmp_path: Path, **kw) -> Path:
    p = tmp_path / "rack.yaml"
    p.write_text("".join(f"{k}: {v}\n" for k, v in {**RACK, **kw}.items() if v is not None))
    return p


@pytest.mark.parametrize("case", list(RACK_CASES))
def test_bad_rack_yaml_is_one_line_naming_file_and_field(case, tmp_path, capsys):
    override, field = RACK_CASES[case]
    p = _rack(tmp_path, **override)
    run(capsys, ["sim", "tuberack", "--rack", p, "--out", tmp_path / "o"], 3, str(p), field)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("content", [b"\x00\xff\xfe\x89PNG\r\n" * 20, b"rows: 5\x00\x01\x02\n", b"- 1\n- 2\n"])
def test_binary_or_non_mapping_rack_yaml(content, tmp_path, capsys):
    p = tmp_path / "rack.yaml"
    p.write_bytes(content)
    run(capsys, ["sim", "tuberack", "--rack", p, "--out", tmp_path / "o"], 3, str(p))


def test_a_22_m_rack_is_refused_before_anything_is_allocated(tmp_path, capsys):
    """500 x 1000 slots of 22 mm: rendering it once took the machine's memory. Now: refused from its numbers."""
    p = _rack(tmp_path, rows="500", cols="1000", pitch_mm="[22.0, 22.0]", size_mm="[22000.0, 11000.0, 56.0]")
    tracemalloc.start()
    try:
        run(capsys, ["sim", "tuberack", "--rack", p, "--out", tmp_path / "o"], 3, str(p), "rows")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6, peak


# -- 4. calibration -------------------------------------------------------------------------------------------------

def _pairs(n: int = 8, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    T = make_transform(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-1, 1, 3))
    P = rng.uniform(-0.4, 0.4, (n, 3)) + [0, 0, 1.2]
    return P, apply(T, P) + rng.normal(0, 0.0005, (n, 3))


def _csv(path: Path, P: np.ndarray, Q: np.ndarray, prefix: str = "") -> Path:
    with path.open("w", encoding="utf-8") as f:
        f.write(prefix + PAIRS_HEADER)
        np.savetxt(f, np.hstack([P, Q]), delimiter=",", fmt="%.17g")
    return path


@pytest.mark.parametrize("case, fragment", [
    ("huge", "beyond 100 m"), ("nan", "NaN"), ("inf", "infinite"), ("two", "at least 3"),
    ("collinear", "collinear"), ("coincide", "collinear"), ("pinv_coplanar", "coplanar"),
])
def test_bad_point_pairs(case, fragment, tmp_path, capsys):
    P, Q = _pairs()
    method = "kabsch"
    if case == "huge":
        P, Q = P * 1e200, Q * 1e200
    elif case == "nan":
        P[3, 1] = np.nan
    elif case == "inf":
        Q[5, 2] = np.inf
    elif case == "two":
        P, Q = P[:2], Q[:2]
    elif case == "collinear":
        P = np.outer(np.linspace(0.1, 1, 8), [1.0, 2.0, 3.0])
    elif case == "coincide":
        Q[:] = Q[0]
    elif case == "pinv_coplanar":
        P[:, 2], method = 1.2, "pinv"
    p = _csv(tmp_path / "pairs.csv", P, Q)
    run(capsys, ["calibrate", "points", p, "--out", tmp_path / "T.json", "--method", method], 3, str(p), fragment)
    assert not (tmp_path / "T.json").exists()


@pytest.mark.parametrize("text, fragment", [
    (PAIRS_HEADER + "0,0,1,1,1,1\n1,2,3\n", "line 3 has 3 values"),
    (PAIRS_HEADER + "0,0,1,1,1,1,9,9\n", "line 2 has 8 values"),
    (PAIRS_HEADER + "0,0,1,1,x,1\n", "robot_y is non-numeric"),
    (PAIRS_HEADER.replace(",", ";") + "0;0;1;1;1;1\n", ";-separated"),
    ("", "missing column"),
    (PAIRS_HEADER + "0,0,1\x00,1,1,1\n", "line 2: camera_z is non-numeric"),
])
def test_malformed_pairs_csv(text, fragment, tmp_path, capsys):
    p = tmp_path / "pairs.csv"
    p.write_text(text)
    run(capsys, ["calibrate", "points", p, "--out", tmp_path / "T.json"], 3, str(p), fragment)


def test_pairs_csv_with_a_bom_gives_the_same_result(tmp_path, capsys):
    P, Q = _pairs()
    run(capsys, ["calibrate", "points", _csv(tmp_path / "a.csv", P, Q), "--out", tmp_path / "a.json"], 0)
    run(capsys, ["calibrate", "points", _csv(tmp_path / "b.csv", P, Q, "\ufeff"), "--out", tmp_path / "b.json"], 0)
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    assert a == b and a["n_pairs"] == 8


def test_out_may_not_overwrite_the_plot_or_the_input(tmp_path, capsys):
    P, Q = _pairs()
    pairs = _csv(tmp_path / "pairs.csv", P, Q)
    before = pairs.read_bytes()
    (tmp_path / "T.png").write_bytes(b"keep me")
    run(capsys, ["calibrate", "points", pairs, "--out", tmp_path / "T.png"], 2, "T.png", "residual plot")
    assert (tmp_path / "T.png").read_bytes() == b"keep me"
    run(capsys, ["calibrate", "points", pairs, "--out", pairs], 2, "overwrite the input")
    assert pairs.read_bytes() == before
    png_named_input = _csv(tmp_path / "R.png", P, Q)  # the plot of --out R.json would replace it
    run(capsys, ["calibrate", "points", png_named_input, "--out", tmp_path / "R.json"], 2, "overwrite the input")


def test_200_000_pairs_finish_with_an_exact_leave_one_out(tmp_path, capsys):
    """Leave-one-out used to refit n times (quadratic: hours for 200 000 pairs); it is O(n) now."""
    P, Q = _pairs(200_000, seed=1)
    p = _csv(tmp_path / "pairs.csv", P, Q)
    run(capsys, ["calibrate", "points", p, "--out", tmp_path / "T.json"], 0)
    d = json.loads((tmp_path / "T.json").read_text())
    assert d["n_pairs"] == 200_000 and len(d["leave_one_out_mm"]["per_pair"]) == 200_000
    assert d["leave_one_out_mm"]["mean"] >= d["mean_mm"] and d["mean_mm"] < 1.5  # sigma 0.5 mm per axis


def _write_board(tmp_path: Path) -> Path:
    p = tmp_path / "board.yaml"
    p.write_text("squares_x: 7\nsquares_y: 5\nsquare_length_m: 0.04\nmarker_length_m: 0.03\n")
    return p


@pytest.mark.parametrize("poses, fragment", [
    ([{"xyz": [0, 0, 0]}] * 3, "quat_xyzw"),
    ([{"xyz": [0, 0], "quat_xyzw": [0, 0, 0, 1]}] * 3, "xyz must have 3 values"),
    ([{"xyz": "abc", "quat_xyzw": [0, 0, 0, 1]}] * 3, "xyz"),
    ([{"xyz": [0, 0, 0], "quat_xyzw": [0, 0, 0, 0]}] * 3, "quaternion"),
    ([{"xyz": [0, 0, float("nan")], "quat_xyzw": [0, 0, 0, 1]}] * 3, "xyz[2]"),
    ([np.eye(3).tolist()] * 3, "pose 0"),
    ({"poses": 3}, "list of poses"),
])
def test_bad_handeye_pose_files(poses, fragment, tmp_path, capsys):
    p = tmp_path / "poses.json"
    p.write_text(json.dumps(poses))
    (tmp_path / "frames").mkdir()
    run(capsys, ["calibrate", "handeye", tmp_path / "frames", "--poses", p, "--board", _write_board(tmp_path),
                 "--out", tmp_path / "T.json"], 3, str(p), fragment)


def test_binary_poses_csv(tmp_path, capsys):
    p = tmp_path / "poses.csv"
    p.write_bytes(b"\xff\xfe\x00" * 50)
    (tmp_path / "frames").mkdir()
    run(capsys, ["calibrate", "handeye", tmp_path / "frames", "--poses", p, "--board", _write_board(tmp_path),
                 "--out", tmp_path / "T.json"], 3, str(p))


@pytest.fixture(scope="module")
def handeye_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("he") / "run"
    assert main(["sim", "handeye", "--n", "5", "--seed", "5", "--out", str(out)]) == 0
    return out


def _motionless(kind: str, n: int = 5) -> list:
    rng = np.random.default_rng(0)
    if kind == "identical":
        return [np.eye(4).tolist()] * n
    if kind == "translations":
        return [make_transform(None, rng.uniform(-0.3, 0.3, 3)).tolist() for _ in range(n)]
    # one axis: rotations about z only (the translation of X along z is undetermined)
    Ts = [make_transform(Rotation.from_euler("z", a).as_matrix(), rng.uniform(-0.3, 0.3, 3))
          for a in np.linspace(0, 1.5, n)]
    return [{"xyz": to_xyz_quat(T)[0].tolist(), "quat_xyzw": to_xyz_quat(T)[1].tolist()} for T in Ts]


@pytest.mark.parametrize("kind, fragment", [
    ("identical", "do not rotate"), ("translations", "do not rotate"), ("one_axis", "same axis"),
])
def test_handeye_without_motion_is_degenerate_not_ok(kind, fragment, handeye_run, tmp_path, capsys):
    p = tmp_path / "poses.json"
    p.write_text(json.dumps(_motionless(kind)))
    run(capsys, ["calibrate", "handeye", handeye_run / "frames", "--poses", p, "--board",
                 handeye_run / "board.yaml", "--out", tmp_path / "T.json"], 3, str(p), "degenerate", fragment)
    assert not (tmp_path / "T.json").exists()


def test_handeye_out_may_not_overwrite_its_inputs(handeye_run, tmp_path, capsys):
    args = ["calibrate", "handeye", handeye_run / "frames", "--poses", handeye_run / "poses.json", "--board",
            handeye_run / "board.yaml", "--out"]
    before = (handeye_run / "poses.json").read_bytes()
    run(capsys, [*args, handeye_run / "poses.json"], 2, "overwrite the input")
    run(capsys, [*args, tmp_path / "T.png"], 2, "residual plot")
    assert (handeye_run / "poses.json").read_bytes() == before
    run(capsys, [*args, tmp_path / "T.json"], 0)  # the valid run still works


# -- 5. the CLI itself ----------------------------------------------------------------------------------------------

def test_errors_go_to_stderr_with_quiet(tmp_path, capsys):
    rc = main(["-q", "info", str(tmp_path / "nope")])
    out, err = capsys.readouterr()
    assert rc == 3 and out == "" and err == f"error: {tmp_path / 'nope'}: no such frame folder or file\n"


@pytest.mark.parametrize("argv, fragment", [
    (["info"], "Missing argument"), (["info", "x", "--bogus"], "No such option"), (["nosuch"], "No such command"),
    (["calibrate", "points", "p.csv", "--out", "T.json", "--threshold-mm", "-1"], "--threshold-mm"),
])
def test_usage_errors_are_one_line_exit_2(argv, fragment, capsys):
    err = run(capsys, argv, 2, fragment)
    assert "--help" in err


def test_out_equal_to_the_frame_input_is_refused(tmp_path, capsys):
    p = _frame(tmp_path, _cam())
    before = (p / "camera.json").read_bytes()
    run(capsys, ["info", p, "--out", p / "camera.json"], 2, "overwrite the input")
    assert (p / "camera.json").read_bytes() == before


def test_keyboard_interrupt_exits_130_with_one_line(monkeypatch, capsys):
    import cellsight.cli.info as info

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "load_frame", interrupted)
    assert main(["info", "x"]) == 130
    assert capsys.readouterr().err == "interrupted\n"


def test_closed_stdout_is_not_an_error(monkeypatch, capsys):
    import cellsight.cli.info as info

    def pipe_closed(*a, **k):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(info, "load_frame", pipe_closed)
    assert main(["info", "x"]) == 141
    assert capsys.readouterr().err == ""


def test_library_warnings_do_not_print_before_our_error(monkeypatch, capsys):
    import cellsight.cli.info as info

    def noisy(*a, **k):
        with np.errstate(all="warn"):
            np.log(np.zeros(2))
            np.float32(3e38) * np.float32(10)
        warnings.warn("decompression bomb", Image.DecompressionBombWarning, stacklevel=1)
        raise InputError("frame/camera.json: fx must be finite, got nan")

    monkeypatch.setattr(info, "load_frame", noisy)
    run(capsys, ["info", "frame"], 3, "frame/camera.json: fx")


def _png_with_bad_iccp(size: tuple[int, int]) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size).save(buf, format="PNG")
    b = buf.getvalue()
    data = b"x\x00\x00garbage"  # a truncated ICC profile: libpng warns "iCCP: too short" on stderr
    chunk = struct.pack(">I", len(data)) + b"iCCP" + data + struct.pack(">I", zlib.crc32(b"iCCP" + data))
    return b[:33] + chunk + b[33:]


def test_libpng_warnings_do_not_print_before_our_error(tmp_path, capfd):
    p = tmp_path / "f"
    p.mkdir()
    (p / "camera.json").write_text(_cam(width=33))
    (p / "rgb.png").write_bytes(_png_with_bad_iccp((32, 24)))
    rc = main(["info", str(p)])
    err = capfd.readouterr().err
    assert rc == 3 and err == f"error: {p / 'rgb.png'} is 32x24 but camera.json says 33x24\n", err


def test_ctrl_c_in_a_real_process_exits_130(tmp_path):
    """SIGINT while a command runs: exit 130 and the one line "interrupted", nothing else on stderr."""
    exe = Path(sys.executable).with_name("cellsight")
    out = tmp_path / "scans"
    proc = subprocess.Popen([str(exe), "-q", "sim", "tuberack", "--n", "50", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):  # until the command itself runs (it creates --out first), not during imports
            if out.exists() or proc.poll() is not None:
                break
            time.sleep(0.1)
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and err == "interrupted\n", (proc.returncode, err)


# -- negative seeds: a usage error before anything runs or is written ------------------------------------------------

@pytest.mark.parametrize("argv", [
    ["sim", "tuberack", "--n", "1", "--seed", "-1", "--out", "OUT"],
    ["sim", "handeye", "--n", "3", "--seed", "-1", "--out", "OUT"],
    ["sim", "pallet", "--n", "1", "--seed", "-1", "--out", "OUT"],
    ["sim", "hdd", "--n", "1", "--seed", "-1", "--out", "OUT"],
    ["tuberack", "scan", "--sim", "--seed", "-1", "--out", "OUT"],
    ["depalletize", "run", "--sim", "--seed", "-1", "--out", "OUT"],
    ["collect", "random-state", "--seed", "-1", "--out", "OUT"],
])
def test_negative_seed_is_a_usage_error(capsys, tmp_path, argv):
    out = tmp_path / "out"
    run(capsys, [out if a == "OUT" else a for a in argv], 2, "--seed")
    assert not out.exists()


# -- outputs (item 5): atomic, checked before anything is written; leftovers of the review -------------------------

def _tree(root: Path) -> dict[str, str]:
    """Every path under ``root`` with a hash of its bytes ("<dir>" for folders): what a refused run must not change."""
    import hashlib

    return {str(p.relative_to(root)): "<dir>" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))}


def _no_temp_files(root: Path) -> None:
    left = [p for p in root.rglob("*") if p.name.endswith(".tmp")]
    assert not left, left


@pytest.fixture
def state_json(tmp_path) -> Path:
    p = tmp_path / "in" / "state.json"
    assert main(["-q", "collect", "random-state", "--tubes", "4", "--seed", "1", "--out", str(p)]) == 0
    return p


def _sim_scan(tmp_path: Path) -> Path:
    out = tmp_path / "in" / "sim"
    assert main(["-q", "sim", "tuberack", "--n", "1", "--tubes", "3", "--types", "1", "--sensor", "ideal",
                 "--out", str(out)]) == 0
    return out


FILE_AS_FOLDER = {  # OUT is a path below a plain file
    "sim tuberack": ["sim", "tuberack", "--n", "1", "--sensor", "ideal", "--out", "OUT"],
    "sim handeye": ["sim", "handeye", "--n", "3", "--out", "OUT"],
    "record": ["record", "--camera", "sim", "--n", "1", "--out", "OUT"],
    "collect random-state": ["collect", "random-state", "--out", "OUT"],
    "collect rearrange": ["collect", "rearrange", "--initial", "STATE", "--steps", "1", "--depth-only", "--out", "OUT"],
    "info --out": ["info", "FRAME", "--out", "OUT"],
    "calibrate points --out": ["calibrate", "points", "PAIRS", "--out", "OUT"],
    "bench sim --out": ["bench", "sim", "--quick", "--out", "OUT"],
    "types backup": ["types", "backup", "OUT", "--library", "LIB"],
}


def _fill(argv: list[str], tmp_path: Path, out: Path, state: Path | None = None) -> list:
    subst: dict[str, Any] = {"OUT": out, "STATE": state}
    (tmp_path / "in").mkdir(exist_ok=True)
    if "FRAME" in argv:
        subst["FRAME"] = _frame(tmp_path / "in", _cam())
    if "PAIRS" in argv:
        subst["PAIRS"] = _csv(tmp_path / "in" / "pairs.csv", *_pairs())
    if "LIB" in argv:
        from cellsight.recognize.library import TypeLibrary

        TypeLibrary(tmp_path / "in" / "lib.sqlite").close()
        subst["LIB"] = tmp_path / "in" / "lib.sqlite"
    return [subst.get(a, a) for a in argv]


@pytest.mark.parametrize("case", list(FILE_AS_FOLDER))
def test_output_below_a_file_is_one_line_exit_3(case, tmp_path, capsys, state_json):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder\n")
    argv = _fill(FILE_AS_FOLDER[case], tmp_path, blocker / "sub" / "out.json", state_json)
    before = _tree(tmp_path)
    run(capsys, argv, 3, str(blocker))
    assert _tree(tmp_path) == before
    _no_temp_files(tmp_path)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
@pytest.mark.parametrize("case", ["sim tuberack", "record", "collect random-state", "collect rearrange", "info --out",
                                  "calibrate points --out", "types backup"])
def test_read_only_output_location_is_one_line_exit_3(case, tmp_path, capsys, state_json):
    ro = tmp_path / "ro"
    ro.mkdir()
    argv = _fill(FILE_AS_FOLDER[case], tmp_path, ro / "out.json", state_json)
    ro.chmod(0o555)
    try:
        run(capsys, argv, 3, "cannot write")
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


@pytest.mark.parametrize("case", list(FILE_AS_FOLDER))
def test_read_only_location_is_refused_before_anything_runs(case, tmp_path, capsys, state_json, monkeypatch):
    """What the skipped test above checks, for root too: os.access says the folder is read-only."""
    ro = tmp_path / "ro"
    ro.mkdir()
    argv = _fill(FILE_AS_FOLDER[case], tmp_path, ro / "sub" / "out.json", state_json)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == ro and mode & os.W_OK
                        else real_access(p, mode, **k))
    before = _tree(tmp_path)
    run(capsys, argv, 3, "cannot write", "read-only")
    assert _tree(tmp_path) == before


def test_a_write_failing_midway_leaves_neither_a_temp_file_nor_a_changed_target(tmp_path, capsys, monkeypatch):
    """Read-only as root, a full disk: the rename never happens, the temp file goes, the old result stays."""
    import cellsight.core.files as files

    p = _frame(tmp_path, _cam())
    out = tmp_path / "summary.json"
    out.write_text("old result\n")
    before = _tree(tmp_path)

    def no_space(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "replace", no_space)
    run(capsys, ["info", p, "--out", out], 3, str(out), "cannot write", "No space left")
    assert _tree(tmp_path) == before
    _no_temp_files(tmp_path)


def test_outputs_are_written_by_rename_with_the_usual_mode(tmp_path, capsys):
    p = _frame(tmp_path, _cam())
    out = tmp_path / "new" / "summary.json"
    run(capsys, ["info", p, "--out", out], 0)
    assert json.loads(out.read_text())["width"] == 32
    mask = os.umask(0o022)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask
    _no_temp_files(tmp_path)


@pytest.mark.parametrize("argv", [
    ["info", "FRAME", "--out", "DIR"],
    ["calibrate", "points", "PAIRS", "--out", "DIR"],
    ["collect", "random-state", "--out", "DIR"],
    ["types", "backup", "DIR", "--library", "LIB"],
])
def test_an_output_file_that_is_an_existing_folder_is_refused(argv, tmp_path, capsys):
    d = tmp_path / "existing"
    d.mkdir()
    (d / "keep.txt").write_text("keep\n")
    argv = [d if a == "DIR" else a for a in _fill(argv, tmp_path, d)]
    before = _tree(tmp_path)
    run(capsys, argv, 2, str(d), "folder")
    assert _tree(tmp_path) == before


def test_an_output_folder_equal_to_an_input_is_refused(tmp_path, capsys, state_json):
    before = _tree(tmp_path)
    run(capsys, ["collect", "rearrange", "--initial", state_json, "--steps", "1", "--out", state_json], 2,
        "overwrite the input")
    run(capsys, ["record", "--camera", "sim", "--initial", state_json, "--out", state_json], 2, "overwrite the input")
    assert _tree(tmp_path) == before


def test_export_into_its_own_source_is_refused(tmp_path, capsys):
    src = _sim_scan(tmp_path)
    frame = src / "scene_00000" / "global"
    before = _tree(tmp_path)
    for kind in ("coco", "yolo"):
        run(capsys, ["export", kind, src, "--out", src], 2, "overwrite the input")
        run(capsys, ["export", kind, src, "--out", frame], 2, "overwrite the input")
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("kind", ["coco", "yolo"])
def test_export_below_a_file_is_one_line_exit_3(kind, tmp_path, capsys):
    src = _sim_scan(tmp_path)
    blocker = tmp_path / "blocker"
    blocker.write_text("x\n")
    before = _tree(tmp_path)
    run(capsys, ["export", kind, src, "--out", blocker / "ds"], 3, str(blocker))
    run(capsys, ["export", kind, src, "--out", blocker], 3, str(blocker), "not a folder")
    assert _tree(tmp_path) == before
    _no_temp_files(tmp_path)


def test_collect_resume_over_a_frame_folder_without_gt_json_is_refused_untouched(tmp_path, capsys, state_json):
    """A frame folder without gt.json (not one this run wrote: frames appear by rename, gt.json inside) used to make
    the rename fail with "internal error" and leave .000001.tmp behind."""
    out = tmp_path / "ds"
    argv = ["-q", "collect", "rearrange", "--initial", state_json, "--seed", "2", "--depth-only", "--out", out]
    run(capsys, [*argv, "--steps", "1"], 0)
    (out / "frames" / "000001" / "gt.json").unlink()
    before = _tree(tmp_path)
    run(capsys, [*argv, "--steps", "2"], 3, "000001", "without gt.json")
    assert _tree(tmp_path) == before
    _no_temp_files(tmp_path)


def test_a_failed_frame_write_leaves_no_temp_folder(tmp_path, capsys, state_json, monkeypatch):
    import cellsight.hw.collect as hc

    def broken(frame, path, extra_meta=None):
        Path(path).mkdir(parents=True)
        (Path(path) / "camera.json").write_text("{")
        raise OSError(28, "No space left on device", str(Path(path) / "rgb.png"))

    monkeypatch.setattr(hc, "save_frame", broken)
    out = tmp_path / "ds"
    run(capsys, ["collect", "rearrange", "--initial", state_json, "--steps", "1", "--depth-only", "--out", out], 3,
        "cannot write", "No space left")
    _no_temp_files(tmp_path)
    assert not (out / "frames" / "000000").exists()


def test_read_json_accepts_a_bom_and_refuses_deep_nesting(tmp_path, capsys, state_json):
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + state_json.read_bytes())
    run(capsys, ["record", "--camera", "sim", "--n", "1", "--initial", bom, "--out", tmp_path / "rec"], 0)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    before = _tree(tmp_path)
    run(capsys, ["record", "--camera", "sim", "--initial", deep, "--out", tmp_path / "rec2"], 3, str(deep), "JSON")
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n\x00\xff\xfe" * 30, "xarm: {ip: 1}\n".encode("utf-16")])
def test_binary_cell_yaml_is_one_line_exit_3(content, tmp_path, capsys, state_json):
    cell = tmp_path / "cell.yaml"
    cell.write_bytes(content)
    before = _tree(tmp_path)
    run(capsys, ["collect", "rearrange", "--initial", state_json, "--steps", "1", "--cell", cell,
                 "--out", tmp_path / "ds"], 3, str(cell))
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("argv, fragment", [
    (["--width", "0"], "--width"),
    (["--height", "-5"], "--height"),
    (["--width", "99999"], "--width"),
    (["--camera", "sim", "--width", "640"], "RealSense"),
])
def test_record_sizes_are_checked_not_ignored(argv, fragment, tmp_path, capsys):
    run(capsys, ["record", *argv, "--out", tmp_path / "rec"], 2, fragment)
    assert not (tmp_path / "rec").exists()


def test_train_masknet_resume_without_a_checkpoint_is_refused(tmp_path, capsys):
    pytest.importorskip("torch")
    out = tmp_path / "mn"
    run(capsys, ["train", "masknet", "--resume", "--pallets", "2", "--val", "1", "--epochs", "1", "--out", out], 3,
        "checkpoint.pt", "--resume")
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["types", "show", "99999999999999999999"],
    ["types", "show", "0"],
    ["types", "name", "99999999999999999999", "x"],
    ["types", "merge", "1", "99999999999999999999"],
    ["types", "delete", "-99999999999999999999"],
])
def test_type_ids_out_of_range_are_usage_errors(argv, tmp_path, capsys):
    from cellsight.recognize.library import TypeLibrary

    lib = tmp_path / "lib.sqlite"
    TypeLibrary(lib).close()
    before = _tree(tmp_path)
    run(capsys, [*argv, "--library", lib], 2)
    assert _tree(tmp_path) == before


def test_tuberack_and_depalletize_outputs_are_checked_first(capsys, tmp_path):
    """scan below a file (exit 3), an overlay or plan that would replace a folder (exit 2); nothing written."""
    blocker = tmp_path / "afile"
    blocker.write_text("keep")
    run(capsys, ["tuberack", "scan", "--sim", "--out", blocker / "scan"], 3, "cannot write")
    folder = tmp_path / "folder"
    folder.mkdir()
    frame = _frame(tmp_path, _cam())
    run(capsys, ["tuberack", "occupancy", frame, "--overlay", folder], 2, "overlay", "folder")
    run(capsys, ["depalletize", "plan", frame, "--out", folder], 2, "plan", "folder")
    run(capsys, ["depalletize", "plan", frame, "--out", tmp_path / "p.json", "--overlay", folder], 2, "overlay")
    assert blocker.read_text() == "keep" and not any(folder.iterdir()) and not (tmp_path / "p.json").exists()
