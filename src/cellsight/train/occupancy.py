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
