"""Depth refinement of learned masks in the planner: trimmed to the mask's own surface, grown within it."""

from __future__ import annotations

import numpy as np

from cellsight.cells.depalletize.pipeline import refine_with_depth


def test_refine_trims_lower_layer_and_restores_a_short_end():
    depth = np.full((60, 120), 0.86, np.float32)  # lower layer
    depth[20:32, 10:110] = 0.80  # a shaft on top, 12 px wide
    depth[20:32, 60] = np.nan  # a dropout across it does not cut it in two (8-connected through the rows)
    depth[20:23, 60] = 0.80
    truth = np.isfinite(depth) & (depth < 0.83)
    mask = np.zeros_like(truth)
    mask[18:36, 14:110] = True  # bleeds 2-4 px onto the lower layer and stops 4 px short of the left end
    out = refine_with_depth(mask[None], depth, band_m=0.03, grow_px=5)[0]
    np.testing.assert_array_equal(out, truth)
    # Without growth the short end stays short, but the lower layer is still removed.
    out0 = refine_with_depth(mask[None], depth, band_m=0.03)[0]
    np.testing.assert_array_equal(out0, truth & mask)


def test_refine_keeps_the_piece_under_the_mask_and_empties_masks_without_depth():
    depth = np.full((40, 80), 0.9, np.float32)
    depth[5:15, 5:75] = 0.80
    depth[25:35, 5:75] = 0.80  # a neighbour at the same height, not touching
    mask = np.zeros((2, 40, 80), bool)
    mask[0, 6:14, 10:70] = True
    mask[1][:] = False
    depth_nan = depth.copy()
    out = refine_with_depth(mask, depth_nan, band_m=0.03, grow_px=3)
    assert out[0, 5:15, 7:73].all() and not out[0, 20:].any()
    assert not out[1].any()
