"""Plain photos (PNG / JPEG, no camera.json) for the disassembly commands: reading with size limits checked from the
header before any pixel is decoded, and the pixel scale of an image from its camera or the drive's outline."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import cv2
import numpy as np

from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: Largest photo accepted (read from the header before decoding): 8192 px a side, 16 MP (a 12 MP phone photo fits;
#: the screw detector needs ~90 bytes per pixel).
MAX_PHOTO_SIDE = 8192
MAX_PHOTO_PIXELS = 16_000_000
#: Smallest: a screw head needs a few pixels, the drive's outline a few dozen.
MIN_PHOTO_SIDE = 32


def is_photo(path: Path) -> bool:
    return path.suffix.lower() in PHOTO_SUFFIXES and path.is_file()


def check_photo(path: Path) -> tuple[int, int]:
    """(width, height) of a photo from its header, then the whole file decoded once by Pillow so that a truncated or
    corrupt file fails here with one line. InputError when it is unreadable, too large or too small."""
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():  # our own limit below is the check, with a better message
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
                if w > MAX_PHOTO_SIDE or h > MAX_PHOTO_SIDE or w * h > MAX_PHOTO_PIXELS:
                    raise InputError(f"{path}: {w}x{h} exceeds the photo size limit ({MAX_PHOTO_SIDE} px a side, "
                                     f"{MAX_PHOTO_PIXELS // 1_000_000} MP); downscale it (a drive needs ~1500 px)")
                if min(w, h) < MIN_PHOTO_SIDE:
                    raise InputError(f"{path}: {w}x{h} px is too small (at least {MIN_PHOTO_SIDE} px a side)")
                im.load()
    except Image.DecompressionBombError:
        raise InputError(f"{path}: image is too large") from None
    except (UnidentifiedImageError, SyntaxError, ValueError, EOFError):
        raise InputError(f"{path}: not a readable image") from None
    except OSError as e:
        what = "truncated" if "truncated" in str(e) else "corrupt"
        raise InputError(f"{path}: not a readable image ({what}: {e})") from None
    return w, h


def read_photo(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a plain photo, checked by ``check_photo`` first (the pixels are OpenCV's decoding, EXIF
    orientation applied, as the screw detector has always read photos)."""
    from cellsight.core.frame import _c_stderr_silenced

    check_photo(path)
    with _c_stderr_silenced():
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def camera_scale(frame: RGBDFrame) -> tuple[float | None, str | None]:
    """Pixel scale (px per mm) of a frame from its camera: the median valid depth, else the camera's distance to the
    work surface (world z = 0) from its pose; (None, None) when neither is known."""
    from cellsight.cells.disassembly.screws import work_distance_m

    K = frame.intrinsics
    f = (K.fx + K.fy) / 2
    if frame.has_depth:
        d = frame.depth_m
        assert d is not None
        ok = np.isfinite(d) & (d > 0)
        if ok.any():
            return f / (float(np.median(d[ok])) * 1000), "depth"
    z = work_distance_m(frame)
    if z is not None and math.isfinite(z) and z > 0:
        return f / (z * 1000), "camera_pose"
    return None, None
