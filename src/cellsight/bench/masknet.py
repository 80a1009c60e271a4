"""``cellsight bench masknet``: the depalletizing paper's segmentation table on held-out simulated pallets.

Pallets of seed ``EVAL_SEED`` with ``EVAL_LAYERS`` layers (the training pallets have 2-10: other seeds and other
layer counts), both gantry stations, rendered at 640 x 480 like the training frames. Counted ground truth: shafts
at least half visible (as ``bench depalletize``); a prediction whose pixels mostly lie on a less visible shaft is
dropped before scoring (neither TP nor FP). Reported per model: precision / recall / F1 at mask IoU 0.6 (at the
model's confidence threshold), COCO mask mAP@0.5 and mAP@0.5:0.95 (pycocotools, all detections), the PR and
F1-vs-confidence curves (the paper's Fig. 10) and the time per frame on this CPU. The classical depth segmenter
is scored the same way, and so is every extra model folder given (the Table 4 ablations at lite scale, or any
other MaskNet), plus the YOLO11n-seg baseline's predictions when a summary of ``bench yolo-baseline`` is given.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.frame import load_frame
from cellsight.core.instances import Instances

EVAL_SEED = 430_000
EVAL_LAYERS = (11, 14)
MIN_VISIBLE = 0.5
PAPER = {"masknet": {"precision": 0.980, "recall": 0.971, "f1": 0.975, "map": 0.723, "fps_rtx3060": 35},
         "yolo11": {"precision": 0.949, "recall": 0.936, "f1": 0.942, "map": 0.592, "fps_rtx3060": 45}}
TARGETS = {"f1": 0.975, "map": 0.75, "fps_640": 10.0}


def eval_frames(root: Path, pallets: int, seed: int = EVAL_SEED, layers: tuple[int, int] = EVAL_LAYERS,
                scale: float = 0.5, progress: Callable | None = None, variation: str = "default") -> list[Path]:
    from cellsight.io.labelled import find_frames
    from cellsight.train.masknet import simulate_pallets

    simulate_pallets(root, pallets, seed, scale=scale, layers=layers, progress=progress, variation=variation)
    return find_frames(root)[: 2 * pallets]


def depth_segmenter_for(frame_dir: Path) -> Any:
    """The depth segmenter with the thresholds of the pallet's product (its gt.json: the line's diameter range, the
    drawing's length and flange), as the planner derives them from product.yaml."""
    from cellsight.segment.depth import DepthSegmenter, DepthSegmenterConfig

    gt = json.loads((Path(frame_dir).parent / "gt.json").read_text())
    cam, var = gt["camshaft"], gt.get("variation") or {}
    d = var.get("diameter_range_m") or (cam["diameter_m"], cam["diameter_m"])
    L = round(cam["length_m"] * 1000)
    return DepthSegmenter(DepthSegmenterConfig.for_shaft((round(d[0] * 1000, 1), round(d[1] * 1000, 1)), (L, L),
                                                         round(cam["head_radius_m"] * 2000, 1)))


def ground_truth(frame_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(counted masks (N, H, W), their class ids, label image with the ids of every shaft, counted or not, and
    negative ids for ignored shafts)."""
    import cv2

    from cellsight.train.masknet import visible_fractions

    labels = cv2.imread(str(frame_dir / "instances.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
    classes = cv2.imread(str(frame_dir / "classes.png"), cv2.IMREAD_UNCHANGED)
    vis = visible_fractions(frame_dir) or {}
    shaft = classes == 3
    ids = np.unique(labels[shaft])
    keep = [i for i in ids if vis.get(int(i), 1.0) >= MIN_VISIBLE]
    masks = labels[None] == np.asarray(keep, np.int64)[:, None, None] if keep else np.zeros((0, *labels.shape), bool)
    marked = np.where(shaft, labels, 0)
    low = [i for i in ids if i not in keep]
    if low:
        marked[np.isin(marked, low)] *= -1
    return masks, np.zeros(len(keep), np.int64), marked


def drop_ignored(pred: Instances, marked: np.ndarray) -> Instances:
    """Predictions whose pixels mostly lie on an ignored (less than half visible) shaft are removed."""
    if not len(pred):
        return pred
    keep = []
    for k, m in enumerate(pred.masks):
        v = marked[m]
        if not len(v):
            keep.append(k)
            continue
        vals, cnt = np.unique(v, return_counts=True)
        keep.append(k) if vals[np.argmax(cnt)] >= 0 else None
    return pred[np.asarray(keep, np.int64)]


def score_model(name: str, segment: Callable[[Any, Path], Instances], frames: Sequence[Path], conf: float,
                progress: Callable | None = None) -> tuple[dict[str, Any], Any, Any]:
    """Metrics of one segmenter (``segment(frame, frame_dir)``) over ``frames``; returns (summary, PR curve,
    F1 curve). Scores below ``conf`` count for the curves and mAP only."""
    from cellsight.segment.metrics import coco_mask_map, evaluate, f1_confidence_curve, pr_curve

    preds, gts, times = [], [], []
    it = frames if progress is None else progress(frames, len(frames), f"{name}: {len(frames)} frames")
    for fd in it:
        frame = load_frame(fd)
        t = time.perf_counter()
        p = segment(frame, fd)
        times.append((time.perf_counter() - t) * 1000)
        masks, cls, marked = ground_truth(fd)
        if p.masks is None:
            p = Instances.empty(*marked.shape)
        preds.append(drop_ignored(p, marked))
        gts.append((masks, cls))
    prf = evaluate(preds, gts, iou=0.6, score_threshold=conf)
    coco = coco_mask_map(preds, gts, ["camshaft"])
    pr = pr_curve(preds, gts, iou=0.5, name=name)
    f1c = f1_confidence_curve(preds, gts, iou=0.6, name=name)
    summary = {
        "precision": round(prf["precision"], 4), "recall": round(prf["recall"], 4), "f1": round(prf["f1"], 4),
        "tp": prf["tp"], "fp": prf["fp"], "fn": prf["fn"], "conf": conf,
        "map": _r(coco["map"]), "map50": _r(coco["map50"]), "map75": _r(coco["map75"]),
        "best_f1": round(f1c.best[1], 4), "best_f1_conf": round(f1c.best[0], 3),
        "ms_per_frame_median": round(statistics.median(times), 1), "frames": len(frames),
    }
    return summary, pr, f1c


def _r(v: float | None) -> float | None:
    return None if v is None else round(float(v), 4)


def network_fps(folder: Path | None, sizes: Sequence[tuple[int, int]] = ((640, 640),), repeats: int = 10
                ) -> dict[str, Any]:
    """Median ONNX Runtime time of the bare network at the model's input size and, re-exported from the
    checkpoint (needs torch), at other input sizes (position embeddings interpolated)."""
    from cellsight.segment.masknet.infer import SHIPPED, MaskNetSegmenter

    folder = Path(folder) if folder else SHIPPED
    seg = MaskNetSegmenter(folder)
    out: dict[str, Any] = {}

    def time_session(sess: Any, names: list[str], w: int, h: int) -> float:
        feeds = {n: np.random.default_rng(0).random((1, 3, h, w), np.float32) * (255 if n == "rgb" else 1)
                 for n in names}
        sess.run(None, feeds)
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            sess.run(None, feeds)
            ts.append(time.perf_counter() - t)
        return statistics.median(ts)

    w, h = seg.config.input_size
    t = time_session(seg.session, seg.inputs, w, h)
    out[f"{w}x{h}"] = {"ms": round(t * 1000, 1), "fps": round(1 / t, 1)}
    ckpt = folder / "checkpoint.pt"
    try:
        import torch  # noqa: F401
    except ImportError:
        return out
    if not ckpt.is_file():
        return out
    import tempfile

    import onnxruntime as ort
    import torch

    from cellsight.segment.masknet.model import build_masknet
    from cellsight.train.masknet import export_onnx

    state = torch.load(ckpt, weights_only=False)
    for sw, sh in sizes:
        cfg = seg.config.with_(input_size=(sw, sh))
        model = build_masknet(cfg)
        sd = {k: v for k, v in state["model"].items() if not k.endswith(".pos")}
        model.load_state_dict(sd, strict=False)
        with tempfile.TemporaryDirectory() as td:
            p = Path(td) / "m.onnx"
            export_onnx(model, cfg, p)
            opts = ort.SessionOptions()
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            sess = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
            t = time_session(sess, [i.name for i in sess.get_inputs()], sw, sh)
        out[f"{sw}x{sh}"] = {"ms": round(t * 1000, 1), "fps": round(1 / t, 1)}
    return out


def run(model: Path | None = None, pallets: int = 20, extra_models: Sequence[Path] = (), yolo: Path | None = None,
        out_dir: Path | None = None, data_dir: Path | None = None, progress: Callable | None = None,
        with_depth: bool = True, fps: bool = True, variation: str = "default") -> dict[str, Any]:
    """The table on held-out pallets of ``variation`` (``default``, or ``shifted``: rendered under ``DATA-shifted``
    unless ``data_dir`` is given; the depth segmenter then takes each pallet's own product thresholds)."""
    from cellsight.bench.sim import cpu_name
    from cellsight.segment.depth import DepthSegmenter
    from cellsight.segment.masknet.infer import SHIPPED, MaskNetSegmenter
    from cellsight.segment.metrics import draw_f1_curves, draw_pr_curves

    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    data = Path(data_dir) if data_dir else (out / "pallets" if out else Path("bench_out/masknet/pallets"))
    if variation != "default" and not data_dir:
        data = data.with_name(f"{data.name}-{variation}")
    frames = eval_frames(data, pallets, progress=progress, variation=variation)
    models: dict[str, Any] = {}
    curves_pr, curves_f1 = [], []
    folders = [("masknet", Path(model) if model else SHIPPED)]
    for p in extra_models:  # named by folder; by path where two share a name (each model keeps its own row)
        folders.append((Path(p).name if Path(p).name not in dict(folders) else str(p), Path(p)))
    for name, folder in folders:
        seg = MaskNetSegmenter(folder, conf=0.01)
        conf = MaskNetSegmenter(folder).decode_config.conf
        s, pr, f1c = score_model(name, lambda f, d, seg=seg: seg.segment(f), frames, conf, progress)
        s["config"] = seg.config.name
        s["params_onnx_bytes"] = (folder / "masknet.onnx").stat().st_size
        models[name] = s
        curves_pr.append(pr)
        curves_f1.append(f1c)
    if with_depth:
        dseg = DepthSegmenter()
        def depth(f: Any, d: Path) -> Instances:
            return (dseg if variation == "default" else depth_segmenter_for(d)).segment(f)
        s, pr, f1c = score_model("depth (classical)", depth, frames, 0.0, progress)
        models["depth"] = s
        curves_pr.append(pr)
        curves_f1.append(f1c)
    if yolo:
        from cellsight.io.predictions import load_predictions

        preds = load_predictions(yolo)
        s, pr, f1c = score_model("yolo11n-seg", lambda f, d: preds[str(d)], frames, 0.25, progress)
        models["yolo11n-seg"] = s
        curves_pr.append(pr)
        curves_f1.append(f1c)
    summary: dict[str, Any] = {
        "benchmark": "masknet", "frames": len(frames), "pallets": pallets, "seed": EVAL_SEED, "variation": variation,
        "layers": list(EVAL_LAYERS), "image": "640x480", "min_visible_fraction": MIN_VISIBLE, "iou": 0.6,
        "models": models, "paper": PAPER, "targets": TARGETS, "machine": cpu_name(),
        "date": time.strftime("%Y-%m-%d"),
    }
    main = models["masknet"]
    summary.update({k: main[k] for k in ("precision", "recall", "f1", "map", "map50")})
    if fps:
        summary["network_fps"] = network_fps(folders[0][1])
    if out:
        summary["pr_png"] = str(draw_pr_curves(out / "pr_curves.png", curves_pr, "Precision-recall (IoU 0.5)"))
        summary["f1_png"] = str(draw_f1_curves(out / "f1_confidence.png", curves_f1, "F1-confidence (IoU 0.6)"))
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def run_rows(variation: str = "both", out_dir: Path | None = None, data_dir: Path | None = None, **kw: Any
             ) -> dict[str, Any]:
    """``run`` per row of ``variation`` (default / shifted / randomised / both); ``both`` gives
    ``{"rows": {name: summary}, "gap": shifted - default}`` (each row under ``out_dir/NAME``)."""
    from cellsight.bench.depalletize import VARIATION_ROWS
    from cellsight.core.errors import UsageError

    if variation not in VARIATION_ROWS:
        raise UsageError(f"--variation must be one of {', '.join(VARIATION_ROWS)}, got {variation!r}")
    names = VARIATION_ROWS[variation]
    if len(names) == 1:
        return run(out_dir=out_dir, data_dir=data_dir, variation=names[0], **kw)
    out = Path(out_dir) if out_dir else None
    rows = {}
    for n in names:
        dd = None if data_dir is None else (Path(data_dir) if n == "default" else Path(f"{data_dir}-{n}"))
        if dd is None and out is not None:
            dd = out / ("pallets" if n == "default" else f"pallets-{n}")
        rows[n] = run(out_dir=None if out is None else out / n, data_dir=dd, variation=n, **kw)
    keys = ("f1", "map", "map50")
    gap = {m: {k: round((rows[names[-1]]["models"][m][k] or 0) - (rows[names[0]]["models"][m][k] or 0), 4)
               for k in keys} for m in rows[names[0]]["models"] if m in rows[names[-1]]["models"]}
    both = {"benchmark": "masknet", "variation": variation, "rows": rows, "gap": gap}
    if out is not None:
        (out / "summary.json").write_text(json.dumps(both, indent=1) + "\n")
    return both
