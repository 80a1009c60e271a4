"""Shared fixtures: a frame folder written by hand (not via save_frame) and a catalogue of broken frames."""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from cellsight.core.errors import ConfigError, InputError, NoDataError

CAM = {"width": 32, "height": 24, "fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5, "depth_scale": 0.001}


@dataclass
class FrameFiles:
    path: Path
    cam: dict
    rgb: np.ndarray | None
    depth_raw: np.ndarray | None


def png_claiming_size(w: int, h: int, mode: str = "RGB") -> bytes:
    """A valid 1x1 PNG whose IHDR is patched (CRC fixed) to claim ``w`` x ``h`` pixels."""
    buf = io.BytesIO()
    Image.new(mode, (1, 1)).save(buf, format="PNG")
    b = bytearray(buf.getvalue())
    assert b[12:16] == b"IHDR"
    b[16:24] = struct.pack(">II", w, h)
    b[29:33] = struct.pack(">I", zlib.crc32(bytes(b[12:29])) & 0xFFFFFFFF)
    return bytes(b)


@pytest.fixture
def make_frame_dir(tmp_path):
    """Factory writing camera.json (json.dumps), rgb.png (PIL) and a uint16 depth.png (cv2) by hand."""

    def make(name="frame", *, rgb=True, depth=True, rgb_img=None, depth_raw=None, **cam_overrides) -> FrameFiles:
        rng = np.random.default_rng(0)
        cam = {**CAM, **cam_overrides}
        h, w = CAM["height"], CAM["width"]
        p = tmp_path / name
        p.mkdir(parents=True)
        (p / "camera.json").write_text(json.dumps(cam))
        if rgb and rgb_img is None:
            rgb_img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        if rgb_img is not None:
            Image.fromarray(rgb_img).save(p / "rgb.png")
        if depth and depth_raw is None:
            depth_raw = rng.integers(500, 1500, (h, w)).astype(np.uint16)
            depth_raw[rng.random((h, w)) < 0.1] = 0
        if depth_raw is not None:
            assert cv2.imwrite(str(p / "depth.png"), depth_raw)
        return FrameFiles(p, cam, rgb_img if rgb else None, depth_raw if depth else None)

    return make


def _delete(*names):
    def f(ff: FrameFiles) -> None:
        for n in names:
            (ff.path / n).unlink()

    return f


def _write(name, data):
    return lambda ff: (ff.path / name).write_bytes(data(ff) if callable(data) else data)


def _truncate(name):
    return lambda ff: (ff.path / name).write_bytes((ff.path / name).read_bytes()[:60])


def _depth_png(arr):
    return lambda ff: cv2.imwrite(str(ff.path / "depth.png"), arr)


# name -> (frame dir kwargs, mutation or None, expected exact error class, fragment of the message)
BAD_FRAMES = {
    "missing_folder": ({}, "missing", InputError, "no such frame folder"),
    "missing_camera_json": ({}, _delete("camera.json"), InputError, "missing camera.json"),
    "neither_png": ({}, _delete("rgb.png", "depth.png"), InputError, "neither rgb.png nor depth.png"),
    "corrupt_rgb_png": ({}, _write("rgb.png", b"\x89PNG garbage" * 8), InputError, "not a readable image"),
    "truncated_depth_png": ({}, _truncate("depth.png"), InputError, "corrupt or truncated"),
    "depth_8bit": ({}, _depth_png(np.full((24, 32), 100, np.uint8)), InputError, "is 8-bit"),
    "rgb_size_mismatch": ({"rgb_img": np.zeros((20, 30, 3), np.uint8)}, None, InputError,
                          "rgb.png is 30x20 but camera.json says 32x24"),
    "depth_size_mismatch": ({"depth_raw": np.full((24, 31), 900, np.uint16)}, None, InputError,
                            "depth.png is 31x24 but camera.json says 32x24"),
    "fx_zero": ({"fx": 0.0}, None, ConfigError, "focal lengths must be positive"),
    "fx_nan": ({"fx": float("nan")}, None, ConfigError, "fx must be finite"),
    "cy_inf": ({"cy": float("inf")}, None, ConfigError, "cy must be finite"),
    "fx_missing": ({}, _write("camera.json", b'{"width": 32, "height": 24}'), ConfigError, "missing field(s) fx"),
    "camera_json_invalid": ({}, _write("camera.json", b'{"width": 32,'), ConfigError, "invalid JSON"),
    "camera_width_huge": ({"width": 100000}, None, ConfigError, "exceeds the limit of 16384"),
    "depth_scale_negative": ({"depth_scale": -0.001}, None, ConfigError, "depth_scale must be a positive"),
    "pose_not_rotation": ({"T_world_camera": np.diag([2.0, 2, 2, 1]).tolist()}, None, InputError,
                          "not a proper rotation"),
    "depth_all_zero": ({"depth_raw": np.zeros((24, 32), np.uint16)}, None, NoDataError, "every depth pixel is 0"),
    "depth_mm_scale_1": ({"depth_scale": 1.0}, None, InputError, "depth_scale 0.001 would give"),
    "depth_scale_1e-6": ({"depth_scale": 1e-6}, None, InputError, "depth_scale 0.001 would give"),
    "png_header_20000x10": ({}, _write("rgb.png", png_claiming_size(20000, 10)), InputError, "exceeds the size limit"),
    "png_header_bomb": ({}, _write("rgb.png", png_claiming_size(100000, 100000)), InputError, "too large"),
    "not_npz_file": ({}, "file", InputError, "expected a frame folder or a .npz"),
    # Regressions: these once escaped as UnicodeDecodeError / BadZipFile / JSONDecodeError.
    "camera_json_not_utf8": ({}, _write("camera.json", b"\xff\xfe\x00{"), ConfigError, "camera.json"),
    "npz_truncated": ({}, "npz_truncated", InputError, ".npz"),
    "npz_camera_invalid_json": ({}, "npz_bad_json", ConfigError, "camera"),
}
KNOWN_BUGS: dict[str, type[Exception]] = {}  # name -> exception that escapes today; empty when all are fixed


@dataclass
class BadFrame:
    path: Path
    exc: type[Exception]
    fragment: str
    bug: type[Exception] | None  # the exception that escapes today (known src bug), else None

    def xfail_if_known_bug(self, request, raises: bool = True) -> None:
        if self.bug is not None:
            reason = f"src bug: escapes as {self.bug.__name__} instead of {self.exc.__name__}"
            request.node.add_marker(pytest.mark.xfail(strict=True, reason=reason, raises=self.bug if raises else None))


@pytest.fixture(params=list(BAD_FRAMES))
def bad_frame(request, make_frame_dir, tmp_path) -> BadFrame:
    """Each way a frame on disk can be broken, with the exact error class and a fragment of its message."""
    kwargs, mutate, exc, fragment = BAD_FRAMES[request.param]
    ff = make_frame_dir(**kwargs)
    path = ff.path
    if mutate == "missing":
        path = tmp_path / "no_such_frame"
    elif mutate == "file":
        path = ff.path / "camera.json"
    elif mutate == "npz_truncated":
        path = tmp_path / "t.npz"
        np.savez_compressed(path, camera=json.dumps(CAM), rgb=np.zeros((24, 32, 3), np.uint8))
        path.write_bytes(path.read_bytes()[:100])
    elif mutate == "npz_bad_json":
        path = tmp_path / "b.npz"
        np.savez(path, camera="{not json", rgb=np.zeros((24, 32, 3), np.uint8))
    elif mutate is not None:
        mutate(ff)
    return BadFrame(path, exc, fragment, KNOWN_BUGS.get(request.param))
