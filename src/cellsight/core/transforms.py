"""4x4 rigid transforms. ``T_a_b`` maps points in frame b to frame a: ``p_a = T_a_b @ p_b``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from cellsight.core.errors import InputError

#: Tolerance for R^T R = I and det R = 1 when checking a transform read from a file.
ORTHONORMAL_TOL = 1e-4


def check_transform(T: np.ndarray | Sequence, name: str = "transform") -> np.ndarray:
    """Return ``T`` as a float64 (4, 4) array, or raise InputError if it is not a proper rigid transform."""
    try:
        A = np.asarray(T, dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float range (JSON allows it)
        raise InputError(f"{name} must be a 4x4 matrix of numbers") from None
    if A.shape != (4, 4):
        raise InputError(f"{name} must be 4x4, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise InputError(f"{name} contains NaN or infinite values")
    if not np.allclose(A[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{name} last row must be [0, 0, 0, 1], got {A[3].tolist()}")
    R = A[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=ORTHONORMAL_TOL) or np.linalg.det(R) < 0:
        raise InputError(f"{name} rotation part is not a proper rotation (orthonormal, det +1)")
    return A


def make_transform(R: np.ndarray | None = None, t: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation (metres)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Left-to-right product: ``compose(T_w_b, T_b_c) == T_w_c``."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Exact inverse of a rigid transform (R^T, -R^T t)."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def from_xyz_quat(xyz: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """4x4 from a translation and a unit quaternion in (x, y, z, w) order (ROS / SciPy order)."""
    try:
        q = np.asarray(quat_xyzw, dtype=float)
        t = np.asarray(xyz, dtype=float)
    except (TypeError, ValueError):
        raise InputError("xyz and quat_xyzw must be lists of numbers") from None
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
        raise InputError(f"quaternion must be 4 finite numbers (x, y, z, w), not all zero; got {q.tolist()}")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InputError(f"xyz must be 3 finite numbers, got {t.tolist()}")
    return make_transform(Rotation.from_quat(q).as_matrix(), t)


def to_xyz_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz, quat_xyzw) of a rigid transform; the quaternion has w >= 0."""
    T = np.asarray(T, dtype=float)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return T[:3, 3].copy(), q


def rotation_about(axis: str | Sequence[float], angle_rad: float) -> np.ndarray:
    """3x3 rotation about 'x', 'y', 'z' or an arbitrary axis vector."""
    if isinstance(axis, str):
        return Rotation.from_euler(axis, angle_rad).as_matrix()
    a = np.asarray(axis, dtype=float)
    return Rotation.from_rotvec(a / np.linalg.norm(a) * angle_rad).as_matrix()


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """T_world_camera of an OpenCV camera at ``eye`` looking at ``target``; image 'up' (-y) points along ``up``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    y = -(up - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-9:
        raise InputError("look_at: 'up' is parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_transform(np.stack([x, y, z], axis=1), eye)
