"""``cellsight train screws``: the screw / artefact classifier ensemble (two small CNNs) on simulated candidate
crops, exported to ONNX with a MODEL_CARD.md and the paper's Table 2 confusion matrix on held-out drives.

Reproducible: training drives from seed ``TRAIN_SEED``, validation from ``VAL_SEED`` (the benchmark uses its own
``EVAL_SEED``); candidates are the detector's own (Hough + blobs, every scale hypothesis), labelled screw when
their box IoU with a visible GT head is >= 0.5; torch is seeded.
"""

from __future__ import annotations

import json
import shutil
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.cells.disassembly.screw_centers import R_REF
from cellsight.cells.disassembly.screws import CROP, CROP_SCALE, normalise_crops
from cellsight.train.screw_data import labelled_candidates

TRAIN_SEED, VAL_SEED = 310_000, 320_000
#: The look of the training and validation drives (``sim/scenes/hdd_appearance.py``): domain randomisation by
#: default. The shipped models were trained on ``classic`` (``--appearance classic`` reproduces them).
TRAIN_APPEARANCE = "randomised"
#: Stages with screws or screw-like artefacts, weighted toward the screw stages.
TRAIN_STAGES = ("pcb", "lid_on", "lid_off", "lid_on", "lid_off", "pcb", "bay", "no_platters")


def build_model(kind: str) -> Any:
    """"a": plain conv net (24-48-96); "b": depthwise-separable residual net with dropout (Xception-like)."""
    import torch.nn as nn

    def sep(cin: int, cout: int) -> nn.Sequential:
        return nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False),
                             nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    if kind == "a":
        return nn.Sequential(
            nn.Conv2d(3, 24, 3, padding=1), nn.BatchNorm2d(24), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(24, 48, 3, padding=1), nn.BatchNorm2d(48), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(48, 96, 3, padding=1), nn.BatchNorm2d(96), nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(0.2), nn.Linear(96, 1))
    return nn.Sequential(
        nn.Conv2d(3, 24, 3, stride=2, padding=1), nn.BatchNorm2d(24), nn.ReLU(inplace=True),
        sep(24, 48), sep(48, 48), nn.MaxPool2d(2), sep(48, 96), sep(96, 96),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(0.4), nn.Linear(96, 1))


def ensure_drives(n: int, seed: int, root: Path, progress: Callable | None = None,
                  appearance: str = TRAIN_APPEARANCE) -> list[Path]:
    """Drive i of ``seed`` (top camera) at ``root/scene_{i:05d}`` in ``appearance``, rendered unless it is there
    already."""
    from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

    out = []
    it = range(n) if progress is None else progress(range(n), n, f"simulating {n} drives (seed {seed})")
    for i in it:
        p = root / f"scene_{i:05d}"
        if not (p / "gt.json").is_file():
            cfg = HddConfig(stages=(TRAIN_STAGES[i % len(TRAIN_STAGES)],), appearance=appearance)
            write_hdd_scene(p, seed, i, cfg, views=("top",))
        out.append(p)
    return out


def generate(scenes: list[Path], centers: Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Labelled candidate crops of the drives (``centers``: a folder with the heatmap network, whose peaks are
    candidates too)."""
    X, Y = [], []
    for p in scenes:
        x, y, _ = labelled_candidates(p, centers=centers)
        X.append(x)
        Y.append(y)
    return np.concatenate(X), np.concatenate(Y)


# --- the centre-heatmap network (trained first: its peaks are candidates for the classifier) --------------------

CENTER_CROP = 192  # training crops of the rescaled image, pixels (the network is fully convolutional)


def center_targets(scene: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Network input (3, h, w) of a drive's top image, targets (3, h/STRIDE, w/STRIDE): Gaussian centre heatmap,
    log radius in cells at each centre (NaN elsewhere), loss weight (0 around heads less than 30 % visible: neither
    screw nor background), GT (N, 3) in input pixels, and the scale."""
    from cellsight.cells.disassembly.screw_centers import STRIDE, input_scale, net_input, to_cell
    from cellsight.cells.disassembly.screws import ScrewConfig, radius_range, work_distance_m
    from cellsight.train.screw_data import gt_screws_px, load_top

    f, gt, vis = load_top(scene)
    s = input_scale(radius_range(f.intrinsics, work_distance_m(f), ScrewConfig()))
    x = net_input(f.rgb, s)[0]
    H, W = x.shape[1] // STRIDE, x.shape[2] // STRIDE
    heat = np.zeros((H, W), np.float32)
    logr = np.full((H, W), np.nan, np.float32)
    weight = np.ones((H, W), np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    every = gt_screws_px(gt, f.intrinsics, f.T_world_camera, None)
    for u, v, r in every:  # heads barely in view: ignore
        cu, cv_ = to_cell(u, s), to_cell(v, s)
        weight[(xx - cu) ** 2 + (yy - cv_) ** 2 <= (1.5 * max(r * s / STRIDE, 1.0)) ** 2] = 0.0
    for u, v, r in vis:
        cu, cv_ = to_cell(u, s), to_cell(v, s)
        rc = r * s / STRIDE
        sigma = max(0.6, rc / 2.5)
        g = np.exp(-((xx - cu) ** 2 + (yy - cv_) ** 2) / (2 * sigma ** 2))
        heat = np.maximum(heat, g)
        iu, iv = int(round(cu)), int(round(cv_))
        if 0 <= iu < W and 0 <= iv < H:
            heat[iv, iu] = 1.0
            logr[iv, iu] = np.log(rc)
        near = (xx - cu) ** 2 + (yy - cv_) ** 2 <= (1.5 * max(rc, 1.0)) ** 2
        weight[near] = 1.0
    return x, np.stack([heat, logr, weight]), np.column_stack([(vis[:, :2] + 0.5) * s - 0.5, vis[:, 2] * s]), s


def center_loss(out: Any, target: Any) -> Any:
    """CenterNet's penalty-reduced focal loss on the heatmap (alpha 2, beta 4) + L1 on the log radius at centres."""
    import torch

    heat, logr, weight = target[:, 0], target[:, 1], target[:, 2]
    p = torch.sigmoid(out[:, 0]).clamp(1e-4, 1 - 1e-4)
    pos = heat >= 1.0
    pos_loss = -((1 - p) ** 2 * torch.log(p))[pos].sum()
    neg_loss = -(((1 - heat) ** 4) * p ** 2 * torch.log(1 - p) * weight)[~pos].sum()
    n = pos.sum().clamp(min=1)
    has_r = torch.isfinite(logr)
    r_loss = (out[:, 1][has_r] - logr[has_r]).abs().sum() / n
    return (pos_loss + neg_loss) / n + 0.5 * r_loss


def _center_batch(items: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator, batch: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Random CENTER_CROP crops (cell-aligned), flips, quarter turns and exposure jitter."""
    from cellsight.cells.disassembly.screw_centers import STRIDE

    C, c = CENTER_CROP, CENTER_CROP // STRIDE
    xs, ts = [], []
    for _ in range(batch):
        x, t = items[int(rng.integers(len(items)))]
        H, W = t.shape[1:]
        i0, j0 = int(rng.integers(0, max(1, H - c + 1))), int(rng.integers(0, max(1, W - c + 1)))
        xc = x[:, i0 * STRIDE:i0 * STRIDE + C, j0 * STRIDE:j0 * STRIDE + C]
        tc = t[:, i0:i0 + c, j0:j0 + c]
        k = int(rng.integers(4))
        xc, tc = np.rot90(xc, k, (1, 2)), np.rot90(tc, k, (1, 2))
        if rng.random() < 0.5:
            xc, tc = xc[:, :, ::-1], tc[:, :, ::-1]
        xc = xc * rng.uniform(0.75, 1.25) + rng.uniform(-0.4, 0.4)
        xs.append(np.ascontiguousarray(xc, np.float32))
        ts.append(np.ascontiguousarray(tc, np.float32))
    return np.stack(xs), np.stack(ts)


def center_recall(model: Any, items: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]], threshold: float
                  ) -> tuple[float, int]:
    """Share of visible GT heads with a heatmap peak (>= threshold) within half a radius, and the peak count."""
    import torch

    from cellsight.cells.disassembly.screw_centers import decode

    model.eval()
    hit = total = peaks = 0
    with torch.no_grad():
        for x, _, g, _ in items:
            out = model(torch.from_numpy(x[None])).numpy()
            c = decode(out, 1.0, x.shape[1:], threshold)
            peaks += len(c)
            for u, v, r in g:
                total += 1
                hit += int(len(c) > 0 and np.min(np.hypot(c[:, 0] - u, c[:, 1] - v)) <= max(0.5 * r, 1.5))
    return hit / max(total, 1), peaks


def train_centers(out: Path, train_scenes: list[Path], val_scenes: list[Path], epochs: int = 30, batch: int = 12,
                  steps_per_epoch: int = 40, lr: float = 3e-3, seed: int = 0, log: Callable = print
                  ) -> dict[str, Any]:
    """Train the heatmap network on the drives' top images; writes screw_centers.onnx to ``out``."""
    import torch

    from cellsight.cells.disassembly.screw_centers import CENTER_MODEL, build_center_model

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    t0 = time.time()
    train_items = [center_targets(p) for p in train_scenes]
    val_items = [center_targets(p) for p in val_scenes]
    items = [(x, t) for x, t, _, _ in train_items]
    model = build_center_model()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * steps_per_epoch)
    history = []
    for ep in range(epochs):
        model.train()
        tot = 0.0
        for _ in range(steps_per_epoch):
            xb, tb = _center_batch(items, rng, batch)
            opt.zero_grad()
            loss = center_loss(model(torch.from_numpy(xb)), torch.from_numpy(tb))
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach())
        row = {"epoch": ep + 1, "loss": round(tot / steps_per_epoch, 4)}
        if (ep + 1) % 5 == 0 or ep + 1 == epochs:
            rec, peaks = center_recall(model, val_items, 0.1)
            row.update({"val_recall_at_0.1": round(rec, 4), "val_peaks": peaks})
        history.append(row)
        log(f"centres epoch {ep + 1}/{epochs}: " + ", ".join(f"{k} {v}" for k, v in row.items() if k != "epoch"))
    model.eval()
    path = out / CENTER_MODEL
    x0 = torch.from_numpy(val_items[0][0][None])
    torch.onnx.export(model, x0, str(path), input_names=["image"], output_names=["heat"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "heat": {2: "hh", 3: "ww"}}, opset_version=17,
                      dynamo=False)
    from cellsight.models.runtime import OnnxModel

    with torch.no_grad():
        ref = model(x0).numpy()
    parity = float(np.abs(ref - OnnxModel(path).run(x0.numpy())).max())
    rec, peaks = center_recall(model, val_items, 0.1)
    return {"val_recall_at_0.1": round(rec, 4), "val_peaks_at_0.1": peaks, "onnx_torch_max_abs_diff": parity,
            "params": sum(p.numel() for p in model.parameters()), "onnx_bytes": path.stat().st_size,
            "epochs": epochs, "batch": batch, "steps_per_epoch": steps_per_epoch, "lr": lr,
            "train_s": round(time.time() - t0, 1), "history": history}


def augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Rotation (any angle), blur, exposure and JPEG re-encoding, per crop (the issue's augmentations)."""
    import cv2

    out = np.empty_like(x)
    for i in range(len(x)):
        img = (x[i].transpose(1, 2, 0) * 255).astype(np.uint8)
        c = img.shape[0] / 2
        img = cv2.warpAffine(img, cv2.getRotationMatrix2D((c - 0.5, c - 0.5), float(rng.uniform(0, 360)), 1.0),
                             img.shape[:2], borderMode=cv2.BORDER_REFLECT)
        if rng.random() < 0.5:
            img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.2)))
        img = np.clip(img.astype(np.float32) * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20), 0, 255).astype(np.uint8)
        if rng.random() < 0.5:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 95))])
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        out[i] = img.transpose(2, 0, 1) / 255.0
    return out


def confusion(p: np.ndarray, y: np.ndarray, thr: float = 0.5) -> dict[str, int]:
    pred, truth = p >= thr, y > 0.5
    return {"tp": int((pred & truth).sum()), "tn": int((~pred & ~truth).sum()), "fp": int((pred & ~truth).sum()),
            "fn": int((~pred & truth).sum())}


def choose_center_weight(model_dir: Path, scenes: list[Path], weights: tuple[float, float],
                         grid: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9)) -> tuple[float, dict[str, float]]:
    """The heatmap's share of the final score: the one with the best detector AP@0.5 on the validation drives
    (ties go to the smaller share; the classifier keeps at least 0.1 of the vote)."""
    from cellsight.cells.disassembly.screws import ScrewConfig, detect_screws, work_distance_m
    from cellsight.segment.metrics import circle_ap50
    from cellsight.train.screw_data import load_top

    data = [load_top(p) for p in scenes]
    gts = [g for _, _, g in data]
    aps = {}
    for w in grid:
        cfg = ScrewConfig(model_dir=model_dir, weights=weights, center_weight=w)
        dets = [detect_screws(f.rgb, f.intrinsics, z_m=work_distance_m(f), config=cfg) for f, _, _ in data]
        aps[f"{w:g}"] = round(circle_ap50(gts, dets), 4)
    best = max(grid, key=lambda w: (aps[f"{w:g}"], -w))
    return float(best), aps


def oversampled_index(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(positives, training index, reps): every crop once and the positives (``Y > 0.5``) ``reps`` times in all,
    ``reps`` bringing them to about half the negatives."""
    pos = np.flatnonzero(Y > 0.5)
    reps = max(1, int(round((len(Y) - len(pos)) / max(len(pos), 1) / 2)))  # rebalance: positives x reps
    return pos, np.concatenate([np.arange(len(Y))] + [pos] * (reps - 1)), reps


def _centre_network(out: Path, centers: bool, centers_from: str | Path | None, train_scenes: list[Path],
                    val_scenes: list[Path], center_epochs: int, seed: int, log: Callable
                    ) -> tuple[dict[str, Any] | None, Path | None, float]:
    """(its card entry, the folder holding screw_centers.onnx or None, training seconds) of the heatmap network:
    trained, reused from ``centers_from`` or, without ``centers``, none (a stale one in ``out`` is removed)."""
    from cellsight.cells.disassembly.screw_centers import CENTER_MODEL

    if centers and centers_from is not None:  # reuse a trained heatmap network (and its card entry)
        src = Path(centers_from)
        if src.resolve() != out.resolve():
            shutil.copyfile(src / CENTER_MODEL, out / CENTER_MODEL)
        prev = src / "metrics.json"
        return (json.loads(prev.read_text()).get("centers") if prev.is_file() else None), out, 0.0
    if centers:
        center_metrics = train_centers(out, train_scenes, val_scenes, center_epochs, seed=seed, log=log)
        return center_metrics, out, center_metrics["train_s"]
    if (out / CENTER_MODEL).exists():
        (out / CENTER_MODEL).unlink()  # a stale network would be used by the detector with these classifiers
    return None, None, 0.0


def _train_classifier(kind: str, Xtr: np.ndarray, Ytr: np.ndarray, idx_all: np.ndarray, Xva: np.ndarray,
                      Yva: np.ndarray, epochs: int, batch: int, lr: float, rng: np.random.Generator,
                      history: list[dict[str, Any]], log: Callable) -> Any:
    """Model ``kind`` trained on the augmented crops ``Xtr[idx_all]`` (one-cycle AdamW, BCE); appends one
    history row per epoch (loss, validation accuracy on the normalised ``Xva``)."""
    import torch

    model = build_model(kind)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * ((len(idx_all) + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    for ep in range(epochs):
        model.train()
        order = rng.permutation(idx_all)
        xs = torch.from_numpy(normalise_crops(augment(Xtr[order], rng)))
        ys = torch.from_numpy(Ytr[order])
        tot = 0.0
        for s in range(0, len(order), batch):
            opt.zero_grad()
            loss = loss_fn(model(xs[s:s + batch]).reshape(-1), ys[s:s + batch])
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(ys[s:s + batch])
        model.eval()
        with torch.no_grad():
            pv = torch.sigmoid(model(torch.from_numpy(Xva)).reshape(-1)).numpy()
        acc = float(((pv >= 0.5) == (Yva > 0.5)).mean())
        history.append({"model": kind, "epoch": ep + 1, "loss": round(tot / len(order), 5), "val_acc": round(acc, 5)})
        log(f"cnn {kind} epoch {ep + 1}/{epochs}: loss {tot / len(order):.4f}, val accuracy {acc:.4f}")
    return model


def _export_classifier(model: Any, path: Path, Xva: np.ndarray) -> dict[str, Any]:
    """ONNX export to ``path``; parity with PyTorch, file size, parameters and the validation probabilities."""
    import torch

    from cellsight.models.runtime import OnnxModel

    torch.onnx.export(model, torch.from_numpy(Xva[:2]), str(path), input_names=["crop"], output_names=["logit"],
                      dynamic_axes={"crop": {0: "n"}, "logit": {0: "n"}}, opset_version=17, dynamo=False)
    with torch.no_grad():
        ref = model(torch.from_numpy(Xva)).numpy().reshape(-1)
    got = OnnxModel(path).run(Xva).reshape(-1)
    return {"parity": float(np.abs(ref - got).max()), "bytes": path.stat().st_size,
            "params": sum(p.numel() for p in model.parameters()), "val_prob": 1 / (1 + np.exp(-got))}


def ensemble_weight(pa: np.ndarray, pb: np.ndarray, y: np.ndarray, grid: np.ndarray | None = None) -> float:
    """The weight of model "a" in the ensemble's weighted sum: the one of ``grid`` (default 0.2-0.8 in steps of 0.1,
    so that both models vote: an ensemble, as in the paper, not a model selection) with the least log-loss."""
    grid = np.linspace(0.2, 0.8, 7) if grid is None else grid
    eps = 1e-6
    nll = [float(-np.mean(y * np.log(w * pa + (1 - w) * pb + eps) + (1 - y) * np.log(1 - w * pa - (1 - w) * pb
                                                                                  + eps))) for w in grid]
    return float(grid[int(np.argmin(nll))])


def train(out_dir: str | Path, n_train: int = 240, n_val: int = 40, epochs: int = 24, batch: int = 128,
          lr: float = 3e-3, seed: int = 0, data_dir: str | Path | None = None, centers: bool = True,
          center_epochs: int = 30, centers_from: str | Path | None = None, progress: Callable | None = None,
          log: Callable = print, command: str | None = None, appearance: str = TRAIN_APPEARANCE) -> dict[str, Any]:
    """Train the centre-heatmap network (``centers``; or reuse the one in ``centers_from``), then the classifier
    ensemble on the candidates of every source, then pick the heatmap's share of the final score on the validation
    drives."""
    import torch

    from cellsight.cells.disassembly.screw_centers import CENTER_MODEL

    if centers and centers_from is not None and not (Path(centers_from) / CENTER_MODEL).is_file():
        from cellsight.core.errors import InputError

        raise InputError(f"{centers_from}: no {CENTER_MODEL} to reuse (--centers-from)")
    torch.manual_seed(seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data_dir) if data_dir else out / "data"
    t0 = time.time()
    train_scenes = ensure_drives(n_train, TRAIN_SEED, data / "train", progress, appearance)
    val_scenes = ensure_drives(n_val, VAL_SEED, data / "val", progress, appearance)
    t_render = time.time() - t0
    center_metrics, center_model, t_centers = _centre_network(out, centers, centers_from, train_scenes, val_scenes,
                                                              center_epochs, seed, log)
    t1 = time.time()
    Xtr, Ytr = generate(train_scenes, center_model)
    Xva, Yva = generate(val_scenes, center_model)
    t_data = t_render + time.time() - t1
    Xva = normalise_crops(Xva)
    rng = np.random.default_rng(seed)
    pos, idx_all, reps = oversampled_index(Ytr)
    log(f"{len(Ytr)} training crops ({len(pos)} screws, oversampled x{reps}), {len(Yva)} validation crops")
    models, history = {}, []
    for kind in ("a", "b"):
        model = _train_classifier(kind, Xtr, Ytr, idx_all, Xva, Yva, epochs, batch, lr, rng, history, log)
        models[kind] = _export_classifier(model, out / f"screw_cnn_{kind}.onnx", Xva)
    t_train = time.time() - t0 - t_data - t_centers
    w_a = ensemble_weight(models["a"]["val_prob"], models["b"]["val_prob"], Yva)
    cm = confusion(w_a * models["a"]["val_prob"] + (1 - w_a) * models["b"]["val_prob"], Yva)
    w_c, aps = choose_center_weight(out, val_scenes, (w_a, 1 - w_a)) if centers else (0.0, {})
    if centers:
        log(f"heatmap share of the score {w_c:g} (validation AP@0.5 by share: {aps})")
    metrics = {
        "command": command or "cellsight train screws --out DIR",
        "center_weight": w_c, "val_ap50_by_center_weight": aps, "centers": center_metrics,
        "val_accuracy_ensemble": round((cm["tp"] + cm["tn"]) / max(len(Yva), 1), 5), "val_confusion": cm,
        "ensemble_weights": [w_a, round(1 - w_a, 4)],
        "val_accuracy": {k: round(float(((m["val_prob"] >= 0.5) == (Yva > 0.5)).mean()), 5)
                         for k, m in models.items()},
        "onnx_torch_max_abs_diff": {k: m["parity"] for k, m in models.items()},
        "params": {k: m["params"] for k, m in models.items()}, "onnx_bytes": {k: m["bytes"] for k, m in models.items()},
        "n_train_drives": n_train, "n_val_drives": n_val, "train_crops": int(len(Ytr)), "train_screws": int(len(pos)),
        "val_crops": int(len(Yva)), "epochs": epochs, "batch": batch, "lr": lr, "seed": seed,
        "train_seed": TRAIN_SEED, "val_seed": VAL_SEED, "appearance": appearance, "data_s": round(t_data, 1),
        "train_s": round(t_train, 1),
        "history": history, "date": time.strftime("%Y-%m-%d"), "torch": torch.__version__,
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    write_card(out / "MODEL_CARD.md", metrics)
    return metrics


def write_card(path: Path, m: dict[str, Any]) -> None:
    cm = m["val_confusion"]
    path.write_text(f"""# screw_cnn_a.onnx + screw_cnn_b.onnx — screw / artefact classifier ensemble

- **Task**: is a circle candidate a screw head? Input (N, 3, {CROP}, {CROP}): a square RGB crop of {CROP_SCALE} x
  the candidate's diameter, centred on it (`cellsight.cells.disassembly.screws.crops`), contrast-normalised per
  crop (`normalise_crops`). Output: one logit per model; the detector combines the two sigmoids by a weighted sum
  ({m['ensemble_weights'][0]:.1f} / {m['ensemble_weights'][1]:.1f}, chosen on the validation crops, read from
  metrics.json), like the HDD paper's InceptionV3 + Xception ensemble.
- **Models**: "a" a plain 3-layer conv net ({m['params']['a']} parameters); "b" a depthwise-separable net with
  dropout, Xception-like ({m['params']['b']} parameters). ONNX {m['onnx_bytes']['a'] / 1e3:.0f} kB +
  {m['onnx_bytes']['b'] / 1e3:.0f} kB.
- **Data**: the detector's own candidates (Hough + blobs + heatmap peaks, radius hypotheses x0.6 / x1 / x1.6)
  on {m['n_train_drives']} simulated drives (seed {m['train_seed']}; stages pcb, lid_on, lid_off, bay, no_platters;
  all 7 brands; flat and tilted table): {m['train_crops']} crops, {m['train_screws']} screws (IoU >= 0.5 with a
  visible GT head; candidates at IoU 0.42-0.5 left out), positives oversampled; augmentation: any rotation, blur,
  exposure, JPEG. Validation: {m['val_crops']} crops from {m['n_val_drives']} drives of seed {m['val_seed']}.
- **Training**: `{m.get('command', 'cellsight train screws --out DIR')}` (AdamW, one-cycle lr {m['lr']},
  batch {m['batch']}, {m['epochs']} epochs per model, seed {m['seed']}, torch {m['torch']}, CPU). Data
  {m['data_s']} s + training {m['train_s']} s on the 2-core CI-class machine, {m['date']}.
- **Validation (Table 2 layout, ensemble, threshold 0.5)**: TP {cm['tp']}, TN {cm['tn']}, FP {cm['fp']},
  FN {cm['fn']}; accuracy {m['val_accuracy_ensemble']:.4f} (a {m['val_accuracy']['a']:.4f}, b
  {m['val_accuracy']['b']:.4f}). Paper: 988 TP, 3254 TN, 12 FP, 31 FN (99.0 %).
{textwrap.fill("- **Centre heatmap** (`screw_centers.onnx`): " + centers_line(m), 118, subsequent_indent="  ")}
- **Limits**: simulated drives only; no real photos.
""")


def centers_line(m: dict[str, Any]) -> str:
    c = m.get("centers")
    if not c:
        return "not trained (`--no-centers`); the detector runs without it."
    return (f"a small fully convolutional network ({c['params']} parameters, {c['onnx_bytes'] / 1e3:.0f} kB) on "
            f"the whole top image rescaled to a {R_REF:g} px head radius; CenterNet focal loss + log-radius L1, "
            f"{c['epochs']} epochs x {c['steps_per_epoch']} steps of {c['batch']} random {CENTER_CROP} px crops "
            f"(turns, mirrors, exposure), {c['train_s']} s. Validation: {100 * c['val_recall_at_0.1']:.1f} % of the "
            f"visible heads have a peak >= 0.1 within half a radius ({c['val_peaks_at_0.1']} peaks on "
            f"{m['n_val_drives']} drives). Its peaks are candidates, and the final score is "
            f"{1 - m['center_weight']:.1f} x classifier + {m['center_weight']:.1f} x heatmap (share chosen by "
            f"validation AP@0.5: {m['val_ap50_by_center_weight']}).")
