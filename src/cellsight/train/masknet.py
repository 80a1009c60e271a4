"""``cellsight train masknet``: MaskNet on simulated camshaft pallets (or any instance-labelled frame folders),
SGD as in the paper, checkpoints every epoch, resumable, ONNX export with a parity check and a MODEL_CARD.md.

Reproducible: training pallets from seed ``TRAIN_SEED``, validation pallets from ``VAL_SEED`` (the benchmark uses
its own seeds and layer counts); batch order, augmentations and torch are seeded from ``seed``. Shafts less than
half visible (``visible_fraction`` < 0.5 in the simulator's ground truth, as in ``bench depalletize``) are neither
targets nor background: anchors on them get no class loss.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.classes import PALLET, ClassPreset
from cellsight.core.errors import InputError, UsageError
from cellsight.io.labelled import InstanceTarget, find_frames
from cellsight.segment.data import InstanceDataset
from cellsight.segment.masknet.config import MaskNetConfig, get_config

TRAIN_SEED, VAL_SEED = 410_000, 420_000
LENGTHS = ("short", "medium", "long")
#: Simulated training pallets: fewer layers than the evaluation's (it holds out other layer counts). One layer is
#: included: only then does the top layer lie on the pallet deck, which is what the last picks of a pallet see.
TRAIN_LAYERS = (1, 10)
MIN_VISIBLE = 0.5


def simulate_pallets(root: Path, n: int, seed: int, scale: float = 0.5, layers: tuple[int, int] = TRAIN_LAYERS,
                     progress: Callable | None = None) -> list[Path]:
    """Render ``n`` pallets (both stations) under ``root`` (kept: a second call reuses them); the frame folders of
    those ``n`` pallets (a folder holding more pallets gives its first ``n``).
    ``root/sim.json`` records the seed, scale and layer range, so a folder is never reused for other pallets."""
    from cellsight.sim.scenes.pallet import PalletConfig, write_pallet_scene

    root = Path(root)
    manifest = {"seed": int(seed), "scale": float(scale), "layers": [int(layers[0]), int(layers[1])]}
    mpath = root / "sim.json"
    if mpath.is_file():
        old = json.loads(mpath.read_text())
        if old != manifest:
            raise UsageError(f"{root} holds other simulated pallets ({old}), not {manifest}: choose another folder")
    root.mkdir(parents=True, exist_ok=True)
    mpath.write_text(json.dumps(manifest) + "\n")
    it = range(n) if progress is None else progress(range(n), n, f"simulating {n} pallets (seed {seed})")
    for i in it:
        p = root / f"pallet_{i:05d}"
        if not (p / "gt.json").is_file():
            write_pallet_scene(p, seed, i, PalletConfig(length_class=LENGTHS[i % 3], layers=layers,
                                                        image_scale=scale))
    return find_frames([root / f"pallet_{i:05d}" for i in range(n)])


def visible_fractions(frame_dir: Path) -> dict[int, float] | None:
    """Instance id -> visible fraction from the pallet's gt.json (None for frames without that ground truth)."""
    gt = frame_dir.parent / "gt.json"
    if not gt.is_file():
        return None
    try:
        parts = json.loads(gt.read_text())["views"][frame_dir.name]["parts"]
    except (KeyError, ValueError):
        return None
    return {int(k): float(v["visible_fraction"]) for k, v in parts.items()}


def split_ignored(s: InstanceTarget, min_visible: float = MIN_VISIBLE) -> tuple[InstanceTarget, np.ndarray | None]:
    """(targets, ignore mask): instances less than ``min_visible`` visible move from the targets to the ignore mask."""
    vis = visible_fractions(s.source)
    if vis is None or not len(s):
        return s, None
    low = np.array([vis.get(int(i), 1.0) < min_visible for i in s.instance_ids], bool)
    if not low.any():
        return s, None
    ignore = s.masks[low].any(0)
    keep = ~low
    t = InstanceTarget(s.rgb, s.xyz, s.masks[keep], s.class_ids[keep], s.boxes_xyxy[keep], s.source, s.valid,
                       s.instance_ids[keep])
    return t, ignore


def to_batch(samples: list[InstanceTarget], cfg: MaskNetConfig) -> tuple[Any, Any, list[Any]]:
    import torch

    from cellsight.segment.masknet.loss import Target

    rgb = torch.from_numpy(np.stack([s.rgb.transpose(2, 0, 1) for s in samples]).astype(np.float32))
    xyz = torch.from_numpy(np.stack([s.xyz.transpose(2, 0, 1) for s in samples])) if cfg.uses_xyz else None
    targets = []
    for s in samples:
        t, ign = split_ignored(s)
        targets.append(Target(torch.from_numpy(t.boxes_xyxy), torch.from_numpy(t.class_ids),
                              torch.from_numpy(t.masks), None if ign is None else torch.from_numpy(ign)))
    return rgb, xyz, targets


def lr_at(it: int, total: int, warmup: int, lr0: float, lrf: float, time_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine from lr0 to lrf over the steps, or over the time budget when ``time_frac``
    (elapsed / limit) is further along."""
    if it < warmup:
        return lr0 * (it + 1) / warmup
    p = max((it - warmup) / max(total - warmup, 1), time_frac)
    return lrf + 0.5 * (lr0 - lrf) * (1 + math.cos(math.pi * min(p, 1.0)))


def param_groups(model: Any, weight_decay: float) -> list[dict[str, Any]]:
    """Weight decay on conv / linear weights only (not on norms, biases, embeddings, attention gains)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.ndim >= 2 and not name.endswith(("pos", "cls")) else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def predict_torch(model: Any, samples: list[InstanceTarget], cfg: MaskNetConfig, out_sizes: list[tuple[int, int]],
                  dc: Any = None) -> list[Any]:
    """Instances per sample (at its ``out_size``) from the PyTorch model through the shared decoder."""
    import torch

    from cellsight.segment.masknet.infer import DecodeConfig, decode

    dc = dc or DecodeConfig()
    model.eval()
    res = []
    with torch.no_grad():
        for s, size in zip(samples, out_sizes):
            rgb, xyz, _ = to_batch([s], cfg)
            cls, boxes, coef, protos = (o.numpy() for o in model(rgb, xyz))
            res.append(decode(cls[0], boxes[0], coef[0], protos[0], cfg.input_size, size, dc))
    return res


def export_onnx(model: Any, cfg: MaskNetConfig, path: Path) -> None:
    import torch

    model.eval()
    w, h = cfg.input_size
    rgb = torch.rand(1, 3, h, w) * 255
    args: tuple[Any, ...] = (rgb, torch.randn(1, 3, h, w)) if cfg.uses_xyz else (rgb,)
    names = ["rgb", "xyz"] if cfg.uses_xyz else ["rgb"]
    with warnings.catch_warnings():  # the tracer notes the fixed input size (the graph is exported for it)
        warnings.simplefilter("ignore")
        torch.onnx.export(model, args, str(path), input_names=names,
                          output_names=["cls", "boxes", "coef", "protos"], opset_version=17, dynamo=False)


def train(out_dir: str | Path, config: str | MaskNetConfig = "lite", n_train: int = 320, n_val: int = 24,
          epochs: int = 12, batch: int = 8, lr0: float = 0.01, lrf: float = 0.0001, momentum: float = 0.937,
          weight_decay: float = 5e-4, seed: int = 0, data_dirs: list[Path] | None = None,
          preset: ClassPreset = PALLET, resume: bool = False, time_limit_min: float | None = None,
          layers: tuple[int, int] = TRAIN_LAYERS, train_seed: int = TRAIN_SEED, sim_data: Path | None = None,
          init: Path | None = None, command: str | None = None, progress: Callable | None = None,
          log: Callable = print) -> dict[str, Any]:
    """Train, export ``out_dir/masknet.onnx`` + ``masknet.json`` + MODEL_CARD.md + metrics.json; returns metrics.

    ``data_dirs``: train on these labelled frame folders instead of simulating pallets (then validation is the
    last 10 % of them). Simulated pallets (``n_train`` of seed ``train_seed`` with ``layers`` layers) are rendered
    into ``sim_data`` (default ``out_dir/data``) and reused by later runs, e.g. every ablation of a comparison.
    ``init``: fine-tune, starting from the weights of a ``checkpoint.pt`` of an earlier run (its configuration is
    used; the optimiser and the learning-rate schedule start afresh)."""
    import torch

    from cellsight.segment.masknet.infer import DecodeConfig
    from cellsight.segment.masknet.loss import masknet_loss
    from cellsight.segment.masknet.model import build_masknet, count_parameters
    from cellsight.segment.metrics import f1_score

    cfg = get_config(config) if isinstance(config, str) else config
    init_state = None
    if init is not None:
        init_state = _load_checkpoint(Path(init))
        cfg = MaskNetConfig.from_dict(init_state["config"])
    if cfg.class_names != preset.names:
        cfg = cfg.with_(class_names=preset.names)
    torch.manual_seed(seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    if data_dirs:
        frames = find_frames(data_dirs)
        if len(frames) < 2:
            raise InputError(f"{', '.join(map(str, data_dirs))}: fewer than 2 labelled frame folders")
        n_va = max(1, len(frames) // 10)
        tr_frames, va_frames = frames[:-n_va], frames[-n_va:]
    else:
        sim_root = Path(sim_data) if sim_data else out / "data"
        tr_frames = simulate_pallets(sim_root / "train", n_train, train_seed, layers=layers, progress=progress)
        va_frames = simulate_pallets(sim_root / "val", n_val, VAL_SEED, layers=layers, progress=progress)
    t_data = time.time() - t0
    ds = InstanceDataset(tr_frames, preset.class_map, size=cfg.input_size, augment=True, seed=seed, cache=True)
    va = InstanceDataset(va_frames, preset.class_map, size=cfg.input_size, augment=False, cache=True)
    log(f"{len(ds)} training frames, {len(va)} validation frames; config {cfg.name}")

    model = build_masknet(cfg)
    if init_state is not None:
        try:
            model.load_state_dict(init_state["model"])
        except RuntimeError:
            raise UsageError(f"{init}: its weights do not fit a {cfg.name} model with classes {cfg.class_names} "
                             "(fine-tune with the classes it was trained on)") from None
        log(f"fine-tuning from {init} (config {cfg.name}, trained {init_state.get('epoch', '?')} epochs)")
    opt = torch.optim.SGD(param_groups(model, weight_decay), lr=lr0, momentum=momentum, nesterov=True)
    steps_per_epoch = len(ds) // batch
    if steps_per_epoch < 1:
        raise UsageError(f"{len(ds)} training frames are fewer than one batch of {batch}")
    total = epochs * steps_per_epoch
    warmup = min(max(steps_per_epoch, 50), total // 5)
    start_epoch, history = 0, []
    ckpt = out / "checkpoint.pt"
    if resume and ckpt.is_file():
        state = torch.load(ckpt, weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        start_epoch, history = state["epoch"], state["history"]
        log(f"resumed from {ckpt} after epoch {start_epoch}")
    train_s = sum(h.get("time_s", 0.0) for h in history)
    points = model.points
    for ep in range(start_epoch, epochs):
        model.train()
        order = np.random.default_rng([seed, ep]).permutation(len(ds))
        te = time.time()
        sums: dict[str, float] = {}
        done = 0
        it = range(steps_per_epoch)
        it = it if progress is None else progress(it, steps_per_epoch, f"epoch {ep + 1}/{epochs}")
        for step in it:
            g = ep * steps_per_epoch + step
            tf = (train_s + time.time() - te) / (time_limit_min * 60) if time_limit_min else 0.0
            if tf >= 1.0:
                break
            for grp in opt.param_groups:
                grp["lr"] = lr_at(g, total, warmup, lr0, lrf, tf)
            idx = order[step * batch:(step + 1) * batch]
            rgb, xyz, targets = to_batch([ds.sample(int(i), ep) for i in idx], cfg)
            loss, parts = masknet_loss(cfg, model(rgb, xyz), points, targets)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            done += 1
        if not done:
            break
        dt = time.time() - te
        train_s += dt
        # validation F1 at IoU 0.6 (the benchmark's matching)
        val = _validate(model, va, cfg, DecodeConfig(), f1_score)
        h = {"epoch": ep + 1, "steps": done, **{k: round(v / done, 4) for k, v in sums.items()}, **val,
             "lr": round(opt.param_groups[0]["lr"], 6), "time_s": round(dt, 1)}
        history.append(h)
        log(f"epoch {ep + 1}/{epochs}: loss cls {h['cls']:.3f} box {h['box']:.3f} mask {h['mask']:.3f}, "
            f"val F1 {val['val_f1']:.3f} mean IoU {val['val_mean_iou']:.3f} ({dt:.0f} s)")
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": ep + 1, "history": history,
                    "config": json.loads(cfg.to_json())}, ckpt)
        if time_limit_min is not None and train_s >= time_limit_min * 60 and ep + 1 < epochs:
            log(f"time limit of {time_limit_min} min reached after epoch {ep + 1}: stopping early")
            break

    onnx = out / "masknet.onnx"
    export_onnx(model, cfg, onnx)
    parity = _parity(model, cfg, onnx, va.sample(0))
    metrics = {
        "config": json.loads(cfg.to_json()), "params": count_parameters(model), "onnx_bytes": onnx.stat().st_size,
        "onnx_torch_max_abs_diff": parity, "train_frames": len(ds), "val_frames": len(va),
        "train_seed": train_seed if not data_dirs else None, "val_seed": VAL_SEED if not data_dirs else None,
        "train_layers": list(layers) if not data_dirs else None, "init": str(init) if init else None,
        "init_history": init_state.get("history", []) if init_state else [],
        "init_command": _base_command(Path(init)) if init else None,
        "data": [str(d) for d in data_dirs] if data_dirs else "simulated pallets", "epochs_run": len(history),
        "epochs": epochs, "batch": batch, "lr0": lr0, "lrf": lrf, "momentum": momentum,
        "weight_decay": weight_decay, "seed": seed, "data_s": round(t_data, 1), "train_s": round(train_s, 1),
        "time_limit_min": time_limit_min, "command": command,
        "history": history, "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__,
    }
    (out / "masknet.json").write_text(json.dumps({"config": metrics["config"],
                                                  "decode": DecodeConfig().__dict__}, indent=1) + "\n")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_card(out / "MODEL_CARD.md", metrics)
    return metrics


def _base_command(ckpt: Path) -> str | None:
    """The command that trained a checkpoint, from the metrics.json beside it (None when unknown)."""
    m = ckpt.parent / "metrics.json"
    try:
        return json.loads(m.read_text()).get("command") if m.is_file() else None
    except ValueError:
        return None


def _load_checkpoint(path: Path) -> dict[str, Any]:
    """A ``checkpoint.pt`` written by :func:`train` (model weights, config, history), or a clear error."""
    import torch

    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint (train masknet writes OUT/checkpoint.pt)")
    try:
        state = torch.load(path, weights_only=False, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise InputError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise InputError(f"{path}: not a MaskNet checkpoint of train masknet (no model weights and config)")
    return state


def _validate(model: Any, va: InstanceDataset, cfg: MaskNetConfig, dc: Any, f1_score: Callable) -> dict[str, float]:
    from cellsight.segment.metrics import match_label_image

    tp = fp = fn = 0
    ious = []
    for i in range(len(va)):
        s = va.sample(i)
        pred = predict_torch(model, [s], cfg, [s.size], dc)[0]
        vis = visible_fractions(s.source)
        labels = np.zeros(s.rgb.shape[:2], np.int64)
        for m, iid in zip(s.masks, s.instance_ids):
            labels[m] = iid
        if vis is None:
            vis = {int(k): 1.0 for k in s.instance_ids}
        r = match_label_image(pred.masks, labels, vis)
        tp, fp, fn = tp + r["tp"], fp + r["fp"], fn + r["fn"]
        for m, iid in zip(s.masks, s.instance_ids):  # mask quality: best IoU of each counted shaft
            if vis.get(int(iid), 0.0) >= MIN_VISIBLE:
                inter = (pred.masks & m).sum((1, 2)) if len(pred) else np.zeros(1)
                union = (pred.masks | m).sum((1, 2)) if len(pred) else np.ones(1)
                ious.append(float((inter / np.maximum(union, 1)).max()))
    return {"val_tp": tp, "val_fp": fp, "val_fn": fn, "val_f1": round(f1_score(tp, fp, fn), 4),
            "val_mean_iou": round(float(np.mean(ious)) if ious else 0.0, 4)}


def _parity(model: Any, cfg: MaskNetConfig, onnx: Path, s: InstanceTarget) -> float:
    import onnxruntime as ort
    import torch

    rgb, xyz, _ = to_batch([s], cfg)
    with torch.no_grad():
        ref = [o.numpy() for o in model(rgb, xyz)]
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    feeds = {"rgb": rgb.numpy()} | ({"xyz": xyz.numpy()} if cfg.uses_xyz else {})
    got = sess.run(None, feeds)
    return float(max(np.abs(a - b).max() for a, b in zip(ref, got)))


def _init_line(m: dict[str, Any]) -> str:
    if not m.get("init"):
        return ""
    h = m.get("init_history") or []
    mins = sum(e.get("time_s", 0.0) for e in h) / 60
    base = m.get("init_command")
    return (f"\n- **Fine-tuned** (`--init`) from `{m['init']}`, itself trained {len(h)} epochs ({mins:.1f} min)"
            + (f" by `{base}`" if base else "") + "; the lines above describe the fine-tuning run.")


def write_card(path: Path, m: dict[str, Any]) -> None:
    c = m["config"]
    last = m["history"][-1] if m["history"] else {}
    w, h = c["input_size"]
    inputs = (f"`rgb` (1, 3, {h}, {w}) 0-255 and `xyz` (1, 3, {h}, {w}): the back-projected camera coordinates, "
              "centred on the median point and divided by 0.25 m (`cellsight.segment.data.normalise_xyz`); both "
              "resized to the input size" if c["modalities"] == "rgbxyz" else f"`rgb` (1, 3, {h}, {w}) 0-255 only")
    arch = (f"ViT branches (patch {c['patch']}, d = {c['dim']}, {c['depth']} layers, {c['heads']} heads, taps "
            f"{tuple(c['taps'])} -> URD with {c['urd_channels']} channels each)" if c["backbone"] == "vit"
            else "CNN branches (ablation)")
    dan = f"on at strides {tuple(c['dan_levels'])}" if c["dan"] else "off"
    lay = m.get("train_layers") or TRAIN_LAYERS
    cmd = m.get("command") or f"cellsight train masknet --config {c['name']}"
    data = (f"simulated pallets of seed {m['train_seed']}, {lay[0]}-{lay[1]} layers, all three "
            "shaft lengths, two gantry stations, FM811-like sensor, rendered at 640 x 480; validation "
            f"{m['val_frames']} frames of seed {m['val_seed']}" if m["train_seed"] is not None
            else f"labelled frame folders {m['data']}; validation: the last {m['val_frames']} of them")
    path.write_text(f"""# masknet.onnx — MaskNet ({c['name']}) instance segmentation

- **Task**: instance masks of {', '.join(c['class_names'])} in an RGB-D frame. Inputs: {inputs}.
  Outputs: class logits, boxes and mask coefficients per anchor (strides 8 / 16 / 32) and {c['n_masks']} prototypes
  at stride {c['proto_stride']}; `cellsight.segment.masknet.infer.decode` turns them into masks (class-aware NMS, then
  sigmoid(coefficients . prototypes) cut to the box).
- **Architecture**: {arch}, fusion {c['fusion']}, DAN {dan}, YOLO-style PAN neck and decoupled head;
  {m['params'] / 1e6:.2f} M parameters; ONNX {m['onnx_bytes'] / 1e6:.1f} MB.
- **Data**: {m['train_frames']} training frames ({data}). Shafts less than half visible are ignored (no class
  loss). Augmentation: horizontal flip p = 0.5, colour jitter +-15 %, depth noise sigma 0.01 m.
- **Training**: `{cmd}`: SGD momentum {m['momentum']} (Nesterov), weight decay
  {m['weight_decay']}, lr {m['lr0']} -> {m['lrf']} (warm-up, cosine), batch {m['batch']}, {m['epochs_run']} epochs,
  seed {m['seed']}, torch {m['torch']}, CPU; data {m['data_s']} s + training {m['train_s'] / 60:.1f} min on the
  2-core CI-class machine, {m['date']}.{_init_line(m)}
- **Validation** (IoU 0.6, shafts at least half visible): F1 {last.get('val_f1', float('nan'))}, mean best mask
  IoU {last.get('val_mean_iou', float('nan'))}. Held-out benchmark: `cellsight bench masknet` (BENCHMARKS.md).
- **ONNX parity** with PyTorch: max abs difference {m['onnx_torch_max_abs_diff']:.2e}.
- **Limits**: simulated data only; not evaluated on real images.
""")
