"""`cellsight train screws` building blocks: model shapes, augmentation, the confusion counts (Table 2 layout)."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.disassembly.screws import CROP, normalise_crops

torch = pytest.importorskip("torch")
from cellsight.train.screws import augment, build_model, confusion  # noqa: E402


@pytest.mark.parametrize("kind", ["a", "b"])
def test_models_take_crops_and_give_one_logit(kind):
    m = build_model(kind).eval()
    with torch.no_grad():
        y = m(torch.zeros(3, 3, CROP, CROP))
    assert tuple(y.shape) == (3, 1)


def test_augment_keeps_shape_range_and_is_seeded():
    x = np.random.default_rng(0).random((4, 3, CROP, CROP)).astype(np.float32)
    a = augment(x, np.random.default_rng(1))
    b = augment(x, np.random.default_rng(1))
    assert a.shape == x.shape and a.min() >= 0 and a.max() <= 1
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, x)


def test_normalise_crops_is_per_crop_zero_mean():
    x = np.random.default_rng(0).random((2, 3, CROP, CROP)).astype(np.float32)
    x[1] *= 0.1  # a dark crop
    n = normalise_crops(x)
    assert np.allclose(n.mean(axis=(1, 2, 3)), 0, atol=1e-5)
    assert n[0].std() > 0.9  # a normal crop comes out with unit spread (up to the 0.02 noise floor)
    assert n[1].std() > 15 * x[1].std()  # a dark crop's contrast is restored, bounded by the floor


def test_confusion_counts():
    p = np.array([0.9, 0.2, 0.7, 0.4])
    y = np.array([1.0, 0.0, 0.0, 1.0])
    assert confusion(p, y) == {"tp": 1, "tn": 1, "fp": 1, "fn": 1}


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

    return write_hdd_scene(tmp_path_factory.mktemp("drive") / "d", 4_321, 0, HddConfig(stages=("lid_on",)),
                           views=("top",))


def test_center_targets_mark_every_visible_head(drive):
    from cellsight.cells.disassembly.screw_centers import STRIDE, to_cell
    from cellsight.train.screws import center_targets

    x, t, g, s = center_targets(drive)
    assert x.shape[1] == t.shape[1] * STRIDE and x.shape[2] == t.shape[2] * STRIDE
    assert len(g) >= 2 and (t[0] == 1.0).sum() == len(g)
    for u, v, r in g:  # g is in network-input pixels
        i, j = int(round(to_cell(v, 1.0))), int(round(to_cell(u, 1.0)))
        assert t[0, i, j] == 1.0 and np.isclose(np.exp(t[1, i, j]), r / STRIDE) and t[2, i, j] == 1.0
    assert np.isfinite(t[1]).sum() == len(g)


def test_center_loss_prefers_the_target():
    from cellsight.train.screws import center_loss

    t = np.zeros((1, 3, 16, 16), np.float32)
    t[0, 1] = np.nan
    t[0, 2] = 1.0
    t[0, 0, 5, 7], t[0, 1, 5, 7] = 1.0, np.log(2.0)
    good = np.full((1, 2, 16, 16), -8.0, np.float32)
    good[0, 0, 5, 7], good[0, 1, 5, 7] = 8.0, np.log(2.0)
    bad = np.full((1, 2, 16, 16), -8.0, np.float32)
    tt = torch.from_numpy(t)
    assert float(center_loss(torch.from_numpy(good), tt)) < 0.01 < float(center_loss(torch.from_numpy(bad), tt))


def test_reusing_a_missing_heatmap_network_is_a_one_line_error(tmp_path, capsys):
    from cellsight.cli.main import main

    rc = main(["train", "screws", "--out", str(tmp_path / "m"), "--centers-from", str(tmp_path / "nothing")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3 and len(err) == 1 and "no screw_centers.onnx to reuse" in err[0]
    assert not (tmp_path / "m").exists()  # refused before anything was rendered or written
