"""Hand-eye calibration: exact synthetic AX = XB, simulated ChArUco runs (both modes), pose files, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellsight.calib.board import CharucoSpec, detect_board_pose
from cellsight.calib.handeye import HAND_EYE, ROBOT_WORLD, calibrate_handeye, load_poses
from cellsight.cli.main import main
from cellsight.core.errors import ConfigError, InputError, NoDataError, UsageError
from cellsight.core.transforms import invert, make_transform, to_xyz_quat
from cellsight.sim.scenes.board import simulate_handeye


def _err(T_est, T_true):
    d = invert(T_true) @ T_est
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(ang), 1000 * float(np.linalg.norm(d[:3, 3]))


def _random_T(rng, t_scale=0.3):
    return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-t_scale, t_scale, 3))


@pytest.mark.parametrize("mode", ["eye_in_hand", "eye_to_hand"])
def test_exact_synthetic_poses_are_solved_by_every_method(mode):
    rng = np.random.default_rng(0)
    X, Y = _random_T(rng, 0.1), _random_T(rng, 0.5)  # hand-eye and the constant board pose
    A = [_random_T(rng) for _ in range(12)]
    if mode == "eye_in_hand":  # A X B = Y  ->  B = X^-1 A^-1 Y
        B = [invert(X) @ invert(a) @ Y for a in A]
    else:  # A^-1 X B = Y  ->  B = X^-1 A Y
        B = [invert(X) @ a @ Y for a in A]
    res = calibrate_handeye(A, B, mode, "all")
    expected = set(HAND_EYE) | (set(ROBOT_WORLD) if mode == "eye_in_hand" else set())
    assert set(res.methods) == expected
    for name, r in res.methods.items():
        assert r.T is not None, name
        rot, trans = _err(r.T, X)
        assert rot < 1e-3 and trans < 1e-2, (name, rot, trans)
        assert r.trans_mm < 1e-2
    d = res.to_json()
    assert d["method"] in expected and ("T_gripper_camera" if mode == "eye_in_hand" else "T_base_camera") in d


@pytest.fixture(scope="module", params=["eye_in_hand", "eye_to_hand"])
def simulated(request):
    return simulate_handeye(15, request.param, seed=3)


def test_simulated_charuco_run_meets_the_accuracy_target(simulated):
    s = simulated
    A, B = [], []
    for T, cap in zip(s.T_base_gripper, s.frames):
        try:
            Tcb, n, rms = detect_board_pose(cap.frame.rgb, s.intrinsics, s.spec)
        except NoDataError:  # a board turned too far away from the camera: the CLI skips it the same way
            continue
        assert n >= 6 and rms < 1.0
        A.append(T)
        B.append(Tcb)
    assert len(A) >= 12
    res = calibrate_handeye(A, B, s.mode, "all")
    rot, trans = _err(res.T, s.X_true)
    assert rot < 0.2 and trans < 1.0, (res.method, rot, trans)
    assert res.methods[res.method].trans_mm < 2.0
    yaml_text = res.easy_handeye_yaml()
    assert f"eye_on_hand: {'true' if s.mode == 'eye_in_hand' else 'false'}" in yaml_text and "qw:" in yaml_text


def test_board_pose_matches_the_rendered_truth(simulated):
    s = simulated
    found = []
    for i, c in enumerate(s.frames):
        try:
            found.append((detect_board_pose(c.frame.rgb, s.intrinsics, s.spec)[1], i))
        except NoDataError:
            pass
    i = max(found)[1]  # the most complete view: few coplanar corners leave PnP's planar ambiguity open
    cap = s.frames[i]
    Tcb, _, _ = detect_board_pose(cap.frame.rgb, s.intrinsics, s.spec)
    if s.mode == "eye_in_hand":
        T_true = invert(cap.frame.T_world_camera) @ s.T_board
    else:
        T_true = invert(cap.frame.T_world_camera) @ s.T_base_gripper[i] @ s.T_board
    rot, trans = _err(Tcb, T_true)
    assert rot < 0.5 and trans < 2.0  # the robot pose carries its small reported-pose noise


def test_no_board_in_view_is_no_data():
    img = np.full((120, 160, 3), 128, np.uint8)
    from cellsight.core.camera import CameraIntrinsics

    with pytest.raises(NoDataError):
        detect_board_pose(img, CameraIntrinsics(160, 120, 150, 150, 79.5, 59.5), CharucoSpec())


def test_usage_and_input_errors():
    rng = np.random.default_rng(1)
    A = [_random_T(rng) for _ in range(5)]
    with pytest.raises(UsageError):
        calibrate_handeye(A, A, "eye_in_hand", "magic")
    with pytest.raises(UsageError):
        calibrate_handeye(A, A, "eye_to_hand", "shah")  # robot-world methods are eye_in_hand only here
    with pytest.raises(UsageError):
        calibrate_handeye(A, A, "sideways")
    with pytest.raises(InputError, match="robot poses but"):
        calibrate_handeye(A, A[:4])
    with pytest.raises(InputError, match="at least 3"):
        calibrate_handeye(A[:2], A[:2])
    with pytest.raises(ConfigError):
        CharucoSpec(7, 5, 0.04, 0.05)


def test_pose_files_json_and_csv(tmp_path):
    rng = np.random.default_rng(2)
    Ts = [_random_T(rng) for _ in range(4)]
    (tmp_path / "p.json").write_text(json.dumps([T.tolist() for T in Ts]))
    assert all(np.allclose(a, b) for a, b in zip(load_poses(tmp_path / "p.json"), Ts))
    rows = ["x,y,z,qx,qy,qz,qw"] + [",".join(f"{v:.12f}" for v in (*to_xyz_quat(T)[0], *to_xyz_quat(T)[1])) for T in Ts]
    (tmp_path / "p.csv").write_text("\n".join(rows) + "\n")
    assert all(np.allclose(a, b, atol=1e-9) for a, b in zip(load_poses(tmp_path / "p.csv"), Ts))
    xq = [{"xyz": to_xyz_quat(T)[0].tolist(), "quat_xyzw": to_xyz_quat(T)[1].tolist()} for T in Ts]
    (tmp_path / "q.json").write_text(json.dumps({"poses": xq}))
    assert all(np.allclose(a, b, atol=1e-9) for a, b in zip(load_poses(tmp_path / "q.json"), Ts))
    (tmp_path / "bad.json").write_text(json.dumps([np.eye(3).tolist()]))
    with pytest.raises(InputError):
        load_poses(tmp_path / "bad.json")


def test_cli_sim_and_calibrate(tmp_path, capsys):
    out = tmp_path / "he"
    assert main(["sim", "handeye", "--n", "10", "--seed", "5", "--out", str(out)]) == 0
    args = ["calibrate", "handeye", str(out / "frames"), "--poses", str(out / "poses.json"), "--board",
            str(out / "board.yaml"), "--out", str(tmp_path / "T.json")]
    assert main(args) == 0
    d = json.loads((tmp_path / "T.json").read_text())
    truth = json.loads((out / "gt.json").read_text())["T_gripper_camera"]
    rot, trans = _err(np.array(d["T_gripper_camera"]), np.array(truth))
    assert rot < 0.3 and trans < 1.5 and d["poses_used"] == 10
    assert (tmp_path / "T_easy_handeye.yaml").is_file() and (tmp_path / "T.png").is_file()
    assert len(d["view_residuals_mm"]) == 10
    # Mismatched pose count: one clear line, exit 3.
    poses = json.loads((out / "poses.json").read_text())
    (out / "poses.json").write_text(json.dumps(poses[:-1]))
    capsys.readouterr()
    assert main(args) == 3
    err = capsys.readouterr().err
    assert err.startswith("error:") and "robot poses" in err and "Traceback" not in err


def _poses_without_motion(kind, rng, n=6):
    if kind == "identical":
        return [np.eye(4)] * n
    if kind == "translations":
        return [make_transform(None, rng.uniform(-0.3, 0.3, 3)) for _ in range(n)]
    if kind == "tiny_rotations":
        return [make_transform(Rotation.from_rotvec(rng.normal(0, 0.005, 3)).as_matrix(), rng.uniform(-0.3, 0.3, 3))
                for _ in range(n)]
    axis = Rotation.random(random_state=rng).apply([0, 0, 1])  # one (arbitrary) axis, any angles
    return [make_transform(Rotation.from_rotvec(axis * a).as_matrix(), rng.uniform(-0.3, 0.3, 3))
            for a in np.linspace(-1.0, 1.0, n)]


@pytest.mark.parametrize("mode", ["eye_in_hand", "eye_to_hand"])
@pytest.mark.parametrize("kind, message", [
    ("identical", "do not rotate"), ("translations", "do not rotate"), ("tiny_rotations", "do not rotate"),
    ("one_axis", "all rotate about the same axis"),
])
def test_poses_without_enough_motion_are_degenerate(kind, message, mode):
    """Every method used to return a T labelled ok (residual 0) for these; AX = XB has no unique solution."""
    rng = np.random.default_rng(7)
    X, Y = _random_T(rng, 0.1), _random_T(rng, 0.5)
    A = _poses_without_motion(kind, rng)
    B = [invert(X) @ (invert(a) if mode == "eye_in_hand" else a) @ Y for a in A]
    with pytest.raises(InputError, match=f"degenerate: the robot poses {message}"):
        calibrate_handeye(A, B, mode)


def test_board_poses_without_motion_are_degenerate_too():
    rng = np.random.default_rng(8)
    A = [_random_T(rng) for _ in range(6)]
    with pytest.raises(InputError, match="the board poses seen in f do not rotate"):
        calibrate_handeye(A, [np.eye(4)] * 6, names=("robot poses", "board poses seen in f"))


def test_translations_must_be_metres():
    rng = np.random.default_rng(9)
    A = [_random_T(rng) for _ in range(5)]
    A[3] = make_transform(A[3][:3, :3], [450.0, 0, 300])  # millimetres
    with pytest.raises(InputError, match="robot poses: pose 3 is 450 m from the origin"):
        calibrate_handeye(A, A)


@pytest.mark.parametrize("entry, message", [
    ({"xyz": [0, 0, 0]}, "pose 1 has no quat_xyzw"),
    ({"quat_xyzw": [0, 0, 0, 1]}, "pose 1 has no xyz"),
    ({"xyz": [0, 0], "quat_xyzw": [0, 0, 0, 1]}, "pose 1: xyz must have 3 values, got 2"),
    ({"xyz": [0, 0, 0], "quat_xyzw": [0, 0, 1]}, "pose 1: quat_xyzw must have 4 values, got 3"),
    ({"xyz": [0, 0, "a"], "quat_xyzw": [0, 0, 0, 1]}, r"pose 1: xyz\[2\] must be a number"),
    ({"xyz": [0, 0, 0], "quat_xyzw": [0, 0, 0, 0]}, "pose 1: quaternion must be"),
])
def test_pose_json_entries_are_checked(entry, message, tmp_path):
    ok = {"xyz": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1]}
    (tmp_path / "p.json").write_text(json.dumps([ok, entry]))
    with pytest.raises(InputError, match=message):
        load_poses(tmp_path / "p.json")


def test_pose_csv_bom_and_errors(tmp_path):
    (tmp_path / "p.csv").write_text("\ufeffx,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,1\n", encoding="utf-8")
    assert np.allclose(load_poses(tmp_path / "p.csv")[0], np.eye(4))
    (tmp_path / "q.csv").write_text("x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,1\n0,0,0,0,0,0\n")
    with pytest.raises(InputError, match="line 3: expected numbers"):
        load_poses(tmp_path / "q.csv")
    (tmp_path / "b.csv").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(InputError, match="not a text CSV"):
        load_poses(tmp_path / "b.csv")


@pytest.mark.parametrize("text, message", [
    ("squares_x: 7.5\nsquares_y: 5\nsquare_length_m: 0.04\nmarker_length_m: 0.03\n", "squares_x must be an integer"),
    ("squares_x: 7\nsquares_y: 5\nsquare_length_m: .nan\nmarker_length_m: 0.03\n", "square_length_m must be finite"),
    ("squares_x: 20\nsquares_y: 20\nsquare_length_m: 0.04\nmarker_length_m: 0.03\n", "needs 200 markers"),
    ("squares_x: 7\nsquares_y: 5\nsquare_length_m: 0.04\nmarker_length_m: 0.03\ndictionary: board\n",
     "unknown ArUco dictionary"),
    ("squares_x: 7\n", r"missing field\(s\) squares_y"),
    ("- 7\n", "expected a mapping"),
])
def test_board_yaml_is_strict(text, message, tmp_path):
    (tmp_path / "b.yaml").write_text(text)
    with pytest.raises(ConfigError, match=message):
        CharucoSpec.from_yaml(tmp_path / "b.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="not a text file"):
        CharucoSpec.from_yaml(tmp_path / "bin.yaml")
