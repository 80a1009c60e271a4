"""RGB-D frames and the frame folder v1 format.

A frame folder holds ``rgb.png`` (8-bit RGB, optional), ``depth.png`` (16-bit, metres = value x depth_scale,
0 = no measurement; optional), ``camera.json`` (intrinsics, depth_scale, optional T_world_camera and distortion)
and an optional free-form ``meta.json``. A ``.npz`` with the same fields is accepted too.
"""

from __future__ import annotations

import io
import json
import math
import os
import threading
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cellsight.core.camera import MAX_IMAGE_SIDE, CameraIntrinsics
from cellsight.core.errors import CellsightError, ConfigError, InputError, NoDataError, read_float
from cellsight.core.files import write_atomic, write_image
from cellsight.core.geometry import backproject_depth
from cellsight.core.transforms import check_transform

FORMAT_VERSION = 1
DEFAULT_DEPTH_SCALE = 0.001
#: Median depths outside this range (metres) mean the depth scale is almost certainly wrong.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.02, 20.0)
#: Depth scales in common use (RealSense D4xx 0.001, D405 0.0001, L515 0.00025, raw metres as mm -> 1.0 ...).
COMMON_DEPTH_SCALES = (0.001, 0.0001, 0.00025, 0.0005, 0.01, 1e-5)
MAX_PIXELS = 50_000_000
#: camera.json / meta.json larger than this are not metadata (16 MiB).
MAX_JSON_BYTES = 16 << 20
#: A .npz field that is not an image (K, camera, meta, ...) larger than this is refused before it is read.
MAX_NPZ_FIELD_BYTES = 16 << 20
#: .npz fields holding an image (H, W[, C]), checked against MAX_IMAGE_SIDE / MAX_PIXELS before they are read...
NPZ_IMAGE_FIELDS = ("rgb", "depth", "depth_m")
#: ... and against this many bytes: a float64 depth_m of MAX_PIXELS (400 MB).
MAX_NPZ_IMAGE_BYTES = MAX_PIXELS * 8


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
        with warnings.catch_warnings():  # our own size limit below is the check, with a better message
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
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
    with _c_stderr_silenced():  # libpng prints its warnings (bad iCCP, CRC errors) straight to the C stderr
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


_SILENCE_LOCK = threading.Lock()
_silence = {"depth": 0, "saved": -1}  # threads reading PNGs at once share one redirection


@contextmanager
def _c_stderr_silenced() -> Iterator[None]:
    """Point file descriptor 2 at /dev/null for the duration (C libraries' own warnings, which would print before
    and bury our one-line error). Python's sys.stderr is untouched when it is not fd 2 (tests); where fd 2 cannot be
    duplicated nothing happens. Re-entrant and thread-safe: the first caller redirects, the last one restores."""
    with _SILENCE_LOCK:
        if _silence["depth"] == 0:
            try:
                saved = os.dup(2)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 2)
                os.close(devnull)
            except OSError:
                saved = -1
            _silence["saved"] = saved
        _silence["depth"] += 1
    try:
        yield
    finally:
        with _SILENCE_LOCK:
            _silence["depth"] -= 1
            if _silence["depth"] == 0 and _silence["saved"] >= 0:
                os.dup2(_silence["saved"], 2)
                os.close(_silence["saved"])
                _silence["saved"] = -1


def _read_json(path: Path) -> Any:
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            raise ConfigError(f"{path}: {path.stat().st_size} bytes is too large for a metadata file "
                              f"(limit {MAX_JSON_BYTES >> 20} MiB)")
        return json.loads(path.read_text(encoding="utf-8-sig"))  # utf-8-sig: a BOM (Windows editors) is fine
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    except RecursionError:
        raise ConfigError(f"{path}: JSON nested too deeply") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def _camera_from_dict(cam: Any, source: str) -> tuple[CameraIntrinsics, float, np.ndarray | None]:
    if not isinstance(cam, dict):
        raise ConfigError(f"{source}: expected a JSON object")
    K = CameraIntrinsics.from_dict(cam, source)
    scale = read_float(cam.get("depth_scale", DEFAULT_DEPTH_SCALE), "depth_scale", source)
    if not scale > 0:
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


def _npz_headers(z: Any, p: Path) -> None:
    """Refuse object arrays and oversized fields from their .npy headers, before any array is read."""
    for name in z.files:
        try:
            with z.zip.open(name + ".npy") as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f)
        except (KeyError, OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as e:
            raise InputError(f"{p}: not a readable .npz (field {name!r}: {e.__class__.__name__})") from None
        if dtype.hasobject:
            raise InputError(f"{p}: field {name!r} holds Python objects; only plain numeric/text arrays are read")
        nbytes = math.prod(shape) * dtype.itemsize
        if name in NPZ_IMAGE_FIELDS:
            h, w = (tuple(shape) + (1, 1))[:2]
            if h > MAX_IMAGE_SIDE or w > MAX_IMAGE_SIDE or h * w > MAX_PIXELS or nbytes > MAX_NPZ_IMAGE_BYTES:
                raise InputError(f"{p}: {name} of shape {tuple(shape)} {dtype} exceeds the size limit "
                                 f"({MAX_IMAGE_SIDE} px a side, {MAX_PIXELS} px, {MAX_NPZ_IMAGE_BYTES >> 20} MiB)")
        elif nbytes > MAX_NPZ_FIELD_BYTES:
            raise InputError(f"{p}: field {name!r} of shape {tuple(shape)} is too large "
                             f"(limit {MAX_NPZ_FIELD_BYTES >> 20} MiB)")


def _npz_scalar(v: np.ndarray, name: str, p: Path) -> Any:
    if v.size != 1:
        raise ConfigError(f"{p}: {name} must be a single value, got an array of shape {v.shape}")
    return v.item()


def _npz_K(v: np.ndarray, p: Path) -> dict[str, float]:
    """fx, fy, cx, cy of a 3x3 pinhole K (9 numbers); anything else (skew, a projective last row) is refused."""
    if not (np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)):
        raise ConfigError(f"{p}: K must be a 3x3 matrix of numbers, got dtype {v.dtype}")
    if v.size != 9:
        raise ConfigError(f"{p}: K must be a 3x3 matrix (9 values), got shape {v.shape}")
    K = v.astype(float).reshape(3, 3)
    if not np.all(np.isfinite(K)):
        raise ConfigError(f"{p}: K contains NaN or infinite values")
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise ConfigError(f"{p}: K must be a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                          f"got {np.round(K, 6).tolist()}")
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}


def _npz_image(data: dict[str, np.ndarray], name: str, p: Path, kind: str) -> np.ndarray | None:
    """``data[name]`` checked for the layout of ``kind``: rgb (H, W, 3) uint8, raw (H, W) uint16, metres (H, W)
    float."""
    a = data.get(name)
    if a is None:
        return None
    if kind == "rgb" and (a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3):
        raise InputError(f"{p}: rgb must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
    if kind == "raw":
        if a.dtype == np.uint8:
            raise InputError(f"{p}: depth is 8-bit; expected 16-bit depth in units of depth_scale")
        if a.dtype != np.uint16:
            raise InputError(f"{p}: depth is {a.dtype}; expected uint16 units of depth_scale (or float 'depth_m')")
    if kind == "metres" and not np.issubdtype(a.dtype, np.floating):
        raise InputError(f"{p}: depth_m must be float metres, got {a.dtype} (integer sensor units go in 'depth' "
                         "as uint16 with a depth_scale)")
    if kind != "rgb" and a.ndim != 2:
        raise InputError(f"{p}: {name} must be a 2-D (H, W) image, got shape {a.shape}")
    return a


def _load_npz(p: Path, check_depth: bool) -> RGBDFrame:
    try:
        with np.load(p, allow_pickle=False) as z:
            _npz_headers(z, p)
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as e:
        # zlib.error: a corrupt deflate stream; NotImplementedError: zip flags or methods zipfile does not support
        raise InputError(f"{p}: not a readable .npz ({e.__class__.__name__})") from None
    rgb = _npz_image(data, "rgb", p, "rgb")
    depth_m = _npz_image(data, "depth_m", p, "metres")
    raw = _npz_image(data, "depth", p, "raw") if depth_m is None else None
    if "camera" in data:
        cam = _json_field(data["camera"], f"{p}: camera")
    else:
        cam = {k: _npz_scalar(data[k], k, p) for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
               if k in data}
        if "K" in data:
            cam.update(_npz_K(data["K"], p))
        for k in ("T_world_camera", "distortion"):
            if k in data:
                cam[k] = data[k].tolist()
        img = next((a for a in (rgb, raw, depth_m) if a is not None), None)
        if img is not None and "width" not in cam and "height" not in cam:
            cam["height"], cam["width"] = int(img.shape[0]), int(img.shape[1])
    K, scale, T = _camera_from_dict(cam, f"{p}: camera")
    for name, a in (("rgb", rgb), ("depth_m", depth_m), ("depth", raw)):
        if a is not None and a.shape[:2] != K.shape:
            raise InputError(f"{p}: {name} is {a.shape[1]}x{a.shape[0]} but the camera is {K.width}x{K.height}")
    depth = None
    if depth_m is not None:
        with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32: inf, then no measurement
            depth = depth_m.astype(np.float32)
        depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
        if check_depth:
            check_depth_plausible(np.nan_to_num(depth, nan=0.0), 1.0, f"{p}: depth_m")
    elif raw is not None:
        if check_depth:
            check_depth_plausible(raw, scale, f"{p}: depth")
        depth = _depth_from_raw(raw, scale)
    meta = _json_field(data["meta"], f"{p}: meta") if "meta" in data else {}
    if not isinstance(meta, dict):
        meta = {"value": meta}
    try:
        return RGBDFrame(K, rgb, depth, T, meta, scale)
    except CellsightError as e:
        raise type(e)(f"{p}: {e}") from None


def _json_field(value: np.ndarray, source: str) -> Any:
    if value.dtype.kind not in "US" or value.size != 1:
        raise ConfigError(f"{source}: expected a JSON string, got an array of {value.dtype} {value.shape}")
    try:
        return json.loads(str(value.item() if value.dtype.kind == "U" else value.item().decode("utf-8", "replace")))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{source}: invalid JSON ({e.msg})") from None
    except RecursionError:
        raise ConfigError(f"{source}: JSON nested too deeply") from None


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
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        write_atomic(p, buf.getvalue())
        return p
    p.mkdir(parents=True, exist_ok=True)
    write_atomic(p / "camera.json", json.dumps(cam, indent=1) + "\n")
    if frame.rgb is not None:
        _write_png(p / "rgb.png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    if frame.depth_m is not None:
        _write_png(p / "depth.png", depth_to_u16(frame.depth_m, frame.depth_scale))
    if meta:
        write_atomic(p / "meta.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return p


def _write_png(path: Path, img: np.ndarray) -> None:
    """``img`` as a PNG at ``path``, written atomically (a reader never sees half an image)."""
    write_image(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 3])


