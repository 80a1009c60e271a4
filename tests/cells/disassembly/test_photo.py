"""Plain photos for the disassembly cell: size limits from the header, truncated files, padding to the parts
model's aspect ratio, the scale from the camera, and the screw detector's head-size range from a pixel scale."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cellsight.cells.disassembly.parts import pad_to_aspect
from cellsight.cells.disassembly.photo import MAX_PHOTO_PIXELS, camera_scale, check_photo, read_photo
from cellsight.cells.disassembly.screws import ScrewClassifier, ScrewConfig, get_classifier, radius_range
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError
from cellsight.core.frame import RGBDFrame


def test_read_photo_round_trip(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (50, 70, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert check_photo(tmp_path / "a.png") == (70, 50)
    assert np.array_equal(read_photo(tmp_path / "a.png"), rgb)


def test_photo_limits_and_corrupt_files(tmp_path):
    from PIL import Image

    big = tmp_path / "big.png"
    Image.new("RGB", (5000, 4000)).save(big)  # 20 MP: refused from the header
    assert 5000 * 4000 > MAX_PHOTO_PIXELS
    with pytest.raises(InputError, match="size limit"):
        read_photo(big)
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((10, 300, 3), np.uint8))
    with pytest.raises(InputError, match="too small"):
        read_photo(tmp_path / "small.png")
    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(0, 256, (200, 200, 3), dtype=np.uint8))
    (tmp_path / "cut.png").write_bytes(buf.tobytes()[:3000])
    with pytest.raises(InputError, match="not a readable image"):
        read_photo(tmp_path / "cut.png")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(InputError, match="not a readable image"):
        read_photo(tmp_path / "empty.jpg")


@pytest.mark.parametrize("shape", [(300, 400), (300, 500), (400, 300), (301, 401)])
def test_pad_to_aspect(shape):
    rgb = np.random.default_rng(0).integers(0, 256, (*shape, 3), dtype=np.uint8)
    canvas, (x0, y0) = pad_to_aspect(rgb, 4 / 3)
    H, W = canvas.shape[:2]
    assert abs(W / H - 4 / 3) < 0.01 and H >= shape[0] and W >= shape[1]
    assert np.array_equal(canvas[y0:y0 + shape[0], x0:x0 + shape[1]], rgb)


def test_camera_scale():
    K = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    depth = np.full((480, 640), 0.5, np.float32)
    assert camera_scale(RGBDFrame(K, depth_m=depth)) == (pytest.approx(1.2), "depth")
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = 0.3  # looking straight down from 0.3 m
    assert camera_scale(RGBDFrame(K, rgb=np.zeros((480, 640, 3), np.uint8), T_world_camera=T)) == (
        pytest.approx(2.0), "camera_pose")
    assert camera_scale(RGBDFrame(K, rgb=np.zeros((480, 640, 3), np.uint8))) == (None, None)


def test_radius_range_from_a_pixel_scale():
    cfg = ScrewConfig()
    K = CameraIntrinsics(1024, 768, 1100.0, 1100.0, 511.5, 383.5)
    # 1100 px at 0.33 m is 3.333 px/mm: the same range either way
    assert radius_range(None, None, cfg, 1100 / 330) == pytest.approx(radius_range(K, 0.33, cfg))
    assert radius_range(None, None, cfg) == cfg.radius_px
    assert radius_range(K, 0.33, cfg, 99.0) == radius_range(K, 0.33, cfg)  # the camera distance wins
    with pytest.raises(InputError, match="implausible|px radius"):
        radius_range(K, 3.0e6, cfg)  # a depth scale off by 1e6: heads of a millionth of a pixel


def test_classifier_in_batches_matches_one_batch():
    from cellsight.cells.disassembly import screws

    clf = get_classifier(ScrewConfig())
    assert isinstance(clf, ScrewClassifier)
    x = np.random.default_rng(0).random((screws.CLASSIFY_BATCH + 37, 3, 32, 32), dtype=np.float32)
    whole = np.concatenate([clf(x[:600]), clf(x[600:])])
    assert np.allclose(clf(x), whole, atol=1e-5)
