"""Fine-tuning the shipped slot occupancy model on collected frames (needs the `train` extra)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.core.errors import InputError, UsageError
from cellsight.hw.collect import collect_rearrange
from cellsight.hw.state import random_state

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from cellsight.train.occupancy import (  # noqa: E402
    Recorded,
    dihedral,
    finetune,
    frame_accuracy,
    slot_model_from_onnx,
    split_holdout,
)


def test_torch_weights_from_the_onnx_export_match_it(tmp_path):
    from cellsight.cells.tuberack.learned import SLOT_MODEL_FILE, SLOT_PATCH
    from cellsight.models.runtime import MODELS_DIR, OnnxModel

    path = MODELS_DIR / SLOT_MODEL_FILE
    x = np.random.default_rng(0).standard_normal((3, 2, SLOT_PATCH, SLOT_PATCH)).astype(np.float32)
    with torch.no_grad():
        ref = slot_model_from_onnx(path)(torch.from_numpy(x)).numpy()
    assert np.abs(ref - OnnxModel(path).run(x)).max() < 1e-4
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        slot_model_from_onnx(bad)


def test_holdout_split_by_episode_or_block():
    mask, how = split_holdout(["a"] * 3 + ["b"] * 3 + ["c"] * 4, 0.3)
    assert mask.tolist() == [False] * 6 + [True] * 4 and "1 of 3 episodes" in how
    mask, how = split_holdout(["a"] * 10, 0.2)
    assert mask.tolist() == [False] * 8 + [True] * 2 and "last 2 of 10 frames" in how


def test_dihedral_turns_and_mirrors_without_changing_content():
    g = torch.Generator().manual_seed(0)
    x = torch.zeros((64, 2, 8, 8))
    x[:, 0, 1, 2] = 1.0  # one marked cell off the centre
    y = dihedral(x, g)
    assert torch.equal(y.sum((1, 2, 3)), x.sum((1, 2, 3)))  # nothing added or lost
    positions = {tuple(torch.nonzero(p[0])[0].tolist()) for p in y}
    # the 8 images of (1, 2) under the square's symmetries, and more than one of them drawn
    assert positions <= {(1, 2), (2, 1), (1, 5), (5, 1), (6, 5), (5, 6), (6, 2), (2, 6)} and len(positions) > 1


def test_frame_accuracy_counts_a_frame_without_a_rack_as_all_empty():
    Y = [np.array([1, 0, 1, 0], np.float32), np.array([1, 1, 0, 0], np.float32)]
    # frame 0 localised (patches 0..3), frame 1 not
    rec = Recorded(np.zeros((4, 2, 4, 4), np.float32), Y[0], np.zeros(4, int), Y, np.array([True, False]),
                   ["a", "b"], ["f0", "f1"])
    logits = np.array([5.0, -5.0, 5.0, 5.0])  # one slot wrong
    acc, exact = frame_accuracy(rec, np.array([True, True]), logits)
    assert acc == pytest.approx((3 + 2) / 8) and exact == 0.0
    assert frame_accuracy(rec, np.array([True, False]), logits) == (0.75, 0.0)


def test_finetune_on_collected_frames(rack, tmp_path):
    from dataclasses import replace

    from cellsight.hw.sim import SimArm, SimCamera, SimRackWorld, get_setting

    # the slot model needs a localised rack: frames at the training resolution, not the 160x120 of the other tests
    setting = replace(get_setting("train"), image_size=(640, 480), rgb=False)
    for ep in range(2):
        world = SimRackWorld(rack, random_state(rack, 12, 10 + ep), 10 + ep, setting)
        arm = SimArm(world)
        cam = SimCamera(world, arm)
        collect_rearrange(cam, arm, rack, random_state(rack, 12, 10 + ep), 2, tmp_path / "data" / f"ep{ep}",
                          10 + ep, cam.capture_pose())
    logs = []
    m = finetune([tmp_path / "data"], tmp_path / "model", epochs=1, batch=16, holdout=0.5, log=logs.append)
    assert m["train_frames"] == 3 and m["heldout_frames"] == 3 and m["heldout_episodes"][0].endswith("ep1")
    assert m["not_localised_frames"] == 0
    # the simulated cell is the shipped model's own setting: it is right before and stays right after
    assert m["before"]["heldout_slot_accuracy"] >= 0.98 and m["after"]["heldout_slot_accuracy"] >= 0.98
    assert m["onnx_torch_max_abs_diff"] < 1e-3
    model = tmp_path / "model"
    assert (model / "occupancy_slots.onnx").is_file() and (model / "MODEL_CARD.md").is_file()
    assert json.loads((model / "metrics.json").read_text())["frames"] == 6
    with pytest.raises(UsageError, match="base model's folder"):
        finetune([tmp_path / "data"], "src/cellsight/models/occupancy_slots", epochs=1)
    with pytest.raises(InputError, match="no labelled frames"):
        finetune([model], tmp_path / "m2", epochs=1)
