"""Point-pair calibration against exact math: recovery, proper rotations, RANSAC, leave-one-out, CSV and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellsight.calib.points import apply, calibrate_points, fit_kabsch, read_pairs_csv
from cellsight.cli.main import main
from cellsight.core.errors import InputError, UsageError


def _truth(seed: int = 0, n: int = 8, sigma: float = 0.0, scale: float = 1.0):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = scale * Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    P = rng.uniform(-0.4, 0.4, (n, 3)) + [0, 0, 1.2]
    Q = apply(T, P) + rng.normal(0, sigma, (n, 3))
    return T, P, Q


@pytest.mark.parametrize("method", ["kabsch", "umeyama", "pinv"])
def test_noise_free_pairs_are_recovered_exactly(method):
    T, P, Q = _truth()
    fit = calibrate_points(P, Q, method)
    assert np.allclose(fit.T_robot_camera, T, atol=1e-9)
    assert fit.residuals_mm.max() < 1e-6 and fit.to_json()["method"] == method


def test_umeyama_recovers_scale_and_kabsch_stays_rigid():
    T, P, Q = _truth(scale=1.5)
    um = calibrate_points(P, Q, "umeyama")
    assert np.allclose(um.T_robot_camera, T, atol=1e-9) and abs(um.to_json()["scale"] - 1.5) < 1e-9
    R = calibrate_points(P, Q, "kabsch").T_robot_camera[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(10, 3))
    Q = P * [1, 1, -1]  # a mirror image: the best orthogonal fit is a reflection
    R = fit_kabsch(P, Q)[:3, :3]
    assert np.linalg.det(R) > 0.999 and np.allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_pinv_baseline_is_not_a_rotation_under_noise():
    _, P, Q = _truth(n=6, sigma=0.001)
    assert calibrate_points(P, Q, "pinv").rotation_orthogonality_error > 1e-4
    assert calibrate_points(P, Q, "kabsch").rotation_orthogonality_error < 1e-12


def test_ransac_rejects_gross_outliers_and_loo_is_honest():
    T, P, Q = _truth(n=12, sigma=0.0005)
    Q[[2, 7]] += [0.015, -0.01, 0.008]
    plain = calibrate_points(P, Q, "kabsch")
    robust = calibrate_points(P, Q, "kabsch", ransac=True, threshold_mm=3)
    assert robust.inliers.tolist() == [i not in (2, 7) for i in range(12)]
    err = lambda f: np.linalg.norm(f.T_robot_camera[:3, 3] - T[:3, 3])  # noqa: E731
    assert err(robust) < err(plain) / 3
    assert len(robust.loo_mm) == 10 and robust.loo_mm.mean() > robust.residuals_mm[robust.inliers].mean()


@pytest.mark.parametrize("case, match", [
    ("two", "at least 3"), ("nan", "NaN"), ("collinear", "collinear"), ("pinv3", "at least 4"), ("shape", "(N, 3)"),
])
def test_degenerate_input_is_a_clear_error(case, match):
    _, P, Q = _truth(n=6)
    method = "kabsch"
    if case == "two":
        P, Q = P[:2], Q[:2]
    elif case == "nan":
        P[1, 2] = np.nan
    elif case == "collinear":
        P = np.outer(np.linspace(0, 1, 6), [1.0, 2.0, 3.0])
    elif case == "pinv3":
        P, Q, method = P[:3], Q[:3], "pinv"
    elif case == "shape":
        Q = Q[:, :2]
    with pytest.raises(InputError, match=match):
        calibrate_points(P, Q, method)
    with pytest.raises(UsageError):
        calibrate_points(P, Q, "svd")


def _write_csv(path, P, Q, header="camera_x,camera_y,camera_z,robot_x,robot_y,robot_z"):
    lines = [header] + [",".join(f"{v:.9f}" for v in (*a, *b)) for a, b in zip(P, Q)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_round_trip_and_errors(tmp_path):
    _, P, Q = _truth(n=5)
    cam, rob = read_pairs_csv(_write_csv(tmp_path / "p.csv", P, Q))
    assert np.allclose(cam, P, atol=1e-9) and np.allclose(rob, Q, atol=1e-9)
    with pytest.raises(InputError, match="missing column"):
        read_pairs_csv(_write_csv(tmp_path / "h.csv", P, Q, header="x,y,z,a,b,c"))
    (tmp_path / "n.csv").write_text("camera_x,camera_y,camera_z,robot_x,robot_y,robot_z\n1,2,x,4,5,6\n")
    with pytest.raises(InputError, match="non-numeric"):
        read_pairs_csv(tmp_path / "n.csv")
    with pytest.raises(InputError, match="no such file"):
        read_pairs_csv(tmp_path / "missing.csv")


def test_cli_writes_the_documented_json_and_a_report(tmp_path, capsys):
    T, P, Q = _truth(n=8, sigma=0.001)
    Q[4] += [0.02, 0, 0]
    csv_path = _write_csv(tmp_path / "pairs.csv", P, Q)
    assert main(["calibrate", "points", str(csv_path), "--out", str(tmp_path / "T.json"), "--ransac"]) == 0
    d = json.loads((tmp_path / "T.json").read_text())
    assert {"T_robot_camera", "residuals_mm", "mean_mm", "max_mm", "method"} <= set(d)
    assert d["method"] == "kabsch" and len(d["residuals_mm"]) == 8 and d["inliers"][4] == 0
    assert np.allclose(np.array(d["T_robot_camera"])[:3, 3], T[:3, 3], atol=0.003)
    assert (tmp_path / "T.png").stat().st_size > 1000
    assert "leave-one-out" in capsys.readouterr().out


@pytest.mark.parametrize("argv, code", [
    (["--method", "svd"], 2), (["--bad"], 2),
])
def test_cli_usage_errors(tmp_path, capsys, argv, code):
    _, P, Q = _truth(n=5)
    csv_path = _write_csv(tmp_path / "pairs.csv", P, Q)
    assert main(["calibrate", "points", str(csv_path), "--out", str(tmp_path / "T.json"), *argv]) == code
    assert "Traceback" not in capsys.readouterr().err


def test_cli_bad_input_exits_3(tmp_path, capsys):
    (tmp_path / "two.csv").write_text("camera_x,camera_y,camera_z,robot_x,robot_y,robot_z\n0,0,1,1,1,1\n1,0,1,2,1,1\n")
    assert main(["calibrate", "points", str(tmp_path / "two.csv"), "--out", str(tmp_path / "T.json")]) == 3
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1
    assert main(["calibrate", "points", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "T.json")]) == 3


def _loo_by_refitting(P, Q, method):
    from cellsight.calib.points import fit, fit_pinv

    out = []
    for i in range(len(P)):
        m = np.arange(len(P)) != i
        T = fit_pinv(P[m], Q[m]) if method == "pinv" else fit(P[m], Q[m], method)
        out.append(1000 * np.linalg.norm(apply(T, P[i:i + 1]) - Q[i:i + 1]))
    return np.array(out)


@pytest.mark.parametrize("method", ["kabsch", "umeyama", "pinv"])
@pytest.mark.parametrize("layout", ["volume", "plane", "plane_plus_one"])
def test_leave_one_out_formula_equals_refitting(method, layout):
    from cellsight.calib.points import leave_one_out_mm

    _, P, Q = _truth(seed=4, n=12, sigma=0.002, scale=1.2 if method == "umeyama" else 1.0)
    if layout != "volume":
        P[:, 2] = 1.2  # coplanar camera points (a board on a table)
    if layout == "plane_plus_one":
        P[0, 2] = 1.0  # for pinv, the only off-plane pair has leverage 1: its prediction needs a real refit
    Q[3] += [0.01, 0, 0]
    np.testing.assert_allclose(leave_one_out_mm(P, Q, method), _loo_by_refitting(P, Q, method), rtol=1e-7, atol=1e-9)


def test_absurd_coordinates_and_thresholds_are_refused():
    _, P, Q = _truth()
    with pytest.raises(InputError, match="camera point of pair 0 is .* beyond 100 m .*metres"):
        calibrate_points(P * 1e200, Q)
    with pytest.raises(InputError, match="robot point of pair 2"):
        Q2 = Q.copy()
        Q2[2] = [0, 0, 1200.0]  # millimetres
        calibrate_points(P, Q2)
    for bad in (float("nan"), float("inf"), 0.0):
        with pytest.raises(UsageError, match="RANSAC threshold"):
            calibrate_points(P, Q, ransac=True, threshold_mm=bad)


def test_csv_bom_blank_lines_and_trailing_separators(tmp_path):
    _, P, Q = _truth(n=5)
    text = _write_csv(tmp_path / "a.csv", P, Q).read_text()
    lines = text.splitlines()
    (tmp_path / "b.csv").write_text("\ufeff" + lines[0] + ",,\n" + "\n\n".join(f"{x},," for x in lines[1:]) + "\n",
                                    encoding="utf-8")
    cam, rob = read_pairs_csv(tmp_path / "b.csv")
    assert np.allclose(cam, P, atol=1e-9) and np.allclose(rob, Q, atol=1e-9)
    (tmp_path / "c.csv").write_text(lines[0] + "\n" + lines[1] + ",7\n")
    with pytest.raises(InputError, match="line 2 has 7 values but the header has 6"):
        read_pairs_csv(tmp_path / "c.csv")


def test_load_handeye_refuses_absurd_transforms(tmp_path):
    from cellsight.calib.points import load_handeye
    from cellsight.core.errors import ConfigError

    p = tmp_path / "T.json"
    far = np.eye(4)
    far[:3, 3] = [450.0, 0, 0]  # millimetres
    p.write_text(json.dumps({"T_robot_camera": far.tolist()}))
    with pytest.raises(ConfigError, match="translation 450 m is beyond 100 m"):
        load_handeye(p)
    gain = np.eye(4)
    gain[0, 0] = 1e6
    p.write_text(json.dumps({"T_robot_camera": gain.tolist(), "method": "pinv"}))
    with pytest.raises(ConfigError, match="3x3 block"):
        load_handeye(p)
    p.write_text(json.dumps({"T_robot_camera": np.eye(4).tolist(), "method": "pinv"}))
    assert np.array_equal(load_handeye(p), np.eye(4))
