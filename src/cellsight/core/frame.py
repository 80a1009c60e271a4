"""RGB-D frames and the frame folder v1 format.

A frame folder holds ``rgb.png`` (8-bit RGB, optional), ``depth.png`` (16-bit, metres = value x depth_scale,
0 = no measurement; optional), ``camera.json`` (intrinsics, depth_scale, optional T_world_camera and distortion)
and an optional free-form ``meta.json``. A ``.npz`` with the same fields is accepted too.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.camera import MAX_IMAGE_SIDE, CameraIntrinsics
from cellsight.core.errors import ConfigError, InputError, NoDataError
from cellsight.core.geometry import backproject_depth
from cellsight.core.transforms import check_transform

FORMAT_VERSION = 1
DEFAULT_DEPTH_SCALE = 0.001
#: Median depths outside this range (metres) mean the depth scale is almost certainly wrong.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.02, 20.0)
#: Depth scales in common use (RealSense D4xx 0.001, D405 0.0001, L515 0.00025, raw metres as mm -> 1.0 ...).
COMMON_DEPTH_SCALES = (0.001, 0.0001, 0.00025, 0.0005, 0.01, 1e-5)
MAX_PIXELS = 50_000_000


@dataclass
class RGBDFrame:
    """One camera frame.

    rgb: (H, W, 3) uint8 or None. depth_m: (H, W) float32 metres, NaN = no measurement, or None.
    T_world_camera: (4, 4) camera-to-world or None. depth_scale: the unit used when the depth is written to PNG.
    """

    intrinsics: CameraIntrinsics
    rgb: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    T_world_camera: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    depth_scale: float = DEFAULT_DEPTH_SCALE

    def __post_init__(self) -> None:
        check_frame(self)

    @property
    def shape(self) -> tuple[int, int]:
        return self.intrinsics.shape

    @property
    def has_depth(self) -> bool:
        return self.depth_m is not None

    @property
    def has_rgb(self) -> bool:
        return self.rgb is not None

    def xyz(self) -> np.ndarray:
        """(H, W, 3) camera-frame XYZ map; NaN where depth is invalid."""
        if self.depth_m is None:
            raise InputError("frame has no depth")
        return backproject_depth(self.depth_m, self.intrinsics)

    def valid_depth(self) -> np.ndarray:
        """(H, W) bool mask of pixels with a depth measurement."""
        if self.depth_m is None:
            return np.zeros(self.shape, dtype=bool)
        return np.isfinite(self.depth_m) & (self.depth_m > 0)


def check_frame(frame: RGBDFrame) -> None:
    """Validate array shapes, dtypes and the transform; raise InputError with an actionable message."""
    h, w = frame.intrinsics.shape
    if frame.rgb is None and frame.depth_m is None:
        raise InputError("frame has neither rgb nor depth")
    if frame.rgb is not None:
        rgb = frame.rgb
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if rgb.shape[:2] != (h, w):
            raise InputError(f"rgb is {rgb.shape[1]}x{rgb.shape[0]} but the camera is {w}x{h}")
    if frame.depth_m is not None:
        d = frame.depth_m
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
            raise InputError(f"depth_m must be a 2-D float array in metres, got {d.shape} {d.dtype}")
        if d.shape != (h, w):
            raise InputError(f"depth is {d.shape[1]}x{d.shape[0]} but the camera is {w}x{h}")
        if frame.rgb is not None and frame.rgb.shape[:2] != d.shape:
            raise InputError(f"rgb is {frame.rgb.shape[1]}x{frame.rgb.shape[0]} but depth is {d.shape[1]}x{d.shape[0]}")
    if frame.T_world_camera is not None:
        frame.T_world_camera = check_transform(frame.T_world_camera, "T_world_camera")
    if not (math.isfinite(frame.depth_scale) and frame.depth_scale > 0):
        raise ConfigError(f"depth_scale must be a positive number, got {frame.depth_scale}")


def _suggest_scale(raw_median: float) -> float | None:
    """The common depth scale that puts a raw median value closest to 1 m (log scale) within the plausible range."""
    best, best_err = None, math.inf
    for s in COMMON_DEPTH_SCALES:
        z = raw_median * s
        if PLAUSIBLE_MEDIAN_DEPTH_M[0] <= z <= PLAUSIBLE_MEDIAN_DEPTH_M[1]:
            err = abs(math.log(z))
            if err < best_err:
                best, best_err = s, err
    return best


def check_depth_plausible(depth_raw: np.ndarray, depth_scale: float, source: str = "depth.png") -> None:
    """Raise NoDataError if no pixel is valid, InputError if the median depth is implausible for ``depth_scale``."""
    valid = depth_raw[(depth_raw > 0) & np.isfinite(depth_raw)]
    if valid.size == 0:
        raise NoDataError(f"{source}: every depth pixel is 0 (no measurement)")
    raw_median = float(np.median(valid))
    z = raw_median * depth_scale
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if not lo <= z <= hi:
        s = _suggest_scale(raw_median)
        hint = f"; depth_scale {s:g} would give {raw_median * s:.3g} m" if s else ""
        raise InputError(
            f"{source}: median depth {z:.4g} m with depth_scale {depth_scale:g} is implausible "
            f"(expected {lo:g}-{hi:g} m){hint}"
        )


def _read_png_checked(path: Path, kind: str) -> np.ndarray:
    """Read a PNG with cv2 after checking its header size (via Pillow, without decoding pixels)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            mode = im.mode
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise InputError(f"{path}: not a readable image ({e.__class__.__name__})") from None
    except Image.DecompressionBombError:
        raise InputError(f"{path}: image is too large") from None
    if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE or w * h > MAX_PIXELS:
        raise InputError(f"{path}: {w}x{h} exceeds the size limit ({MAX_IMAGE_SIDE} px a side, {MAX_PIXELS} px)")
    if kind == "depth" and mode in ("L", "P", "RGB", "RGBA", "LA", "1"):
        raise InputError(
            f"{path} is 8-bit ({mode}); expected 16-bit single-channel depth in units of depth_scale (camera.json)"
        )
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: PNG could not be decoded (corrupt or truncated)")
    if kind == "depth":
        if img.ndim != 2:
            raise InputError(f"{path} has {img.shape[2]} channels; expected single-channel 16-bit depth")
        if img.dtype != np.uint16:
            raise InputError(f"{path} is {img.dtype}; expected 16-bit depth in units of depth_scale (camera.json)")
    else:
        if img.dtype != np.uint8:
            raise InputError(f"{path} is {img.dtype}; expected 8-bit RGB")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def _camera_from_dict(cam: Any, source: str) -> tuple[CameraIntrinsics, float, np.ndarray | None]:
    if not isinstance(cam, dict):
        raise ConfigError(f"{source}: expected a JSON object")
    K = CameraIntrinsics.from_dict(cam, source)
    scale = cam.get("depth_scale", DEFAULT_DEPTH_SCALE)
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: depth_scale must be a number, got {scale!r}") from None
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"{source}: depth_scale must be a positive number, got {scale}")
    T = cam.get("T_world_camera")
    if T is not None:
        T = check_transform(T, f"{source}: T_world_camera")
    return K, scale, T


def _depth_from_raw(raw: np.ndarray, scale: float) -> np.ndarray:
    d = raw.astype(np.float32) * np.float32(scale)
    d[raw == 0] = np.nan
    return d


def load_frame(path: str | os.PathLike[str], check_depth: bool = True) -> RGBDFrame:
    """Load a frame folder (v1) or a ``.npz``. Raises InputError/ConfigError/NoDataError with one-line messages.

    ``check_depth`` rejects frames whose depth is all invalid or whose median depth is implausible for the scale.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such frame folder or file")
    if p.is_file():
        if p.suffix.lower() == ".npz":
            return _load_npz(p, check_depth)
        raise InputError(f"{p}: expected a frame folder or a .npz file")
    cam_path = p / "camera.json"
    if not cam_path.exists():
        raise InputError(f"{p}: missing camera.json (frame folder v1 needs camera.json plus rgb.png and/or depth.png)")
    K, scale, T = _camera_from_dict(_read_json(cam_path), str(cam_path))
    rgb_path, depth_path = p / "rgb.png", p / "depth.png"
    if not rgb_path.exists() and not depth_path.exists():
        raise InputError(f"{p}: neither rgb.png nor depth.png present")
    rgb = _read_png_checked(rgb_path, "rgb") if rgb_path.exists() else None
    depth = None
    if depth_path.exists():
        raw = _read_png_checked(depth_path, "depth")
        if check_depth:
            check_depth_plausible(raw, scale, str(depth_path))
        depth = _depth_from_raw(raw, scale)
    for name, img in (("rgb.png", rgb), ("depth.png", depth)):
        if img is not None and img.shape[:2] != K.shape:
            raise InputError(f"{p / name} is {img.shape[1]}x{img.shape[0]} but camera.json says {K.width}x{K.height}")
    meta_path = p / "meta.json"
    meta = _read_json(meta_path) if meta_path.exists() else {}
    if not isinstance(meta, dict):
        meta = {"value": meta}
    return RGBDFrame(K, rgb, depth, T, meta, scale)


def _load_npz(p: Path, check_depth: bool) -> RGBDFrame:
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(f"{p}: not a readable .npz ({e.__class__.__name__})") from None
    if "camera" in data:
        cam = _json_field(data["camera"], f"{p}: camera")
    else:
        cam = {k: data[k].item() for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale") if k in data}
        if "K" in data:
            Km = np.asarray(data["K"], dtype=float).reshape(3, 3)
            cam.update(fx=Km[0, 0], fy=Km[1, 1], cx=Km[0, 2], cy=Km[1, 2])
        for k in ("T_world_camera", "distortion"):
            if k in data:
                cam[k] = data[k].tolist()
        img = data.get("rgb", data.get("depth", data.get("depth_m")))
        if img is not None and "width" not in cam:
            cam["height"], cam["width"] = int(img.shape[0]), int(img.shape[1])
    K, scale, T = _camera_from_dict(cam, f"{p}: camera")
    rgb = data.get("rgb")
    if rgb is not None and (rgb.dtype != np.uint8 or rgb.ndim != 3):
        raise InputError(f"{p}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    depth = None
    if "depth_m" in data:
        depth = np.asarray(data["depth_m"], dtype=np.float32).copy()
        depth[~(depth > 0)] = np.nan
        if check_depth:
            check_depth_plausible(np.nan_to_num(depth, nan=0.0), 1.0, f"{p}: depth_m")
    elif "depth" in data:
        raw = data["depth"]
        if raw.dtype == np.uint8:
            raise InputError(f"{p}: depth is 8-bit; expected 16-bit depth in units of depth_scale")
        if raw.dtype != np.uint16:
            raise InputError(f"{p}: depth is {raw.dtype}; expected uint16 units of depth_scale (or float 'depth_m')")
        if check_depth:
            check_depth_plausible(raw, scale, f"{p}: depth")
        depth = _depth_from_raw(raw, scale)
    meta = _json_field(data["meta"], f"{p}: meta") if "meta" in data else {}
    if not isinstance(meta, dict):
        meta = {"value": meta}
    return RGBDFrame(K, rgb, depth, T, meta, scale)


def _json_field(value: np.ndarray, source: str) -> Any:
    try:
        return json.loads(str(value))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{source}: invalid JSON ({e.msg})") from None


def depth_to_u16(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Encode metres to uint16 units of ``depth_scale`` (0 for NaN/invalid); raises if depths overflow 65535 units."""
    d = np.nan_to_num(depth_m, nan=0.0)
    units = np.rint(d / depth_scale)
    if units.max(initial=0) > 65535:
        raise InputError(
            f"depth up to {float(np.nanmax(depth_m)):.3f} m does not fit 16 bits at depth_scale {depth_scale:g}"
        )
    units[units < 0] = 0
    return units.astype(np.uint16)


def save_frame(frame: RGBDFrame, path: str | os.PathLike[str], extra_meta: dict[str, Any] | None = None) -> Path:
    """Write ``frame`` as a frame folder v1 (or a .npz when ``path`` ends in .npz). Returns the path."""
    p = Path(path)
    cam: dict[str, Any] = frame.intrinsics.to_dict()
    cam["depth_scale"] = frame.depth_scale
    if frame.T_world_camera is not None:
        cam["T_world_camera"] = np.asarray(frame.T_world_camera).tolist()
    meta = {**frame.meta, **(extra_meta or {})}
    if p.suffix.lower() == ".npz":
        arrays: dict[str, Any] = {"camera": json.dumps(cam), "meta": json.dumps(meta)}
        if frame.rgb is not None:
            arrays["rgb"] = frame.rgb
        if frame.depth_m is not None:
            arrays["depth"] = depth_to_u16(frame.depth_m, frame.depth_scale)
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, **arrays)
        return p
    p.mkdir(parents=True, exist_ok=True)
    (p / "camera.json").write_text(json.dumps(cam, indent=1) + "\n")
    if frame.rgb is not None:
        _write_png(p / "rgb.png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    if frame.depth_m is not None:
        _write_png(p / "depth.png", depth_to_u16(frame.depth_m, frame.depth_scale))
    if meta:
        (p / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return p


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise InputError(f"{path}: could not write PNG")
