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
from dataclasses import dataclass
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
                     progress: Callable | None = None, variation: str = "default") -> list[Path]:
    """Render ``n`` pallets (both stations) under ``root`` (kept: a second call reuses them); the frame folders of
    those ``n`` pallets (a folder holding more pallets gives its first ``n``).
    ``root/sim.json`` records the seed, scale and layer range, so a folder is never reused for other pallets."""
    from cellsight.sim.scenes.pallet import PalletConfig, write_pallet_scene

    root = Path(root)
    manifest: dict[str, Any] = {"seed": int(seed), "scale": float(scale), "layers": [int(layers[0]), int(layers[1])]}
    if variation != "default":  # (default folders keep their old manifest)
        manifest["variation"] = variation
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
                                                        image_scale=scale, variation=variation))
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


@dataclass(frozen=True)
class _Run:
    """The settings of one ``train`` call (its arguments, see there)."""

    out: Path
    n_train: int
    n_val: int
    epochs: int
    batch: int
    lr0: float
    lrf: float
    momentum: float
    weight_decay: float
    seed: int
    data_dirs: list[Path] | None
    time_limit_min: float | None
    layers: tuple[int, int]
    train_seed: int
    sim_data: Path | None
    init: Path | None
    command: str | None
    variation: str = "default"  # simulated pallets' variation (sim/scenes/pallet_variation.py)


@dataclass(frozen=True)
class Schedule:
    """Optimiser steps of a run: ``steps_per_epoch`` batches of ``batch`` frames per epoch, ``total`` in all,
    ``warmup`` of them warming up; the learning rate at a step is ``lr_at`` (also annealed by elapsed time with
    ``time_limit_min``)."""

    steps_per_epoch: int
    batch: int
    total: int
    warmup: int
    lr0: float
    lrf: float
    time_limit_min: float | None = None

    @classmethod
    def of(cls, n_frames: int, epochs: int, batch: int, lr0: float, lrf: float,
           time_limit_min: float | None = None) -> Schedule:
        steps_per_epoch = n_frames // batch
        if steps_per_epoch < 1:
            raise UsageError(f"{n_frames} training frames are fewer than one batch of {batch}")
        total = epochs * steps_per_epoch
        return cls(steps_per_epoch, batch, total, min(max(steps_per_epoch, 50), total // 5), lr0, lrf, time_limit_min)

    def time_frac(self, elapsed_s: float) -> float:
        """Share of the time budget spent (0 without one)."""
        return elapsed_s / (self.time_limit_min * 60) if self.time_limit_min else 0.0

    def lr(self, step: int, time_frac: float = 0.0) -> float:
        return lr_at(step, self.total, self.warmup, self.lr0, self.lrf, time_frac)


def _resolve_config(config: str | MaskNetConfig, init: Path | None, preset: ClassPreset
                    ) -> tuple[MaskNetConfig, dict[str, Any] | None]:
    """The model configuration (that of the ``init`` checkpoint when fine-tuning) with ``preset``'s classes, and the
    loaded ``init`` checkpoint."""
    cfg = get_config(config) if isinstance(config, str) else config
    init_state = None
    if init is not None:
        init_state = _load_checkpoint(Path(init))
        cfg = MaskNetConfig.from_dict(init_state["config"])
    if cfg.class_names != preset.names:
        cfg = cfg.with_(class_names=preset.names)
    return cfg, init_state


def _frames(r: _Run, progress: Callable | None) -> tuple[list[Path], list[Path]]:
    """(training, validation) frame folders: the last 10 % of ``data_dirs``' frames validate; else simulated."""
    if r.data_dirs:
        frames = find_frames(r.data_dirs)
        if len(frames) < 2:
            raise InputError(f"{', '.join(map(str, r.data_dirs))}: fewer than 2 labelled frame folders")
        n_va = max(1, len(frames) // 10)
        return frames[:-n_va], frames[-n_va:]
    sim_root = Path(r.sim_data) if r.sim_data else r.out / "data"
    return (simulate_pallets(sim_root / "train", r.n_train, r.train_seed, layers=r.layers, progress=progress,
                             variation=r.variation),
            simulate_pallets(sim_root / "val", r.n_val, VAL_SEED, layers=r.layers, progress=progress,
                             variation=r.variation))


def _build_model(cfg: MaskNetConfig, init_state: dict[str, Any] | None, init: Path | None, log: Callable) -> Any:
    """A fresh model (torch-seeded), with the ``init`` checkpoint's weights when fine-tuning."""
    from cellsight.segment.masknet.model import build_masknet

    model = build_masknet(cfg)
    if init_state is not None:
        try:
            model.load_state_dict(init_state["model"])
        except RuntimeError:
            raise UsageError(f"{init}: its weights do not fit a {cfg.name} model with classes {cfg.class_names} "
                             "(fine-tune with the classes it was trained on)") from None
        log(f"fine-tuning from {init} (config {cfg.name}, trained {init_state.get('epoch', '?')} epochs)")
    return model


def _resume(ckpt: Path, model: Any, opt: Any, log: Callable) -> tuple[int, list[dict[str, Any]]]:
    """(epochs done, history) of ``ckpt``, its weights and optimiser state loaded into ``model`` and ``opt``."""
    import torch

    state = torch.load(ckpt, weights_only=False)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["opt"])
    log(f"resumed from {ckpt} after epoch {state['epoch']}")
    return state["epoch"], state["history"]


def _train_epoch(model: Any, opt: Any, ds: InstanceDataset, cfg: MaskNetConfig, sch: Schedule, ep: int, seed: int,
                 train_s: float, progress: Callable | None, epochs: int) -> tuple[dict[str, float], int, float]:
    """One epoch of SGD in a seeded order (``train_s``: training seconds before it, for the time budget);
    returns (summed loss parts, steps done, seconds)."""
    import torch

    from cellsight.segment.masknet.loss import masknet_loss

    model.train()
    order = np.random.default_rng([seed, ep]).permutation(len(ds))
    te = time.time()
    sums: dict[str, float] = {}
    done = 0
    it = range(sch.steps_per_epoch)
    it = it if progress is None else progress(it, sch.steps_per_epoch, f"epoch {ep + 1}/{epochs}")
    for step in it:
        tf = sch.time_frac(train_s + time.time() - te)
        if tf >= 1.0:
            break
        for grp in opt.param_groups:
            grp["lr"] = sch.lr(ep * sch.steps_per_epoch + step, tf)
        idx = order[step * sch.batch:(step + 1) * sch.batch]
        rgb, xyz, targets = to_batch([ds.sample(int(i), ep) for i in idx], cfg)
        loss, parts = masknet_loss(cfg, model(rgb, xyz), model.points, targets)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        done += 1
    return sums, done, time.time() - te


def _epoch_row(ep: int, done: int, sums: dict[str, float], val: dict[str, float], lr: float, dt: float
               ) -> dict[str, Any]:
    """The history entry of epoch ``ep`` (0-based): mean loss parts over its ``done`` steps, validation, lr, time."""
    return {"epoch": ep + 1, "steps": done, **{k: round(v / done, 4) for k, v in sums.items()}, **val,
            "lr": round(lr, 6), "time_s": round(dt, 1)}


def train(out_dir: str | Path, config: str | MaskNetConfig = "lite", n_train: int = 320, n_val: int = 24,
          epochs: int = 12, batch: int = 8, lr0: float = 0.01, lrf: float = 0.0001, momentum: float = 0.937,
          weight_decay: float = 5e-4, seed: int = 0, data_dirs: list[Path] | None = None,
          preset: ClassPreset = PALLET, resume: bool = False, time_limit_min: float | None = None,
          layers: tuple[int, int] = TRAIN_LAYERS, train_seed: int = TRAIN_SEED, sim_data: Path | None = None,
          init: Path | None = None, command: str | None = None, progress: Callable | None = None,
          log: Callable = print, variation: str = "default") -> dict[str, Any]:
    """Train, export ``out_dir/masknet.onnx`` + ``masknet.json`` + MODEL_CARD.md + metrics.json; returns metrics.

    ``data_dirs``: train on these labelled frame folders instead of simulating pallets (then validation is the
    last 10 % of them). Simulated pallets (``n_train`` of seed ``train_seed`` with ``layers`` layers) are rendered
    into ``sim_data`` (default ``out_dir/data``) and reused by later runs, e.g. every ablation of a comparison.
    ``init``: fine-tune, starting from the weights of a ``checkpoint.pt`` of an earlier run (its configuration is
    used; the optimiser and the learning-rate schedule start afresh)."""
    import torch

    from cellsight.segment.masknet.infer import DecodeConfig
    from cellsight.segment.metrics import f1_score

    r = _Run(Path(out_dir), n_train, n_val, epochs, batch, lr0, lrf, momentum, weight_decay, seed, data_dirs,
             time_limit_min, layers, train_seed, sim_data, init, command, variation)
    if resume and not (r.out / "checkpoint.pt").is_file():  # refused before anything is rendered or written
        raise InputError(f"{r.out / 'checkpoint.pt'}: no checkpoint to resume from; leave out --resume to start "
                         "afresh")
    cfg, init_state = _resolve_config(config, init, preset)
    torch.manual_seed(seed)
    r.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    tr_frames, va_frames = _frames(r, progress)
    t_data = time.time() - t0
    ds = InstanceDataset(tr_frames, preset.class_map, size=cfg.input_size, augment=True, seed=seed, cache=True)
    va = InstanceDataset(va_frames, preset.class_map, size=cfg.input_size, augment=False, cache=True)
    log(f"{len(ds)} training frames, {len(va)} validation frames; config {cfg.name}")
    model = _build_model(cfg, init_state, init, log)
    opt = torch.optim.SGD(param_groups(model, weight_decay), lr=lr0, momentum=momentum, nesterov=True)
    sch = Schedule.of(len(ds), epochs, batch, lr0, lrf, time_limit_min)
    ckpt = r.out / "checkpoint.pt"
    start_epoch, history = _resume(ckpt, model, opt, log) if resume else (0, [])
    train_s = sum(h.get("time_s", 0.0) for h in history)
    for ep in range(start_epoch, epochs):
        sums, done, dt = _train_epoch(model, opt, ds, cfg, sch, ep, seed, train_s, progress, epochs)
        if not done:
            break
        train_s += dt
        val = _validate(model, va, cfg, DecodeConfig(), f1_score)  # F1 at IoU 0.6 (the benchmark's matching)
        h = _epoch_row(ep, done, sums, val, opt.param_groups[0]["lr"], dt)
        history.append(h)
        log(f"epoch {ep + 1}/{epochs}: loss cls {h['cls']:.3f} box {h['box']:.3f} mask {h['mask']:.3f}, "
            f"val F1 {val['val_f1']:.3f} mean IoU {val['val_mean_iou']:.3f} ({dt:.0f} s)")
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": ep + 1, "history": history,
                    "config": json.loads(cfg.to_json())}, ckpt)
        if time_limit_min is not None and train_s >= time_limit_min * 60 and ep + 1 < epochs:
            log(f"time limit of {time_limit_min} min reached after epoch {ep + 1}: stopping early")
            break
    return _export(r, model, cfg, va, len(ds), init_state, history, t_data, train_s)


def _export(r: _Run, model: Any, cfg: MaskNetConfig, va: InstanceDataset, n_train_frames: int,
            init_state: dict[str, Any] | None, history: list[dict[str, Any]], t_data: float, train_s: float
            ) -> dict[str, Any]:
    """ONNX export with its parity check, masknet.json, metrics.json and MODEL_CARD.md; returns the metrics."""
    import torch

    from cellsight.segment.masknet.infer import DecodeConfig
    from cellsight.segment.masknet.model import count_parameters

    onnx = r.out / "masknet.onnx"
    export_onnx(model, cfg, onnx)
    write_weights(model, cfg, r.out / WEIGHTS_FILE, len(history) + (init_state or {}).get("epoch", 0), history)
    parity = _parity(model, cfg, onnx, va.sample(0))
    sim, init = not r.data_dirs, r.init
    metrics = {
        "config": json.loads(cfg.to_json()), "params": count_parameters(model), "onnx_bytes": onnx.stat().st_size,
        "onnx_torch_max_abs_diff": parity, "train_frames": n_train_frames, "val_frames": len(va),
        "train_seed": r.train_seed if sim else None, "val_seed": VAL_SEED if sim else None,
        "train_layers": list(r.layers) if sim else None, "init": str(init) if init else None,
        "init_history": init_state.get("history", []) if init_state else [],
        "init_command": _base_command(Path(init)) if init else None,
        "data": [str(d) for d in r.data_dirs] if r.data_dirs else "simulated pallets", "epochs_run": len(history),
        "epochs": r.epochs, "batch": r.batch, "lr0": r.lr0, "lrf": r.lrf, "momentum": r.momentum,
        "weight_decay": r.weight_decay, "seed": r.seed, "data_s": round(t_data, 1), "train_s": round(train_s, 1),
        "time_limit_min": r.time_limit_min, "command": r.command, "variation": r.variation,
        "history": history, "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__,
    }
    (r.out / "masknet.json").write_text(json.dumps({"config": metrics["config"],
                                                    "decode": DecodeConfig().__dict__}, indent=1) + "\n")
    (r.out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_card(r.out / "MODEL_CARD.md", metrics)
    return metrics


#: The weights shipped beside masknet.onnx for fine-tuning (``--init`` / ``train parts --finetune``): the model's
#: state in float16 with its config, no optimiser state (half the size of checkpoint.pt's weights).
WEIGHTS_FILE = "masknet.pt"


def write_weights(model: Any, cfg: MaskNetConfig, path: Path, epochs: int, history: list[dict[str, Any]]) -> Path:
    """``path``: the model's weights (float tensors as float16) + config, loadable as an ``init`` checkpoint."""
    import io

    import torch

    from cellsight.core.files import write_atomic

    state = {k: v.detach().to(torch.float16) if v.is_floating_point() else v.detach()
             for k, v in model.state_dict().items()}
    buf = io.BytesIO()
    torch.save({"model": state, "config": json.loads(cfg.to_json()), "epoch": epochs, "history": history}, buf)
    return write_atomic(path, buf.getvalue())


def slim_checkpoint(ckpt: str | Path, out: str | Path) -> Path:
    """``masknet.pt`` (float16 weights + config) from a run's ``checkpoint.pt``, e.g. for a model trained before
    exports wrote one."""
    from cellsight.segment.masknet.model import build_masknet

    state = _load_checkpoint(Path(ckpt))
    cfg = MaskNetConfig.from_dict(state["config"])
    model = build_masknet(cfg)
    model.load_state_dict(state["model"])
    return write_weights(model, cfg, Path(out), int(state.get("epoch", 0)), state.get("history", []))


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
