"""``cellsight bench masknet-ablations``: the depalletizing paper's Table 4 at lite scale.

Every variant (``ABLATIONS`` of ``segment.masknet.config``: the full lite model, a CNN backbone instead of ViT + URD,
element-wise add or concatenation instead of AFF, no DAN, RGB only, and our stride-2 prototypes switched back to
stride 4) is trained by the same ``train masknet`` code on the same simulated pallets for the same number of epochs
(seed 0, the same batch order and learning-rate schedule), then scored by ``bench masknet`` on its held-out pallets.
An equal step budget keeps the comparison fair whatever else runs on the machine (wall-clock time per variant is
reported beside it). A variant whose folder already holds a model trained with the same budget and data is not
trained again, so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cellsight.core.errors import UsageError
from cellsight.segment.masknet.config import ABLATIONS

#: What each variant changes, in the paper's Table 4 terms.
DESCRIPTIONS = {
    "full": "ViT + URD, AFF, DAN (MaskNet lite)",
    "cnn_backbone": "CNN backbone instead of ViT + URD",
    "fusion_add": "element-wise add instead of AFF",
    "fusion_concat": "concatenation + 1x1 conv instead of AFF",
    "no_dan": "without the DAN modules",
    "rgb_only": "RGB branch only (no XYZ)",
    "proto_stride4": "prototypes at stride 4 (YOLO's) instead of our stride 2",
}


def _trained(folder: Path, epochs: int, pallets: int, layers: tuple[int, int]) -> bool:
    m = folder / "metrics.json"
    if not (m.is_file() and (folder / "masknet.onnx").is_file()):
        return False
    d = json.loads(m.read_text())
    return (d.get("epochs_run") == epochs and d.get("train_frames") == 2 * pallets
            and d.get("train_layers") == list(layers))


def run(out_dir: Path, variants: Sequence[str] = tuple(ABLATIONS), epochs: int = 4, pallets: int = 160,
        val_pallets: int = 8, layers: tuple[int, int] = (1, 10), sim_data: Path | None = None,
        eval_pallets: int = 20, eval_data: Path | None = None, progress: Callable | None = None,
        log: Callable = print) -> dict[str, Any]:
    from cellsight.bench import masknet as bench
    from cellsight.train.masknet import train

    unknown = [v for v in variants if v not in ABLATIONS]
    if unknown:
        raise UsageError(f"unknown ablation {unknown[0]!r}; choose among {', '.join(ABLATIONS)}")
    if "full" not in variants:
        variants = ("full", *variants)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = Path(sim_data) if sim_data else out / "data"
    trained: dict[str, dict[str, Any]] = {}
    for v in variants:
        folder = out / v
        if _trained(folder, epochs, pallets, layers):
            log(f"{v}: already trained for {epochs} epochs in {folder}")
        else:
            log(f"{v}: training lite+{v} for {epochs} epochs ({DESCRIPTIONS[v]})")
            train(folder, f"lite+{v}" if v != "full" else "lite", n_train=pallets, n_val=val_pallets,
                  epochs=epochs, layers=layers, sim_data=sim, progress=progress, log=log)
        trained[v] = json.loads((folder / "metrics.json").read_text())
    others = [out / v for v in variants if v != "full"]
    s = bench.run(model=out / "full", extra_models=others, out_dir=out / "eval", data_dir=eval_data,
                  pallets=eval_pallets, progress=progress, with_depth=False, fps=False)
    rows = []
    for v in variants:
        key = "masknet" if v == "full" else v
        r, m = s["models"][key], trained[v]
        rows.append({"variant": v, "change": DESCRIPTIONS[v], "precision": r["precision"], "recall": r["recall"],
                     "f1": r["f1"], "map50": r["map50"], "map": r["map"], "ms_per_frame": r["ms_per_frame_median"],
                     "params": m["params"], "epochs": m["epochs_run"], "train_min": round(m["train_s"] / 60, 1)})
    summary = {"benchmark": "masknet-ablations", "epochs_per_variant": epochs, "train_pallets": pallets,
               "train_layers": list(layers), "eval_frames": s["frames"], "eval_seed": s["seed"],
               "eval_layers": s["layers"], "rows": rows, "machine": s["machine"], "date": time.strftime("%Y-%m-%d")}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def table(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table (BENCHMARKS.md)."""
    lines = ["| variant | change | P | R | F1 (IoU 0.6) | mAP@0.5 | mAP@0.5:0.95 | epochs | train min | params | "
             "ms / frame |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in summary["rows"]:
        lines.append(f"| {r['variant']} | {r['change']} | {r['precision']:.3f} | {r['recall']:.3f} | {r['f1']:.3f} | "
                     f"{r['map50']:.3f} | {r['map']:.3f} | {r['epochs']} | {r['train_min']:.1f} | "
                     f"{r['params'] / 1e6:.2f} M | {r['ms_per_frame']:.0f} |")
    return "\n".join(lines)
