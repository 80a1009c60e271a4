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
