"""``cellsight bench ...``: reproduce paper tables and measure speed (see BENCHMARKS.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import check_outputs, say, write_json
from cellsight.cli.sim import ray_option

app = typer.Typer(help="Benchmarks (see BENCHMARKS.md).", no_args_is_help=True)


def _summary(out: Path) -> Path:
    """OUT/summary.json, checked before the bench runs (a read-only or file-as-folder --out fails first)."""
    check_outputs({"summary JSON": out / "summary.json"}, folders={"output folder": out})
    return out / "summary.json"


@app.command("sim")
def sim(
    out: Path = typer.Option(Path("bench_out/sim"), "--out", help="Folder for summary.json."),
    quick: bool = typer.Option(False, "--quick", help="Fewer frames (same code path)."),
    frames: int = typer.Option(20, "--frames", min=1, help="Frames per run."),
    runs: int = typer.Option(3, "--runs", min=1, help="Runs; the median is reported."),
    sensor: str = typer.Option("d405", "--sensor", help="Sensor model."),
    workers: int = typer.Option(1, "--workers", min=1, help="Runs at a time (processes or Ray CPUs); 1 for the "
                                "recorded single-frame latency."),
    ray: str | None = ray_option(),
) -> None:
    """Simulator speed: 640x480 global view of a full 5x10 rack (RGB + depth + labels)."""
    from cellsight.bench.sim import bench_sim

    summary = _summary(out)
    s = bench_sim(frames=min(frames, 5) if quick else frames, runs=runs, sensor=sensor, workers=workers, ray=ray)
    write_json(s, summary)
    say(f"sim bench on {s['machine']['cpu']} ({s['machine']['cores']} cores), {s['triangles']} triangles, "
        f"{s['resolution'][0]}x{s['resolution'][1]}, sensor {s['sensor']}:")
    for name, m in s["modes"].items():
        say(f"  {name:18s} {m['ms_per_frame']:7.1f} ms/frame  {m['fps']:6.1f} fps  (runs {m['runs_ms']})")
    say(f"  scene build + BVH {s['scene_build_s']:.2f} s; target {s['target_fps']:.0f} fps (full); "
        f"summary in {out / 'summary.json'}")
    p = s["parallel"]
    if workers > 1 or ray:
        say(f"  {s['runs']} runs, {workers} at a time{f' on Ray {ray}' if ray else ''}: {p['frames_per_s']:.1f} "
            f"frames/s over {p['wall_s']:.1f} s ({len(p['hosts'])} host(s))")


@app.command("tuberack-occupancy")
def tuberack_occupancy(
    out: Path = typer.Option(Path("bench_out/tuberack-occupancy"), "--out", help="Folder for summary.json."),
    quick: bool = typer.Option(False, "--quick", help="2 scenes per condition instead of 10 (same code path)."),
    n: int = typer.Option(10, "--n", min=1, help="Scenes per condition."),
    sensor: str = typer.Option("d405", "--sensor", help="Sensor model."),
    width: int = typer.Option(848, "--width", help="Image width (height 480)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Scenes at a time (processes or Ray CPUs); latencies "
                                "are timed on busy cores then."),
    ray: str | None = ray_option(),
) -> None:
    """Tube-rack paper Table I protocol: per-slot accuracy, exact match, cap error, latency; both methods."""
    from cellsight.bench.tuberack_occupancy import run
    from cellsight.cli.common import progress

    summary = _summary(out)
    s = run(2 if quick else n, sensor, (width, 480), progress=progress, workers=workers, ray=ray)
    write_json(s, summary)
    for m, ms in s["methods"].items():
        if not ms["available"]:
            say(f"{m}: not available ({next(iter(ms['conditions'].values()))['status']})")
            continue
        say(f"{m}: slot accuracy {ms['slot_accuracy']:.4%}, exact match {ms['exact_match']:.1%}, cap error "
            f"median {ms['cap_error_px_median']} px (p95 {ms['cap_error_px_p95']}), latency median "
            f"{ms['latency_ms_median']} ms (p95 {ms['latency_ms_p95']})")
        for name, r in ms["conditions"].items():
            if "scenes" in r:
                say(f"  {name:10s} acc {r['slot_accuracy']:.4f}  exact {r['exact_match']:.2f}  "
                    f"cap {r['cap_error_px_median']} px  {r['latency_ms_median']} ms  ({r['scenes']} scenes)")
    say(f"summary in {out / 'summary.json'}")


@app.command("calibration")
def calibration(
    out: Path = typer.Option(Path("bench_out/calibration"), "--out", help="Folder for summary.json."),
    quick: bool = typer.Option(False, "--quick", help="30 trials per cell instead of 200."),
    trials: int = typer.Option(200, "--trials", min=5),
) -> None:
    """Point-pair calibration sweeps (noise x pairs x outliers), every method side by side."""
    from cellsight.bench.calibration import run
    from cellsight.cli.common import progress

    summary = _summary(out)
    s = run(30 if quick else trials, progress=progress)
    write_json(s, summary)
    say("sigma  pairs outl  method          rot(deg)  trans(mm)  check RMS (mm)")
    for r in s["rows"]:
        say(f"{r['sigma_mm']:5.1f} {r['pairs']:6d} {r['outliers']:4.0%}  {r['method']:14s}  {r['rot_deg_median']:8.3f}"
            f"  {r['trans_mm_median']:9.2f}  {r['check_rms_mm_median']:8.2f} (p95 {r['check_rms_mm_p95']:.2f})")
    k = s["six_pairs_sigma1"]["kabsch"]
    say(f"6 pairs, sigma 1 mm: kabsch rot {k['rot_deg_median']:.3f} deg, trans {k['trans_mm_median']:.2f} mm; "
        f"check RMS {s['rms_ratio_kabsch_vs_pinv']:.2f} x pinv; RANSAC with 10 % outliers "
        f"{s['ransac_10pct_outliers_ratio']:.2f} x the clean case")
    say("hand-eye (15 poses), synthetic board poses: mode, robot noise, method -> rot / trans error (median)")
    for r in s["handeye"]["synthetic"]:
        say(f"  {r['mode']:11s} {r['robot_noise_mm']:4.2f} mm {r['robot_noise_deg']:4.2f} deg  {r['method']:13s}"
            f" {r['rot_deg_median']:7.4f} deg {r['trans_mm_median']:7.3f} mm  failed/inconsistent "
            f"{r['failed_or_inconsistent']}/{r['trials']}")
    say("hand-eye, rendered ChArUco runs (15 poses):")
    for r in s["handeye"]["rendered"]:
        say(f"  {r['mode']:11s} {r['method']:11s}{' *' if r['picked'] else '  '} {r['rot_deg']:7.4f} deg "
            f"{r['trans_mm']:7.3f} mm ({r['status']}, {r['poses_used']} poses)")


@app.command("tuberack-extraction")
def tuberack_extraction(
    out: Path = typer.Option(Path("bench_out/tuberack-extraction"), "--out", help="Folder for summary.json."),
    quick: bool = typer.Option(False, "--quick", help="1 scene per cell instead of 5."),
    n: int = typer.Option(5, "--n", min=1, help="Scenes per cell."),
) -> None:
    """Table II: cap-extraction success, robot motion and extraction time vs tube count; raster vs planned."""
    from cellsight.bench.tuberack_extraction import run
    from cellsight.cli.common import progress

    summary = _summary(out)
    s = run(1 if quick else n, progress=progress)
    write_json(s, summary)
    say("tubes planner  views  motion (s)  success  false caps  extraction ms/tube")
    for r in s["rows"]:
        say(f"{r['tubes']:5d} {r['planner']:8s} {r['views_mean']:5.1f} {r['motion_s_mean']:9.2f}  "
            f"{r['success']:.4f}  {r['false_caps']:10d}  {r['extraction_ms_per_tube_median']:.1f}")
    say(f"success (planned) {s['success']:.4f}; motion at 40 tubes: planned / raster = {s['motion_ratio_40']}")


@app.command("tuberack-types")
def tuberack_types(
    out: Path = typer.Option(Path("bench_out/tuberack-types"), "--out", help="Folder for summary.json."),
    quick: bool = typer.Option(False, "--quick", help="1 repetition of the cells 2x10, 3x20 and 4x30 only (the "
                               "same racks as in the full run)."),
    reps: int = typer.Option(2, "--reps", min=1),
    seed: int = typer.Option(None, "--seed", min=0, help="Scene seed of the racks (default 930000, the recorded "
                             "benchmark; another seed draws other racks, lamps and cameras)."),
    appearance: str = typer.Option("default", "--appearance", help="default, shifted (light, exposure, white "
                                   "balance, tone curve, rack colours outside the calibrated ranges) or both."),
) -> None:
    """Table III: matching and new-type accuracy with 2/3/4 known types x 10/20/30 tubes, look-alikes included."""
    from cellsight.bench.tuberack_types import APPEARANCES, CELLS, EVAL_SEED, QUICK_CELLS, run_appearances
    from cellsight.cli.common import progress
    from cellsight.core.errors import UsageError

    if appearance not in (*APPEARANCES, "both"):
        raise UsageError(f"unknown appearance {appearance!r}; choose default, shifted or both")
    summary = _summary(out)
    looks = APPEARANCES if appearance == "both" else (appearance,)
    s = run_appearances(looks, 1 if quick else reps, progress=progress, seed=EVAL_SEED if seed is None else seed,
                        cells=QUICK_CELLS if quick else CELLS)
    write_json(s, summary)
    runs = s["appearances"]
    say("known types  tubes  " + "  ".join(f"{a + ' matching':>17s}  {a + ' new-type':>17s}" for a in runs)
        + "   (paper, 4 known: matching 86.7 %, new-type 58.8 %)")
    for i, r in enumerate(s["rows"]):
        say(f"{r['known_types']:11d} {r['tubes']:6d}  " + "  ".join(
            f"{q['rows'][i]['matching_accuracy']:17.3f}  {q['rows'][i]['new_type_accuracy']:17.3f}"
            for q in runs.values()))
    for a, q in runs.items():
        say(f"{a}: mean matching {q['matching_accuracy']:.3f}, mean new-type {q['new_type_accuracy']:.3f}; worst "
            f"cell {q['worst_cell']} ({q['wall_s']:.0f} s)")
    if "gap" in s:
        say(f"gap (default - shifted): {s['gap']}")


@app.command("occupancy-finetune")
def occupancy_finetune(
    out: Path = typer.Option(Path("bench_out/occupancy-finetune"), "--out", help="Folder for data, model, summary."),
    quick: bool = typer.Option(False, "--quick", help="5 short episodes and 2 epochs instead of 11 and 6."),
) -> None:
    """Sim-to-real in simulation: collect (shifted cell) -> fine-tune the shipped slot model -> held-out
    before/after."""
    from cellsight.bench.occupancy_finetune import run
    from cellsight.cli.common import progress
    from cellsight.cli.train import _need_torch

    _need_torch()
    summary = _summary(out)
    s = run(out, quick, progress=progress, log=say)
    write_json(s, summary)
    say(f"shipped slot model, training setting: {s['train_setting_slot_accuracy']:.4f} per slot")
    if s["frame_model_sim_only_slot_accuracy"] is not None:
        say(f"paper-design whole-frame model (sim only), shifted held-out: "
            f"{s['frame_model_sim_only_slot_accuracy']:.4f} per slot")
    say(f"shifted setting, held-out ({s['heldout_frames']} frames): sim only {s['sim_only_slot_accuracy']:.4f} -> "
        f"fine-tuned on {s['finetune_frames']} frames {s['finetuned_slot_accuracy']:.4f} "
        f"(target >= 0.99: {'met' if s['met'] else 'missed'}); summary in {out / 'summary.json'}")


@app.command("disassembly-real")
def disassembly_real(
    images: Path = typer.Option(..., "--images", help="Folder of the labelled photos (PNG/JPEG)."),
    labels: Path = typer.Option(..., "--labels", help="COCO instance JSON file, or a folder of YOLO .txt labels "
                                "(class names from data.yaml or classes.txt there or up to two folders above)."),
    model: Path = typer.Option(None, "--model", help="Parts model folder (default: the shipped rgb model)."),
    out: Path = typer.Option(Path("bench_out/disassembly-real"), "--out", help="Folder for summary.json."),
    conf: float = typer.Option(0.01, "--conf", min=0.0, max=1.0, help="Lowest part score kept for AP (COCO "
                               "practice: all detections); screws are scored at the detector's own threshold."),
    seed: int = typer.Option(0, "--seed", min=0, help="Recorded only: nothing in this benchmark is random."),
) -> None:
    """Parts mask / box AP per class and screw P/R/AP@0.5 on your own labelled photos (COCO or YOLO labels)."""
    import shlex

    from cellsight.bench.disassembly_real import run
    from cellsight.cli.common import progress

    summary = _summary(out)
    argv = ["cellsight", "bench", "disassembly-real", "--images", str(images), "--labels", str(labels),
            *(["--model", str(model)] if model is not None else []), "--out", str(out), "--conf", f"{conf:g}",
            "--seed", str(seed)]
    s = run(images, labels, model, conf, seed, shlex.join(argv), progress=progress)
    write_json(s, summary)
    _print_real(s)
    say(f"summary in {summary}")


def _print_real(s: dict) -> None:
    def f(v: float | None) -> str:
        return "  n/a" if v is None else f"{v:5.1f}"

    lab = s["labels"]
    say(f"{s['images']} labelled image(s), {lab['instances']} instance(s) ({lab['format']} labels "
        f"{lab['source']}); parts model {s['model']['folder']} (part score >= {s['conf']:g})")
    if lab["note"]:
        say(f"note: {lab['note']}")
    say(f"{'class':16s} {'labels':>6s} {'masks':>6s} {'maskAP':>6s} {'AP50':>6s} {'boxAP':>6s} {'AP50':>6s}")
    p = s["parts"]
    for name, e in p["per_class"].items():
        say(f"{name:16s} {e['instances']:6d} {e['mask_instances']:6d} {f(e['mask_ap']):>6s} {f(e['mask_ap50']):>6s} "
            f"{f(e['box_ap']):>6s} {f(e['box_ap50']):>6s}")
    say(f"{'mean (present)':16s} {'':6s} {'':6s} {f(p['mask_ap']):>6s} {f(p['mask_ap50']):>6s} {f(p['box_ap']):>6s} "
        f"{f(p['box_ap50']):>6s}   ({p['classes_with_mask_labels']} / {p['classes_with_labels']} classes)")
    sc = s["screws"]
    if sc["labelled"]:
        pr = "n/a" if sc["precision"] is None else f"{sc['precision']:.3f}"
        rc = "n/a" if sc["recall"] is None else f"{sc['recall']:.3f}"
        say(f"screws: {sc['labelled']} labelled, AP@0.5 {f(sc['ap50']).strip()}, precision {pr}, recall {rc} "
            f"(TP {sc['tp']}, FP {sc['fp']}, FN {sc['fn']} at score >= {sc['score_threshold']:g}, IoU "
            f"{sc['iou']:g})")
    else:
        say(f"screws: n/a (no screw labels; {sc['fp']} detection(s))")
    say(f"{s['ms_parts_median']} ms parts model, {s['ms_screws_median']} ms screw detector per image (median)")
