"""``cellsight train occupancy``: train the learned occupancy CNN on simulated scans and ship its ONNX export.

Reproducible: scenes come from fixed seeds (train ``TRAIN_SEED``, validation ``VAL_SEED``; the benchmark uses its
own ``EVAL_SEED``), green racks are held out of training, torch is seeded, and the command writes the model,
a MODEL_CARD.md with the measured validation metrics, and the torch-vs-ONNX parity.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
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
    Xf, Yf = _flip(Xtr, Ytr)
    Xall, Yall = torch.from_numpy(np.concatenate([Xtr, Xf])), torch.from_numpy(np.concatenate([Ytr, Yf]))

    def evaluate(m: Any) -> dict[str, Any]:
        return dict(zip(("val_slot_accuracy", "val_exact_match"), evaluate_torch(m, Xva, Yva)))

    history = fit_bce(model, Xall, Yall, epochs, batch, lr, seed, evaluate, log)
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
        **_run_record(model, onnx_path, t_data, t_train, history),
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


# --- the rack-aligned slot model (``cellsight train occupancy``, the default design) ---------------------------


def localized_slots(frame: Any, rack: Any) -> np.ndarray | None:
    """Slot-model inputs (rows * cols, 2, p, p) of a frame, or None when the rack cannot be localised in it."""
    from cellsight.cells.tuberack.learned import slot_inputs
    from cellsight.cells.tuberack.localize import localize_rack
    from cellsight.cells.tuberack.occupancy import OccupancyConfig

    pose = localize_rack(frame, rack, OccupancyConfig().localize)
    return slot_inputs(frame, rack, pose.T_camera_rack) if pose.ok else None


def generate_slots(n: int, seed: int, colors: tuple[str, ...] | None, progress: Callable | None = None
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """n simulated global views -> slot patches (k * 50, 2, p, p), labels (k * 50,) and the number of scans whose
    rack the localiser did not find (left out: the pipeline reports no_rack for them, it never guesses)."""
    from dataclasses import replace

    from cellsight.core.rack import RackModel
    from cellsight.sim.capture import capture
    from cellsight.sim.render import Renderer
    from cellsight.sim.scenes.tuberack import TubeRackConfig, make_tuberack_scene
    from cellsight.sim.sensors import get_sensor

    rack = RackModel.standard()
    sens = get_sensor("d405")
    xs, ys, failed = [], [], 0
    it = range(n) if progress is None else progress(range(n), n, f"simulating {n} scans (seed {seed})")
    for i in it:
        size = IMAGE_SIZES[i % len(IMAGE_SIZES)]
        cfg = TubeRackConfig(tubes=(0, 50), types=(1, 4), image_size=size, rack_colors=colors)
        cfg = replace(cfg, render=replace(cfg.render, rgb=False, shadows=False))
        trs = make_tuberack_scene(seed, i, cfg)
        cap = capture(Renderer(trs.scene), trs.global_view(), sens, cfg.render, np.random.default_rng([seed, i, 9]))
        x = localized_slots(cap.frame, rack)
        if x is None:
            failed += 1
            continue
        xs.append(x.astype(np.float16))
        ys.append(trs.occupancy().reshape(-1).astype(np.float32))
    if not xs:
        from cellsight.core.errors import NoDataError

        raise NoDataError(f"the rack was localised in none of the {n} simulated scans")
    return np.concatenate(xs), np.concatenate(ys), failed


def dihedral(x: Any, gen: Any) -> Any:
    """Each patch turned by a random multiple of 90 degrees and mirrored at random (a slot's neighbourhood has
    these symmetries up to the 0.5 mm pitch difference; the label does not change)."""
    import torch

    x = x.clone()
    k = torch.randint(0, 8, (len(x),), generator=gen)
    for t in range(1, 8):
        sel = k == t
        if sel.any():
            y = torch.rot90(x[sel], t % 4, dims=(2, 3))
            x[sel] = y.flip(-1) if t >= 4 else y
    return x


def fit_bce(model: Any, X: Any, Y: Any, epochs: int, batch: int, lr: float, seed: int,
            evaluate: Callable[[Any], dict[str, Any]], log: Callable, pct_start: float = 0.3,
            augment: Callable[[Any, Any], Any] | None = None) -> list[dict[str, Any]]:
    """BCE on logits, AdamW + one-cycle over ``epochs``, ``augment(batch, generator)`` on every batch when given;
    ``evaluate(model)`` after every epoch. Returns the per-epoch history."""
    import torch

    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * ((len(X) + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=pct_start)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    gen = torch.Generator().manual_seed(seed)
    history = []
    for ep in range(epochs):
        model.train()
        perm = torch.randperm(len(X), generator=gen)
        tot = 0.0
        for s in range(0, len(perm), batch):
            idx = perm[s:s + batch]
            xb = X[idx].float()
            if augment is not None:
                xb = augment(xb, gen)
            opt.zero_grad()
            loss = loss_fn(model(xb).reshape(Y[idx].shape), Y[idx])
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
        row = {"epoch": ep + 1, "train_loss": round(tot / len(perm), 5), **evaluate(model)}
        history.append(row)
        log(f"epoch {ep + 1}/{epochs}: " + ", ".join(f"{k} {v}" for k, v in row.items() if k != "epoch"))
    return history


def slot_logits_torch(model: Any, X: np.ndarray) -> np.ndarray:
    import torch

    model.eval()
    with torch.no_grad():
        return np.concatenate([model(torch.from_numpy(X[i:i + 1024].astype(np.float32)))[:, 0].numpy()
                               for i in range(0, len(X), 1024)])


def slot_accuracy(logits: np.ndarray, Y: np.ndarray, n_slots: int = 50) -> tuple[float, float]:
    """Per-slot accuracy and rack exact match (consecutive groups of ``n_slots`` are one frame)."""
    ok = (logits > 0) == (Y > 0.5)
    return round(float(ok.mean()), 5), round(float(ok.reshape(-1, n_slots).all(axis=1).mean()), 4)


def export_slot_model(model: Any, path: Path, X: np.ndarray) -> float:
    """ONNX export (dynamic batch) and the largest |logit| difference to PyTorch on ``X``."""
    import torch

    from cellsight.models.runtime import OnnxModel

    model.eval()
    torch.onnx.export(model, torch.from_numpy(X[:2].astype(np.float32)), str(path), input_names=["patches"],
                      output_names=["logits"], dynamic_axes={"patches": {0: "n"}, "logits": {0: "n"}},
                      opset_version=17, dynamo=False)
    return float(np.abs(slot_logits_torch(model, X) - OnnxModel(path).run(X)[:, 0]).max())


def train_slots(out_dir: str | Path, n_train: int = 800, n_val: int = 240, epochs: int = 6, batch: int = 256,
                lr: float = 2e-3, seed: int = 0, progress: Callable | None = None, log: Callable = print
                ) -> dict[str, Any]:
    """Train the rack-aligned slot model on simulated scans; writes occupancy_slots.onnx, metrics.json and
    MODEL_CARD.md to ``out_dir``."""
    import torch

    from cellsight.cells.tuberack.learned import build_slot_model

    torch.manual_seed(seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    Xtr, Ytr, fail_tr = generate_slots(n_train, TRAIN_SEED, TRAIN_RACK_COLORS, progress)
    Xva, Yva, fail_va = generate_slots(n_val, VAL_SEED, None, progress)
    t_data = time.time() - t0
    log(f"{len(Xtr)} training patches ({fail_tr} of {n_train} scans not localised), {len(Xva)} validation "
        f"({fail_va} of {n_val} not localised)")
    model = build_slot_model()

    def evaluate(m: Any) -> dict[str, Any]:
        acc, exact = slot_accuracy(slot_logits_torch(m, Xva), Yva)
        return {"val_slot_accuracy": acc, "val_exact_match": exact}

    history = fit_bce(model, torch.from_numpy(Xtr), torch.from_numpy(Ytr), epochs, batch, lr, seed, evaluate, log,
                      augment=dihedral)
    t_train = time.time() - t0 - t_data
    onnx_path = out / "occupancy_slots.onnx"
    parity = export_slot_model(model, onnx_path, Xva[:512])
    from cellsight.models.runtime import OnnxModel

    acc, exact = slot_accuracy(OnnxModel(onnx_path).run(Xva)[:, 0], Yva)
    metrics = {
        "design": "slots", "val_slot_accuracy": acc, "val_exact_match": exact, "onnx_torch_max_abs_diff": parity,
        "n_train": n_train, "n_val": n_val, "train_not_localised": fail_tr, "val_not_localised": fail_va,
        "train_patches": int(len(Xtr)), "epochs": epochs, "batch": batch, "lr": lr, "seed": seed,
        **_run_record(model, onnx_path, t_data, t_train, history),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_slot_card(out / "MODEL_CARD.md", metrics)
    return metrics


def _run_record(model: Any, onnx_path: Path, t_data: float, t_train: float, history: list) -> dict[str, Any]:
    """The metrics fields every occupancy training run records (seeds, timing, size, history, versions)."""
    import torch

    return {"train_seed": TRAIN_SEED, "val_seed": VAL_SEED, "train_rack_colors": list(TRAIN_RACK_COLORS),
            "data_s": round(t_data, 1), "train_s": round(t_train, 1),
            "params": sum(p.numel() for p in model.parameters()), "onnx_bytes": onnx_path.stat().st_size,
            "history": history, "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__}


def write_slot_card(path: Path, m: dict[str, Any]) -> None:
    from cellsight.cells.tuberack.learned import SLOT_GRID_MM, SLOT_PATCH

    path.write_text(f"""# occupancy_slots.onnx — learned tube-rack occupancy, rack-aligned

- **Task**: is a tube in this slot? One logit per slot from a {SLOT_PATCH} x {SLOT_PATCH} patch
  ({SLOT_PATCH * SLOT_GRID_MM:g} mm) of the top-down height map centred on the slot. The rack is localised first
  (`localize_rack`), depth points are mapped into the rack frame and rasterised at {SLOT_GRID_MM:g} mm (channel 0:
  highest point per cell above the plate / 30 mm, clipped to [-1, 3]; channel 1: a point fell there)
  (`cellsight.cells.tuberack.learned.slot_inputs`). Input (n, 2, {SLOT_PATCH}, {SLOT_PATCH}), output (n, 1).
- **Data**: {m['n_train']} simulated global views (seed {m['train_seed']}, D405-like depth, 640x480 and 848x480,
  0-50 tubes of 1-4 types, rack pose noise +-10 mm / +-4 deg, camera tilt +-2 deg, tubes leaning to their limit;
  rack colours {', '.join(m['train_rack_colors'])} — green held out) -> {m['train_patches']} slot patches
  ({m['train_not_localised']} scans without a localised rack left out), each turned / mirrored at random
  (8 symmetries). Validation: {m['n_val']} scans from seed {m['val_seed']}, all rack colours.
- **Training**: `cellsight train occupancy --out DIR` (AdamW, one-cycle lr {m['lr']}, batch {m['batch']} patches,
  {m['epochs']} epochs, torch seed {m['seed']}, torch {m['torch']}, CPU). Data {m['data_s']} s + training
  {m['train_s']} s on the 2-core CI-class machine, {m['date']}.
- **Size**: {m['params']} parameters, {m['onnx_bytes'] / 1e6:.2f} MB ONNX.
- **Validation** (ONNX): per-slot accuracy {m['val_slot_accuracy']:.4f}, rack exact match {m['val_exact_match']:.3f}
  ({m['val_not_localised']} validation scans not localised, left out); ONNX vs PyTorch max |logit difference|
  {m['onnx_torch_max_abs_diff']:.2e}.
- **Limits**: trained on simulated depth only. Needs metric depth and a localised rack; RGB-only frames go to the
  whole-frame model (`occupancy_cnn.onnx`, the paper's design) through Depth Anything V2.
""")


# --- fine-tuning on recorded frames (``cellsight train occupancy --finetune DATASET_DIR``) ----------------------


def slot_model_from_onnx(path: str | Path) -> Any:
    """The PyTorch slot model with the weights of an exported ONNX file (the model has no BatchNorm, so every
    convolution and linear layer maps one to one, in graph order)."""
    import onnx
    import torch
    from onnx import numpy_helper

    from cellsight.cells.tuberack.learned import build_slot_model
    from cellsight.core.errors import InputError

    try:
        m = onnx.load(str(path))
    except Exception as e:  # a missing, truncated or foreign file
        raise InputError(f"{path}: not a loadable ONNX model ({e.__class__.__name__})") from None
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    params = [(n.input[1], n.input[2]) for n in m.graph.node if n.op_type in ("Conv", "Gemm") and len(n.input) > 2]
    if not params or params[0][0] not in init:
        raise InputError(f"{path}: not an occupancy slot model export")
    model = build_slot_model(width=int(init[params[0][0]].shape[0]))
    layers = [mod for mod in model.modules() if isinstance(mod, (torch.nn.Conv2d, torch.nn.Linear))]
    if len(layers) != len(params):
        raise InputError(f"{path}: not an occupancy slot model export ({len(params)} layers, expected {len(layers)})")
    with torch.no_grad():
        for (w_name, b_name), layer in zip(params, layers):
            w = torch.from_numpy(init[w_name].copy())
            if w.shape != layer.weight.shape:
                raise InputError(f"{path}: weight {w_name} is {tuple(w.shape)}, expected {tuple(layer.weight.shape)}")
            layer.weight.copy_(w)
            layer.bias.copy_(torch.from_numpy(init[b_name].copy()))
    return model.eval()


@dataclass
class Recorded:
    """Labelled frames of recorded datasets as slot-model inputs. ``X`` / ``Y`` hold the patches and labels of the
    frames whose rack was localised; ``frame_of`` maps each patch to its frame; ``Y_frames`` has every frame's
    labels (localised or not) so accuracies count a frame without a rack as the pipeline reports it (all
    empty)."""

    X: np.ndarray
    Y: np.ndarray
    frame_of: np.ndarray
    Y_frames: list[np.ndarray]
    localised: np.ndarray
    episodes: list[str]
    paths: list[str]


def load_recorded(dirs: list[Path], progress: Callable | None = None) -> Recorded:
    """Labelled frame folders (``gt.json`` beside ``camera.json``) under ``dirs``; the rack of a frame is the one in
    its run's ``collect.json`` (the standard 5x10 rack without one). The episode of a frame is the folder holding
    collect.json, else the frame's parent."""
    from cellsight.core.errors import InputError
    from cellsight.core.frame import load_frame
    from cellsight.core.rack import RackModel
    from cellsight.hw.collect import dataset_frames

    items = [it for d in dirs for it in dataset_frames(d)]
    if not items:
        raise InputError(f"no labelled frames (gt.json beside camera.json) under {', '.join(map(str, dirs))}")
    racks: dict[str, RackModel] = {}
    xs, ys, owner, y_frames, localised, episodes, paths = [], [], [], [], [], [], []
    it = enumerate(items)
    if progress is not None:
        it = progress(it, len(items), f"reading {len(items)} recorded frames")
    for i, (d, gt) in it:
        ep = next((p for p in d.parents if (p / "collect.json").is_file()), None)
        key = str(ep or d.parent)
        if key not in racks:
            cfg = json.loads((ep / "collect.json").read_text()) if ep else {}
            racks[key] = RackModel.from_dict(cfg["rack"], str(ep / "collect.json")) if "rack" in cfg \
                else RackModel.standard()
        rack = racks[key]
        occ = np.asarray(gt["occupancy"], np.float32)
        if occ.shape != rack.shape:
            raise InputError(f"{d}/gt.json: occupancy is {'x'.join(map(str, occ.shape))}, the rack is "
                             f"{rack.rows}x{rack.cols}")
        frame = load_frame(d)
        if frame.depth_m is None:
            raise InputError(f"{d}: no depth.png (the occupancy model reads depth)")
        x = localized_slots(frame, rack)
        y_frames.append(occ.reshape(-1))
        localised.append(x is not None)
        if x is not None:
            xs.append(x)
            ys.append(occ.reshape(-1))
            owner.append(np.full(len(x), i))
        episodes.append(key)
        paths.append(str(d))
    P = xs[0].shape[-1] if xs else 0
    return Recorded(np.concatenate(xs) if xs else np.zeros((0, 2, P, P), np.float32),
                    np.concatenate(ys) if ys else np.zeros(0, np.float32),
                    np.concatenate(owner) if owner else np.zeros(0, int), y_frames, np.asarray(localised),
                    episodes, paths)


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


def frame_accuracy(rec: Recorded, frames: np.ndarray, logits: np.ndarray) -> tuple[float, float]:
    """Per-slot accuracy and exact match over the selected frames (bool mask); ``logits`` are those of the patches
    of the selected, localised frames, in order. A frame without a localised rack predicts every slot empty."""
    sel = np.flatnonzero(frames)
    pred: dict[int, np.ndarray] = {}
    patch_sel = np.isin(rec.frame_of, sel)
    owners = rec.frame_of[patch_sel]
    for f in np.unique(owners):
        pred[int(f)] = logits[owners == f] > 0
    right = total = exact = 0
    for f in sel:
        y = rec.Y_frames[f] > 0.5
        p = pred.get(int(f), np.zeros_like(y))
        right += int((p == y).sum())
        total += y.size
        exact += int(np.array_equal(p, y))
    return round(right / max(total, 1), 5), round(exact / max(len(sel), 1), 4)


def finetune(dataset_dirs: list[str | Path], out_dir: str | Path, epochs: int = 6, batch: int = 128,
             lr: float = 5e-4, holdout: float = 0.2, seed: int = 0, base_model: str | Path | None = None,
             progress: Callable | None = None, log: Callable = print) -> dict[str, Any]:
    """Continue training the shipped slot model on recorded frames; before/after on a held-out split.

    Writes ``occupancy_slots.onnx``, ``metrics.json`` and ``MODEL_CARD.md`` to ``out_dir`` (never over the shipped
    model)."""
    import torch

    from cellsight.cells.tuberack.learned import SLOT_MODEL_FILE
    from cellsight.core.errors import NoDataError, UsageError
    from cellsight.models.runtime import MODELS_DIR, OnnxModel

    base = Path(base_model) if base_model else MODELS_DIR / SLOT_MODEL_FILE
    out = Path(out_dir)
    if out.resolve() == base.parent.resolve():
        raise UsageError(f"--out {out} is the base model's folder; write the fine-tuned model elsewhere")
    torch.manual_seed(seed)
    t0 = time.time()
    rec = load_recorded([Path(d) for d in dataset_dirs], progress)
    test, how = split_holdout(rec.episodes, holdout)
    n_frames = len(rec.episodes)
    tr_patch, te_patch = ~test[rec.frame_of], test[rec.frame_of]
    if not tr_patch.any():
        raise NoDataError("the rack was localised in none of the training frames")
    log(f"{n_frames} frames: {int((~test).sum())} for training, {int(test.sum())} held out ({how}); "
        f"{int((~rec.localised).sum())} without a localised rack")
    base_net = OnnxModel(base)

    def run_onnx(net: OnnxModel, sel: np.ndarray) -> np.ndarray:
        return net.run(rec.X[sel])[:, 0] if sel.any() else np.zeros(0, np.float32)

    before = frame_accuracy(rec, test, run_onnx(base_net, te_patch))
    before_train = frame_accuracy(rec, ~test, run_onnx(base_net, tr_patch))
    log(f"before: held-out slot accuracy {before[0]:.4f}, exact {before[1]:.3f}")
    model = slot_model_from_onnx(base)
    Xte = rec.X[te_patch]

    def evaluate(m: Any) -> dict[str, Any]:
        acc, exact = frame_accuracy(rec, test, slot_logits_torch(m, Xte) if len(Xte) else np.zeros(0))
        return {"heldout_slot_accuracy": acc, "heldout_exact_match": exact}

    t1 = time.time()
    history = fit_bce(model, torch.from_numpy(rec.X[tr_patch]), torch.from_numpy(rec.Y[tr_patch]), epochs, batch,
                      lr, seed, evaluate, log, pct_start=0.15, augment=dihedral)
    t_train = time.time() - t1
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = out / "occupancy_slots.onnx"
    parity = export_slot_model(model, onnx_path, rec.X[:256])
    after = frame_accuracy(rec, test, run_onnx(OnnxModel(onnx_path), te_patch))
    metrics = {
        "design": "slots", "base_model": str(base), "datasets": [str(d) for d in dataset_dirs], "frames": n_frames,
        "train_frames": int((~test).sum()), "heldout_frames": int(test.sum()), "split": how,
        "not_localised_frames": int((~rec.localised).sum()),
        "heldout_episodes": sorted(set(np.asarray(rec.episodes)[test].tolist())),
        "before": {"heldout_slot_accuracy": before[0], "heldout_exact_match": before[1],
                   "train_slot_accuracy": before_train[0]},
        "after": {"heldout_slot_accuracy": after[0], "heldout_exact_match": after[1]},
        "onnx_torch_max_abs_diff": parity, "epochs": epochs, "batch": batch, "lr": lr, "seed": seed,
        "holdout": holdout, "load_s": round(t1 - t0, 1), "train_s": round(t_train, 1), "history": history,
        "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_finetune_card(out / "MODEL_CARD.md", metrics)
    log(f"after: held-out slot accuracy {after[0]:.4f}, exact {after[1]:.3f}")
    return metrics


def write_finetune_card(path: Path, m: dict[str, Any]) -> None:
    path.write_text(f"""# occupancy_slots.onnx — fine-tuned on recorded frames

- **Base**: `{m['base_model']}` (the shipped sim-trained slot model), same input and output (see its MODEL_CARD.md).
- **Data**: {m['frames']} labelled frames from {', '.join(m['datasets'])}; {m['train_frames']} for training
  (slot patches turned / mirrored at random), {m['heldout_frames']} held out ({m['split']});
  {m['not_localised_frames']} frames without a localised rack (not trained on; counted as all-empty when held out).
- **Training**: `cellsight train occupancy --finetune ...` (AdamW, one-cycle lr {m['lr']}, batch {m['batch']}
  patches, {m['epochs']} epochs, torch seed {m['seed']}, torch {m['torch']}, CPU): {m['train_s']} s, {m['date']}.
- **Held-out per-slot accuracy**: {m['before']['heldout_slot_accuracy']:.4f} before ->
  **{m['after']['heldout_slot_accuracy']:.4f}** after (rack exact match {m['before']['heldout_exact_match']:.3f} ->
  {m['after']['heldout_exact_match']:.3f}); ONNX vs PyTorch max |logit difference|
  {m['onnx_torch_max_abs_diff']:.2e}.
- **Use**: to deploy it, replace `models/occupancy_slots/occupancy_slots.onnx` in your installation (the learned
  pipeline reads that file). The shipped model is never overwritten.
""")
