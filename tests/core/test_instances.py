"""Instances: parallel arrays, indexing, label images, JSON round trip and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.core.errors import InputError
from cellsight.core.instances import Instances, masks_to_boxes

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")  # pycocotools


def _instances(n=6, h=20, w=30):
    rng = np.random.default_rng(0)
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        y, x = rng.integers(0, h - 5), rng.integers(0, w - 5)
        masks[i, y : y + rng.integers(1, 6), x : x + rng.integers(1, 6)] = True
        masks[i] &= rng.random((h, w)) < 0.9
        masks[i, y, x] = True
    return Instances.from_masks(
        masks, scores=rng.random(n), class_ids=rng.integers(0, 4, n),
        data={"centers_m": rng.normal(size=(n, 3)), "name": np.array([f"i{i}" for i in range(n)])},
    )


def _expected_box(m):
    v, u = np.nonzero(m)
    return [u.min(), v.min(), u.max() + 1, v.max() + 1]


def test_from_masks_boxes_and_areas():
    inst = _instances()
    assert len(inst) == 6 and inst.boxes_xyxy.dtype == np.float32
    assert inst.scores.dtype == np.float32 and inst.class_ids.dtype == np.int64
    for i in range(6):
        np.testing.assert_array_equal(inst.boxes_xyxy[i], _expected_box(inst.masks[i]))
    np.testing.assert_array_equal(inst.areas, inst.masks.sum(axis=(1, 2)))
    boxes_only = Instances(inst.boxes_xyxy)
    b = inst.boxes_xyxy
    np.testing.assert_allclose(boxes_only.areas, (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))
    np.testing.assert_array_equal(boxes_only.scores, np.ones(6))
    np.testing.assert_array_equal(boxes_only.class_ids, np.zeros(6))


def test_masks_to_boxes_empty_mask_is_zero_box():
    m = np.zeros((2, 5, 5), bool)
    m[1, 2, 3] = True
    np.testing.assert_array_equal(masks_to_boxes(m), [[0, 0, 0, 0], [3, 2, 4, 3]])


@pytest.mark.parametrize("index", [
    2, -1, np.int64(4), slice(1, 5, 2), slice(None), [5, 0, 3], np.array([1, 1, 2]),
    np.array([True, False, True, True, False, False]), [True] * 6, np.zeros(6, bool),
], ids=lambda x: repr(x)[:30])
def test_indexing_keeps_arrays_parallel(index):
    inst = _instances()
    sub = inst[index]
    ref = [int(index)] if isinstance(index, int | np.integer) else index
    ref = np.asarray(ref) if not isinstance(ref, slice) else ref
    expected = np.arange(6)[ref]
    assert isinstance(sub, Instances) and len(sub) == len(expected)
    np.testing.assert_array_equal(sub.boxes_xyxy, inst.boxes_xyxy[expected])
    np.testing.assert_array_equal(sub.masks, inst.masks[expected])
    np.testing.assert_array_equal(sub.scores, inst.scores[expected])
    np.testing.assert_array_equal(sub.class_ids, inst.class_ids[expected])
    for k in inst.data:
        np.testing.assert_array_equal(sub.data[k], inst.data[k][expected])


def test_from_label_image():
    labels = np.zeros((10, 12), np.int32)
    labels[1:4, 1:5] = 7
    labels[5:9, 2:4] = 3
    labels[6:10, 8:12] = 12
    classes = np.zeros_like(labels)
    classes[labels == 7] = 2
    classes[5:9, 2:4] = 1
    classes[5, 2] = 5  # minority pixel
    classes[labels == 12] = 4
    inst = Instances.from_label_image(labels, classes)
    np.testing.assert_array_equal(inst.data["instance_id"], [3, 7, 12])
    for m, i in zip(inst.masks, [3, 7, 12], strict=True):
        np.testing.assert_array_equal(m, labels == i)
    np.testing.assert_array_equal(inst.class_ids, [1, 2, 4])
    np.testing.assert_array_equal(inst.boxes_xyxy, [[2, 5, 4, 9], [1, 1, 5, 4], [8, 6, 12, 10]])
    assert len(Instances.from_label_image(np.zeros((4, 4), int))) == 0


def test_json_round_trip():
    inst = _instances()
    d = json.loads(json.dumps(inst.to_json()))
    assert d["image_size"] == [20, 30] and len(d["masks_rle"]) == 6
    back = Instances.from_json(d)
    np.testing.assert_array_equal(back.masks, inst.masks)
    np.testing.assert_allclose(back.boxes_xyxy, inst.boxes_xyxy, atol=0.005)
    np.testing.assert_allclose(back.scores, inst.scores, atol=5e-5)
    np.testing.assert_array_equal(back.class_ids, inst.class_ids)
    np.testing.assert_allclose(back.data["centers_m"], inst.data["centers_m"])
    np.testing.assert_array_equal(back.data["name"], inst.data["name"])


def test_json_without_masks():
    inst = Instances([[1.234, 2, 3, 4.5678]], scores=[0.123456])
    d = inst.to_json()
    assert "masks_rle" not in d
    assert d["boxes_xyxy"] == [pytest.approx([1.23, 2.0, 3.0, 4.57], abs=1e-6)]  # float32 noise survives rounding
    assert d["scores"] == [pytest.approx(0.1235, abs=1e-6)]
    back = Instances.from_json(d)
    assert back.masks is None and len(back) == 1


def test_empty():
    e = Instances.empty()
    assert len(e) == 0 and e.masks is None and e.boxes_xyxy.shape == (0, 4) and len(e.areas) == 0
    e = Instances.empty(8, 9)
    assert e.masks.shape == (0, 8, 9)
    back = Instances.from_json(json.loads(json.dumps(e.to_json())))
    assert len(back) == 0 and back.masks.shape == (0, 8, 9)
    assert len(_instances()[np.zeros(6, bool)]) == 0
    assert len(Instances.from_json({})) == 0


@pytest.mark.parametrize("kw, name", [
    ({"scores": np.ones(2)}, "scores has 2 entries but boxes_xyxy has 3"),
    ({"class_ids": np.ones(4)}, "class_ids has 4 entries"),
    ({"masks": np.zeros((2, 5, 5), bool)}, "masks has 2 entries"),
    ({"data": {"centers_m": np.zeros((1, 3))}}, r"data\['centers_m'\] has 1 entries"),
    ({"masks": np.zeros((5, 5), bool)}, r"masks must be \(N, H, W\)"),
])
def test_length_mismatch_raises(kw, name):
    with pytest.raises(InputError, match=name):
        Instances(np.zeros((3, 4)), **kw)
