"""Adapters for Berkeley AUTOLAB's perception files (gqcnn / Dex-Net): ``*.intr`` camera intrinsics (JSON with
underscore keys) and ``*.tf`` rigid transforms (from-frame, to-frame, translation, three rotation rows)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import ConfigError, InputError, read_float, read_int
from cellsight.core.transforms import check_transform, make_transform


def load_intr(path: str | os.PathLike[str]) -> CameraIntrinsics:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such .intr file")
    try:
        d = json.loads(p.read_text(encoding="utf-8-sig"))
        src = str(p)
        w, h = (read_int(d[k], k, src) for k in ("_width", "_height"))
        return CameraIntrinsics(w, h, *(read_float(d[k], k, src) for k in ("_fx", "_fy", "_cx", "_cy")))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, RecursionError) as e:
        raise ConfigError(f"{p}: not an AUTOLAB .intr file ({e.__class__.__name__})") from None
    except ConfigError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None


def load_tf(path: str | os.PathLike[str]) -> tuple[str, str, np.ndarray]:
    """(from_frame, to_frame, T_to_from): the file maps points in ``from_frame`` to ``to_frame``."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such .tf file")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not an AUTOLAB .tf file (not UTF-8 text)") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    try:
        t = [float(x) for x in lines[2].split()]
        R = np.array([[float(x) for x in ln.split()] for ln in lines[3:6]])
        return lines[0], lines[1], check_transform(make_transform(R, t), f"{p}")
    except (IndexError, ValueError) as e:
        raise ConfigError(f"{p}: not an AUTOLAB .tf file ({e.__class__.__name__})") from None
