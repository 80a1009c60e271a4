"""Fine-tuning the shipped occupancy model on collected frames (needs the `train` extra)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.core.errors import InputError, UsageError
from cellsight.hw.collect import collect_rearrange
from cellsight.hw.state import random_state

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from cellsight.train.occupancy import finetune, jitter, model_from_onnx, split_holdout  # noqa: E402


def test_torch_weights_from_the_onnx_export_match_it():
    from cellsight.models.runtime import MODELS_DIR, OnnxModel

    path = MODELS_DIR / "occupancy" / "occupancy_cnn.onnx"
    x = np.random.default_rng(0).standard_normal((3, 2, 96, 128)).astype(np.float32)
    with torch.no_grad():
        ref = model_from_onnx(path)(torch.from_numpy(x)).numpy()
    assert np.abs(ref - OnnxModel(path).run(x)).max() < 1e-4


def test_holdout_split_by_episode_or_block():
    mask, how = split_holdout(["a"] * 3 + ["b"] * 3 + ["c"] * 4, 0.3)
    assert mask.tolist() == [False] * 6 + [True] * 4 and "1 of 3 episodes" in how
    mask, how = split_holdout(["a"] * 10, 0.2)
    assert mask.tolist() == [False] * 8 + [True] * 2 and "last 2 of 10 frames" in how


def test_jitter_keeps_labels_with_the_image():
    g = torch.Generator().manual_seed(0)
    x = torch.zeros((64, 2, 96, 128))
    x[:, 0, :, :10] = 1.0  # a bright band on the left
    y = torch.zeros((64, 50))
    y[:, 0] = 1.0  # slot (0, 0)
    xj, yj = jitter(x, y, g)
    left = xj[:, 0, :, :20].mean((1, 2)) > xj[:, 0, :, -20:].mean((1, 2))
    assert torch.equal(left, yj[:, 0] == 1) and torch.equal(~left, yj[:, 9] == 1)  # mirrored together


def test_finetune_on_collected_frames(make_cell, rack, tmp_path):
    for ep in range(2):
        world, cam, arm = make_cell(rack, seed=10 + ep)
        collect_rearrange(cam, arm, rack, random_state(rack, 12, 10 + ep), 2, tmp_path / "data" / f"ep{ep}",
                          10 + ep, cam.capture_pose())
    logs = []
    m = finetune([tmp_path / "data"], tmp_path / "model", epochs=1, batch=4, holdout=0.5, log=logs.append)
    assert m["train_frames"] == 3 and m["heldout_frames"] == 3 and m["heldout_episodes"][0].endswith("ep1")
    assert 0 <= m["before"]["heldout_slot_accuracy"] <= 1 and 0 <= m["after"]["heldout_slot_accuracy"] <= 1
    assert m["onnx_torch_max_abs_diff"] < 1e-3
    assert (tmp_path / "model" / "occupancy_cnn.onnx").is_file() and (tmp_path / "model" / "MODEL_CARD.md").is_file()
    assert json.loads((tmp_path / "model" / "metrics.json").read_text())["frames"] == 6
    with pytest.raises(UsageError, match="base model's folder"):
        finetune([tmp_path / "data"], "src/cellsight/models/occupancy", epochs=1)
    with pytest.raises(InputError, match="no labelled frames"):
        finetune([tmp_path / "model"], tmp_path / "m2", epochs=1)
