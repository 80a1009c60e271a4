"""bench/yolo_baseline.py + _yolo_worker.py: skip path without .venv-baseline, the worker's prediction JSON read
back as Instances and scored like MaskNet, and (only where the baseline venv exists) a short train/predict."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.bench import yolo_baseline as yb
from cellsight.cli.main import main
from cellsight.core.errors import InputError
from cellsight.io.predictions import load_predictions

CAM = {"width": 64, "height": 48, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "depth_scale": 0.001}
SHAFT = 3  # simulator class id of a camshaft (the pallet preset's only class)


def write_frame(path: Path, boxes: list[tuple[int, int, int, int]], seed: int = 0,
                visible: dict[int, float] | None = None) -> Path:
    """A 64 x 48 labelled frame: one bright shaft-class rectangle (y0, y1, x0, x1) per instance id 1, 2, ...;
    with ``visible`` a pallet-style gt.json beside it (parent folder, view named after the frame folder)."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    (path / "camera.json").write_text(json.dumps(CAM))
    inst = np.zeros((48, 64), np.uint16)
    rgb = rng.integers(0, 60, (48, 64, 3), dtype=np.uint8)
    for k, (y0, y1, x0, x1) in enumerate(boxes, start=1):
        inst[y0:y1, x0:x1] = k
        rgb[y0:y1, x0:x1] = (200, 180, 40)
    cv2.imwrite(str(path / "rgb.png"), rgb)
    cv2.imwrite(str(path / "depth.png"), np.full((48, 64), 900, np.uint16))
    cv2.imwrite(str(path / "instances.png"), inst)
    cv2.imwrite(str(path / "classes.png"), np.where(inst > 0, SHAFT, 0).astype(np.uint16))
    if visible is not None:
        parts = {str(k): {"visible_fraction": v, "visible_px": int((inst == k).sum())} for k, v in visible.items()}
        (path.parent / "gt.json").write_text(json.dumps({"views": {path.name: {"parts": parts}}}))
    return path


def load_worker():
    spec = importlib.util.spec_from_file_location("_yolo_worker_under_test", yb.WORKER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _T:  # stands in for a torch tensor: .cpu().numpy()
    def __init__(self, a: np.ndarray):
        self.a = np.asarray(a)

    def cpu(self) -> _T:
        return self

    def numpy(self) -> np.ndarray:
        return self.a

    def __len__(self) -> int:
        return len(self.a)


class _Boxes:
    def __init__(self, xyxy, conf, cls):
        self.xyxy, self.conf, self.cls = _T(xyxy), _T(conf), _T(cls)

    def __len__(self) -> int:
        return len(self.xyxy)


class _Masks:
    def __init__(self, data):
        self.data = _T(data)


class _Result:
    """What the worker reads from an ultralytics ``Results``: orig_shape, boxes, masks (None when empty)."""

    def __init__(self, masks: np.ndarray, scores: list[float], h: int = 48, w: int = 64):
        self.orig_shape = (h, w)
        n = len(masks)
        boxes = np.array([[0, 0, 1, 1]] * n, np.float32).reshape(n, 4)
        self.boxes = _Boxes(boxes, np.asarray(scores, np.float32), np.zeros(n, np.float32))
        self.masks = _Masks(np.asarray(masks, np.float32)) if n else None


def predictions_doc(frames: list[Path], masks_per_frame: list[np.ndarray], scores: list[list[float]]) -> dict:
    w = load_worker()
    return {"format": w.FORMAT, "frames": [w.result_to_json(_Result(m, s), str(f.resolve()), str(f / "rgb.png"))
                                           for f, m, s in zip(frames, masks_per_frame, scores, strict=True)]}


# --- the skip path -----------------------------------------------------------------------------------------------

@pytest.fixture
def no_baseline(monkeypatch, tmp_path):
    monkeypatch.delenv(yb.PYTHON_ENV_VAR, raising=False)
    monkeypatch.setattr(yb, "REPO_ROOT", tmp_path / "repo")
    monkeypatch.chdir(tmp_path)


def test_available_is_none_without_the_baseline_venv(no_baseline, tmp_path):
    assert yb.available() is None
    (tmp_path / yb.BASELINE_VENV / "bin").mkdir(parents=True)  # a venv without ultralytics does not count
    (tmp_path / yb.BASELINE_VENV / "bin" / "python").write_text("")
    assert yb.available() is None
    site = tmp_path / yb.BASELINE_VENV / "lib" / "python3.11" / "site-packages" / "ultralytics"
    site.mkdir(parents=True)
    (site / "__init__.py").write_text("")
    assert yb.available() == tmp_path / yb.BASELINE_VENV / "bin" / "python"


def test_available_follows_the_env_override(monkeypatch, tmp_path):
    py = tmp_path / "python"
    py.write_text("")
    monkeypatch.setenv(yb.PYTHON_ENV_VAR, str(py))
    assert yb.available() == py
    monkeypatch.setenv(yb.PYTHON_ENV_VAR, str(tmp_path / "missing"))
    assert yb.available() is None


def test_train_and_predict_raise_the_install_hint_without_the_venv(monkeypatch, tmp_path):
    monkeypatch.setattr(yb, "available", lambda: None)
    (tmp_path / "data.yaml").write_text("names: {0: camshaft}\n")
    with pytest.raises(yb.BaselineError, match="make baseline-env"):
        yb.train_yolo(tmp_path, tmp_path / "run", minutes=1)
    f = write_frame(tmp_path / "p" / "station0", [(5, 10, 5, 40)])
    with pytest.raises(yb.BaselineError, match="make baseline-env"):
        yb.predict_yolo(tmp_path / "w.pt", [f], tmp_path / "preds.json")


def test_cli_skips_cleanly_without_the_baseline(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(yb, "available", lambda: None)
    frames = write_frame(tmp_path / "data" / "pallet_00000" / "station0", [(5, 10, 5, 40)])
    out = tmp_path / "out"
    rc = main(["bench", "yolo-baseline", "--train-data", str(frames.parent), "--minutes", "1", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0
    assert "YOLO baseline not installed: run `make baseline-env`" in cap.out
    assert "Traceback" not in cap.out + cap.err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "skipped" and s["benchmark"] == "yolo-baseline"
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]  # nothing exported, rendered or trained


def test_cli_rejects_an_unknown_preset(capsys, tmp_path):
    rc = main(["bench", "yolo-baseline", "--train-data", str(tmp_path), "--preset", "nope", "--out", str(tmp_path)])
    assert rc == 2
    assert "--preset must be one of" in capsys.readouterr().err


# --- the worker's output, read back and scored --------------------------------------------------------------------

def test_worker_json_reads_back_as_instances(tmp_path):
    rng = np.random.default_rng(0)
    f0, f1 = tmp_path / "a" / "station0", tmp_path / "a" / "station1"
    masks = rng.random((3, 48, 64)) > 0.7
    doc = predictions_doc([f0, f1], [masks, np.zeros((0, 48, 64))], [[0.9, 0.5, 0.01], []])
    p = tmp_path / "predictions.json"
    p.write_text(json.dumps(doc))
    preds = load_predictions(p)
    a, b = preds[str(f0.resolve())], preds[str(f1.resolve())]
    assert np.array_equal(a.masks, masks)
    np.testing.assert_allclose(a.scores, [0.9, 0.5, 0.01], atol=1e-4)
    assert a.class_ids.tolist() == [0, 0, 0]
    assert len(b) == 0 and b.masks.shape == (0, 48, 64)  # the empty frame keeps its image size
    # looked up by an unresolved path, as bench masknet does with its find_frames() paths
    rel = os.path.relpath(f0, Path.cwd())
    assert np.array_equal(preds[rel].masks, masks)
    with pytest.raises(InputError, match="no YOLO prediction for frame"):
        preds[str(tmp_path / "elsewhere")]


def test_worker_resizes_masks_that_are_not_at_the_image_size():
    w = load_worker()
    res = _Result(np.ones((1, 24, 32)), [0.8])  # e.g. masks at the network's resolution
    d = w.result_to_json(res, "k", "k/rgb.png")
    from cellsight.core.instances import Instances

    inst = Instances.from_json(d)
    assert inst.masks.shape == (1, 48, 64) and inst.masks.all()


def test_predictions_are_found_through_the_summary_and_bad_files_are_input_errors(tmp_path):
    f = tmp_path / "p" / "station0"
    doc = predictions_doc([f], [np.zeros((1, 48, 64), bool)], [[0.3]])
    (tmp_path / "predictions.json").write_text(json.dumps(doc))
    (tmp_path / "summary.json").write_text(json.dumps({"benchmark": "yolo-baseline", "status": "ok",
                                                       "predictions": "predictions.json"}))
    assert list(load_predictions(tmp_path / "summary.json")) == [str(f.resolve())]
    (tmp_path / "skipped.json").write_text(json.dumps({"benchmark": "yolo-baseline", "status": "skipped"}))
    with pytest.raises(InputError, match="holds no predictions"):
        load_predictions(tmp_path / "skipped.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something else", "frames": []}))
    with pytest.raises(InputError, match="not a YOLO predictions file"):
        load_predictions(tmp_path / "other.json")
    with pytest.raises(InputError, match="cannot read"):
        load_predictions(tmp_path / "missing.json")
    doc["frames"][0]["image_size"] = [10, 10]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="no masks of its image size"):
        load_predictions(tmp_path / "bad.json")


def test_read_back_predictions_score_like_masknet(tmp_path):
    """Exact masks of the counted shafts score F1 1; a prediction on a barely visible shaft is ignored; a spurious
    one is a false positive (bench masknet's score_model, the code that scores MaskNet)."""
    from cellsight.bench.masknet import score_model

    boxes = [(4, 12, 4, 60), (16, 24, 4, 60), (30, 34, 10, 30)]
    f = write_frame(tmp_path / "pallet_00000" / "station0", boxes, visible={1: 0.95, 2: 0.8, 3: 0.2})
    inst = cv2.imread(str(f / "instances.png"), cv2.IMREAD_UNCHANGED)
    gt = np.stack([inst == k for k in (1, 2, 3)])
    spurious = np.zeros((1, 48, 64), bool)
    spurious[40:46, 40:60] = True
    doc = predictions_doc([f], [np.concatenate([gt, spurious])], [[0.9, 0.8, 0.7, 0.6]])
    (tmp_path / "predictions.json").write_text(json.dumps(doc))
    preds = load_predictions(tmp_path / "predictions.json")
    s, _, _ = score_model("yolo11n-seg", lambda fr, d: preds[str(d)], [f], yb.SCORE_CONF)
    assert (s["tp"], s["fp"], s["fn"]) == (2, 1, 0)
    assert s["recall"] == 1.0 and s["precision"] == pytest.approx(2 / 3, abs=1e-4)
    doc = predictions_doc([f], [gt[:2]], [[0.9, 0.8]])
    (tmp_path / "predictions.json").write_text(json.dumps(doc))
    preds = load_predictions(tmp_path / "predictions.json")
    s, _, _ = score_model("yolo11n-seg", lambda fr, d: preds[str(d)], [f], yb.SCORE_CONF)
    assert s["f1"] == 1.0 and s["map"] == pytest.approx(1.0)


# --- the real thing, only where `make baseline-env` was run -------------------------------------------------------

@pytest.mark.skipif(yb.available() is None, reason=yb.NOT_INSTALLED)
def test_smoke_train_and_predict_on_four_tiny_frames(tmp_path):
    """A 15-second offline train on 4 tiny frames, then predictions for them at their own resolution."""
    from cellsight.core.classes import PALLET
    from cellsight.io.yolo import export_yolo

    frames = [write_frame(tmp_path / "data" / f"pallet_{i:05d}" / "station0",
                          [(4 + i, 12 + i, 4, 60), (20, 28, 8 + 2 * i, 56)], seed=i) for i in range(4)]
    export_yolo(frames, tmp_path / "yolo", PALLET, val_fraction=0.25, link=True)
    rec = yb.train_yolo(tmp_path / "yolo", tmp_path / "run", minutes=0.25, imgsz=64, batch=4, threads=1)
    assert Path(rec["weights"]).is_file() and rec["epochs_run"] >= 1 and rec["model_yaml"] == "yolo11n-seg.yaml"
    preds = yb.predict_yolo(rec["weights"], frames, tmp_path / "run" / "predictions.json", imgsz=64, threads=1)
    assert sorted(preds) == sorted(str(f.resolve()) for f in frames)
    for f in frames:
        p = preds[str(f)]
        assert p.masks.shape[1:] == (48, 64)
        assert len(p.scores) == len(p) and np.all((p.scores >= yb.PREDICT_CONF) & (p.scores <= 1))
