"""Camera-to-robot transform from corresponding 3-D points (metres).

Methods: ``kabsch`` (rigid: rotation + translation, SVD with a proper-rotation guard), ``umeyama`` (similarity:
adds one scale), and ``pinv`` — the depalletizing paper's baseline: an unconstrained 4x4 fitted by least squares
through the pseudo-inverse (P^T P)^-1 P^T, whose 3x3 block is not forced to be a rotation. RANSAC (minimal samples
of 3 pairs) rejects gross outliers before the final fit. Accuracy is reported honestly by leave-one-out residuals:
each pair predicted by a fit made without it, computed in O(n) from the full fit's sums (exactly the same numbers as
refitting n times; see ``leave_one_out_mm``), so 200 000 pairs take seconds, not hours.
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
#: Coordinates are metres in a robot cell a few metres across: beyond 100 m a value is a unit mix-up (millimetres)
#: or garbage, and values near 1e200 overflow the SVD (LinAlgError) long before that.
MAX_ABS_COORD_M = 100.0
#: The pinv baseline's affine 3x3 stays near a rotation (entries within +-1 plus noise); beyond this it is garbage.
MAX_AFFINE_GAIN = 10.0
#: Most pairs read from one CSV (a touch-up session has tens; a dense scan a few 100 000).
MAX_PAIRS = 1_000_000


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
        far = np.flatnonzero(np.abs(X).max(1) > MAX_ABS_COORD_M)
        if len(far):
            raise InputError(f"{name} point of pair {far[0]} is {np.abs(X[far[0]]).max():.3g} m from the origin, "
                             f"beyond {MAX_ABS_COORD_M:g} m ({len(far)} such pair(s)): coordinates must be metres")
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
        if np.linalg.svd(P - P.mean(0), compute_uv=False)[2] < MIN_SPREAD_M:
            raise InputError("the pseudo-inverse baseline needs camera points that are not coplanar (its affine 3x3 "
                             "is undetermined off their plane); use kabsch")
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
    if ransac and not (math.isfinite(threshold_mm) and threshold_mm > 0):
        raise UsageError(f"the RANSAC threshold must be a positive number of mm, got {threshold_mm}")
    P, Q = check_pairs(camera, robot, 4 if method == "pinv" else 3)
    inl = ransac_inliers(P, Q, method, threshold_mm / 1000, seed=seed) if ransac else np.ones(len(P), bool)
    if inl.sum() < (4 if method == "pinv" else 3):
        raise InputError(f"RANSAC kept only {int(inl.sum())} pairs within {threshold_mm} mm: check the data")
    T = fit(P[inl], Q[inl], method)
    res = 1000 * np.linalg.norm(apply(T, P) - Q, axis=1)
    loo = leave_one_out_mm(P[inl], Q[inl], method)
    return PointFit(T, method, res, inl, loo)


def leave_one_out_mm(P: np.ndarray, Q: np.ndarray, method: str) -> np.ndarray:
    """Error (mm) of each pair predicted by a fit to the others; empty when too few pairs remain.

    O(n), no refitting: for kabsch/umeyama, pair i's fit without it has the cross-covariance
    C - n/(n-1) b_i a_i^T (a, b: pairs centred on the full means) and the variance V - n/(n-1) |a_i|^2, so the n
    3x3 SVDs run as one batch, and its prediction error is n/(n-1) |s_i R_i a_i - b_i|. For pinv (ordinary least
    squares) it is the classic e_i / (1 - h_ii) with h the hat matrix; a pair with leverage ~1 (the others are
    coplanar without it) is refitted directly.
    """
    need = 4 if method == "pinv" else 3
    n = len(P)
    if n - 1 < need:
        return np.zeros(0)
    if method == "pinv":
        return _loo_pinv(P, Q)
    A, B = P - P.mean(0), Q - Q.mean(0)
    k = n / (n - 1)
    C = (B.T @ A)[None] - k * B[:, :, None] * A[:, None, :]  # (n, 3, 3)
    U, S, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    D = np.ones((n, 3))
    D[:, 2] = d
    R = (U * D[:, None, :]) @ Vt
    s = np.ones(n)
    if method == "umeyama":
        var = float((A**2).sum()) - k * (A**2).sum(1)
        s = (S * D).sum(1) / var
    err = k * np.linalg.norm(s[:, None] * np.einsum("nij,nj->ni", R, A) - B, axis=1)
    return 1000 * err


def _loo_pinv(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    Ph = np.hstack([P, np.ones((len(P), 1))])
    M = np.linalg.pinv(Ph) @ Q
    U, sv, _ = np.linalg.svd(Ph, full_matrices=False)
    U = U[:, sv > sv[0] * 1e-12]
    h = (U**2).sum(1)
    e = Q - Ph @ M
    out = np.empty(len(P))
    ok = h < 1 - 1e-9
    out[ok] = np.linalg.norm(e[ok], axis=1) / (1 - h[ok])
    for i in np.flatnonzero(~ok):  # the others alone leave the fit undetermined: what a refit without i predicts
        m = np.arange(len(P)) != i
        out[i] = np.linalg.norm(apply(fit_pinv(P[m], Q[m]), P[i:i + 1]) - Q[i:i + 1])
    return 1000 * out


def read_pairs_csv(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """PAIRS.csv with header camera_x,camera_y,camera_z,robot_x,robot_y,robot_z (metres); other columns are ignored,
    a UTF-8 BOM (Excel's "CSV UTF-8") is fine. Every row must have a number under each of the six columns."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    rows: list[list[float]] = []
    try:
        with p.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            header = [c.strip() for c in next(reader, [])]
            missing = [c for c in CSV_COLUMNS if c not in header]
            if missing:
                hint = " (the file looks ;-separated: use commas)" if len(header) == 1 and ";" in header[0] else ""
                raise InputError(f"{p}: missing column(s) {', '.join(missing)} "
                                 f"(header must be {','.join(CSV_COLUMNS)}){hint}")
            idx = [header.index(c) for c in CSV_COLUMNS]
            for row in reader:
                if not row or all(not v.strip() for v in row):
                    continue
                line = reader.line_num
                if len(row) > len(header) and not any(v.strip() for v in row[len(header):]):
                    row = row[:len(header)]  # trailing separators (spreadsheet exports)
                if len(row) != len(header):
                    raise InputError(f"{p}: line {line} has {len(row)} values but the header has {len(header)}")
                if len(rows) >= MAX_PAIRS:
                    raise InputError(f"{p}: more than {MAX_PAIRS} point pairs")
                try:
                    rows.append([float(row[i]) for i in idx])
                except ValueError:
                    bad = next(c for c, i in zip(CSV_COLUMNS, idx) if not _is_float(row[i]))
                    raise InputError(f"{p}: line {line}: {bad} is non-numeric ({row[header.index(bad)][:30]!r})"
                                     ) from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text CSV file") from None
    except csv.Error as e:
        raise InputError(f"{p}: not a readable CSV file ({e})") from None
    A = np.array(rows, float).reshape(-1, 6)
    return A[:, :3], A[:, 3:]


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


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
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float range
        raise ConfigError(f"{p}: T_robot_camera must be a 4x4 matrix of numbers") from None
    if d.get("method") == "pinv":
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ConfigError(f"{p}: T_robot_camera must be a finite 4x4 with last row [0, 0, 0, 1]")
        if np.abs(T[:3, :3]).max() > MAX_AFFINE_GAIN:
            raise ConfigError(f"{p}: T_robot_camera's 3x3 block has entries beyond {MAX_AFFINE_GAIN:g}: not a "
                              "camera-to-robot fit")
    else:
        try:
            T = check_transform(T, f"{p}: T_robot_camera")
        except InputError as e:
            raise ConfigError(str(e)) from None
    if np.abs(T[:3, 3]).max() > MAX_ABS_COORD_M:
        raise ConfigError(f"{p}: T_robot_camera translation {np.abs(T[:3, 3]).max():.3g} m is beyond "
                          f"{MAX_ABS_COORD_M:g} m (metres expected)")
    return T
