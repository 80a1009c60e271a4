"""Standalone worker for the YOLO11n-seg baseline; runs in ``.venv-baseline`` (``make baseline-env``), never in
the main venv. It imports only the standard library, NumPy, pycocotools and ultralytics (nothing from cellsight),
so it can live in this package and still be run as a plain script::

    .venv-baseline/bin/python _yolo_worker.py train --data DIR/data.yaml --out RUN --minutes 50 --imgsz 384
    .venv-baseline/bin/python _yolo_worker.py predict --weights RUN/train/weights/best.pt --images LIST.json \
        --out preds.json --imgsz 384 --conf 0.001

``train`` builds the network from ultralytics' ``yolo11n-seg.yaml`` (random init, no ``.pt`` download) and trains
with ultralytics' own defaults except: ``time`` = minutes / 60 hours (ultralytics then re-plans the epoch count
after the first epoch so that training, including its per-epoch validation, ends within the budget), CPU,
``workers=0``, ``plots=False``, ``amp=False``, ``pretrained=False``, ``seed``, ``deterministic=True``,
``patience=0`` (no early stop inside the budget). It writes
``RUN/train/weights/{best,last}.pt``, ultralytics' ``results.csv`` and ``RUN/worker_train.json``.

``predict`` reads a JSON list of ``{"key": str, "image": path}``, runs ultralytics at ``imgsz`` with
``retina_masks=True`` (masks at the image's own resolution) and writes ``{"format": FORMAT, "frames": [...]}``
where each frame holds ``key``, ``image`` and the fields of ``cellsight.core.instances.Instances.to_json``
(``boxes_xyxy``, ``scores``, ``class_ids``, ``masks_rle`` as COCO compressed RLE, ``image_size`` [H, W]), so the
main venv reads every frame back with ``Instances.from_json``.

Nothing is fetched from the network: the environment below turns off ultralytics' online checks, auto-installs
and settings sync, and its settings/fonts folder is a private folder under the run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import sys
import time
from pathlib import Path

FORMAT = "cellsight-yolo-predictions-v1"
MODEL_YAML = "yolo11n-seg.yaml"


def offline_env(config_dir: Path) -> None:
    """Environment that keeps ultralytics off the network; must run before ``import ultralytics``."""
    config_dir.mkdir(parents=True, exist_ok=True)
    # check_det_dataset() looks for Arial.ttf in the config folder and otherwise probes ultralytics' asset server;
    # nothing is drawn (plots=False), so matplotlib's bundled DejaVu Sans stands in under that name.
    spec = importlib.util.find_spec("matplotlib")
    font = Path(spec.origin).parent / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf" if spec and spec.origin else None
    for name in ("Arial.ttf", "Arial.Unicode.ttf"):
        if font is not None and font.is_file() and not (config_dir / name).exists():
            shutil.copyfile(font, config_dir / name)
    os.environ["YOLO_CONFIG_DIR"] = str(config_dir)  # settings.json (and any font lookup) under the run
    os.environ["YOLO_OFFLINE"] = "1"  # skips is_online() probes and GitHub asset checks
    os.environ["YOLO_AUTOINSTALL"] = "false"  # never pip-install a "missing" requirement at run time
    os.environ.setdefault("YOLO_VERBOSE", "true")
    os.environ.setdefault("WANDB_MODE", "disabled")


def _settings_off() -> None:
    """No telemetry, no logger integrations, and ultralytics' default folders under its (private) config folder."""
    from ultralytics import settings

    off = ("sync", "hub", "wandb", "tensorboard", "mlflow", "clearml", "comet", "dvc", "neptune", "raytune")
    upd: dict = {k: False for k in off if k in settings}  # the key set differs between versions
    home = Path(os.environ["YOLO_CONFIG_DIR"])
    upd.update({k: str(home / k.removesuffix("_dir")) for k in ("datasets_dir", "weights_dir", "runs_dir")
                if k in settings})
    settings.update(upd)


def _threads(n: int) -> int:
    """Torch intra-op threads: ``n``, else OMP_NUM_THREADS as given to us, else every core (what torch gives the
    MaskNet run by default). Read before ``import ultralytics``, which sets OMP_NUM_THREADS=1 when unset."""
    return n if n > 0 else int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)


def _apply_threads(n: int) -> None:
    import torch
    from ultralytics.utils import torch_utils

    torch.set_num_threads(n)
    # select_device() resets CPU runs to min(8, cores - 1) threads (1 on a 2-core machine); keep ours instead.
    torch_utils.NUM_THREADS = n


def cmd_train(a: argparse.Namespace) -> int:
    out = Path(a.out).resolve()
    offline_env(out / "ultralytics_config")
    threads = _threads(a.threads)
    from ultralytics import YOLO, __version__

    _settings_off()
    _apply_threads(threads)
    import torch

    model = YOLO(MODEL_YAML, task="segment")  # architecture from the YAML shipped in the wheel; random weights
    t0 = time.time()
    model.train(data=str(Path(a.data).resolve()), epochs=a.epochs, time=a.minutes / 60.0, imgsz=a.imgsz,
                batch=a.batch, device="cpu", workers=0, plots=False, amp=False, pretrained=False, seed=a.seed,
                deterministic=True, project=str(out), name="train", exist_ok=True, verbose=True, patience=0)
    train_s = time.time() - t0
    save_dir = Path(model.trainer.save_dir)
    best, last = save_dir / "weights" / "best.pt", save_dir / "weights" / "last.pt"
    info = {"ultralytics": __version__, "torch": torch.__version__, "model_yaml": MODEL_YAML,
            "minutes": a.minutes, "imgsz": a.imgsz, "batch": a.batch, "seed": a.seed,
            "threads": torch.get_num_threads(),
            "epochs_run": int(getattr(model.trainer, "epoch", -1)) + 1, "epochs_planned": int(model.trainer.epochs),
            "train_s": round(train_s, 1), "save_dir": str(save_dir),
            "weights": str(best if best.is_file() else last)}
    (out / "worker_train.json").write_text(json.dumps(info, indent=1) + "\n")
    print(json.dumps(info))
    return 0


def _rle(mask):  # (H, W) bool -> COCO compressed RLE, as cellsight.core.rle.encode_mask writes it
    import numpy as np
    from pycocotools import mask as mask_utils

    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(s) for s in r["size"]], "counts": r["counts"].decode("ascii")}


def result_to_json(res, key: str, image: str) -> dict:
    """One ultralytics ``Results`` -> the fields of ``Instances.to_json`` plus key and image."""
    import numpy as np

    h, w = (int(v) for v in res.orig_shape)
    boxes = res.boxes
    n = 0 if boxes is None else len(boxes)
    if n and res.masks is not None:
        masks = res.masks.data.cpu().numpy() > 0.5
        if masks.shape[1:] != (h, w):  # retina_masks gives the image size; guard against a version that does not
            import cv2

            masks = np.stack([cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
                              for m in masks])
    else:
        masks = np.zeros((0, h, w), bool)
    xyxy = boxes.xyxy.cpu().numpy().reshape(-1, 4) if n else np.zeros((0, 4))
    return {"key": key, "image": image,
            "boxes_xyxy": np.round(xyxy, 2).tolist(),
            "scores": (np.round(boxes.conf.cpu().numpy(), 4).tolist() if n else []),
            "class_ids": (boxes.cls.cpu().numpy().astype(int).tolist() if n else []),
            "data": {}, "masks_rle": [_rle(m) for m in masks], "image_size": [h, w]}


def cmd_predict(a: argparse.Namespace) -> int:
    out = Path(a.out).resolve()
    offline_env(out.parent / "ultralytics_config")
    threads = _threads(a.threads)
    from ultralytics import YOLO

    _settings_off()
    _apply_threads(threads)
    items = json.loads(Path(a.images).read_text())
    model = YOLO(a.weights, task="segment")
    frames, times = [], []
    for it in items:
        t = time.perf_counter()
        res = model.predict(it["image"], imgsz=a.imgsz, conf=a.conf, iou=a.iou, max_det=a.max_det, device="cpu",
                            retina_masks=True, save=False, verbose=False)[0]
        times.append(1000 * (time.perf_counter() - t))  # read + letterbox + network + NMS + full-size masks
        frames.append(result_to_json(res, it["key"], it["image"]))
    ms = sorted(times)[len(times) // 2] if times else 0.0
    doc = {"format": FORMAT, "weights": str(a.weights), "imgsz": a.imgsz, "conf": a.conf, "iou": a.iou,
           "max_det": a.max_det, "threads": threads, "ms_per_frame": round(ms, 1), "frames": frames}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc) + "\n")
    print(json.dumps({"frames": len(frames), "ms_per_frame": doc["ms_per_frame"], "out": str(out)}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--data", required=True, help="data.yaml of `cellsight export yolo`")
    t.add_argument("--out", required=True)
    t.add_argument("--minutes", type=float, required=True, help="training budget (ultralytics `time`)")
    t.add_argument("--imgsz", type=int, default=384)
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--epochs", type=int, default=1000, help="upper bound; `time` decides")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=0, help="torch threads (0: OMP_NUM_THREADS, else all cores)")
    p = sub.add_parser("predict")
    p.add_argument("--weights", required=True)
    p.add_argument("--images", required=True, help='JSON list of {"key": ..., "image": path}')
    p.add_argument("--out", required=True)
    p.add_argument("--imgsz", type=int, default=384)
    p.add_argument("--conf", type=float, default=0.001)
    p.add_argument("--iou", type=float, default=0.7, help="NMS IoU (ultralytics' default)")
    p.add_argument("--max-det", type=int, default=100)
    p.add_argument("--threads", type=int, default=0)
    a = ap.parse_args(argv)
    return cmd_train(a) if a.cmd == "train" else cmd_predict(a)


if __name__ == "__main__":
    sys.exit(main())
