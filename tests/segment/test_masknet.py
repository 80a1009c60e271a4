"""MaskNet: configs, module math (URD, AFF, DAN at init), assignment and loss, decoding, training / resume,
ONNX export + the registered segmenter, and the shipped model against simulator ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cellsight.core.errors import InputError, UsageError  # noqa: E402
from cellsight.core.frame import load_frame  # noqa: E402
from cellsight.segment.masknet import ABLATIONS, get_config  # noqa: E402
from cellsight.segment.masknet.config import MaskNetConfig  # noqa: E402
from cellsight.segment.masknet.infer import SHIPPED, DecodeConfig, decode  # noqa: E402
from cellsight.segment.masknet.loss import Target, assign, masknet_loss  # noqa: E402
from cellsight.segment.masknet.model import AFF, DAN, URD, anchor_points, build_masknet  # noqa: E402

TINY = MaskNetConfig(name="tiny", input_size=(64, 64), dim=16, depth=2, heads=2, taps=(1, 2), urd_channels=4,
                     widths=(8, 8, 16, 16), n_masks=4, head_width=8, mlp_ratio=1.0)


def test_presets_and_ablations():
    assert get_config("lite").backbone == "vit" and get_config("paper").dim == 768
    assert get_config("paper").taps == (4, 8, 12, 16, 20) and get_config("paper").input_size == (960, 960)
    for name, over in ABLATIONS.items():
        cfg = get_config(f"lite+{name}")
        assert all(getattr(cfg, k) == v for k, v in over.items())
    with pytest.raises(UsageError):
        get_config("huge")
    with pytest.raises(UsageError):
        get_config("lite+nothing")
    with pytest.raises(UsageError):
        TINY.with_(input_size=(60, 64))
    with pytest.raises(UsageError):
        TINY.with_(fusion="mul")
    assert MaskNetConfig.from_dict(json.loads(TINY.to_json())) == TINY


@pytest.mark.parametrize("over", [{}, {"backbone": "cnn"}, {"fusion": "add"}, {"fusion": "concat"},
                                  {"dan": False}, {"modalities": "rgb"}, {"proto_stride": 4}])
def test_forward_shapes(over):
    cfg = TINY.with_(**over)
    m = build_masknet(cfg).eval()
    rgb = torch.rand(2, 3, 64, 64) * 255
    xyz = torch.randn(2, 3, 64, 64) if cfg.uses_xyz else None
    cls, boxes, coef, protos = m(rgb, xyz)
    A = len(anchor_points(64, 64)[0])
    assert A == 8 * 8 + 4 * 4 + 2 * 2
    assert cls.shape == (2, A, 1) and boxes.shape == (2, A, 4) and coef.shape == (2, A, 4)
    s = cfg.proto_stride
    assert protos.shape == (2, 4, 64 // s, 64 // s)
    assert torch.all(boxes[..., 2] >= boxes[..., 0]) and torch.all(boxes[..., 3] >= boxes[..., 1])


def test_urd_places_each_token_in_its_patch():
    urd = URD(dim=1, channels=1, patch=4)  # r = 2: each token becomes a 2 x 2 block
    with torch.no_grad():
        urd.lin.weight.fill_(1.0)
        urd.lin.bias.zero_()
    tokens = torch.arange(1 + 6, dtype=torch.float32).reshape(1, 7, 1)  # class token + a 2 x 3 grid
    out = urd(tokens, 2, 3)[0, 0].detach()
    assert out.shape == (4, 6)
    expected = np.kron(np.arange(1, 7).reshape(2, 3), np.ones((2, 2)))
    np.testing.assert_array_equal(out.numpy(), expected)


def test_aff_blends_and_dan_starts_as_identity():
    torch.manual_seed(0)
    aff = AFF(8).eval()
    x, y = torch.randn(1, 8, 5, 5), torch.randn(1, 8, 5, 5)
    np.testing.assert_allclose(aff(x, x).detach().numpy(), 2 * x.numpy(), rtol=1e-5, atol=1e-5)
    out = aff(x, y).detach().numpy()
    lo, hi = 2 * np.minimum(x.numpy(), y.numpy()), 2 * np.maximum(x.numpy(), y.numpy())
    assert np.all(out >= lo - 1e-5) and np.all(out <= hi + 1e-5)  # a per-pixel convex blend (times 2)
    dan = DAN(8)
    np.testing.assert_array_equal(dan(x).detach().numpy(), x.numpy())


def _rect_target(h=64, w=64, rects=((8, 10, 40, 22), (20, 40, 60, 52))) -> Target:
    masks = np.zeros((len(rects), h, w), bool)
    for i, (x1, y1, x2, y2) in enumerate(rects):
        masks[i, y1:y2, x1:x2] = True
    boxes = torch.tensor(rects, dtype=torch.float32)
    return Target(boxes, torch.zeros(len(rects), dtype=torch.long), torch.from_numpy(masks))


def test_assignment_uses_anchors_on_the_mask_only():
    pts = torch.from_numpy(anchor_points(64, 64)[0])
    t = _rect_target()
    A = len(pts)
    cls = torch.zeros(A, 1)
    boxes = torch.cat([pts - 4, pts + 4], 1)
    gt_idx, scores, _ = assign(TINY, cls, boxes, pts, t)
    pos = gt_idx >= 0
    assert pos.sum() > 0
    for a in torch.nonzero(pos).squeeze(1):
        x, y = pts[a].long()
        assert t.masks[gt_idx[a], y, x]
    assert set(gt_idx[pos].tolist()) == {0, 1}
    assert torch.all(scores[~pos] == 0) and torch.all(scores[pos] >= 0)


def test_ignore_region_removes_class_loss():
    torch.manual_seed(0)
    m = build_masknet(TINY).train()
    rgb, xyz = torch.rand(1, 3, 64, 64) * 255, torch.randn(1, 3, 64, 64)
    out = m(rgb, xyz)
    empty = Target(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long), torch.zeros(0, 64, 64, dtype=torch.bool))
    full = torch.ones(64, 64, dtype=torch.bool)
    ignored = Target(empty.boxes, empty.classes, empty.masks, full)
    _, p0 = masknet_loss(TINY, out, m.points, [empty])
    _, p1 = masknet_loss(TINY, out, m.points, [ignored])
    assert p0["cls"] > 0 and p1["cls"] == 0.0


def test_loss_falls_when_fitting_one_image():
    torch.manual_seed(0)
    cfg = TINY
    m = build_masknet(cfg).train()
    t = _rect_target()
    rgb = torch.zeros(1, 3, 64, 64)
    rgb[:, :, t.masks.any(0)] = 255.0
    xyz = torch.zeros(1, 3, 64, 64)
    xyz[:, 2][:, t.masks.any(0)] = -0.5
    opt = torch.optim.SGD(m.parameters(), lr=0.01, momentum=0.937, nesterov=True)
    losses = []
    for _ in range(40):
        loss, _ = masknet_loss(cfg, m(rgb, xyz), m.points, [t])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0]


def test_decode_nms_and_masks():
    pts, _ = anchor_points(64, 64)
    A = len(pts)
    cls = np.full((A, 2), -20.0, np.float32)
    boxes = np.zeros((A, 4), np.float32)
    coef = np.zeros((A, 2), np.float32)
    protos = np.full((2, 32, 32), -10.0, np.float32)
    protos[0, 4:12, 2:20] = 10.0  # stride 2: box (4, 8)-(40, 24) px
    protos[1, 20:30, 16:30] = 10.0
    for a, c, b, k in [(0, 0, (4, 8, 40, 24), 0), (1, 0, (5, 8, 40, 25), 0), (2, 1, (4, 8, 40, 24), 0),
                       (3, 0, (32, 40, 60, 60), 1)]:
        cls[a, c] = 3.0 - 0.1 * a
        boxes[a] = b
        coef[a, k] = 1.0
    inst = decode(cls, boxes, coef, protos, (64, 64), (128, 128), DecodeConfig(conf=0.5))
    assert len(inst) == 3  # anchor 1 suppressed by anchor 0 (same class); anchor 2 kept (other class)
    assert sorted(inst.class_ids.tolist()) == [0, 0, 1]
    first = inst.masks[0]
    assert first.shape == (128, 128)
    ys, xs = np.nonzero(first)
    assert (xs.min(), xs.max() + 1, ys.min(), ys.max() + 1) == (8, 80, 16, 48)  # x2 output scale
    np.testing.assert_allclose(inst.boxes_xyxy[0], [8, 16, 80, 48])
    assert decode(cls, boxes, coef, protos, (64, 64), (64, 64), DecodeConfig(conf=0.99)).masks.shape == (0, 64, 64)


@pytest.fixture(scope="module")
def pallet_frames(tmp_path_factory) -> Path:
    from cellsight.train.masknet import simulate_pallets

    root = tmp_path_factory.mktemp("mn_pallets")
    simulate_pallets(root, 1, 7700, scale=0.25, layers=(2, 3))
    return root


@pytest.fixture(scope="module")
def tiny_model(pallet_frames, tmp_path_factory) -> tuple[Path, dict]:
    from cellsight.train.masknet import train

    out = tmp_path_factory.mktemp("mn_model")
    m = train(out, TINY.with_(input_size=(96, 64)), epochs=1, batch=1, data_dirs=[pallet_frames], log=lambda s: None)
    return out, m


def test_train_writes_model_and_resumes(tiny_model, pallet_frames):
    from cellsight.train.masknet import train

    out, m = tiny_model
    for f in ("masknet.onnx", "masknet.json", "MODEL_CARD.md", "metrics.json", "checkpoint.pt"):
        assert (out / f).is_file()
    assert m["onnx_torch_max_abs_diff"] < 1e-3
    assert m["epochs_run"] == 1 and m["history"][0]["steps"] == 1
    m2 = train(out, TINY.with_(input_size=(96, 64)), epochs=2, batch=1, data_dirs=[pallet_frames], resume=True,
               log=lambda s: None)
    assert [h["epoch"] for h in m2["history"]] == [1, 2]
    assert m2["history"][0] == m["history"][0]


def test_segmenter_registry_runs_the_onnx_model(tiny_model, pallet_frames):
    from cellsight.io.labelled import find_frames
    from cellsight.segment import get_segmenter

    out, _ = tiny_model
    frame = load_frame(find_frames(pallet_frames)[0])
    seg = get_segmenter(f"masknet:{out}")
    inst = seg.segment(frame)
    assert inst.masks is not None and inst.masks.shape[1:] == frame.shape
    assert get_segmenter(f"masknet:{out}") is seg  # loaded once per folder
    with pytest.raises(UsageError):
        get_segmenter("sam9")
    with pytest.raises(InputError):
        get_segmenter(f"masknet:{out / 'missing'}")


@pytest.mark.skipif(not (SHIPPED / "masknet.onnx").is_file(), reason="no shipped MaskNet weights")
# The deck pallets are ones where the model trained without 1-layer pallets made false positives (F1 0.94-0.97).
@pytest.mark.parametrize("layers,seeds,min_f1", [(12, (880_000,), 0.9), (1, (880_001, 880_002, 880_006), 0.99)],
                         ids=["tall-stack", "last-layer-on-the-deck"])
def test_shipped_model_finds_the_shafts_of_a_held_out_pallet(tmp_path, layers, seeds, min_f1):
    from cellsight.bench.masknet import drop_ignored, ground_truth
    from cellsight.io.labelled import find_frames
    from cellsight.segment.masknet.infer import MaskNetSegmenter
    from cellsight.segment.metrics import evaluate
    from cellsight.train.masknet import simulate_pallets

    for seed in seeds:
        simulate_pallets(tmp_path / str(seed), 1, seed, scale=0.5, layers=(layers, layers))
    seg = MaskNetSegmenter()
    preds, gts = [], []
    for fd in find_frames(tmp_path):
        masks, cls, marked = ground_truth(fd)
        preds.append(drop_ignored(seg.segment(load_frame(fd)), marked))
        gts.append((masks, cls))
    r = evaluate(preds, gts, iou=0.6, score_threshold=seg.decode_config.conf)
    assert r["f1"] >= min_f1, r


def test_bench_masknet_scores_models_the_same_way(tiny_model, tmp_path):
    from cellsight.bench.masknet import run

    out, _ = tiny_model
    s = run(out, pallets=1, extra_models=[out, out], out_dir=tmp_path / "b", data_dir=tmp_path / "p", fps=False)
    assert set(s["models"]) == {"masknet", out.name, str(out), "depth"}  # same-named folders keep their own rows
    assert s["models"][out.name]["map"] == s["models"]["masknet"]["map"]
    assert s["models"]["depth"]["f1"] > 0.8  # the classical segmenter through the same scoring
    for r in s["models"].values():
        assert 0 <= r["precision"] <= 1 and 0 <= r["recall"] <= 1 and r["frames"] == 2
    assert (tmp_path / "b" / "pr_curves.png").is_file() and (tmp_path / "b" / "summary.json").is_file()


def test_fine_tune_starts_from_the_checkpoint_and_keeps_its_config(tiny_model, pallet_frames, tmp_path):
    import torch

    from cellsight.train.masknet import train

    out, _ = tiny_model
    m = train(tmp_path / "ft", "lite", epochs=1, batch=1, lr0=1e-12, data_dirs=[pallet_frames],
              init=out / "checkpoint.pt", log=lambda s: None)
    assert m["config"]["input_size"] == [96, 64]  # the checkpoint's config, not the "lite" asked for
    assert m["init"] == str(out / "checkpoint.pt") and len(m["init_history"]) >= 1
    before = torch.load(out / "checkpoint.pt", weights_only=False)["model"]
    after = torch.load(tmp_path / "ft" / "checkpoint.pt", weights_only=False)["model"]
    params = [k for k in before if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert max(float((before[k].float() - after[k].float()).abs().max()) for k in params) < 1e-6
    assert "Fine-tuned" in (tmp_path / "ft" / "MODEL_CARD.md").read_text()
    with pytest.raises(InputError):
        train(tmp_path / "ft2", epochs=1, data_dirs=[pallet_frames], init=tmp_path / "none.pt", log=lambda s: None)
    from cellsight.core.classes import HDD_PARTS

    with pytest.raises(UsageError):  # a 1-class checkpoint cannot start a 12-class model
        train(tmp_path / "ft4", epochs=1, data_dirs=[pallet_frames], preset=HDD_PARTS, init=out / "checkpoint.pt",
              log=lambda s: None)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError):
        train(tmp_path / "ft3", epochs=1, data_dirs=[pallet_frames], init=tmp_path / "bad.pt", log=lambda s: None)


def test_simulated_pallet_folder_is_never_reused_for_other_pallets(pallet_frames):
    import json

    from cellsight.train.masknet import simulate_pallets

    assert json.loads((pallet_frames / "sim.json").read_text()) == {"seed": 7700, "scale": 0.25, "layers": [2, 3]}
    assert len(simulate_pallets(pallet_frames, 1, 7700, scale=0.25, layers=(2, 3))) == 2  # same pallets: reused
    for seed, layers in ((7701, (2, 3)), (7700, (1, 3))):
        with pytest.raises(UsageError):
            simulate_pallets(pallet_frames, 1, seed, scale=0.25, layers=layers)


def test_ablation_bench_reuses_trained_variants_and_tabulates(tmp_path):
    import json

    from cellsight.bench.masknet_ablations import _trained, run, table
    from cellsight.cli.train import parse_layers

    f = tmp_path / "no_dan"
    f.mkdir()
    (f / "masknet.onnx").write_bytes(b"x")
    (f / "metrics.json").write_text(json.dumps({"epochs_run": 4, "train_frames": 320, "train_layers": [1, 10]}))
    assert _trained(f, 4, 160, (1, 10))
    assert not _trained(f, 3, 160, (1, 10)) and not _trained(f, 4, 80, (1, 10))
    assert not _trained(f, 4, 160, (2, 10)) and not _trained(tmp_path / "full", 4, 160, (1, 10))
    with pytest.raises(UsageError):
        run(tmp_path, variants=("no_such",))
    row = {"variant": "no_dan", "change": "x", "precision": 1, "recall": 0.5, "f1": 2 / 3, "map50": 0.7, "map": 0.6,
           "ms_per_frame": 40.2, "params": 3_360_000, "epochs": 2, "train_min": 4.26}
    t = table({"rows": [row]}).splitlines()
    assert len(t) == 3 and t[2] == "| no_dan | x | 1.000 | 0.500 | 0.667 | 0.700 | 0.600 | 2 | 4.3 | 3.36 M | 40 |"
    assert parse_layers("1:10") == (1, 10)
    for bad in ("3:1", "0:2", "5", "a:b"):
        with pytest.raises(UsageError):
            parse_layers(bad)


def test_exported_weights_file_is_the_checkpoint_in_half_precision_and_can_start_a_fine_tune(tiny_model, pallet_frames,
                                                                                              tmp_path):
    import torch

    from cellsight.train.masknet import WEIGHTS_FILE, slim_checkpoint, train

    out, _ = tiny_model
    full = torch.load(out / "checkpoint.pt", weights_only=False)
    slim = torch.load(out / WEIGHTS_FILE, weights_only=False)
    assert "opt" not in slim and slim["config"] == full["config"] and slim["epoch"] == full["epoch"]
    for k, v in full["model"].items():
        w = slim["model"][k]
        assert w.shape == v.shape
        if v.is_floating_point():
            assert w.dtype == torch.float16
            assert torch.allclose(w.float(), v.float(), rtol=1e-3, atol=1e-4), k
        else:
            assert torch.equal(w, v)
    again = slim_checkpoint(out / "checkpoint.pt", tmp_path / "again.pt")
    assert all(torch.equal(torch.load(again, weights_only=False)["model"][k], w) for k, w in slim["model"].items())
    m = train(tmp_path / "ft", "lite", epochs=1, batch=1, lr0=1e-12, data_dirs=[pallet_frames],
              init=out / WEIGHTS_FILE, log=lambda s: None)
    assert m["config"]["input_size"] == [96, 64] and m["init"] == str(out / WEIGHTS_FILE)
