"""Camera-to-robot transform from corresponding 3-D points (metres).

Methods: ``kabsch`` (rigid: rotation + translation, SVD with a proper-rotation guard), ``umeyama`` (similarity:
adds one scale), and ``pinv`` — the depalletizing paper's baseline: an unconstrained 4x4 fitted by least squares
through the pseudo-inverse (P^T P)^-1 P^T, whose 3x3 block is not forced to be a rotation. RANSAC (minimal samples
of 3 pairs) rejects gross outliers before the final fit. Accuracy is reported honestly by leave-one-out residuals:
each pair predicted by a fit made without it.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import ConfigError, InputError, UsageError

METHODS = ("kabsch", "umeyama", "pinv")
CSV_COLUMNS = ("camera_x", "camera_y", "camera_z", "robot_x", "robot_y", "robot_z")
#: Points whose spread has a second singular value below this (metres) are treated as collinear.
MIN_SPREAD_M = 1e-4


def check_pairs(camera: np.ndarray, robot: np.ndarray, min_pairs: int = 3) -> tuple[np.ndarray, np.ndarray]:
    P, Q = np.asarray(camera, float), np.asarray(robot, float)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise InputError(f"point pairs must be two (N, 3) arrays of equal size, got {P.shape} and {Q.shape}")
    if len(P) < min_pairs:
        raise InputError(f"need at least {min_pairs} point pairs, got {len(P)}")
    if not (np.isfinite(P).all() and np.isfinite(Q).all()):
        bad = np.flatnonzero(~(np.isfinite(P).all(1) & np.isfinite(Q).all(1)))
        raise InputError(f"point pairs contain NaN or infinite values (pairs {bad.tolist()[:10]})")
    for name, X in (("camera", P), ("robot", Q)):
        s = np.linalg.svd(X - X.mean(0), compute_uv=False)
        if s[1] < MIN_SPREAD_M:
            raise InputError(f"{name} points are collinear (or coincide): a rotation about their line is undetermined")
    return P, Q


def fit_kabsch(P: np.ndarray, Q: np.ndarray, scale: bool = False) -> np.ndarray:
    """4x4 T with Q ~ T(P): Kabsch (rigid) or, with ``scale``, Umeyama's similarity (s R p + t in the 3x3 block)."""
    mp, mq = P.mean(0), Q.mean(0)
    A, B = P - mp, Q - mq
    U, S, Vt = np.linalg.svd(B.T @ A / len(P))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])  # proper rotation, never a reflection
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (A**2).sum(1).mean()) if scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mq - s * R @ mp
    return T


def fit_pinv(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The paper's baseline: unconstrained affine 4x4 by least squares, M = (Ph^T Ph)^-1 Ph^T Q (needs >= 4 pairs)."""
    Ph = np.hstack([P, np.ones((len(P), 1))])
    M = np.linalg.pinv(Ph) @ Q  # (4, 3)
    T = np.eye(4)
    T[:3, :] = M.T
    return T


def fit(P: np.ndarray, Q: np.ndarray, method: str) -> np.ndarray:
    if method == "kabsch":
        return fit_kabsch(P, Q)
    if method == "umeyama":
        return fit_kabsch(P, Q, scale=True)
    if method == "pinv":
        if len(P) < 4:
            raise InputError("the pseudo-inverse baseline needs at least 4 point pairs")
        return fit_pinv(P, Q)
    raise UsageError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return P @ T[:3, :3].T + T[:3, 3]


def ransac_inliers(P: np.ndarray, Q: np.ndarray, method: str, threshold_m: float, iterations: int = 500,
                   seed: int = 0) -> np.ndarray:
    """Boolean inlier mask of the largest consensus set (minimal samples: 3 pairs; 4 for pinv)."""
    rng = np.random.default_rng(seed)
    k = 4 if method == "pinv" else 3
    best = np.ones(len(P), bool)
    best_n, best_err = -1, math.inf
    for _ in range(iterations):
        idx = rng.choice(len(P), k, replace=False)
        if np.linalg.svd(P[idx] - P[idx].mean(0), compute_uv=False)[1] < MIN_SPREAD_M:
            continue
        T = fit_kabsch(P[idx], Q[idx]) if method != "umeyama" else fit_kabsch(P[idx], Q[idx], True)
        err = np.linalg.norm(apply(T, P) - Q, axis=1)
        inl = err < threshold_m
        n, e = int(inl.sum()), float(err[inl].sum())
        if n > best_n or (n == best_n and e < best_err):
            best, best_n, best_err = inl, n, e
    return best


@dataclass
class PointFit:
    """Result of ``calibrate_points``: ``T_robot_camera`` maps camera-frame points to the robot base frame."""

    T_robot_camera: np.ndarray
    method: str
    residuals_mm: np.ndarray
    inliers: np.ndarray
    loo_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def rotation_orthogonality_error(self) -> float:
        R = self.T_robot_camera[:3, :3]
        s = np.cbrt(abs(np.linalg.det(R))) or 1.0
        return float(np.abs((R / s).T @ (R / s) - np.eye(3)).max())

    def to_json(self) -> dict[str, Any]:
        r = self.residuals_mm
        inl = r[self.inliers] if self.inliers.any() else r
        out: dict[str, Any] = {
            "T_robot_camera": np.round(self.T_robot_camera, 9).tolist(),
            "residuals_mm": np.round(r, 4).tolist(),
            "mean_mm": round(float(inl.mean()), 4),
            "max_mm": round(float(inl.max()), 4),
            "std_mm": round(float(inl.std()), 4),
            "method": self.method,
            "inliers": self.inliers.astype(int).tolist(),
            "n_pairs": len(r),
            "rotation_orthogonality_error": self.rotation_orthogonality_error,
        }
        if len(self.loo_mm):
            out["leave_one_out_mm"] = {"per_pair": np.round(self.loo_mm, 4).tolist(),
                                       "mean": round(float(self.loo_mm.mean()), 4),
                                       "max": round(float(self.loo_mm.max()), 4)}
        if self.method == "umeyama":
            out["scale"] = float(np.cbrt(np.linalg.det(self.T_robot_camera[:3, :3])))
        return out


def calibrate_points(camera: np.ndarray, robot: np.ndarray, method: str = "kabsch", ransac: bool = False,
                     threshold_mm: float = 3.0, seed: int = 0) -> PointFit:
    """Fit T_robot_camera to N pairs (camera point, robot point), optionally with RANSAC outlier rejection."""
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    P, Q = check_pairs(camera, robot, 4 if method == "pinv" else 3)
    inl = ransac_inliers(P, Q, method, threshold_mm / 1000, seed=seed) if ransac else np.ones(len(P), bool)
    if inl.sum() < (4 if method == "pinv" else 3):
        raise InputError(f"RANSAC kept only {int(inl.sum())} pairs within {threshold_mm} mm: check the data")
    T = fit(P[inl], Q[inl], method)
    res = 1000 * np.linalg.norm(apply(T, P) - Q, axis=1)
    loo = leave_one_out_mm(P[inl], Q[inl], method)
    return PointFit(T, method, res, inl, loo)


def leave_one_out_mm(P: np.ndarray, Q: np.ndarray, method: str) -> np.ndarray:
    """Error (mm) of each pair predicted by a fit to the others; empty when too few pairs remain."""
    need = 4 if method == "pinv" else 3
    if len(P) - 1 < need:
        return np.zeros(0)
    out = []
    for i in range(len(P)):
        m = np.arange(len(P)) != i
        try:
            T = fit(P[m], Q[m], method)
        except InputError:
            return np.zeros(0)
        out.append(1000 * np.linalg.norm(apply(T, P[i:i + 1]) - Q[i:i + 1]))
    return np.array(out)


def read_pairs_csv(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """PAIRS.csv with header camera_x,camera_y,camera_z,robot_x,robot_y,robot_z (metres)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        with p.open(newline="") as f:
            reader = csv.DictReader(f)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            missing = [c for c in CSV_COLUMNS if c not in cols]
            if missing:
                raise InputError(f"{p}: missing column(s) {', '.join(missing)} "
                                 f"(header must be {','.join(CSV_COLUMNS)})")
            rows = [[float(r[c] if r.get(c) is not None else "nan") for c in CSV_COLUMNS]
                    for r in ({k.strip(): v for k, v in row.items() if k} for row in reader)]
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text CSV file") from None
    except ValueError as e:
        raise InputError(f"{p}: non-numeric value ({e})") from None
    A = np.array(rows, float).reshape(-1, 6)
    return A[:, :3], A[:, 3:]


def load_handeye(path: str | os.PathLike[str]) -> np.ndarray:
    """T_robot_camera from a T.json written by ``cellsight calibrate points`` (or any JSON object with a 4x4
    ``T_robot_camera``). The pinv baseline's affine 3x3 is accepted as written; others must be rigid."""
    from cellsight.core.files import read_json
    from cellsight.core.transforms import check_transform

    p = Path(path)
    d = read_json(p, "no such hand-eye file (write one with `cellsight calibrate points`)")
    if not isinstance(d, dict) or "T_robot_camera" not in d:
        raise ConfigError(f"{p}: no T_robot_camera field (expected the T.json of `cellsight calibrate points`)")
    try:
        T = np.asarray(d["T_robot_camera"], float)
    except (TypeError, ValueError):
        raise ConfigError(f"{p}: T_robot_camera must be a 4x4 matrix of numbers") from None
    if d.get("method") == "pinv":
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ConfigError(f"{p}: T_robot_camera must be a finite 4x4 with last row [0, 0, 0, 1]")
        return T
    try:
        return check_transform(T, f"{p}: T_robot_camera")
    except InputError as e:
        raise ConfigError(str(e)) from None
