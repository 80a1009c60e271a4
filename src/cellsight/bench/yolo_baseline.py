"""``cellsight bench yolo-baseline``: ultralytics YOLO11n-seg trained on the same exported data and CPU budget as
MaskNet, scored by the same code (issue 10, item 5).

The network is built from ultralytics' ``yolo11n-seg.yaml`` (random initialisation: no ``.pt`` is downloaded, as
MaskNet starts from scratch too) and trained on ``cellsight export yolo`` output with ultralytics' own recipe
(its defaults: ``optimizer=auto`` picks AdamW lr 0.002 for runs under 10k iterations, mosaic, HSV / flip / scale
augmentation, ``close_mosaic=10``, per-epoch validation on the val split, best.pt by mask + box fitness), changed
only where the comparison needs it: ``time`` = the budget in hours (ultralytics re-plans the epoch count after the
first epoch and stops when the budget is spent, validation included; the final validation of best.pt comes on
top), ``imgsz`` = MaskNet lite's input long side (384: a 640 x 480 frame is letterboxed to 384 x 288), CPU,
``workers=0``, ``plots=False``, ``amp=False``, ``seed=0``, ``deterministic=True``, ``patience=0``, and as many
torch threads as the MaskNet run had (all cores unless OMP_NUM_THREADS says otherwise; ultralytics alone would drop
to cores - 1).

ultralytics needs torch 2.14.1 + torchvision 0.29.1 and the non-headless opencv-python, which clashes with the
main venv's opencv-python-headless, so it lives in ``.venv-baseline/`` (``make baseline-env``, ~6 GB) and runs as
a subprocess: ``_yolo_worker.py`` (standalone; imports nothing from cellsight). Predictions come back as JSON
(the fields of ``Instances.to_json`` per frame, masks as RLE at the frame's resolution) and are scored here by
``bench.masknet.score_model``: P / R / F1 at mask IoU 0.6 over shafts at least half visible (at confidence 0.25,
ultralytics' predict default and MaskNet's decode threshold), COCO mask mAP (pycocotools) over all detections
down to ``conf`` 0.001, the PR and F1-confidence curves. Without the baseline venv everything skips: the bench
writes ``{"status": "skipped"}`` and exits 0.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from cellsight.core.errors import CellsightError, InputError, NoDataError
from cellsight.io.predictions import Predictions, load_predictions

BASELINE_VENV = ".venv-baseline"
#: Points at another interpreter that has ultralytics (overrides the .venv-baseline lookup).
PYTHON_ENV_VAR = "CELLSIGHT_BASELINE_PYTHON"
NOT_INSTALLED = "YOLO baseline not installed: run `make baseline-env`"
WORKER = Path(__file__).with_name("_yolo_worker.py")
REPO_ROOT = Path(__file__).resolve().parents[3]
#: MaskNet lite's input is 384 x 288 (config.py): the same long side for YOLO, whose input is square.
IMGSZ = 384
#: ultralytics' default batch size.
BATCH = 16
#: P / R / F1 threshold: ultralytics' predict default, and MaskNet's DecodeConfig.conf.
SCORE_CONF = 0.25
#: Predictions kept for mAP and the curves (ultralytics' val default).
PREDICT_CONF = 0.001


class BaselineError(CellsightError):
    """The baseline worker failed (exit 1: the message names its log)."""


def available() -> Path | None:
    """The baseline interpreter (``$CELLSIGHT_BASELINE_PYTHON``, else ``.venv-baseline/bin/python`` in the working
    folder or the source checkout) when ultralytics is installed there, else None."""
    env = os.environ.get(PYTHON_ENV_VAR)
    if env:
        return Path(env) if Path(env).is_file() else None
    for root in dict.fromkeys((Path.cwd(), REPO_ROOT)):
        py = root / BASELINE_VENV / "bin" / "python"
        if py.is_file() and any((root / BASELINE_VENV / "lib").glob("python3*/site-packages/ultralytics/__init__.py")):
            return py
    return None


def _require() -> Path:
    py = available()
    if py is None:
        raise BaselineError(NOT_INSTALLED)
    return py


def _worker_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env.update(PYTHONNOUSERSITE="1", YOLO_OFFLINE="1", YOLO_AUTOINSTALL="false")
    return env


def _run_worker(args: list[str], log_path: Path, timeout_s: float, cwd: Path) -> None:
    """Run the worker in the baseline venv, its output in ``log_path``; BaselineError on failure."""
    py = _require()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        try:
            rc = subprocess.run([str(py), str(WORKER), *args], stdout=log, stderr=subprocess.STDOUT, cwd=cwd,
                                env=_worker_env(), timeout=timeout_s).returncode
        except subprocess.TimeoutExpired:
            raise BaselineError(f"YOLO worker {args[0]} ran past {timeout_s:.0f} s; see {log_path}") from None
    if rc != 0:
        tail = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()][-1:] or ["(no output)"]
        raise BaselineError(f"YOLO worker {args[0]} failed (exit {rc}): {tail[0][:300]}; see {log_path}")


def train_yolo(yolo_data_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], minutes: float,
               imgsz: int = IMGSZ, seed: int = 0, batch: int = BATCH, threads: int = 0) -> dict[str, Any]:
    """Train YOLO11n-seg from its YAML on ``yolo_data_dir`` (a ``cellsight export yolo`` folder, or its
    data.yaml) for ``minutes`` of wall time on the CPU; returns the worker's record (``weights``: best.pt, epochs,
    train_s, versions). Files under ``out_dir``: train/ (ultralytics' run), train.log, worker_train.json."""
    if minutes <= 0:
        raise InputError(f"minutes must be > 0, got {minutes}")
    data = Path(yolo_data_dir)
    data = data / "data.yaml" if data.is_dir() else data
    if not data.is_file():
        raise InputError(f"{data}: no data.yaml (write one with `cellsight export yolo`)")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    _run_worker(["train", "--data", str(data.resolve()), "--out", str(out), "--minutes", str(minutes),
                 "--imgsz", str(imgsz), "--batch", str(batch), "--seed", str(seed), "--threads", str(threads)],
                out / "train.log", timeout_s=minutes * 120 + 900, cwd=out)
    return json.loads((out / "worker_train.json").read_text())


def predict_yolo(weights: str | os.PathLike[str], frame_dirs: Sequence[str | os.PathLike[str]],
                 out_json: str | os.PathLike[str], imgsz: int = IMGSZ, conf: float = PREDICT_CONF,
                 threads: int = 0) -> Predictions:
    """Run trained YOLO weights on each frame folder's rgb.png; writes ``out_json`` (masks at the frame's own
    resolution) and returns it parsed, keyed by the resolved frame folder."""
    frames = [Path(f).resolve() for f in frame_dirs]
    for f in frames:
        if not (f / "rgb.png").is_file():
            raise InputError(f"{f}: no rgb.png")
    out = Path(out_json).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    items = out.with_name(out.stem + "_frames.json")
    items.write_text(json.dumps([{"key": str(f), "image": str(f / "rgb.png")} for f in frames]))
    _run_worker(["predict", "--weights", str(Path(weights).resolve()), "--images", str(items), "--out", str(out),
                 "--imgsz", str(imgsz), "--conf", str(conf), "--threads", str(threads)],
                out.with_name("predict.log"), timeout_s=120 + 30 * len(frames), cwd=out.parent)
    return load_predictions(out)


def export_data(train_data: Sequence[Path], out: Path, preset_name: str = "pallet",
                val_data: Sequence[Path] | None = None, val_fraction: float = 0.1, seed: int = 0) -> dict[str, Any]:
    """``cellsight export yolo`` of the training frames into ``out/yolo_data`` (images symlinked). With
    ``val_data`` (MaskNet's own validation pallets) those are exported to ``out/yolo_val`` and data.yaml's val
    points there; otherwise ``val_fraction`` of the training scenes are held out (scene-grouped, seeded)."""
    from cellsight.core.classes import PRESETS
    from cellsight.io.labelled import find_frames
    from cellsight.io.yolo import export_yolo

    preset = PRESETS[preset_name]
    tr = find_frames(train_data)
    if not tr:
        raise NoDataError(f"no labelled frame folders under {', '.join(map(str, train_data))}")
    va = find_frames(val_data) if val_data else []
    if val_data and not va:
        raise NoDataError(f"no labelled frame folders under {', '.join(map(str, val_data))}")
    s = export_yolo(tr, out / "yolo_data", preset, val_fraction=0.0 if va else val_fraction, seed=seed, link=True,
                    overwrite=True)
    info = {"train_images": s.images.get("train", 0), "train_instances": s.instances.get("train", 0),
            "val_images": s.images.get("val", 0), "val_instances": s.instances.get("val", 0),
            "val_source": "val_data" if va else f"val_fraction {val_fraction}"}
    if va:
        sv = export_yolo(va, out / "yolo_val", preset, link=True, overwrite=True)
        y = out / "yolo_data" / "data.yaml"
        data = yaml.safe_load(y.read_text())
        data["val"] = str((out / "yolo_val" / "images" / "train").resolve())
        y.write_text(f"# cellsight bench yolo-baseline: train {len(tr)} frames, val {len(va)} frames\n"
                     + yaml.safe_dump(data, sort_keys=False))
        info.update(val_images=sv.images.get("train", 0), val_instances=sv.instances.get("train", 0))
    return info


def run(train_data: Sequence[Path], minutes: float, out_dir: Path, eval_data: Sequence[Path] | None = None,
        eval_pallets: int = 20, val_data: Sequence[Path] | None = None, val_fraction: float = 0.1,
        imgsz: int = IMGSZ, batch: int = BATCH, seed: int = 0, threads: int = 0, preset: str = "pallet",
        progress: Callable | None = None, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Export -> train -> predict -> score; writes and returns ``out_dir/summary.json``. Without the baseline
    venv: ``{"status": "skipped", ...}`` (nothing else is done). ``eval_data`` defaults to ``bench masknet``'s
    held-out pallets (``eval_pallets`` of seed 430000, rendered under ``out_dir/pallets`` or reused)."""
    from cellsight.bench.masknet import EVAL_LAYERS, EVAL_SEED, eval_frames, score_model
    from cellsight.bench.sim import cpu_name
    from cellsight.io.labelled import find_frames
    from cellsight.segment.metrics import draw_f1_curves, draw_pr_curves

    say = log or (lambda _m: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base: dict[str, Any] = {"benchmark": "yolo-baseline", "model": "yolo11n-seg", "budget_minutes": minutes}
    if available() is None:
        s = {**base, "status": "skipped", "reason": NOT_INSTALLED}
        (out / "summary.json").write_text(json.dumps(s, indent=1) + "\n")
        return s
    t0 = time.time()
    say(f"exporting YOLO-seg data to {out / 'yolo_data'}")
    exp = export_data(train_data, out, preset, val_data, val_fraction, seed)
    if eval_data:
        frames = find_frames(eval_data)
        if not frames:
            raise NoDataError(f"no labelled frame folders under {', '.join(map(str, eval_data))}")
        eval_info: dict[str, Any] = {"source": [str(p) for p in eval_data]}
    else:
        frames = eval_frames(out / "pallets", eval_pallets, progress=progress)
        eval_info = {"source": str(out / "pallets"), "seed": EVAL_SEED, "layers": list(EVAL_LAYERS),
                     "pallets": eval_pallets}
    say(f"training YOLO11n-seg (from yolo11n-seg.yaml) for {minutes:g} min on the CPU: {exp['train_images']} "
        f"train / {exp['val_images']} val images, imgsz {imgsz}, batch {batch}; log {out / 'train' / 'train.log'}")
    tr = train_yolo(out / "yolo_data", out / "train", minutes, imgsz, seed, batch, threads)
    say(f"trained {tr['epochs_run']} epochs in {tr['train_s']:.0f} s; predicting {len(frames)} frames")
    preds = predict_yolo(tr["weights"], frames, out / "predictions.json", imgsz, PREDICT_CONF, threads)
    summ, pr, f1c = score_model("yolo11n-seg", lambda f, d: preds[str(d)], frames, SCORE_CONF, progress)
    summ["ms_per_frame_median"] = preds.meta.get("ms_per_frame")  # the worker's timing, not the dict lookup
    s = {**base, "status": "ok",
         **{k: summ[k] for k in ("precision", "recall", "f1", "map", "map50")},
         "yolo11n-seg": summ, "iou": 0.6, "min_visible_fraction": 0.5, "score_conf": SCORE_CONF,
         "predict_conf": PREDICT_CONF, "eval": {**eval_info, "frames": len(frames)}, "export": exp,
         "train": tr, "imgsz": imgsz, "batch": batch, "seed": seed,
         "ultralytics_settings": {"model": "yolo11n-seg.yaml (random init)", "time_h": minutes / 60, "device": "cpu",
                                  "workers": 0, "plots": False, "amp": False, "pretrained": False,
                                  "deterministic": True, "patience": 0, "optimizer": "auto",
                                  "offline": "YOLO_OFFLINE=1"},
         "predictions": "predictions.json",
         "pr_png": str(draw_pr_curves(out / "pr_curve.png", [pr], "YOLO11n-seg precision-recall (IoU 0.5)")),
         "f1_png": str(draw_f1_curves(out / "f1_confidence.png", [f1c], "YOLO11n-seg F1-confidence (IoU 0.6)")),
         "machine": cpu_name(), "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d"),
         "wall_s": round(time.time() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(s, indent=1) + "\n")
    return s
