"""Learned occupancy: input normalisation, ONNX export parity, the shipped model on simulated scans, auto mode."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.tuberack import estimate_occupancy
from cellsight.cells.tuberack.learned import INPUT_HW, build_model, normalise_depth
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


requires_model = pytest.mark.skipif(not learned_available(), reason="no shipped learned model")


@requires_model
def test_shipped_model_on_simulated_scans(d405_scans, rack):
    wrong = total = 0
    for s in d405_scans:
        res = estimate_occupancy(s.frame, rack, "learned")
        assert res.status == "ok" and res.method == "learned" and res.pose is None
        wrong += int((res.occupancy != s.occupancy).sum())
        total += s.occupancy.size
    assert 1 - wrong / total >= 0.9, (wrong, total)  # measured 95.3 % on the validation scans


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


@requires_model
def test_rgb_only_learned_through_depth_anything(d405_scans, rack, tmp_path):
    pytest.importorskip("transformers")
    from cellsight.depth.depth_anything import save_tiny_random

    path = save_tiny_random(tmp_path / "da")
    f = d405_scans[0].frame
    res = estimate_occupancy(RGBDFrame(f.intrinsics, f.rgb), rack, "learned", depth_model=path)
    # A random tiny network gives meaningless depth; the test covers the loading and plumbing.
    assert res.status == "ok" and res.occupancy.shape == rack.shape
