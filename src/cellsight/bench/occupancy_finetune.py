"""``cellsight bench occupancy-finetune``: the tube-rack paper's sim-to-real step (Table I "dav2" vs "dav2+real")
in simulation. The "real" cell is the ``shifted`` simulated setting (lower camera, noisier D405, a green rack the
model never saw, a brighter lamp); data comes from the rearrangement collection loop (simulated camera + arm),
the shipped model is fine-tuned on <= 400 of its frames and evaluated on held-out episodes (other rack
placements and initial states). A reference run of the same protocol in the ``train`` setting shows the shipped
model's accuracy without the domain gap.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH_SEED = 920_000  # disjoint from training (500 000 / 600 000) and the occupancy benchmark (910 000)


def plan(quick: bool) -> dict[str, Any]:
    if quick:
        return {"train_episodes": 3, "train_steps": 15, "test_episodes": 2, "test_steps": 10, "ref_episodes": 1,
                "ref_steps": 10, "epochs": 2}
    return {"train_episodes": 8, "train_steps": 49, "test_episodes": 3, "test_steps": 30, "ref_episodes": 2,
            "ref_steps": 30, "epochs": 6}


def collect_episode(out: Path, index: int, steps: int, setting: str) -> tuple[Path, list[float], float]:
    """One simulated collection episode (its own seed: rack placement, initial state, moves)."""
    from cellsight.core.rack import RackModel
    from cellsight.hw.cell import CellConfig, open_cell
    from cellsight.hw.collect import collect_rearrange
    from cellsight.hw.state import random_state

    rack = RackModel.standard()
    seed = BENCH_SEED + index
    tubes = int(np.random.default_rng([seed, 1]).integers(8, 43))
    state = random_state(rack, tubes, seed)
    t0 = time.perf_counter()
    cell = open_cell("sim", "sim", rack, state, CellConfig(), seed, setting, depth_only=True)
    res = collect_rearrange(cell.camera, cell.arm, rack, state, steps, out, seed, cell.capture_pose,
                            {"camera": "sim", "arm": "sim", "sim_setting": setting, "depth_only": True})
    return out, res.motion_s, time.perf_counter() - t0


def evaluate_base(dirs: list[Path]) -> tuple[float, float, int]:
    """The shipped slot model on every frame under ``dirs``: per-slot accuracy, exact match, frames."""
    from cellsight.cells.tuberack.learned import SLOT_MODEL_FILE
    from cellsight.models.runtime import shipped
    from cellsight.train.occupancy import frame_accuracy, load_recorded

    rec = load_recorded(dirs)
    logits = shipped(SLOT_MODEL_FILE).run(rec.X)[:, 0] if len(rec.X) else np.zeros(0)
    acc, exact = frame_accuracy(rec, np.ones(len(rec.episodes), bool), logits)
    return acc, exact, len(rec.episodes)


def evaluate_frame_model(frames: list[str]) -> float | None:
    """The paper-design whole-frame model (sim only) on these frames: per-slot accuracy (None if not shipped)."""
    import json

    from cellsight.cells.tuberack.learned import MODEL_FILE, normalise_depth
    from cellsight.cells.tuberack.pipeline import learned_available
    from cellsight.core.frame import load_frame
    from cellsight.models.runtime import shipped

    if not learned_available("frame") or not frames:
        return None
    X = np.stack([normalise_depth(load_frame(f).depth_m) for f in frames])
    Y = np.stack([np.asarray(json.loads((Path(f) / "gt.json").read_text())["occupancy"]).reshape(-1)
                  for f in frames])
    return round(float(((shipped(MODEL_FILE).run(X) > 0) == (Y > 0.5)).mean()), 5)


def run(out: str | Path, quick: bool = False, progress: Any = None, log: Any = print) -> dict[str, Any]:
    from cellsight.bench.sim import cpu_name
    from cellsight.train.occupancy import finetune

    out = Path(out)
    p = plan(quick)
    n_tr, n_te = p["train_episodes"], p["test_episodes"]
    jobs = [(f"shifted/ep{i:02d}", i, p["train_steps"] if i < n_tr else p["test_steps"], "shifted")
            for i in range(n_tr + n_te)]
    jobs += [(f"train_setting/ep{i:02d}", 100 + i, p["ref_steps"], "train") for i in range(p["ref_episodes"])]
    motion: list[float] = []
    t_collect = 0.0
    it = progress(jobs, len(jobs), "collecting (simulated cell)") if progress else jobs
    for name, index, steps, setting in it:
        _, m, dt = collect_episode(out / "data" / name, index, steps, setting)
        if setting == "shifted":
            motion += m
            t_collect += dt
    ref_acc, ref_exact, ref_n = evaluate_base([out / "data" / "train_setting"])
    log(f"shipped model in the training setting: slot accuracy {ref_acc:.4f} on {ref_n} frames")
    m = finetune([out / "data" / "shifted"], out / "model", epochs=p["epochs"], holdout=n_te / (n_tr + n_te),
                 progress=progress, log=log)
    frames_shifted = m["frames"]
    heldout = [f for f in sorted(str(p) for p in (out / "data" / "shifted").glob("ep*/frames/*"))
               if any(f.startswith(e + "/") for e in m["heldout_episodes"])]
    frame_model = evaluate_frame_model(heldout)
    summary = {
        "benchmark": "occupancy-finetune", "quick": quick, "plan": p, "bench_seed": BENCH_SEED,
        "sim_only_slot_accuracy": m["before"]["heldout_slot_accuracy"],
        "finetuned_slot_accuracy": m["after"]["heldout_slot_accuracy"],
        "sim_only_exact_match": m["before"]["heldout_exact_match"],
        "finetuned_exact_match": m["after"]["heldout_exact_match"],
        "frame_model_sim_only_slot_accuracy": frame_model,
        "train_setting_slot_accuracy": ref_acc, "train_setting_exact_match": ref_exact, "train_setting_frames": ref_n,
        "finetune_frames": m["train_frames"], "heldout_frames": m["heldout_frames"],
        "collected_frames": frames_shifted, "split": m["split"],
        "collect_s": round(t_collect, 1), "collect_s_per_frame": round(t_collect / max(frames_shifted, 1), 3),
        "finetune_train_s": m["train_s"],
        "sim_arm_s_per_step": {"mean": round(float(np.mean(motion)), 2), "min": round(float(np.min(motion)), 2),
                               "max": round(float(np.max(motion)), 2)} if motion else None,
        "target": {"finetuned_slot_accuracy": 0.99, "finetune_frames_max": 400},
        "met": bool(m["after"]["heldout_slot_accuracy"] >= 0.99 and m["train_frames"] <= 400),
        "paper": {"sim_only": "0.737-0.922", "finetuned_400_real": "0.972-0.991", "s_per_step": "18.56 (13-28)"},
        "model": str(out / "model" / "occupancy_slots.onnx"),
        "machine": {"cpu": cpu_name()}, "date": time.strftime("%Y-%m-%d"),
    }
    return summary
