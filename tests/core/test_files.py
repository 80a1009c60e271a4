"""core.files: strict JSON reading (BOM, deep nesting) and atomic writes (temp file beside the target, renamed)."""

from __future__ import annotations

import json
import os

import pytest

from cellsight.core.errors import ConfigError, InputError
from cellsight.core.files import copy_atomic, read_json, write_atomic, write_folder_atomic


def test_read_json_accepts_a_utf8_bom(tmp_path):
    p = tmp_path / "T.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps({"T": [[1, 0], [0, 1]]}).encode())
    assert read_json(p, "missing") == {"T": [[1, 0], [0, 1]]}


@pytest.mark.parametrize("text", ["[" * 100_000 + "]" * 100_000, '{"a":' * 50_000 + "1" + "}" * 50_000, "{",
                                  b"\xff\xfe\x00".decode("latin-1")])
def test_read_json_refuses_bad_json_with_config_error(text, tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(text, encoding="latin-1")
    with pytest.raises(ConfigError, match="bad.json: not valid JSON"):
        read_json(p, "missing")


def test_read_json_missing(tmp_path):
    with pytest.raises(InputError, match="x.json: no such state"):
        read_json(tmp_path / "x.json", "no such state")


def test_write_atomic_replaces_whole_and_leaves_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "out.json"
    write_atomic(p, "old\n")
    write_atomic(p, b"new\n")
    assert p.read_bytes() == b"new\n" and sorted(x.name for x in tmp_path.iterdir()) == ["out.json"]

    def fail(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        write_atomic(p, "newer\n")
    with pytest.raises(OSError):
        copy_atomic(p, tmp_path / "copy.json")
    assert p.read_bytes() == b"new\n" and sorted(x.name for x in tmp_path.iterdir()) == ["out.json"]


def test_write_atomic_below_a_file_raises_oserror(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError):
        write_atomic(tmp_path / "f" / "out.json", "{}")


def test_write_folder_atomic_keeps_other_files_and_cleans_up(tmp_path):
    d = tmp_path / "frame"

    def write(tmp):
        tmp.mkdir(exist_ok=True)
        (tmp / "a.txt").write_text("a")

    write_folder_atomic(d, write)
    (d / "keep.txt").write_text("keep")
    write_folder_atomic(d, write)
    assert sorted(x.name for x in d.iterdir()) == ["a.txt", "keep.txt"]

    def broken(tmp):
        (tmp / "half.txt").write_text("h")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        write_folder_atomic(tmp_path / "other", broken)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["frame"]


def test_write_image_same_bytes_as_imwrite_and_refuses_unencodable(tmp_path):
    import cv2
    import numpy as np

    from cellsight.core.files import write_image

    img = (np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    cv2.imwrite(str(tmp_path / "ref.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    write_image(tmp_path / "ours.png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    assert (tmp_path / "ours.png").read_bytes() == (tmp_path / "ref.png").read_bytes()
    with pytest.raises(InputError, match="could not encode"):
        write_image(tmp_path / "bad.xyz", img)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["ours.png", "ref.png"]


def test_save_frame_writes_each_file_whole(tmp_path, monkeypatch):
    """A frame folder's files are each renamed into place: a failure while writing one leaves the earlier ones whole,
    no partial file and no temp file."""
    import numpy as np

    from cellsight.core import files
    from cellsight.core.camera import CameraIntrinsics
    from cellsight.core.frame import RGBDFrame, load_frame, save_frame

    k = CameraIntrinsics(40, 30, 50.0, 50.0, 20.0, 15.0)
    f = RGBDFrame(k, np.full((30, 40, 3), 90, np.uint8), np.full((30, 40), 0.5, np.float32))
    save_frame(f, tmp_path / "fr")
    assert sorted(x.name for x in (tmp_path / "fr").iterdir()) == ["camera.json", "depth.png", "rgb.png"]
    before = (tmp_path / "fr" / "depth.png").read_bytes()
    real = os.replace

    def fail_on_depth(src, dst):
        if str(dst).endswith("depth.png"):
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(files.os, "replace", fail_on_depth)
    with pytest.raises(OSError):
        save_frame(RGBDFrame(k, f.rgb, np.full((30, 40), 0.7, np.float32)), tmp_path / "fr")
    monkeypatch.undo()
    assert sorted(x.name for x in (tmp_path / "fr").iterdir()) == ["camera.json", "depth.png", "rgb.png"]
    assert (tmp_path / "fr" / "depth.png").read_bytes() == before
    assert float(np.nanmedian(load_frame(tmp_path / "fr").depth_m)) == pytest.approx(0.5, abs=1e-3)
    save_frame(f, tmp_path / "f.npz")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.npz", "fr"]
