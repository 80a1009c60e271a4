"""``cellsight train occupancy``: train the learned occupancy CNN on simulated scans and ship its ONNX export.

Reproducible: scenes come from fixed seeds (train ``TRAIN_SEED``, validation ``VAL_SEED``; the benchmark uses its
own ``EVAL_SEED``), green racks are held out of training, torch is seeded, and the command writes the model,
a MODEL_CARD.md with the measured validation metrics, and the torch-vs-ONNX parity.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.cells.tuberack.learned import INPUT_HW, build_model, normalise_depth

TRAIN_SEED, VAL_SEED = 500_000, 600_000
TRAIN_RACK_COLORS = ("white", "grey", "blue", "yellow", "black")  # "green" is held out for evaluation
IMAGE_SIZES = ((640, 480), (848, 480))


def generate(n: int, seed: int, colors: tuple[str, ...] | None, progress: Callable | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """n simulated global views -> inputs (n, 2, h, w) float32 and labels (n, rows*cols) float32."""
    from dataclasses import replace

    from cellsight.sim.capture import capture
    from cellsight.sim.render import Renderer
    from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene
    from cellsight.sim.sensors import get_sensor

    X = np.zeros((n, 2, *INPUT_HW), np.float32)
    Y = np.zeros((n, 50), np.float32)
    sens = get_sensor("d405")
    it = range(n) if progress is None else progress(range(n), n, f"simulating {n} scans (seed {seed})")
    for i in it:
        size = IMAGE_SIZES[i % len(IMAGE_SIZES)]
        cfg = TubeRackConfig(tubes=(0, 50), types=(1, 4), image_size=size, rack_colors=colors)
        cfg = replace(cfg, render=replace(cfg.render, rgb=False, shadows=False))
        trs = make_tuberack_scene(seed, i, cfg)
        cap = capture(Renderer(trs.scene), trs.global_view(), sens, cfg.render, np.random.default_rng([seed, i, 9]))
        X[i] = normalise_depth(cap.frame.depth_m)
        Y[i] = trs.occupancy().reshape(-1)
    return X, Y


def _flip(X: np.ndarray, Y: np.ndarray, rows: int = 5, cols: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Mirror left-right: image columns and slot columns swap together (augmentation)."""
    return X[..., ::-1].copy(), Y.reshape(-1, rows, cols)[:, :, ::-1].reshape(len(Y), -1).copy()


def train(out_dir: str | Path, n_train: int = 2400, n_val: int = 240, epochs: int = 14, batch: int = 32,
          lr: float = 2e-3, seed: int = 0, progress: Callable | None = None, log: Callable = print) -> dict[str, Any]:
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    Xtr, Ytr = generate(n_train, TRAIN_SEED, TRAIN_RACK_COLORS, progress)
    Xva, Yva = generate(n_val, VAL_SEED, None, progress)
    t_data = time.time() - t0
    model = build_model()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * ((2 * n_train + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    Xf, Yf = _flip(Xtr, Ytr)
    Xall, Yall = torch.from_numpy(np.concatenate([Xtr, Xf])), torch.from_numpy(np.concatenate([Ytr, Yf]))
    gen = torch.Generator().manual_seed(seed)
    history = []
    for ep in range(epochs):
        model.train()
        perm = torch.randperm(len(Xall), generator=gen)
        tot = 0.0
        for s in range(0, len(perm), batch):
            idx = perm[s:s + batch]
            opt.zero_grad()
            loss = loss_fn(model(Xall[idx]), Yall[idx])
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
        acc, exact = evaluate_torch(model, Xva, Yva)
        history.append({"epoch": ep + 1, "train_loss": round(tot / len(perm), 5), "val_slot_accuracy": acc,
                        "val_exact_match": exact})
        log(f"epoch {ep + 1}/{epochs}: loss {tot / len(perm):.4f}, val slot accuracy {acc:.4f}, exact {exact:.3f}")
    t_train = time.time() - t0 - t_data
    model.eval()
    onnx_path = out / "occupancy_cnn.onnx"
    dummy = torch.from_numpy(Xva[:2])
    torch.onnx.export(model, dummy, str(onnx_path), input_names=["depth"], output_names=["logits"],
                      dynamic_axes={"depth": {0: "n"}, "logits": {0: "n"}}, opset_version=17, dynamo=False)
    from cellsight.models.runtime import OnnxModel

    with torch.no_grad():
        ref = model(torch.from_numpy(Xva)).numpy()
    got = OnnxModel(onnx_path).run(Xva)
    parity = float(np.abs(ref - got).max())
    acc, exact = evaluate_logits(got, Yva)
    metrics = {
        "val_slot_accuracy": acc, "val_exact_match": exact, "onnx_torch_max_abs_diff": parity,
        "n_train": n_train, "n_val": n_val, "epochs": epochs, "batch": batch, "lr": lr, "seed": seed,
        "train_seed": TRAIN_SEED, "val_seed": VAL_SEED, "train_rack_colors": list(TRAIN_RACK_COLORS),
        "data_s": round(t_data, 1), "train_s": round(t_train, 1), "params": sum(p.numel() for p in model.parameters()),
        "onnx_bytes": onnx_path.stat().st_size, "history": history, "date": time.strftime("%Y-%m-%d"),
        "torch": torch.__version__,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_card(out / "MODEL_CARD.md", metrics)
    return metrics


def evaluate_logits(logits: np.ndarray, Y: np.ndarray) -> tuple[float, float]:
    pred = logits > 0
    truth = Y > 0.5
    return round(float((pred == truth).mean()), 5), round(float((pred == truth).all(axis=1).mean()), 4)


def evaluate_torch(model: Any, X: np.ndarray, Y: np.ndarray) -> tuple[float, float]:
    import torch

    model.eval()
    with torch.no_grad():
        logits = np.concatenate([model(torch.from_numpy(X[i:i + 64])).numpy() for i in range(0, len(X), 64)])
    return evaluate_logits(logits, Y)


def write_card(path: Path, m: dict[str, Any]) -> None:
    path.write_text(f"""# occupancy_cnn.onnx — learned tube-rack occupancy

- **Task**: 5x10 slot occupancy from one depth image (the tube-rack paper's design: depth -> small ResNet ->
  50 logits, BCE). Input (1, 2, {INPUT_HW[0]}, {INPUT_HW[1]}): depth standardised by its median / MAD (near is
  negative) and a validity channel (`cellsight.cells.tuberack.learned.normalise_depth`). Output: 50 logits, row-major.
- **Data**: {m['n_train']} simulated global views (seed {m['train_seed']}, D405-like depth, 640x480 and 848x480,
  0-50 tubes of 1-4 types, rack pose noise +-10 mm / +-4 deg, camera tilt +-2 deg, tubes leaning to their limit;
  rack colours {', '.join(m['train_rack_colors'])} — green held out), mirrored left-right (x2).
  Validation: {m['n_val']} scans from seed {m['val_seed']}, all rack colours.
- **Training**: `cellsight train occupancy --out DIR` (AdamW, one-cycle lr {m['lr']}, batch {m['batch']},
  {m['epochs']} epochs, torch seed {m['seed']}, torch {m['torch']}, CPU). Data {m['data_s']} s + training
  {m['train_s']} s on the 2-core CI-class machine, {m['date']}.
- **Size**: {m['params']} parameters, {m['onnx_bytes'] / 1e6:.2f} MB ONNX.
- **Validation** (ONNX): per-slot accuracy {m['val_slot_accuracy']:.4f}, rack exact match {m['val_exact_match']:.3f};
  ONNX vs PyTorch max |logit difference| {m['onnx_torch_max_abs_diff']:.2e}.
- **Limits**: trained on simulated depth only; no real images. For RGB-only frames the input can be Depth Anything V2
  relative depth (`cellsight.depth`), which this model has not been trained on.
""")


# --- fine-tuning on recorded frames (``cellsight train occupancy --finetune DATASET_DIR``) ----------------------


def model_from_onnx(path: str | Path) -> Any:
    """The PyTorch model with the weights of an exported ONNX file. The export folds each BatchNorm into its
    convolution, so every conv gets the folded weight and its BatchNorm becomes the identity plus the folded bias
    (running mean 0, running variance 1 - eps, scale 1): in eval mode the output equals the ONNX model's."""
    import onnx
    import torch
    from onnx import numpy_helper

    from cellsight.core.errors import InputError

    m = onnx.load(str(path))
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    convs = [(n.input[1], n.input[2] if len(n.input) > 2 else None) for n in m.graph.node if n.op_type == "Conv"]
    gemm = next((n for n in m.graph.node if n.op_type == "Gemm"), None)
    model = build_model()
    pairs = [(model.stem[0], model.stem[1])]
    for b in model.stages:
        pairs += [(b.c1, b.b1), (b.c2, b.b2), (b.skip[0], b.skip[1])]
    if len(convs) != len(pairs) or gemm is None:
        raise InputError(f"{path}: not an occupancy model export ({len(convs)} convolutions, expected {len(pairs)})")
    with torch.no_grad():
        for (w_name, b_name), (conv, bn) in zip(convs, pairs):
            w = torch.from_numpy(init[w_name].copy())
            if w.shape != conv.weight.shape:
                raise InputError(f"{path}: weight {w_name} is {tuple(w.shape)}, expected {tuple(conv.weight.shape)}")
            conv.weight.copy_(w)
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(init[b_name].copy()) if b_name else torch.zeros_like(bn.bias))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        model.head.weight.copy_(torch.from_numpy(init[gemm.input[1]].copy()))
        model.head.bias.copy_(torch.from_numpy(init[gemm.input[2]].copy()))
    return model.eval()


def load_recorded(dirs: list[Path], progress: Callable | None = None
                  ) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """Labelled frame folders (``gt.json`` beside ``camera.json``) under ``dirs`` -> X (n, 2, h, w), Y (n, 50),
    the episode of each frame (the folder holding collect.json, else the frame's parent) and the frame paths."""
    from cellsight.core.errors import InputError
    from cellsight.core.frame import load_frame
    from cellsight.hw.collect import dataset_frames

    items = [it for d in dirs for it in dataset_frames(d)]
    if not items:
        raise InputError(f"no labelled frames (gt.json beside camera.json) under {', '.join(map(str, dirs))}")
    X = np.zeros((len(items), 2, *INPUT_HW), np.float32)
    Y = np.zeros((len(items), 50), np.float32)
    episodes, paths = [], []
    it = enumerate(items)
    if progress is not None:
        it = progress(it, len(items), f"reading {len(items)} recorded frames")
    for i, (d, gt) in it:
        occ = np.asarray(gt["occupancy"], np.float32)
        if occ.size != 50:
            raise InputError(f"{d}/gt.json: occupancy has {occ.size} slots; the model predicts 50 (5x10)")
        frame = load_frame(d)
        if frame.depth_m is None:
            raise InputError(f"{d}: no depth.png (the occupancy model reads depth)")
        X[i], Y[i] = normalise_depth(frame.depth_m), occ.reshape(-1)
        ep = next((p for p in d.parents if (p / "collect.json").is_file()), d.parent)
        episodes.append(str(ep))
        paths.append(str(d))
    return X, Y, episodes, paths


def split_holdout(episodes: list[str], holdout: float) -> tuple[np.ndarray, str]:
    """Boolean test mask: whole episodes (the last ceil(holdout x n) by name) when there are >= 2, else the last
    ``holdout`` share of the frames (a contiguous block: neighbouring frames differ by one tube)."""
    import math

    names = sorted(set(episodes))
    ep = np.asarray(episodes)
    if len(names) >= 2:
        k = min(len(names) - 1, max(1, math.ceil(holdout * len(names))))
        return np.isin(ep, names[-k:]), f"{k} of {len(names)} episodes held out"
    n = len(ep)
    k = min(n - 1, max(1, math.ceil(holdout * n)))
    mask = np.zeros(n, bool)
    mask[n - k:] = True
    return mask, f"last {k} of {n} frames held out (one episode)"


#: Fine-tuning augmentation: a recorded dataset sees few rack placements, so each batch is shifted by up to
#: JITTER_PX input pixels (~3.7 mm each at 0.28 m) and turned by up to JITTER_DEG, and half of it is mirrored.
JITTER_PX, JITTER_DEG = 2.0, 3.0


def jitter(x: Any, y: Any, gen: Any) -> tuple[Any, Any]:
    """Random small rigid motion of (n, 2, h, w) inputs (labels unchanged) and a left-right mirror of half the
    batch (image and slot columns together)."""
    import torch
    import torch.nn.functional as F

    n, _, h, w = x.shape
    u = torch.rand((n, 3), generator=gen) * 2 - 1
    a = torch.deg2rad(u[:, 0] * JITTER_DEG)
    theta = torch.zeros((n, 2, 3))
    theta[:, 0, 0], theta[:, 0, 1], theta[:, 1, 0], theta[:, 1, 1] = a.cos(), -a.sin() * h / w, a.sin() * w / h, a.cos()
    theta[:, 0, 2], theta[:, 1, 2] = u[:, 1] * 2 * JITTER_PX / w, u[:, 2] * 2 * JITTER_PX / h
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    flip = torch.rand(n, generator=gen) < 0.5
    x[flip] = x[flip].flip(-1)
    y = y.clone()
    y[flip] = y[flip].reshape(-1, 5, 10).flip(-1).reshape(-1, 50)
    return x, y


def finetune(dataset_dirs: list[str | Path], out_dir: str | Path, epochs: int = 15, batch: int = 16,
             lr: float = 1e-3, holdout: float = 0.2, seed: int = 0, base_model: str | Path | None = None,
             progress: Callable | None = None, log: Callable = print) -> dict[str, Any]:
    """Continue training the shipped occupancy model on recorded frames; before/after on a held-out split.

    BatchNorm statistics stay frozen (the ONNX export folded them; a few hundred frames would estimate them
    poorly anyway); dropout stays on. Writes ``occupancy_cnn.onnx``, ``metrics.json`` and ``MODEL_CARD.md`` to
    ``out_dir`` (never over the shipped model)."""
    import torch

    from cellsight.core.errors import UsageError
    from cellsight.models.runtime import OnnxModel

    base = Path(base_model) if base_model else Path(__file__).resolve().parent.parent / "models" / "occupancy" / \
        "occupancy_cnn.onnx"
    out = Path(out_dir)
    if out.resolve() == base.parent.resolve():
        raise UsageError(f"--out {out} is the base model's folder; write the fine-tuned model elsewhere")
    torch.manual_seed(seed)
    t0 = time.time()
    X, Y, episodes, paths = load_recorded([Path(d) for d in dataset_dirs], progress)
    test, how = split_holdout(episodes, holdout)
    Xtr, Ytr, Xte, Yte = X[~test], Y[~test], X[test], Y[test]
    log(f"{len(X)} frames: {len(Xtr)} for training, {len(Xte)} held out ({how})")
    before = evaluate_logits(OnnxModel(base).run(Xte), Yte)
    before_train = evaluate_logits(OnnxModel(base).run(Xtr), Ytr)
    log(f"before: held-out slot accuracy {before[0]:.4f}, exact {before[1]:.3f}")
    model = model_from_onnx(base)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    Xall, Yall = torch.from_numpy(Xtr), torch.from_numpy(Ytr)
    steps = epochs * ((len(Xall) + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.15)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    gen = torch.Generator().manual_seed(seed)
    history = []
    t1 = time.time()
    for ep in range(epochs):
        model.train()
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()
        perm = torch.randperm(len(Xall), generator=gen)
        tot = 0.0
        for s in range(0, len(perm), batch):
            idx = perm[s:s + batch]
            xb, yb = jitter(Xall[idx], Yall[idx], gen)
            opt.zero_grad()
            loss = loss_fn(model(xb), yb)
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
        acc, exact = evaluate_torch(model, Xte, Yte)
        history.append({"epoch": ep + 1, "train_loss": round(tot / len(perm), 5), "heldout_slot_accuracy": acc})
        log(f"epoch {ep + 1}/{epochs}: loss {tot / len(perm):.4f}, held-out slot accuracy {acc:.4f}, exact {exact:.3f}")
    t_train = time.time() - t1
    model.eval()
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = out / "occupancy_cnn.onnx"
    torch.onnx.export(model, torch.from_numpy(Xte[:2]), str(onnx_path), input_names=["depth"],
                      output_names=["logits"], dynamic_axes={"depth": {0: "n"}, "logits": {0: "n"}},
                      opset_version=17, dynamo=False)
    with torch.no_grad():
        ref = model(torch.from_numpy(Xte)).numpy()
    got = OnnxModel(onnx_path).run(Xte)
    after = evaluate_logits(got, Yte)
    metrics = {
        "base_model": str(base), "datasets": [str(d) for d in dataset_dirs], "frames": len(X),
        "train_frames": int(len(Xtr)), "heldout_frames": int(len(Xte)), "split": how,
        "heldout_episodes": sorted(set(np.asarray(episodes)[test].tolist())),
        "before": {"heldout_slot_accuracy": before[0], "heldout_exact_match": before[1],
                   "train_slot_accuracy": before_train[0]},
        "after": {"heldout_slot_accuracy": after[0], "heldout_exact_match": after[1]},
        "onnx_torch_max_abs_diff": float(np.abs(ref - got).max()),
        "epochs": epochs, "batch": batch, "lr": lr, "seed": seed, "holdout": holdout,
        "load_s": round(t1 - t0, 1), "train_s": round(t_train, 1), "history": history,
        "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_finetune_card(out / "MODEL_CARD.md", metrics)
    log(f"after: held-out slot accuracy {after[0]:.4f}, exact {after[1]:.3f}")
    return metrics


def write_finetune_card(path: Path, m: dict[str, Any]) -> None:
    path.write_text(f"""# occupancy_cnn.onnx — fine-tuned on recorded frames

- **Base**: `{m['base_model']}` (the shipped sim-trained model), same input and output (see its MODEL_CARD.md).
- **Data**: {m['frames']} labelled frames from {', '.join(m['datasets'])}; {m['train_frames']} for training
  (random shifts <= {JITTER_PX:g} px, turns <= {JITTER_DEG:g} deg, half mirrored), {m['heldout_frames']} held out
  ({m['split']}).
- **Training**: `cellsight train occupancy --finetune ...` (AdamW, one-cycle lr {m['lr']}, batch {m['batch']},
  {m['epochs']} epochs, BatchNorm frozen, torch seed {m['seed']}, torch {m['torch']}, CPU): {m['train_s']} s,
  {m['date']}.
- **Held-out per-slot accuracy**: {m['before']['heldout_slot_accuracy']:.4f} before ->
  **{m['after']['heldout_slot_accuracy']:.4f}** after (rack exact match {m['before']['heldout_exact_match']:.3f} ->
  {m['after']['heldout_exact_match']:.3f}); ONNX vs PyTorch max |logit difference|
  {m['onnx_torch_max_abs_diff']:.2e}.
- **Use**: load it with `cellsight.models.runtime.OnnxModel`; to deploy it, replace
  `models/occupancy/occupancy_cnn.onnx`
  in your installation (the learned pipeline reads that file). The shipped model is never overwritten.
""")
