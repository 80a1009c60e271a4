"""Uploaded files -> a frame folder v1 -> ``load_frame``: every check the CLI makes on a frame folder (8-bit depth,
corrupt PNGs, sizes against camera.json, implausible depth) applies to an upload, with the same one-line messages
(naming the form field instead of a temp path)."""

from __future__ import annotations

from pathlib import Path

import cv2

from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame, load_frame

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
#: Optional per-cell files an upload may carry, and the name each is stored under.
EXTRA_FILES = {"rack": "rack.yaml", "product": "product.yaml", "handeye": "T.json"}


def _write_rgb(data: bytes, folder: Path) -> None:
    if data.startswith(PNG_MAGIC):
        (folder / "rgb.png").write_bytes(data)
        return
    if not data.startswith(JPEG_MAGIC):
        raise InputError("rgb: not a PNG or JPEG image")
    from cellsight.cells.disassembly.photo import read_photo

    jpg = folder / "rgb.jpg"
    jpg.write_bytes(data)
    try:
        rgb = read_photo(jpg)
    finally:
        jpg.unlink(missing_ok=True)
    cv2.imwrite(str(folder / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])


def _clean(message: str, folder: Path) -> str:
    """A load_frame message without the temp folder's path: 'rgb.png: ...', 'depth.png is 8-bit ...'."""
    return message.replace(f"{folder}/", "").replace(f"{folder}: ", "upload: ").replace(str(folder), "upload")


def frame_from_upload(files: dict[str, bytes], folder: Path, need_depth: bool = False) -> RGBDFrame:
    """Write the uploaded ``rgb`` / ``depth`` / ``camera`` (+ EXTRA_FILES) into ``folder`` and load it as a frame.

    Raises InputError (HTTP 400) naming the field for a missing or bad part."""
    if "camera" not in files:
        raise InputError("missing form field 'camera' (camera.json)")
    if "rgb" not in files and "depth" not in files:
        raise InputError("missing form field 'rgb' and/or 'depth' (PNG/JPEG colour, 16-bit PNG depth)")
    if need_depth and "depth" not in files:
        raise InputError("missing form field 'depth' (16-bit PNG): this cell needs depth")
    if "depth" in files and not files["depth"].startswith(PNG_MAGIC):
        raise InputError("depth: not a PNG (expected a 16-bit single-channel PNG in units of depth_scale)")
    (folder / "camera.json").write_bytes(files["camera"])
    if "depth" in files:
        (folder / "depth.png").write_bytes(files["depth"])
    try:
        if "rgb" in files:
            _write_rgb(files["rgb"], folder)
        for field, name in EXTRA_FILES.items():
            if field in files:
                (folder / name).write_bytes(files[field])
        return load_frame(folder)
    except InputError as e:  # ConfigError is an InputError
        raise type(e)(_clean(str(e), folder)) from None


def extra_file(folder: Path, field: str) -> Path | None:
    """The stored optional file of ``field`` (rack, product, handeye), or None when it was not uploaded."""
    p = folder / EXTRA_FILES[field]
    return p if p.is_file() else None
