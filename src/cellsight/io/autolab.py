"""Adapters for Berkeley AUTOLAB's perception files (gqcnn / Dex-Net): ``*.intr`` camera intrinsics (JSON with
underscore keys) and ``*.tf`` rigid transforms (from-frame, to-frame, translation, three rotation rows)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import ConfigError, InputError
from cellsight.core.transforms import check_transform, make_transform


def load_intr(path: str | os.PathLike[str]) -> CameraIntrinsics:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such .intr file")
    try:
        d = json.loads(p.read_text())
        return CameraIntrinsics(int(d["_width"]), int(d["_height"]), float(d["_fx"]), float(d["_fy"]),
                                float(d["_cx"]), float(d["_cy"]))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{p}: not an AUTOLAB .intr file ({e.__class__.__name__})") from None


def load_tf(path: str | os.PathLike[str]) -> tuple[str, str, np.ndarray]:
    """(from_frame, to_frame, T_to_from): the file maps points in ``from_frame`` to ``to_frame``."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such .tf file")
    lines = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    try:
        t = [float(x) for x in lines[2].split()]
        R = np.array([[float(x) for x in ln.split()] for ln in lines[3:6]])
        return lines[0], lines[1], check_transform(make_transform(R, t), f"{p}")
    except (IndexError, ValueError) as e:
        raise ConfigError(f"{p}: not an AUTOLAB .tf file ({e.__class__.__name__})") from None
