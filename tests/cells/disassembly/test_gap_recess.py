"""Bounded cost and recesses of the gap detector: a synthetic bin of known size on a table, the pixel stride, the
volume bound that skips small clusters."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.disassembly.gaps import (
    GapConfig,
    decimate_frame,
    detect_gaps,
    fill_level,
    find_recesses,
    gap_cloud,
    support_plane,
    upsample_mask,
)
from cellsight.core.camera import CameraIntrinsics
from cellsight.core.frame import RGBDFrame

# A bin seen square-on from 0.8 m: 300 x 200 mm inside, walls 10 mm thick and 100 mm high, floor 5 mm thick, on a
# table that fills the view; a 60 x 40 x 30 mm box stands on its floor.
CAM_Z, INNER, WALL, RIM, FLOOR = 0.8, (0.300, 0.200), 0.010, 0.100, 0.005


def _bin_frame(box: bool = True, size: tuple[int, int] = (640, 480)) -> RGBDFrame:
    K = CameraIntrinsics(size[0], size[1], 600.0 * size[0] / 640, 600.0 * size[0] / 640,
                         (size[0] - 1) / 2, (size[1] - 1) / 2)
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rx, ry = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    depth = np.full(u.shape, CAM_Z)
    hit = np.zeros(u.shape, bool)
    for z in np.arange(CAM_Z - RIM, CAM_Z, 0.0002):  # march the rays down: the first surface they meet
        x, y = rx * z, ry * z
        new = ~hit & (_height(x, y, box) >= CAM_Z - z - 1e-9)
        depth[new] = z
        hit |= new
    return RGBDFrame(K, None, depth.astype(np.float32), None, {}, 0.0001)


def _height(x: np.ndarray, y: np.ndarray, box: bool) -> np.ndarray:
    ax, ay = np.abs(x), np.abs(y)
    inside = (ax < INNER[0] / 2) & (ay < INNER[1] / 2)
    outer = (ax < INNER[0] / 2 + WALL) & (ay < INNER[1] / 2 + WALL)
    h = np.where(inside, FLOOR, np.where(outer, RIM, 0.0))
    if box:
        h = np.where((np.abs(x - 0.05) < 0.03) & (np.abs(y) < 0.02), FLOOR + 0.030, h)
    return h


def test_fill_level_of_a_basin_and_a_leaky_one():
    top = np.zeros((9, 9))
    top[2:7, 2:7] = 5.0
    top[3:6, 3:6] = 1.0
    assert np.array_equal(fill_level(top)[3:6, 3:6], np.full((3, 3), 5.0))
    assert fill_level(top)[0, 0] == 0.0
    top[4, 2] = 2.0  # a notch in the rim: the water stands at the notch
    assert np.allclose(fill_level(top)[3:6, 3:6], 2.0)


@pytest.mark.parametrize("box", [False, True])
def test_synthetic_bin_is_a_recess_of_its_inner_volume(box):
    f = _bin_frame(box)
    cfg = GapConfig(recesses=True)
    pts, valid, sample = gap_cloud(f, None)
    n, d = support_plane(sample, cfg)
    rec = find_recesses(pts, pts @ n + d, n, d, cfg, valid, f.intrinsics)
    assert len(rec) >= 1
    r = rec[0]
    inner = INNER[0] * INNER[1] * (RIM - FLOOR) * 1e6  # 5700 cm3
    assert r.volume_cm3 == pytest.approx(inner, rel=0.04)
    assert r.rim_height_mm == pytest.approx((RIM - FLOOR) * 1000, abs=1.0)
    assert r.area_mm2 == pytest.approx(INNER[0] * INNER[1] * 1e6, rel=0.04)
    occupied = 0.06 * 0.04 * 0.030 * 1e6 if box else 0.0  # 72 cm3 seen from above
    assert r.free_volume_cm3 == pytest.approx(inner - occupied, rel=0.04)
    if box:
        assert r.volume_cm3 - r.free_volume_cm3 == pytest.approx(occupied, rel=0.25)
    assert abs(abs(float(r.floor_normal_camera @ n)) - 1) < 1e-3
    assert r.mask is not None and r.mask.shape == valid.shape and 0.05 < r.mask.mean() < 0.3
    ring = r.outline_camera_m
    assert ring.shape[1] == 3 and len(ring) >= 4
    assert np.ptp(ring[:, 0]) == pytest.approx(INNER[0], abs=0.008)
    doc = r.to_json()
    assert set(doc) >= {"volume_cm3", "free_volume_cm3", "rim_height_mm", "floor_plane", "outline_camera_m"}


def test_detect_gaps_reports_recesses_only_when_asked_and_in_json():
    f = _bin_frame(False)
    res = detect_gaps(f, config=GapConfig(recesses=True))
    assert res.recesses and res.recesses[0].volume_cm3 == pytest.approx(5700, rel=0.04)
    doc = res.to_json()
    assert doc["recesses"][0]["volume_cm3"] == pytest.approx(5700, rel=0.04) and "support_plane" in doc
    assert detect_gaps(f).recesses == []


def test_flat_table_has_no_recess():
    f = _bin_frame(False)
    flat = RGBDFrame(f.intrinsics, None, np.full_like(f.depth_m, CAM_Z), None, {}, 0.0001)
    pts, valid, sample = gap_cloud(flat, None)
    n, d = support_plane(sample, GapConfig())
    assert find_recesses(pts, pts @ n + d, n, d, GapConfig(), valid, flat.intrinsics) == []


def test_decimate_frame_keeps_the_points_and_masks_map_back():
    f = _bin_frame(False, (1280, 960))
    small, k = decimate_frame(f, 640 * 480)
    assert k == 2 and small.depth_m.shape == (480, 640)
    xyz, xs = f.xyz(), small.xyz()
    assert np.allclose(xs, xyz[::2, ::2], atol=1e-9)  # pixel (u, v) of the stride grid is pixel (2u, 2v)
    assert decimate_frame(f, 1280 * 960)[1] == 1
    m = np.zeros((480, 640), bool)
    m[10:20, 30:40] = True
    valid = np.ones((960, 1280), bool)
    up = upsample_mask(m, 2, valid)
    assert up.shape == (960, 1280) and up.sum() == 4 * m.sum() and up[20:40, 60:80].all()
    res = detect_gaps(f, config=GapConfig(recesses=True, max_points=640 * 480))
    assert res.recesses[0].mask.shape == (960, 1280)
    assert res.recesses[0].volume_cm3 == pytest.approx(5700, rel=0.04)


def test_cli_gaps_recesses_flag(tmp_path):
    """`disassembly gaps --recesses` writes the recess list into gaps.json; without the flag it is empty."""
    import json

    from cellsight.cli.main import main
    from cellsight.core.frame import save_frame

    save_frame(_bin_frame(box=False), tmp_path / "bin")
    assert main(["-q", "disassembly", "gaps", str(tmp_path / "bin"), "--out", str(tmp_path / "g.json")]) == 0
    assert json.loads((tmp_path / "g.json").read_text())["recesses"] == []
    assert main(["-q", "disassembly", "gaps", str(tmp_path / "bin"), "--out", str(tmp_path / "r.json"),
                 "--recesses"]) == 0
    doc = json.loads((tmp_path / "r.json").read_text())
    assert len(doc["recesses"]) >= 1 and doc["support_plane"]["offset_m"] != 0
    assert abs(doc["recesses"][0]["volume_cm3"] - 5700) / 5700 < 0.05
