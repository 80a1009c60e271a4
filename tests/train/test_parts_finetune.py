"""``cellsight train parts --finetune``: a user's labelled photos (COCO / YOLO) become training frames exactly, and
the model continues from the given weights."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")

from cellsight.cli.main import main  # noqa: E402
from cellsight.core.classes import PART_CLASSES  # noqa: E402
from cellsight.segment.masknet.config import get_config  # noqa: E402
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene  # noqa: E402

TINY = get_config("lite").with_(dim=32, depth=2, heads=2, taps=(1, 2), urd_channels=4, widths=(8, 16, 16, 32),
                                head_width=16, n_masks=8, dan_levels=(32,))


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    """Three simulated drives (top camera) exported as COCO (RLE) and YOLO with --preset hdd."""
    root = tmp_path_factory.mktemp("ft_photos")
    for i, stage in enumerate(("lid_off", "no_platters", "lid_off")):
        cfg = HddConfig(stages=(stage,), table_states=("flat",), damaged_p=0.0, misplaced_p=0.0, sensor="ideal",
                        image_size=(256, 192))
        write_hdd_scene(root / "drives" / f"scene_{i:05d}", 21, i, cfg, views=("top",))
    for fmt in ("coco", "yolo"):
        assert main(["-q", "export", fmt, str(root / "drives"), "--out", str(root / fmt), "--preset", "hdd",
                     "--val-fraction", "0"]) == 0
    return root


@pytest.fixture(scope="module")
def init(tmp_path_factory, photos) -> Path:
    """A tiny parts model to start from (its masknet.pt)."""
    from cellsight.core.classes import HDD_PARTS
    from cellsight.train.masknet import train as train_masknet
    from cellsight.train.parts import parts_config

    out = tmp_path_factory.mktemp("ft_init")
    train_masknet(out, parts_config("rgb", (128, 96), TINY), epochs=1, batch=1, data_dirs=[photos / "drives"],
                  preset=HDD_PARTS, log=lambda s: None)
    return out / "masknet.pt"


def test_photos_become_the_simulator_labels_exactly(photos, tmp_path):
    from cellsight.io.labelled import MIN_PIXELS
    from cellsight.train.parts import frames_from_labels

    frames, counts = frames_from_labels(photos / "coco", tmp_path / "f")
    assert len(frames) == counts["photos"] == 3 and counts["box_only"] == 0
    drives = sorted((photos / "drives").glob("scene_*/top"))
    n = 0
    for fr, drive in zip(frames, drives, strict=True):
        assert np.array_equal(cv2.imread(str(fr / "rgb.png")), cv2.imread(str(drive / "rgb.png")))
        inst = cv2.imread(str(drive / "instances.png"), cv2.IMREAD_UNCHANGED)
        cls = cv2.imread(str(drive / "classes.png"), cv2.IMREAD_UNCHANGED)
        got_i = cv2.imread(str(fr / "instances.png"), cv2.IMREAD_UNCHANGED)
        got_c = cv2.imread(str(fr / "classes.png"), cv2.IMREAD_UNCHANGED)
        for iid in np.unique(inst[inst > 0]):
            m = inst == iid
            c = int(np.bincount(cls[m]).argmax())
            if c not in PART_CLASSES or m.sum() < MIN_PIXELS:
                continue
            n += 1
            ids = np.unique(got_i[m])
            assert len(ids) >= 1 and ids[0] > 0  # every pixel of the part is labelled ...
            assert set(np.unique(got_c[m])) <= {c} | set(PART_CLASSES)  # ... and the part's class where on top
            assert (got_c[m] == c).mean() > 0.5
    assert n == counts["instances"] > 0
    # screws (exported with --preset hdd) are not part classes: the frames carry parts only
    assert not any((cv2.imread(str(fr / "classes.png"), cv2.IMREAD_UNCHANGED) == 13).any() for fr in frames)


def test_finetune_from_weights_through_the_cli(photos, init, tmp_path, capsys):
    import torch

    out = tmp_path / "ft"
    rc = main(["train", "parts", "--finetune", str(photos / "coco"), "--init", str(init), "--epochs", "1",
               "--batch", "1", "--lr0", "1e-6", "--out", str(out)])
    cap = capsys.readouterr()
    o = cap.out
    assert rc == 0, o + cap.err
    assert "fine-tuned on 3 photos" in " ".join(o.split())
    m = json.loads((out / "metrics.json").read_text())
    assert m["finetune"]["frames"] == 3 and m["init"] == str(init) and m["config"]["input_size"] == [128, 96]
    before = torch.load(init, weights_only=False)["model"]
    after = torch.load(out / "masknet.pt", weights_only=False)["model"]
    params = [k for k in before if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert max(float((before[k].float() - after[k].float()).abs().max()) for k in params) < 1e-2  # lr 1e-6, one step
    from cellsight.cells.disassembly.parts import load_parts_model

    assert load_parts_model(out).variant == "rgb"  # a 12-class parts model `disassembly parts --model` loads
    # YOLO labels give the same frames
    from cellsight.train.parts import frames_from_labels

    yolo, _ = frames_from_labels(photos / "yolo" / "labels" / "train", tmp_path / "y",
                                 images=photos / "yolo" / "images" / "train")
    assert len(yolo) == 3


def test_finetune_bad_inputs_are_one_line_errors(photos, init, tmp_path, capsys):
    def err(argv):
        rc = main(argv)
        cap = capsys.readouterr()
        assert "Traceback" not in cap.out + cap.err
        return rc, [ln for ln in (cap.out + cap.err).splitlines() if ln.startswith("error:")]

    rc, e = err(["train", "parts", "--finetune", str(photos / "yolo" / "labels" / "train"), "--init", str(init)])
    assert rc == 2 and len(e) == 1 and "--images" in e[0]
    rc, e = err(["train", "parts", "--finetune", str(tmp_path / "nope"), "--init", str(init)])
    assert rc == 3 and len(e) == 1
    rc, e = err(["train", "parts", "--images", str(tmp_path)])
    assert rc == 2 and "--finetune" in e[0]
    boxes = json.loads((photos / "coco" / "annotations" / "instances_train.json").read_text())
    for a in boxes["annotations"]:
        a.pop("segmentation", None)
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    rc, e = err(["train", "parts", "--finetune", str(tmp_path / "boxes.json"), "--images",
                 str(photos / "coco" / "images" / "train"), "--init", str(init), "--out", str(tmp_path / "o")])
    assert rc == 3 and "at least 2" in e[0]


def test_onnx_weights_back_into_pytorch_reproduce_the_export(photos, init, tmp_path):
    """A model shipped as ONNX only (BatchNorm folded into its convolutions) is rebuilt in PyTorch: eval outputs
    match onnxruntime, and the rebuilt weights can start a fine-tune."""
    import onnxruntime as ort
    import torch

    from cellsight.core.classes import HDD_PARTS
    from cellsight.core.errors import InputError
    from cellsight.io.labelled import find_frames
    from cellsight.segment.data import InstanceDataset
    from cellsight.train.masknet import to_batch
    from cellsight.train.masknet_onnx import masknet_from_onnx, weights_from_onnx

    folder = init.parent
    ds = InstanceDataset(find_frames(photos / "drives"), HDD_PARTS.class_map, size=(128, 96), augment=False)
    samples = [ds.sample(i) for i in range(len(ds))]
    model, cfg = masknet_from_onnx(folder, samples)
    sess = ort.InferenceSession(str(folder / "masknet.onnx"), providers=["CPUExecutionProvider"])
    for s in samples:
        rgb, xyz, _ = to_batch([s], cfg)
        with torch.no_grad():
            ours = [o.numpy() for o in model(rgb, xyz)]
        theirs = sess.run(None, {"rgb": rgb.numpy()})
        for a, b in zip(ours, theirs, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3)
    # the BatchNorm statistics come from the data: in training mode the function stays close to the export
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and all(float(b.running_var.min()) > 0 for b in bns)
    pt = weights_from_onnx(folder, samples, tmp_path / "rebuilt.pt")
    assert set(torch.load(pt, weights_only=False)["model"]) == set(model.state_dict())
    with pytest.raises(InputError):
        masknet_from_onnx(tmp_path, samples)  # no masknet.json
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "masknet.json").write_text((folder / "masknet.json").read_text())
    (tmp_path / "bad" / "masknet.onnx").write_bytes(b"not onnx")
    with pytest.raises(InputError, match="not a loadable ONNX"):
        masknet_from_onnx(tmp_path / "bad", samples)
