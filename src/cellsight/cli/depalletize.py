"""``cellsight depalletize ...`` (plus its ``sim`` and ``bench`` commands, registered from here)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from cellsight.cli.common import (
    check_outputs,
    output_dir,
    progress,
    rerun_option,
    rerun_spawn_option,
    say,
    write_json,
    write_png,
)
from cellsight.cli.sim import ray_option

app = typer.Typer(help="Depalletizing camshafts: plan grasps, run the pick-and-place loop.", no_args_is_help=True)

LENGTHS = ("short", "medium", "long")


def _lengths(text: str) -> tuple[str, ...]:
    from cellsight.core.errors import UsageError

    names = LENGTHS if text == "all" else tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in LENGTHS]
    if bad or not names:
        raise UsageError(f"--length must be all or a comma list of {', '.join(LENGTHS)}, got {text!r}")
    return names


@app.command("plan")
def plan(
    frame_dir: Path = typer.Argument(..., help="Frame folder (or .npz) looking down on the pallet."),
    handeye: Path | None = typer.Option(None, "--handeye", help="T.json from `cellsight calibrate points`."),
    out: Path = typer.Option(..., "--out", help="plan.json to write."),
    overlay: Path | None = typer.Option(None, "--overlay", help="Write a PNG of masks, grasps and pick order."),
    part_length_mm: float | None = typer.Option(None, "--part-length-mm", min=1.0,
                                                help="Known camshaft length: completes shafts with a hidden end."),
    diameter_mm: float | None = typer.Option(None, "--diameter-mm", min=1.0,
                                             help="Nominal section diameter [default: the product's, else 44]."),
    segmenter: str = typer.Option("depth", "--segmenter",
                                  help="Segmentation backend: depth | masknet | masknet:MODEL_DIR."),
    product: str | None = typer.Option(None, "--product",
                                       help="product.yaml, or a shipped product: camshaft_short | camshaft_medium | "
                                            "camshaft_long | camshaft_any [default: camshaft_any]. Candidates "
                                            "that are not the product are never planned."),
    rerun: Path | None = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Instances, grasp points (camera and robot frame) and the pick order of one frame.

    Every candidate is checked in 3-D against the product (cylinder fit: radius, length, straightness, tilt); a
    frame without the product in view gives status no_parts and an empty pick order (exit 0)."""
    from cellsight.cells.depalletize import load_handeye, plan_frame
    from cellsight.cells.depalletize.pipeline import plan_config
    from cellsight.cells.depalletize.product import load_product
    from cellsight.core.frame import load_frame
    from cellsight.io.rerun import log_plan, require_rerun, write_recording

    check_outputs({"plan": out, "overlay": overlay, "recording": rerun},
                  [frame_dir, handeye, Path(product) if product is not None else None])
    require_rerun(rerun, rerun_spawn)
    prod = load_product(product)
    T = load_handeye(handeye) if handeye is not None else None
    frame = load_frame(frame_dir)
    cfg = plan_config(prod, product_given=product is not None, diameter_mm=diameter_mm,
                      part_length_mm=part_length_mm, segmenter=segmenter)
    res = plan_frame(frame, cfg, T)
    data = res.to_json()
    data["frame"] = str(frame_dir)
    write_json(data, out)
    if overlay is not None:
        from cellsight.cells.depalletize.overlay import draw_plan

        write_png(overlay, draw_plan(frame, res))
    write_recording(rerun, rerun_spawn, log_plan, frame, data)
    n, k = len(res.ids), len(res.pick_order)
    if res.status == "no_parts":
        say(f"no_parts: none of {n} candidate(s) is a {prod.name} ({res.timing_ms['total']:.0f} ms); wrote {out}")
        return
    n = sum(res.verified)
    say(f"{n} camshafts, {k} pickable ({res.timing_ms['total']:.0f} ms: segment {res.timing_ms['segment']:.0f}, "
        f"grasp {res.timing_ms['grasp']:.0f}); wrote {out}")
    for rank, iid in enumerate(res.pick_order[:5], 1):
        g = res.grasps[res.index(iid)]
        where = data["instances"][res.index(iid)]["grasp_robot_m" if T is not None else "grasp_camera_m"]
        say(f"  {rank}. id {iid}: {'robot' if T is not None else 'camera'} {where} m, angle {g.angle_deg:.1f} deg")


@app.command("run")
def run(
    out: Path = typer.Option(..., "--out", help="Folder for picks.jsonl and summary.json."),
    sim: bool = typer.Option(False, "--sim", help="Run the loop in the simulator (the only backend so far)."),
    pallets: int = typer.Option(1, "--pallets", min=1),
    seed: int = typer.Option(0, "--seed", min=0),
    length: str = typer.Option("medium", "--length", help="short | medium | long | all (cycled per pallet)."),
    layers: str = typer.Option("8:12", "--layers", help="Layers on the pallet, N or MIN:MAX."),
    top: str = typer.Option("1:16", "--top", help="Shafts left on the top layer, N or MIN:MAX."),
    layers_to_clear: int | None = typer.Option(None, "--layers-to-clear", min=1, help="Stop after N layers."),
    scale: float = typer.Option(1.0, "--scale", min=0.1, max=1.0, help="Image scale (1 = 1280x960)."),
    calib_error_mm: float = typer.Option(0.0, "--calib-error-mm", min=0.0, help="Inject hand-eye error."),
    segmenter: str = typer.Option("depth", "--segmenter",
                                  help="Segmentation backend: depth | masknet | masknet:MODEL_DIR."),
    mode: str = typer.Option("realistic", "--mode",
                             help="realistic: what a real cell knows (calibrated hand-eye, product.yaml, lift from "
                                  "depth, Table 2 noise); oracle: the simulator's truths (labelled oracle)."),
    rerun: Path | None = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Empty simulated pallets: capture, plan, pick, platform, conveyor; log every pick and summarise."""
    from cellsight.cells.depalletize.pipeline import PlanConfig
    from cellsight.cli.sim import parse_range
    from cellsight.core.errors import InputError, UsageError
    from cellsight.hw.sim_pallet import LoopConfig, run_pallet, summarize
    from cellsight.io.rerun import recording, require_rerun
    from cellsight.segment import get_segmenter
    from cellsight.sim.scenes.pallet import PalletConfig, make_pallet_scene

    if not sim:
        raise UsageError("only the simulated loop exists so far: pass --sim")
    if mode not in ("realistic", "oracle"):
        raise UsageError(f"--mode must be realistic or oracle, got {mode!r}")
    names = _lengths(length)
    lay, tp = parse_range(layers, "layers", 0, 40), parse_range(top, "top", 0, 16)
    get_segmenter(segmenter)  # a bad name or model folder fails here, before anything is written
    if rerun is not None:
        check_outputs({"recording": rerun, "pick log": out / "picks.jsonl", "summary": out / "summary.json"}, [],
                      {"output folder": out})
    require_rerun(rerun, rerun_spawn)
    output_dir(out)
    try:
        log = (out / "picks.jsonl").open("w")
    except OSError as e:
        raise InputError(f"{out}: cannot write ({e.strerror})") from None
    runs = []
    with log, recording(rerun, rerun_spawn) as rec:
        for i in progress(range(pallets), pallets, "pallets"):
            cfg = PalletConfig(length_class=names[i % len(names)], layers=lay, top_remaining=tp, image_scale=scale)
            ps = make_pallet_scene(seed, i, cfg)
            lc = LoopConfig(plan=PlanConfig(segmenter=segmenter), layers_to_clear=layers_to_clear,
                            calib_error_mm=calib_error_mm, mode=mode)
            r = run_pallet(ps, lc, i,
                           on_record=lambda r: log.write(json.dumps(r) + "\n"), recorder=rec)
            runs.append(r)
    s = summarize(runs, names[0] if len(names) == 1 else None)
    s.update({"seed": seed, "lengths": list(names), "image_scale": scale, "segmenter": segmenter})
    write_json(s, out / "summary.json")
    e = s["grasp_err_mm"]
    rate = "n/a" if s["success_rate"] is None else f"{s['success_rate']:.1%}"
    say(f"{pallets} pallet(s): {s['picks']} picks, {s['failures']} failures, success {rate}, grasp error mean "
        f"{e['mean']} mm, max {e['max']} mm; {s['missed']} left, {s['double_picks']} double picks")
    if "cycle_s" in s:
        cy = s["cycle_s"]
        say(f"  cycle {cy['per_part']:.1f} s/part ({cy['parts_per_hour']:.0f}/h; {cy['minutes_per_160']:.0f} min per "
            f"160, simulated) vs the paper's real cell (Table 5): manual {cy['paper_manual_minutes_per_160']:.0f} min,"
            f" robot {cy['paper_robot_minutes_per_160']:.0f} min per 160")
    for m in s["messages"]:
        say(f"  {'HALTED ' if m.startswith('halted') or 'operator' in m else ''}{m}")
    say(f"  wrote {out / 'picks.jsonl'} and {out / 'summary.json'}")


def register_sim(sim_app: typer.Typer) -> None:
    """Add this cell's ``cellsight sim ...`` command(s)."""
    from cellsight.cli.sim import RAY_HELP

    @sim_app.command("pallet")
    def pallet(
        n: int = typer.Option(1, "--n", min=1, help="Number of pallets."),
        seed: int = typer.Option(0, "--seed", min=0, help="Run seed; pallet i is seeded from (seed, i)."),
        out: Path = typer.Option(..., "--out", help="Output folder; pallet i goes to OUT/pallet_{i:05d}/."),
        length: str = typer.Option("medium", "--length", help="short | medium | long | all (cycled)."),
        layers: str = typer.Option("8:12", "--layers", help="Layers, N or MIN:MAX."),
        top: str = typer.Option("1:16", "--top", help="Shafts left on the top layer, N or MIN:MAX."),
        scale: float = typer.Option(1.0, "--scale", min=0.1, max=1.0, help="Image scale (1 = 1280x960)."),
        variation: str = typer.Option("default", "--variation",
                                      help="default | randomised (training) | shifted (held out): shaft geometry, "
                                           "finish, layers, separators, deck, light, noise."),
        workers: int = typer.Option(1, "--workers", min=1, help="Parallel worker processes."),
        ray: str | None = typer.Option(None, "--ray", metavar="local|ADDRESS", help=RAY_HELP),
    ) -> None:
        """Camshaft pallets: a frame folder per gantry station and gt.json per pallet."""
        from cellsight.cli.common import run_jobs
        from cellsight.cli.sim import one_pallet, parse_range
        from cellsight.sim.scenes.pallet import PalletConfig
        from cellsight.sim.scenes.pallet_variation import get_variation

        names = _lengths(length)
        get_variation(variation)
        lay, tp = parse_range(layers, "layers", 0, 40), parse_range(top, "top", 0, 16)
        jobs = [(out / f"pallet_{i:05d}", seed, i, PalletConfig(length_class=names[i % len(names)], layers=lay,
                                                                  top_remaining=tp, image_scale=scale,
                                                                  variation=variation))
                for i in range(n)]
        run_jobs(one_pallet, jobs, workers, "pallets", ray=ray, folders=True)
        say(f"wrote {n} pallet(s) to {out}")


def register_bench(bench_app: typer.Typer) -> None:
    """Add this cell's ``cellsight bench ...`` command(s)."""
    _register_depalletize_bench(bench_app)
    _register_masknet_bench(bench_app)
    _register_masknet_ablations_bench(bench_app)


def _register_depalletize_bench(bench_app: typer.Typer) -> None:
    @bench_app.command("depalletize")
    def depalletize(
        out: Path = typer.Option(Path("bench_out/depalletize"), "--out", help="Folder for summary.json."),
        quick: bool = typer.Option(False, "--quick", help="2 pallets per length, top layer only (same code path)."),
        pallets: int = typer.Option(10, "--pallets", min=1, help="Pallets per camshaft length."),
        layers: int = typer.Option(2, "--layers", min=0, help="Layers cleared per pallet (0 = whole pallet)."),
        seed: int = typer.Option(990_000, "--seed", min=0, help="Pallet seed (990000: the evaluation seed)."),
        mode: str = typer.Option("realistic", "--mode", help="realistic (default) | oracle (the simulator's truths)."),
        workers: int = typer.Option(1, "--workers", min=1, help="Pallets run in this many processes."),
        ray: str | None = ray_option(),
        variation: str = typer.Option("default", "--variation", help="default | shifted (held-out pallets: other "
                                      "shafts, layers, light, noise) | randomised | both (side by side, the gap)."),
    ) -> None:
        """Paper's grasp experiment: success rate, grasp error, segmentation F1, planning time."""
        from cellsight.bench.depalletize import VARIATION_ROWS, run_rows
        from cellsight.core.errors import UsageError

        if mode not in ("realistic", "oracle"):
            raise UsageError(f"--mode must be realistic or oracle, got {mode!r}")
        if variation not in VARIATION_ROWS:
            raise UsageError(f"--variation must be one of {', '.join(VARIATION_ROWS)}, got {variation!r}")
        s = run_rows(variation, out_dir=out, pallets=2 if quick else pallets, layers=1 if quick else (layers or None),
                     seed=seed, progress=progress, mode=mode, ray=ray, workers=workers)
        for name, row in (s["rows"] if "rows" in s else {variation: s}).items():
            say(f"== {name} pallets")
            _say_depalletize(row, mode, out if "rows" not in s else out / name)
        if "rows" in s:
            _say_rows(s["rows"], s["gap"])


def _say_rows(rows: dict, gap: dict) -> None:
    """The headline figures of each row side by side, then the gap (last row - first)."""
    from cellsight.bench.depalletize import headline

    heads = {n: headline(r) for n, r in rows.items()}
    say("metric               " + "".join(f"{n:>12s}" for n in heads) + "         gap")
    for k in gap:
        cells = "".join(f"{heads[n][k]:12.4f}" if heads[n][k] is not None else f"{'-':>12s}" for n in heads)
        say(f"{k:20s} {cells}  {gap[k]:+10.4f}" if gap[k] is not None else f"{k:20s} {cells}           -")


def _say_depalletize(s: dict, mode: str, out: Path) -> None:
    """One row of `bench depalletize` as text (per length, all, segmentation, timing)."""
    say(f"mode {mode}" + (" (the simulator's truths: not comparable with a real cell)" if mode == "oracle" else
                          f" (hand-eye error at the top layer {s['handeye_error_at_top_layer_mm']['mean']:.2f} "
                          f"mm mean, {s['handeye_error_at_top_layer_mm']['max']:.2f} max)"))
    say("length   picks  fail  success   grasp err mean / max / std (mm)   cycle s/part")
    for lc, r in s["per_length"].items():
        e, cy = r["grasp_err_mm"], r.get("cycle_s") or {}
        say(f"{lc:7s} {r['picks']:6d} {r['failures']:5d}  {r['success_rate']:.4f}   {e['mean']:.2f} / "
            f"{e['max']:.2f} / {e['std']:.2f}   {cy.get('per_part', float('nan')):.1f}")
    e, sg = s["grasp_err_mm"], s["segmentation"]
    say(f"all: success {s['success_rate']:.4f} (paper 0.96-0.98), grasp error mean {e['mean']:.2f} mm, max "
        f"{e['max']:.2f} mm (paper 5.61 / 9.85); halted {s['halted']}, missed {s['missed']}, double picks "
        f"{s['double_picks']}")
    say(f"segmenter F1 {sg['f1']:.4f} at IoU 0.6 ({sg['tp']} TP, {sg['fp']} FP, {sg['fn']} FN, {sg['frames']} "
        f"frames); first pick uncovered top-layer {sg['first_pick_ok']}/{sg['frames']}; first five of pick_order "
        f"uncovered {sg['first5_uncovered']}/{sg['first5']}; plan median "
        f"{s['plan_ms']['median']:.0f} ms (p95 {s['plan_ms']['p95']:.0f}) per 1280x960 frame; "
        f"{s['wall_s']:.0f} s; summary in {out / 'summary.json'}")


def _register_masknet_bench(bench_app: typer.Typer) -> None:
    @bench_app.command("masknet")
    def masknet(
        out: Path = typer.Option(Path("bench_out/masknet"), "--out", help="Folder for summary.json and the curves."),
        model: Path | None = typer.Option(None, "--model", help="MaskNet folder (default: the shipped model)."),
        pallets: int = typer.Option(20, "--pallets", min=1, help="Held-out pallets (two frames each)."),
        quick: bool = typer.Option(False, "--quick", help="4 pallets, no re-exported FPS check (same code path)."),
        compare: list[Path] = typer.Option(None, "--compare", help="More MaskNet folders (e.g. ablations)."),
        yolo: Path | None = typer.Option(None, "--yolo", help="predictions.json of `bench yolo-baseline`."),
        data: Path | None = typer.Option(None, "--data", help="Where the held-out pallets are rendered/reused."),
        variation: str = typer.Option("default", "--variation", help="default | shifted (held-out pallets of "
                                      "other shafts, layers, light; under DATA-shifted) | randomised | both."),
    ) -> None:
        """Depalletizing paper's segmentation table: P / R / F1 at IoU 0.6, mask mAP, curves, FPS."""
        from cellsight.bench.masknet import run_rows

        both = run_rows(variation, out_dir=out, data_dir=data, model=model, pallets=4 if quick else pallets,
                        extra_models=compare or (), yolo=yolo, progress=progress, fps=not quick)
        for name, s in (both["rows"] if "rows" in both else {variation: both}).items():
            say(f"== {name} pallets")
            say("model                  P       R       F1      mAP50   mAP50:95   ms/frame")
            for m, r in s["models"].items():
                say(f"{m:20s} {r['precision']:.4f}  {r['recall']:.4f}  {r['f1']:.4f}  {r['map50'] or 0:.4f}  "
                    f"{r['map'] or 0:.4f}     {r['ms_per_frame_median']:.0f}")
            for size, r in s.get("network_fps", {}).items():
                say(f"network alone at {size}: {r['ms']:.0f} ms ({r['fps']:.1f} FPS, ONNX Runtime, this CPU)")
            say(f"{s['frames']} frames of seed {s['seed']} ({s['layers'][0]}-{s['layers'][1]} layers)")
        for m, g in both.get("gap", {}).items():
            say(f"gap (shifted - default) {m}: F1 {g['f1']:+.4f}, mAP50:95 {g['map']:+.4f}, mAP50 {g['map50']:+.4f}")
        say(f"summary in {out / 'summary.json'}")


def _register_masknet_ablations_bench(bench_app: typer.Typer) -> None:
    @bench_app.command("masknet-ablations")
    def masknet_ablations(
        out: Path = typer.Option(Path("bench_out/masknet-ablations"), "--out",
                                 help="Folder for one model per variant, eval/ and summary.json."),
        variants: list[str] = typer.Option(None, "--variant", help="Variants to run (repeatable; default all)."),
        epochs: int = typer.Option(4, "--epochs", min=1, help="Training epochs per variant (the same for all)."),
        pallets: int = typer.Option(160, "--pallets", min=2, help="Simulated training pallets, shared by all."),
        layers: str = typer.Option("1:10", "--layers", help="Layer range MIN:MAX of the training pallets."),
        sim_data: Path | None = typer.Option(None, "--sim-data", help="Simulated training pallets (default OUT/data)."),
        eval_pallets: int = typer.Option(20, "--eval-pallets", min=1, help="Held-out pallets (two frames each)."),
        data: Path | None = typer.Option(None, "--data", help="Where the held-out pallets are rendered/reused."),
        quick: bool = typer.Option(False, "--quick", help="full + no_dan, 1 epoch on 8 pallets, 2 held out."),
    ) -> None:
        """Table 4 at lite scale: every MaskNet ablation trained on the same data and budget, scored alike."""
        from cellsight.bench.masknet_ablations import run as ablation_run
        from cellsight.bench.masknet_ablations import table
        from cellsight.cli.train import _need_torch, parse_layers
        from cellsight.segment.masknet.config import ABLATIONS

        _need_torch()
        lo_hi = parse_layers(layers)
        if quick:
            variants, epochs, pallets, eval_pallets = ["no_dan"], 1, 8, 2
        s = ablation_run(out, tuple(variants) if variants else tuple(ABLATIONS), epochs, pallets,
                         layers=lo_hi, sim_data=sim_data, eval_pallets=eval_pallets, eval_data=data,
                         progress=progress, log=say)
        say(table(s))
        say(f"{s['eval_frames']} held-out frames; summary in {out / 'summary.json'}"
            + ("; --quick only checks the code path (a few training steps: the models are untrained)" if quick else ""))
