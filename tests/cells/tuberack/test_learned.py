"""Learned occupancy: the rack-aligned slot model (height map, patches, the shipped model on simulated scans) and the
paper-design whole-frame model (input normalisation, ONNX export parity, RGB-only through Depth Anything)."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.tuberack import estimate_occupancy
from cellsight.cells.tuberack.learned import (
    HEIGHT_SCALE_M,
    INPUT_HW,
    SLOT_PATCH,
    build_model,
    build_slot_model,
    normalise_depth,
    rack_height_map,
    slot_patches,
)
from cellsight.cells.tuberack.pipeline import learned_available
from cellsight.core.frame import RGBDFrame
from cellsight.models.runtime import OnnxModel


def _depth(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = 0.3 + 0.02 * rng.random((120, 160)).astype(np.float32)
    d[40:60, 50:90] -= 0.05
    d[rng.random(d.shape) < 0.1] = np.nan
    return d


def test_normalise_is_affine_invariant_and_marks_validity():
    d = _depth()
    a = normalise_depth(d)
    b = normalise_depth(2.5 * d + 0.7)
    assert a.shape == (2, *INPUT_HW) and a.dtype == np.float32
    assert np.allclose(a, b, atol=1e-3)
    inv = normalise_depth(1.0 / d, inverse=True)  # disparity-like input: near is large, sign flipped
    assert np.corrcoef(a[0].ravel(), inv[0].ravel())[0, 1] > 0.95
    assert set(np.unique(a[1])) <= {0.0, 1.0} and a[1].mean() > 0.9
    assert a[0][34:46, 42:70].mean() < -1  # the near box (rows 40-60, cols 50-90 of 120x160) is strongly negative
    assert not normalise_depth(np.full((50, 60), np.nan, np.float32)).any()


def test_onnx_export_matches_pytorch(tmp_path):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = build_model().eval()
    x = torch.from_numpy(np.stack([normalise_depth(_depth(i)) for i in range(3)]))
    path = tmp_path / "m.onnx"
    torch.onnx.export(model, x[:1], str(path), input_names=["depth"], output_names=["logits"],
                      dynamic_axes={"depth": {0: "n"}, "logits": {0: "n"}}, opset_version=17, dynamo=False)
    with torch.no_grad():
        ref = model(x).numpy()
    got = OnnxModel(path).run(x.numpy())
    assert got.shape == (3, 50)
    assert np.abs(ref - got).max() < 1e-4


def test_height_map_has_caps_at_their_height_and_deep_empty_wells(ideal_scans, rack):
    """Ideal depth and the true rack pose: the highest cell near each cap centre is the cap's top, and the centre of
    an empty well lies below the plate (its floor) or was not seen."""
    for s in ideal_scans:
        hm = rack_height_map(s.frame, rack, s.T_camera_rack)
        top = rack.top_height_mm / 1000
        half_x, half_y = rack.size_mm[0] / 2 + SLOT_PATCH / 2, rack.size_mm[1] / 2 + SLOT_PATCH / 2
        assert hm.shape == (2, round(2 * half_y), round(2 * half_x))
        for r in range(rack.rows):
            for c in range(rack.cols):
                if s.occupancy[r, c]:
                    x, y, z = 1000 * s.cap_center_rack(r, c)
                    i, j = int(half_y - y), int(x + half_x)
                    win = hm[0, i - 2:i + 3, j - 2:j + 3]
                    assert abs(win.max() * HEIGHT_SCALE_M - (z / 1000 - top)) < 0.002, (r, c)
                else:
                    x, y = 1000 * rack.slot_xy(r, c)
                    i, j = int(half_y - y), int(x + half_x)
                    assert hm[1, i, j] == 0 or hm[0, i, j] < 0, (r, c)


def test_slot_patches_are_centred_on_their_slots(rack):
    half_x, half_y = rack.size_mm[0] / 2 + SLOT_PATCH / 2, rack.size_mm[1] / 2 + SLOT_PATCH / 2
    hm = np.zeros((2, round(2 * half_y), round(2 * half_x)), np.float32)
    for r, c, v in ((0, 0, 1.0), (2, 7, 2.0), (4, 9, 3.0)):
        x, y = 1000 * rack.slot_xy(r, c)
        hm[0, int(round(half_y - y)), int(round(x + half_x))] = v
    P = slot_patches(hm, rack)
    assert P.shape == (rack.rows * rack.cols, 2, SLOT_PATCH, SLOT_PATCH)
    for r, c, v in ((0, 0, 1.0), (2, 7, 2.0), (4, 9, 3.0)):
        patch = P[r * rack.cols + c, 0]
        assert patch[SLOT_PATCH // 2, SLOT_PATCH // 2] == v
    # the corner slot's patch reaches past the map's margin: padded with zeros, still full size
    assert P[0, 0].max() == 1.0 and P[0, 0].sum() == 1.0


def test_slot_model_onnx_export_matches_pytorch(tmp_path):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = build_slot_model().eval()
    x = torch.randn(5, 2, SLOT_PATCH, SLOT_PATCH)
    path = tmp_path / "s.onnx"
    torch.onnx.export(model, x[:1], str(path), input_names=["patches"], output_names=["logits"],
                      dynamic_axes={"patches": {0: "n"}, "logits": {0: "n"}}, opset_version=17, dynamo=False)
    with torch.no_grad():
        ref = model(x).numpy()
    got = OnnxModel(path).run(x.numpy())
    assert got.shape == (5, 1) and np.abs(ref - got).max() < 1e-4


requires_slots = pytest.mark.skipif(not learned_available("slots"), reason="no shipped slot model")
requires_frame = pytest.mark.skipif(not learned_available("frame"), reason="no shipped whole-frame model")


@requires_slots
def test_shipped_slot_model_on_simulated_scans(d405_scans, full_scan, empty_scan, rack):
    wrong = total = 0
    for s in [*d405_scans, full_scan, empty_scan]:
        res = estimate_occupancy(s.frame, rack, "learned")
        assert res.status == "ok" and res.method == "learned" and res.pose is not None
        wrong += int((res.occupancy != s.occupancy).sum())
        total += s.occupancy.size
    assert 1 - wrong / total >= 0.99, (wrong, total)


@requires_slots
def test_learned_reports_no_rack_when_there_is_none(table_only_frame, rack):
    res = estimate_occupancy(table_only_frame, rack, "learned")
    assert res.status == "no_rack" and res.method == "learned" and not res.occupancy.any()


def test_auto_is_geometric_when_depth_is_valid(d405_scans, rack):
    for s in d405_scans[:2]:
        auto = estimate_occupancy(s.frame, rack, "auto")
        geo = estimate_occupancy(s.frame, rack, "geometric")
        assert auto.method == "geometric" and np.array_equal(auto.occupancy, geo.occupancy)


def test_rgb_only_learned_without_depth_model_is_an_error(d405_scans, rack, monkeypatch):
    monkeypatch.delenv("CELLSIGHT_DEPTH_ANYTHING", raising=False)
    f = d405_scans[0].frame
    res = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb), rack, "learned")
    assert res.status == "error" and res.message


@requires_frame
def test_rgb_only_learned_through_depth_anything(d405_scans, rack, tmp_path):
    pytest.importorskip("transformers")
    from cellsight.depth.depth_anything import save_tiny_random

    path = save_tiny_random(tmp_path / "da")
    f = d405_scans[0].frame
    res = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb), rack, "learned", depth_model=path)
    # A random tiny network gives meaningless depth; the test covers the loading and plumbing. Without a rack pose,
    # one answer for every slot is reported as degenerate (issue 23), never as ok.
    assert res.status in ("ok", "degenerate") and res.occupancy.shape == rack.shape and res.pose is None
    if res.status == "ok":
        assert 0 < res.occupancy.sum() < res.occupancy.size


def test_degenerate_without_a_pose_but_ok_with_one(rack):
    from cellsight.cells.tuberack.localize import RackPose
    from cellsight.cells.tuberack.pipeline import _from_probabilities

    for p in (0.9, 0.1):
        prob = np.full(rack.shape, p)
        res = _from_probabilities(rack, prob, None, "learned", {})
        assert res.status == "degenerate" and not res.occupancy.any() and "cannot be trusted" in res.message
        assert res.to_json()["status"] == "degenerate"
        posed = _from_probabilities(rack, prob, RackPose("ok", T_camera_rack=np.eye(4)), "learned", {})
        assert posed.status == "ok" and posed.occupancy.all() == (p > 0.5)
    mixed = np.zeros(rack.shape)
    mixed[0, 0] = 1
    res = _from_probabilities(rack, mixed, None, "learned", {})
    assert res.status == "ok" and res.occupancy.sum() == 1


@requires_frame
def test_whole_frame_method_on_sensor_depth(d405_scans, table_only_frame, rack):
    res = estimate_occupancy(d405_scans[0].frame, rack, "frame")
    assert res.status == "ok" and res.method == "frame" and res.pose is not None
    assert (res.occupancy == d405_scans[0].occupancy).mean() >= 0.8
    none = estimate_occupancy(table_only_frame, rack, "frame")
    assert none.status == "no_rack" and not none.occupancy.any()
