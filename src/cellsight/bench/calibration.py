"""``cellsight bench calibration``: point-pair calibration under noise, pair count and outliers, every method.

Each trial draws a random true T_robot_camera, N camera points in a depalletizing-like working volume (x, y within
+-0.5 m, z 1.0-1.6 m in the camera frame), maps them to the robot with Gaussian noise sigma on the robot side, turns
a share of pairs into gross outliers (5-20 mm), fits, and measures the rotation and translation error and the RMS
error of 2 000 check points of the working volume mapped by the fit against their true positions.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.calib.points import apply, calibrate_points


def _trial(rng: np.random.Generator, n: int, sigma_m: float, outlier_share: float, check: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    P = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(1.0, 1.6, n)])
    Q = apply(T, P) + rng.normal(0, sigma_m, (n, 3))
    k = int(round(outlier_share * n))
    if k:
        idx = rng.choice(n, k, replace=False)
        d = rng.normal(size=(k, 3))
        Q[idx] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.005, 0.02, (k, 1))
    return T, P, Q


def errors(T_est: np.ndarray, T_true: np.ndarray, check: np.ndarray) -> tuple[float, float, float]:
    """(rotation error deg, translation error mm, check-set RMS mm). A non-rotation block is projected onto the
    nearest rotation for the angle only; the RMS uses the fitted matrix as it is."""
    U, _, Vt = np.linalg.svd(T_est[:3, :3])
    R = U @ Vt
    dR = R @ T_true[:3, :3].T
    ang = math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    dt = 1000 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    rms = 1000 * float(np.sqrt(np.mean(np.sum((apply(T_est, check) - apply(T_true, check)) ** 2, axis=1))))
    return ang, dt, rms


def run(trials: int = 200, seed: int = 0, progress: Any = None) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    check = np.column_stack([rng.uniform(-0.5, 0.5, 2000), rng.uniform(-0.5, 0.5, 2000), rng.uniform(1.0, 1.6, 2000)])
    cells = [(s, n, o) for s in (0.5, 1.0, 2.0) for n in (4, 6, 10, 20) for o in (0.0, 0.1)]
    variants = [("kabsch", False), ("umeyama", False), ("pinv", False), ("kabsch", True)]
    rows = []
    it = progress(cells, len(cells), "calibration sweeps") if progress else cells
    for sigma_mm, n, share in it:
        res: dict[str, list[tuple[float, float, float]]] = {}
        for t in range(trials):
            trng = np.random.default_rng([seed, int(sigma_mm * 10), n, int(share * 100), t])
            T, P, Q = _trial(trng, n, sigma_mm / 1000, share, check)
            for method, ransac in variants:
                name = method + ("+ransac" if ransac else "")
                try:
                    fit = calibrate_points(P, Q, method, ransac=ransac, threshold_mm=max(3.0, 4 * sigma_mm))
                except Exception:  # degenerate draw for this method (e.g. RANSAC left < 3 pairs)
                    continue
                res.setdefault(name, []).append(errors(fit.T_robot_camera, T, check))
        for name, vals in res.items():
            a = np.array(vals)
            rows.append({"sigma_mm": sigma_mm, "pairs": n, "outliers": share, "method": name, "trials": len(a),
                         "rot_deg_median": round(float(np.median(a[:, 0])), 4),
                         "trans_mm_median": round(float(np.median(a[:, 1])), 3),
                         "check_rms_mm_median": round(float(np.median(a[:, 2])), 3),
                         "check_rms_mm_p95": round(float(np.percentile(a[:, 2], 95)), 3)})

    def get(s: float, n: int, o: float, m: str) -> dict[str, Any]:
        key = (s, n, o, m)
        return next(r for r in rows if (r["sigma_mm"], r["pairs"], r["outliers"], r["method"]) == key)

    k6, p6 = get(1.0, 6, 0.0, "kabsch"), get(1.0, 6, 0.0, "pinv")
    clean, dirty = get(1.0, 10, 0.0, "kabsch"), get(1.0, 10, 0.1, "kabsch+ransac")
    return {
        "benchmark": "calibration",
        "rows": rows,
        "six_pairs_sigma1": {"kabsch": k6, "pinv": p6, "umeyama": get(1.0, 6, 0.0, "umeyama")},
        "rms_ratio_kabsch_vs_pinv": round(k6["check_rms_mm_median"] / p6["check_rms_mm_median"], 3),
        "ransac_10pct_outliers_ratio": round(dirty["check_rms_mm_median"] / clean["check_rms_mm_median"], 3),
        "targets": {"rot_deg": 0.2, "trans_mm": 1.5, "rms_ratio_vs_pinv": 0.6, "ransac_ratio": 1.5},
        "paper": {"grasp_error_mean_mm": 5.61, "grasp_error_max_mm": 9.85, "method": "pinv, 6 pairs"},
        "trials": trials, "seed": seed, "date": time.strftime("%Y-%m-%d"),
        "handeye": handeye_sweep(max(10, trials // 5), seed),
    }


def handeye_sweep(trials: int = 30, seed: int = 0, rendered: bool = True) -> dict[str, Any]:
    """AX = XB under robot-pose noise (synthetic board poses with 0.2 mm / 0.05 deg detection noise), 15 poses,
    both modes, every method; plus one rendered ChArUco run per mode (the full image pipeline)."""
    from cellsight.calib.handeye import calibrate_handeye
    from cellsight.core.transforms import invert, make_transform

    def rand_T(rng: np.random.Generator, t: float) -> np.ndarray:
        return make_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-t, t, 3))

    def noisy(rng: np.random.Generator, T: np.ndarray, mm: float, deg: float) -> np.ndarray:
        dR = Rotation.from_rotvec(np.radians(rng.normal(0, deg, 3))).as_matrix()
        return make_transform(T[:3, :3] @ dR, T[:3, 3] + rng.normal(0, mm / 1000, 3))

    def err(T: np.ndarray, X: np.ndarray) -> tuple[float, float]:
        d = invert(X) @ T
        return (math.degrees(math.acos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))),
                1000 * float(np.linalg.norm(d[:3, 3])))

    rows = []
    for mode in ("eye_in_hand", "eye_to_hand"):
        for mm, deg in ((0.05, 0.01), (0.2, 0.05), (0.5, 0.1)):
            acc: dict[str, list[tuple[float, float]]] = {}
            fails: dict[str, int] = {}
            for t in range(trials):
                rng = np.random.default_rng([seed, int(mm * 100), t, mode == "eye_in_hand"])
                X, Y = rand_T(rng, 0.1), rand_T(rng, 0.5)
                A = [rand_T(rng, 0.3) for _ in range(15)]
                B = [invert(X) @ (invert(a) if mode == "eye_in_hand" else a) @ Y for a in A]
                A = [noisy(rng, a, mm, deg) for a in A]
                B = [noisy(rng, b, 0.2, 0.05) for b in B]
                res = calibrate_handeye(A, B, mode, "all")
                for name, r in res.methods.items():
                    if r.T is None or r.status != "ok":
                        fails[name] = fails.get(name, 0) + 1
                    if r.T is not None:
                        acc.setdefault(name, []).append(err(r.T, X))
                acc.setdefault("all (picked)", []).append(err(res.T, X))
            for name, v in acc.items():
                a = np.array(v)
                rows.append({"mode": mode, "robot_noise_mm": mm, "robot_noise_deg": deg, "method": name,
                             "rot_deg_median": round(float(np.median(a[:, 0])), 4),
                             "trans_mm_median": round(float(np.median(a[:, 1])), 3),
                             "failed_or_inconsistent": fails.get(name, 0), "trials": trials})
    rendered_rows = []
    if rendered:
        from cellsight.calib.board import detect_board_pose
        from cellsight.core.errors import NoDataError
        from cellsight.sim.scenes.board import simulate_handeye

        for mode in ("eye_in_hand", "eye_to_hand"):
            s = simulate_handeye(15, mode, seed=seed)
            A, B = [], []
            for T, cap in zip(s.T_base_gripper, s.frames):
                try:
                    B.append(detect_board_pose(cap.frame.rgb, s.intrinsics, s.spec)[0])
                    A.append(T)
                except NoDataError:
                    pass
            res = calibrate_handeye(A, B, mode, "all")
            for name, r in res.methods.items():
                e = err(r.T, s.X_true) if r.T is not None else (math.nan, math.nan)
                rendered_rows.append({"mode": mode, "method": name, "picked": name == res.method,
                                      "rot_deg": round(e[0], 4), "trans_mm": round(e[1], 3), "status": r.status,
                                      "poses_used": len(A)})
    return {"synthetic": rows, "rendered": rendered_rows}
