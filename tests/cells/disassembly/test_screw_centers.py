"""The screw-centre heatmap network's plumbing: coordinate maps, input, peak decoding, heatmap sampling."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.disassembly import screw_centers as C


def test_cell_and_image_coordinates_are_inverse():
    u = np.array([0.0, 10.3, 511.7])
    for s in (0.37, 0.5, 1.0):
        np.testing.assert_allclose(C.to_image(C.to_cell(u, s), s), u, atol=1e-9)
    # a pixel centre maps to the centre of the cell holding it (scale 1: cells of STRIDE pixels)
    assert C.to_cell(np.array([(C.STRIDE - 1) / 2]), 1.0)[0] == pytest.approx(0.0)


def test_input_scale_brings_the_expected_radius_to_the_reference():
    assert C.input_scale((4.0, 16.0)) * 8.0 == pytest.approx(C.R_REF)


def test_net_input_is_standardised_and_padded():
    rgb = np.full((101, 150, 3), 128, np.uint8)
    x = C.net_input(rgb, 0.5)
    assert x.shape[:2] == (1, 3) and x.shape[2] % C.PAD == 0 and x.shape[3] % C.PAD == 0
    assert x.shape[2] >= 51 and x.shape[3] >= 75 and x.dtype == np.float32
    assert abs(float(x[0, :, :50, :74].mean())) < 0.05  # mid grey -> ~0


def _output(peaks: list[tuple[float, float, float]], shape=(40, 60)) -> np.ndarray:
    """A network output with Gaussian logit bumps at cell (x, y) and log radius r cells there."""
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    prob = np.full(shape, 1e-4)
    logr = np.zeros(shape)
    for x, y, r in peaks:
        prob = np.maximum(prob, 0.9 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 0.8 ** 2)))
        logr[int(round(y)), int(round(x))] = np.log(r)
    out = np.stack([np.log(prob / (1 - prob)), logr])[None]
    return out.astype(np.float32)


def test_decode_finds_peaks_with_sub_cell_position_and_radius():
    peaks = [(10.0, 8.0, 2.0), (30.3, 20.0, 3.0), (50.0, 33.7, 1.5)]
    out = _output(peaks)
    s = 0.5
    c = C.decode(out, s, (2 * 40 * C.STRIDE, 2 * 60 * C.STRIDE), threshold=0.3)
    assert len(c) == 3
    c = c[np.argsort(c[:, 0])]
    for (x, y, r), (u, v, rr, p) in zip(peaks, c):
        assert abs(u - C.to_image(x, s)) < 0.3 * C.STRIDE / s and abs(v - C.to_image(y, s)) < 0.3 * C.STRIDE / s
        assert rr == pytest.approx(r * C.STRIDE / s, rel=1e-4) and 0.8 < p <= 0.9  # the peak cell's probability
    # nothing above a high threshold, and peaks outside the image are dropped
    assert len(C.decode(out, s, (1000, 1000), threshold=0.95)) == 0
    assert len(C.decode(out, s, (60, 60), threshold=0.3)) == 1  # only the first peak (41.5, 33.5 px) is inside


def test_sample_reads_the_heatmap_near_a_point():
    out = _output([(10.0, 8.0, 2.0)])
    s = 0.5
    near = np.array([[C.to_image(10.0, s), C.to_image(9.0, s)]])  # one cell off the peak
    far = np.array([[C.to_image(40.0, s), C.to_image(30.0, s)]])
    assert C.sample(out, s, near)[0] > 0.85 and C.sample(out, s, far)[0] < 0.01


def test_model_output_is_on_the_heatmap_grid():
    torch = pytest.importorskip("torch")
    m = C.build_center_model().eval()
    with torch.no_grad():
        y = m(torch.zeros(1, 3, 64, 96))
    assert tuple(y.shape) == (1, 2, 64 // C.STRIDE, 96 // C.STRIDE)
    assert float(torch.sigmoid(y[0, 0]).max()) < 0.05  # starts at the background prior
