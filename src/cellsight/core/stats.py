"""Summaries of frames for humans and JSON (``cellsight info``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cellsight.core.frame import RGBDFrame


def frame_summary(frame: RGBDFrame) -> dict[str, Any]:
    """Intrinsics, sizes and depth statistics (valid fraction, min/median/max in metres) of a frame."""
    K = frame.intrinsics
    out: dict[str, Any] = {
        "width": K.width,
        "height": K.height,
        "intrinsics": K.to_dict(),
        "hfov_deg": float(np.degrees(2 * np.arctan2(K.width / 2, K.fx))),
        "vfov_deg": float(np.degrees(2 * np.arctan2(K.height / 2, K.fy))),
        "has_rgb": frame.has_rgb,
        "has_depth": frame.has_depth,
        "depth_scale": frame.depth_scale,
        "has_pose": frame.T_world_camera is not None,
    }
    if frame.T_world_camera is not None:
        out["T_world_camera"] = np.asarray(frame.T_world_camera).round(6).tolist()
    if frame.depth_m is not None:
        valid = frame.valid_depth()
        d = frame.depth_m[valid]
        out["depth"] = {
            "valid_fraction": float(valid.mean()),
            "min_m": float(d.min()) if d.size else None,
            "median_m": float(np.median(d)) if d.size else None,
            "max_m": float(d.max()) if d.size else None,
        }
    if frame.rgb is not None:
        out["rgb_mean"] = frame.rgb.reshape(-1, 3).mean(axis=0).round(1).tolist()
    return out
