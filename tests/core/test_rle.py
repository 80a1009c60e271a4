"""COCO RLE encode/decode of binary masks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from cellsight.core.rle import decode_mask, decode_masks, encode_mask, encode_masks

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")  # pycocotools


def _masks():
    rng = np.random.default_rng(0)
    out = {f"random_{p}": rng.random((37, 53)) < p for p in (0.05, 0.5, 0.95)}
    out.update(empty=np.zeros((20, 30), bool), full=np.ones((20, 30), bool), row=rng.random((1, 41)) < 0.5,
               col=rng.random((41, 1)) < 0.5, pixel=np.ones((1, 1), bool))
    blob = np.zeros((40, 40), bool)
    blob[5:25, 10:33] = True
    out["blob"] = blob
    return out


@pytest.mark.parametrize("name", list(_masks()))
def test_round_trip(name):
    m = _masks()[name]
    rle = encode_mask(m)
    assert rle["size"] == list(m.shape) and isinstance(rle["counts"], str)
    rle = json.loads(json.dumps(rle))  # JSON-ready
    out = decode_mask(rle)
    assert out.dtype == bool and out.shape == m.shape
    np.testing.assert_array_equal(out, m)
    assert mask_utils.area({"size": rle["size"], "counts": rle["counts"].encode()}) == m.sum()


def _uncompressed(m):
    """COCO uncompressed RLE by hand: column-major run lengths, starting with a run of zeros."""
    flat = m.ravel(order="F").astype(np.int8)
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    return [0, *runs] if flat[0] else runs


@pytest.mark.parametrize("name", ["random_0.5", "blob", "full", "row", "col"])
def test_decode_uncompressed_counts(name):
    m = _masks()[name]
    np.testing.assert_array_equal(decode_mask({"size": list(m.shape), "counts": _uncompressed(m)}), m)


def test_decode_uncompressed_by_hand():
    # 3x2, column-major: col0 = [0, 1, 1], col1 = [1, 0, 0] -> runs 1 zero, 3 ones, 2 zeros
    np.testing.assert_array_equal(decode_mask({"size": [3, 2], "counts": [1, 3, 2]}), [[0, 1], [1, 0], [1, 0]])


def test_many_masks():
    ms = np.stack([_masks()[k] for k in ("random_0.05", "random_0.5", "random_0.95")])
    rles = encode_masks(ms)
    assert len(rles) == 3
    np.testing.assert_array_equal(decode_masks(rles, ms.shape[1:]), ms)
    empty = decode_masks([], (7, 9))
    assert empty.shape == (0, 7, 9) and empty.dtype == bool
