"""Depth Anything V2 loader: local folders only, tested with a tiny random model saved to a temp dir."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.core.errors import InputError

pytest.importorskip("transformers")
pytest.importorskip("torch")

from cellsight.depth.depth_anything import DepthAnything, save_tiny_random  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return save_tiny_random(tmp_path_factory.mktemp("da") / "tiny")


def test_tiny_model_round_trip(tiny):
    m = DepthAnything(tiny)
    rgb = np.random.default_rng(0).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    d = m.relative_depth(rgb)
    assert d.shape == (90, 120) and d.dtype == np.float32 and np.isfinite(d).all()
    assert np.array_equal(d, m.relative_depth(rgb))  # deterministic in eval mode


def test_missing_folder_is_a_clear_input_error(tmp_path):
    with pytest.raises(InputError, match="config.json missing"):
        DepthAnything(tmp_path / "nope")


def test_corrupt_weights_are_an_input_error(tiny, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny, bad)
    (bad / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(InputError):
        DepthAnything(bad)


def test_rgb_must_be_uint8(tiny):
    with pytest.raises(InputError, match="uint8"):
        DepthAnything(tiny).relative_depth(np.zeros((10, 10, 3), np.float32))
