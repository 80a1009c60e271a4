"""``cellsight bench disassembly-parts``: HDD part instance segmentation, the HDD paper's Table 1 columns (COCO
mask AP, AP50, AP75, AP_s / AP_m / AP_l, COCO scale 0-100) on held-out simulated drives, per-class AP, and the
damaged / occluded drives reported separately (the paper's Fig. 7).

Held out from training (``train/parts.py``): drives of ``EVAL_SEED`` (never rendered for training), brands
``HELDOUT_BRANDS`` (brand_f, brand_g) only, damaged with p = 0.4 (a bent lid on lid_on drives: the held-out
damage setting; a missing part at lid_off .. no_head_stack) and a removed part lying on top with p = 0.4 (stages
after lid_off). Drive i is at stage ``STAGES[i % 6]`` so every stage is equally represented. Frames
are rendered at 1024 x 768 (the issue's 1024-px image) and the model resizes them; masks are scored at 1024 x 768.
Ground truth: every part instance with >= 50 visible pixels (``segment.data.MIN_PIXELS``), as in training.

Subsets (images): ``clean`` (no damage, nothing on top), ``damaged`` (bent lid or missing part), ``bent_lid``,
``occluded`` (a removed part lying on the drive), plus per stage and per brand.

``appearance`` (issue #22 item 5): ``classic`` renders the held-out drives in the look the shipped models were
trained on (the in-distribution row, today's figures); ``shifted`` renders the same drives in the held-out look of
``sim/scenes/hdd_appearance.py`` (background families, lighting model and camera responses never used in
training); ``both`` scores the two and reports the gap (relative drop of mask AP), the number to shrink.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.bench.hdd_appearance import appearance_gap, check_appearance, scenes_dir
from cellsight.core.errors import InputError, UsageError
from cellsight.train.parts import HELDOUT_BRANDS, HELDOUT_DAMAGE, VARIANTS, check_variant

EVAL_SEED = 540_000
EVAL_DAMAGED_P = 0.4
EVAL_MISPLACED_P = 0.4
EVAL_IMAGE_SIZE = (1024, 768)
DRIVES, QUICK_DRIVES = 60, 12
PAPER = {"Mask-RCNN R101": 41.2, "MobV1-RCNN": 56.2, "Cas-RCNN R101": 61.3}
TARGETS = {"mask_ap": 70.0, "ms_per_1024px_image": 300.0}


#: COCO AP is computed over all detections down to this score (as `bench masknet` does); the model's own threshold
#: is for the predicates.
AP_CONF = 0.01


def eval_scene_config(image_size: tuple[int, int] = EVAL_IMAGE_SIZE, sensor: str = "d405",
                      appearance: str = "classic") -> Any:
    from cellsight.sim.scenes.hdd import HddConfig

    return HddConfig(brands=HELDOUT_BRANDS, damaged_p=EVAL_DAMAGED_P, misplaced_p=EVAL_MISPLACED_P,
                     image_size=image_size, sensor=sensor, appearance=appearance)


def resolve_model(model: str | Path | None, variant: str | None) -> tuple[Path, str]:
    """(model folder, variant): ``model`` defaults to the shipped ``cellsight/models/parts_<variant>``; a given
    ``variant`` must match the model's own (read from its masknet.json)."""
    from cellsight.cells.disassembly.parts import MODELS_DIR
    from cellsight.segment.masknet.infer import load_model_config

    if variant is not None:
        check_variant(variant)
    if model is None:
        folder = MODELS_DIR / f"parts_{variant or 'rgb'}"
        if not (folder / "masknet.onnx").is_file():
            raise InputError(f"no shipped parts model in {folder}; train one with `cellsight train parts --variant "
                             f"{variant or 'rgb'} --out DIR` and pass --model DIR")
    else:
        folder = Path(model)
        if not folder.is_dir():
            raise InputError(f"{folder}: no such model folder")
    cfg, _, _ = load_model_config(folder)
    own = cfg.modalities
    if own not in VARIANTS:
        raise InputError(f"{folder}: unknown modalities {own!r}")
    if variant is not None and variant != own:
        raise UsageError(f"{folder} is the {own} variant, but --variant {variant} was asked")
    return folder, own


def ap100(v: float | None) -> float | None:
    return None if v is None else round(100 * float(v), 2)


def _table(m: dict[str, Any]) -> dict[str, Any]:
    return {"mask_ap": ap100(m["map"]), "ap50": ap100(m["map50"]), "ap75": ap100(m["map75"]),
            "ap_s": ap100(m["ap_small"]), "ap_m": ap100(m["ap_medium"]), "ap_l": ap100(m["ap_large"])}


def render_eval(out: Path, n: int, view: str, image_size: tuple[int, int] = EVAL_IMAGE_SIZE,
                progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
                appearance: str = "classic") -> list[Path]:
    """Held-out drives ``scenes_dir(out, appearance)/drive_NNNNN`` (only ``view`` rendered; kept for a rerun)."""
    from dataclasses import replace

    from cellsight.sim.scenes.hdd import write_hdd_scene
    from cellsight.sim.scenes.hdd_parts import STAGES

    cfg = eval_scene_config(image_size, appearance=appearance)
    scenes = []
    it: Iterable[int] = range(n) if progress is None else progress(range(n), n,
                                                                   f"rendering {n} held-out drives ({appearance})")
    for i in it:
        p = scenes_dir(out, appearance) / f"drive_{i:05d}"
        if not (p / "gt.json").is_file() or not (p / view).is_dir():
            write_hdd_scene(p, EVAL_SEED, i, replace(cfg, stages=(STAGES[i % len(STAGES)],)), views=(view,))
        scenes.append(p)
    return scenes


def run(out: str | Path, model: str | Path | None = None, variant: str | None = None, drives: int = DRIVES,
        quick: bool = False, image_size: tuple[int, int] = EVAL_IMAGE_SIZE,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
        segmenter: Any = None, conf: float | None = AP_CONF, appearance: str = "classic") -> dict[str, Any]:
    """Render, segment and score; returns the summary (also the caller's summary.json). APs on COCO's 0-100.
    ``segmenter`` (anything with ``segment(frame) -> Instances`` in the 12 model classes) replaces the model's
    MaskNetSegmenter: other backends, or an oracle in the tests. ``conf``: lowest score kept (default ``AP_CONF``,
    all detections as COCO scores them; None keeps the model's own threshold, as `analyze` runs it).
    ``appearance`` (``bench.hdd_appearance.BENCH_APPEARANCES``): with ``both`` the summary is the classic one plus
    ``by_appearance`` (both rows), ``mask_ap_in_distribution``, ``mask_ap_shifted`` and ``appearance_gap``."""
    if check_appearance(appearance) != "both":
        return _run_one(out, model, variant, drives, quick, image_size, progress, segmenter, conf, appearance)
    rows = {a: _run_one(out, model, variant, drives, quick, image_size, progress, segmenter, conf, a)
            for a in ("classic", "shifted")}
    table = {a: {"images": r["drives"], **{k: r[k] for k in ("mask_ap", "ap50", "ap75", "ap_s", "ap_m", "ap_l")},
                 "subsets": r["subsets"], "per_class": r["per_class"], "ms_per_image_median": r["ms_per_image_median"]}
             for a, r in rows.items()}
    return {**rows["classic"], "appearance": "both", "by_appearance": table,
            "mask_ap_in_distribution": rows["classic"]["mask_ap"], "mask_ap_shifted": rows["shifted"]["mask_ap"],
            "appearance_gap": appearance_gap({a: r["mask_ap"] for a, r in rows.items()})}


def _run_one(out: str | Path, model: str | Path | None, variant: str | None, drives: int, quick: bool,
             image_size: tuple[int, int], progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None,
             segmenter: Any, conf: float | None, appearance: str) -> dict[str, Any]:
    from cellsight.core.classes import HDD_PARTS
    from cellsight.core.frame import load_frame
    from cellsight.io.labelled import load_sample
    from cellsight.segment.masknet.infer import MaskNetSegmenter
    from cellsight.segment.metrics import coco_mask_map, draw_pr_curves, pr_curve

    folder, variant = resolve_model(model, variant)
    view, _ = VARIANTS[variant]
    n = min(drives, QUICK_DRIVES) if quick else drives
    if n < 1:
        raise UsageError(f"--drives must be at least 1, got {drives}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = render_eval(out, n, view, image_size, progress, appearance)
    seg = MaskNetSegmenter(folder, conf=conf) if segmenter is None else segmenter
    names = HDD_PARTS.names
    preds, gts, meta, ms = [], [], [], []
    it: Iterable[Path] = scenes if progress is None else progress(scenes, len(scenes), "segmenting")
    for p in it:
        fdir = p / view
        frame = load_frame(fdir) if view == "rgbd" else load_frame(fdir, check_depth=False)
        s = load_sample(fdir, HDD_PARTS.class_map)
        gt = json.loads((p / "gt.json").read_text())
        if not ms:
            seg.segment(frame)  # warm-up: the first run allocates
        t0 = time.perf_counter()
        pred = seg.segment(frame)
        ms.append((time.perf_counter() - t0) * 1000)
        preds.append(pred)
        gts.append((s.masks, s.class_ids))
        meta.append({"stage": gt["stage"], "brand": gt["brand"], "damaged": gt["damaged"],
                     "misplaced": any(i.get("misplaced") for i in gt["instances"])})
    overall = coco_mask_map(preds, gts, names)

    def subset(sel: list[int]) -> dict[str, Any]:
        if not sel:
            return {"images": 0}
        m = coco_mask_map([preds[i] for i in sel], [gts[i] for i in sel], names)
        return {"images": len(sel), "instances": int(sum(len(gts[i][1]) for i in sel)), **_table(m)}

    idx = range(len(meta))
    subsets = {"clean": subset([i for i in idx if not meta[i]["damaged"] and not meta[i]["misplaced"]]),
               "damaged": subset([i for i in idx if meta[i]["damaged"]]),
               HELDOUT_DAMAGE: subset([i for i in idx if meta[i]["damaged"] == HELDOUT_DAMAGE]),
               "occluded": subset([i for i in idx if meta[i]["misplaced"]])}
    by_stage = {st: subset([i for i in idx if meta[i]["stage"] == st])
                for st in sorted({m["stage"] for m in meta})}
    by_brand = {b: subset([i for i in idx if meta[i]["brand"] == b]) for b in sorted({m["brand"] for m in meta})}
    per_class = {k: {"ap": ap100(v["map"]), "ap50": ap100(v["map50"]),
                     "instances": int(sum((g[1] == c).sum() for g in gts))}
                 for c, (k, v) in enumerate(overall["per_class"].items())}
    curves = [pr_curve(preds, gts, 0.5, c, names[c]) for c in range(len(names))
              if any((g[1] == c).any() for g in gts)]
    png = out / ("pr_curves.png" if appearance == "classic" else f"pr_curves_{appearance}.png")
    plots = [str(draw_pr_curves(png, curves, f"Parts ({variant}), mask IoU 0.5, held-out, {appearance}"))
             ] if curves else []
    in_size = list(seg.config.input_size) if hasattr(seg, "config") else None
    used_conf = seg.decode_config.conf if hasattr(seg, "decode_config") else None
    return {"benchmark": "disassembly-parts", "appearance": appearance, "variant": variant, "view": view,
            "model": str(folder),
            "drives": n, "quick": quick, "seed": EVAL_SEED, "brands": list(HELDOUT_BRANDS),
            "damaged_p": EVAL_DAMAGED_P, "misplaced_p": EVAL_MISPLACED_P, "heldout_damage": HELDOUT_DAMAGE,
            "image_size": list(image_size), "model_input_size": in_size, "conf": used_conf,
            "gt_instances": int(sum(len(g[1]) for g in gts)), "scale": "COCO 0-100", **_table(overall),
            "per_class": per_class, "subsets": subsets, "by_stage": by_stage, "by_brand": by_brand,
            "ms_per_image_median": round(float(np.median(ms)), 1), "ms_per_image_max": round(float(np.max(ms)), 1),
            "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
            "paper_mask_ap": PAPER, "targets": TARGETS, "plots": plots}
