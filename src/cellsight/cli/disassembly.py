"""``cellsight disassembly ...`` (plus ``cellsight sim hdd`` and ``cellsight bench disassembly-gaps``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer

from cellsight.cli.common import check_outputs, progress, rerun_option, rerun_spawn_option, run_jobs, say, write_json
from cellsight.core.errors import InputError, UsageError

app = typer.Typer(help="Hard-drive scene analysis: gaps, pixel-to-3D mapping, predicates.", no_args_is_help=True)


def _split(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(s.strip() for s in text.split(",") if s.strip())


def _gap_config(clusterer: str, threshold: str, volume: str, roi: str | None):
    from cellsight.cells.disassembly.gaps import GapConfig

    box = None
    if roi is not None:
        try:
            box = tuple(float(v) for v in roi.split(","))
        except ValueError:
            raise UsageError(f"--roi must be 6 numbers xmin,xmax,ymin,ymax,zmin,zmax (metres), got {roi!r}") from None
        if len(box) != 6 or not all(math.isfinite(v) for v in box):
            raise UsageError(f"--roi must be 6 numbers xmin,xmax,ymin,ymax,zmin,zmax (metres), got {roi!r}")
        if any(box[i] >= box[i + 1] for i in (0, 2, 4)):
            raise UsageError(f"--roi needs each min below its max (xmin,xmax,ymin,ymax,zmin,zmax), got {roi!r}")
    return GapConfig(clusterer=clusterer, threshold=threshold, volume=volume, roi_camera_m=box)


@app.command("gaps")
def gaps(
    source: Path = typer.Argument(..., help="Frame folder (or .npz) with depth, or a PLY/PCD cloud (camera frame)."),
    out: Path = typer.Option(..., "--out", help="gaps.json"),
    clusterer: str = typer.Option("dbscan", "--clusterer", help="dbscan | hdbscan"),
    threshold: str = typer.Option("surface", "--threshold", help="surface (ours) | otsu (paper)"),
    volume: str = typer.Option("footprint", "--volume", help="footprint (ours) | hull (paper)"),
    roi: str = typer.Option(None, "--roi", help="Camera-frame passthrough box xmin,xmax,ymin,ymax,zmin,zmax (m)."),
    overlay: bool = typer.Option(False, "--overlay", help="Also write the overlay PNG beside gaps.json."),
    overlay_path: Path = typer.Option(None, "--overlay-path", help="Where to write the overlay (implies --overlay)."),
    recesses: bool = typer.Option(False, "--recesses", help="Also report containers' interiors (a raised rim "
                                  "around a lower floor, e.g. a bin) with their volumes (0.1-1 s more)."),
    rerun: Path = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Gaps (openings) in a depth frame or point cloud: centres, bounds and volumes; optionally recesses."""
    from cellsight.cells.disassembly.gaps import detect_gaps
    from cellsight.core.frame import load_frame
    from cellsight.io.rerun import log_gaps, require_rerun, write_recording
    from cellsight.pointcloud.filters import read_cloud

    if rerun is not None:
        check_outputs({"gaps JSON": out, "overlay": overlay_path, "recording": rerun}, [source])
    require_rerun(rerun, rerun_spawn)
    cfg = _gap_config(clusterer, threshold, volume, roi)
    if recesses:
        from dataclasses import replace

        cfg = replace(cfg, recesses=True)
    frame = pts = None
    if source.suffix.lower() in (".ply", ".pcd", ".xyz", ".pts"):
        pts = read_cloud(source)
        res = detect_gaps(points=pts, config=cfg)
    else:
        frame = load_frame(source)
        res = detect_gaps(frame, config=cfg)
    T = frame.T_world_camera if frame is not None else None
    doc = res.to_json(T)
    write_json(doc, out)
    if overlay or overlay_path is not None:
        if frame is None:
            raise InputError("--overlay needs a frame (an image to draw on); a point cloud has none")
        from cellsight.cells.disassembly.overlay import gaps_overlay, write_overlay

        write_overlay(gaps_overlay(frame, res), overlay_path or out.with_name(out.stem + "_overlay.png"))
    write_recording(rerun, rerun_spawn, log_gaps, frame, doc, pts)
    say(f"{len(res.gaps)} gap(s): " + ", ".join(f"{g.volume_cm3:.2f} cm3" for g in res.gaps[:8])
        + f"; {res.timing_ms['total']:.0f} ms; wrote {out}")


@app.command("analyze")
def analyze(
    scene: Path = typer.Argument(..., help="Scene folder (rgbd/ + optional top/) or an RGB-D frame folder."),
    out: Path = typer.Option(..., "--out", help="predicates.json"),
    clusterer: str = typer.Option("dbscan", "--clusterer", help="dbscan | hdbscan"),
    parts_model: list[Path] = typer.Option(None, "--parts-model", help="Parts model folder (`cellsight train "
                                           "parts`); repeat for both variants. Default: the shipped ones."),
    no_parts: bool = typer.Option(False, "--no-parts", help="Skip part segmentation."),
    rerun: Path = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """All detectors on one scene, merged into one predicate document (predicates.json)."""
    from cellsight.cells.disassembly.gaps import GapConfig
    from cellsight.cells.disassembly.parts import cached_parts_model
    from cellsight.cells.disassembly.predicates import AnalyzeConfig, analyze, load_scene
    from cellsight.io.rerun import log_predicates, require_rerun, write_recording

    if rerun is not None:
        check_outputs({"predicates JSON": out, "recording": rerun}, [scene])
    require_rerun(rerun, rerun_spawn)
    if no_parts and parts_model:
        raise UsageError("--no-parts and --parts-model exclude each other")
    for p in parts_model or []:
        cached_parts_model(p)  # a bad folder fails before the scene is read (analyze reuses the session)
    models = () if no_parts else (tuple(parts_model) if parts_model else None)
    rgbd, top = load_scene(scene)
    doc = analyze(rgbd, top, AnalyzeConfig(gaps=GapConfig(clusterer=clusterer), parts_models=models))
    write_json(doc, out)
    write_recording(rerun, rerun_spawn, log_predicates, rgbd, top, doc)
    vols = ", ".join(f"{g['volume_cm3']:.2f}" for g in doc["gaps"][:8])
    parts = doc.get("parts")
    part_txt = "" if parts is None else (f"{len(parts)} part(s) in the "
                                         f"{'/'.join(m['image'] for m in doc['parts_models'])} image; ")
    say(f"predicates: {len(doc['gaps'])} gap(s) [{vols}] cm3; {part_txt}{len(doc.get('screws', []))} screw(s) in the "
        f"{doc.get('screws_image', '-')} image; surface {doc['surface']['height_m'] * 1000:.1f} mm above the support "
        f"plane; not yet detected: {', '.join(doc['absent']) or '-'}; {doc['timing_ms']['total']:.0f} ms; wrote {out}")


def _check_distance(distance_m: float | None) -> None:
    from cellsight.core.frame import PLAUSIBLE_MEDIAN_DEPTH_M

    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if distance_m is not None and not (math.isfinite(distance_m) and lo <= distance_m <= hi):
        raise UsageError(f"--distance-m must be the camera-to-surface distance in metres, {lo:g}-{hi:g}, "
                         f"got {distance_m:g}")


def _form_factor_config(form_factor: str):
    from cellsight.cells.disassembly.localize import FORM_FACTORS_MM, LocalizeConfig

    if form_factor not in ("auto", *FORM_FACTORS_MM):
        raise UsageError(f"--form-factor must be auto, {' or '.join(FORM_FACTORS_MM)}, got {form_factor!r}")
    return LocalizeConfig(form_factor=form_factor)


@app.command("screws")
def screws(
    source: Path = typer.Argument(..., help="Frame folder (or .npz) or a plain image (PNG/JPEG)."),
    out: Path = typer.Option(..., "--out", help="screws.json"),
    overlay: Path = typer.Option(None, "--overlay", help="Write an overlay PNG here."),
    distance_m: float = typer.Option(None, "--distance-m", help="Camera-to-surface distance (m) when there is no "
                                     "depth: sets the expected head size in pixels."),
    sources: str = typer.Option("all", "--sources", help="all (Hough + blobs) | hough"),
    form_factor: str = typer.Option("auto", "--form-factor", help="Drive size for the scale from its outline when "
                                    "there is no depth, pose or --distance-m: auto | 3.5 | 2.5."),
    rerun: Path = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Screw heads: circle candidates classified by the CNN ensemble (sizes in mm need depth, a distance, or the
    drive's outline in view)."""
    from cellsight.cells.disassembly.photo import is_photo, read_photo
    from cellsight.cells.disassembly.screws import work_distance_m
    from cellsight.cells.disassembly.screws_image import find_image_screws, screws_overlay
    from cellsight.core.frame import load_frame
    from cellsight.io.rerun import log_screws, require_rerun, write_recording

    if rerun is not None:
        check_outputs({"screws JSON": out, "overlay": overlay, "recording": rerun}, [source])
    require_rerun(rerun, rerun_spawn)
    if sources not in ("all", "hough"):
        raise UsageError(f"--sources must be all or hough, got {sources!r}")
    _check_distance(distance_m)
    loc_cfg = _form_factor_config(form_factor)
    K = depth = f = None
    if is_photo(source):
        rgb = read_photo(source)
        z = distance_m
    else:
        f = load_frame(source)
        if f.rgb is None:
            raise InputError(f"{source}: the frame has no rgb.png; screws are found in the colour image")
        rgb, K, depth = f.rgb, f.intrinsics, f.depth_m
        z = distance_m if distance_m is not None else (None if f.has_depth else work_distance_m(f))
    if distance_m is not None and K is None:
        from cellsight.core.camera import CameraIntrinsics

        K = CameraIntrinsics.from_fov(rgb.shape[1], rgb.shape[0], 50.0)
        say("note: no intrinsics for a plain image; assuming a 50 deg horizontal field of view for --distance-m")
    res = find_image_screws(rgb, K, depth, z, sources, loc_cfg)
    write_json(res.doc, out)
    if overlay is not None:
        from cellsight.cells.disassembly.overlay import write_overlay

        write_overlay(screws_overlay(rgb, res.screws), overlay)
    write_recording(rerun, rerun_spawn, log_screws, f, rgb, res.doc)
    note = "" if res.doc["status"] == "ok" else " (no drive outline in view: pixel sizes only, default head-size range)"
    say(f"{len(res.screws)} screw(s){note}; wrote {out}")


@app.command("parts")
def parts(
    source: Path = typer.Argument(..., help="A plain photo (PNG/JPEG), a frame folder or an HDD scene folder "
                                  "(its top view)."),
    out: Path = typer.Option(..., "--out", help="parts.json"),
    overlay: Path = typer.Option(None, "--overlay", help="Write an overlay PNG here."),
    model: Path = typer.Option(None, "--model", help="Parts model folder (default: the shipped rgb model)."),
    form_factor: str = typer.Option("auto", "--form-factor", help="Drive size for the scale from its outline: "
                                    "auto | 3.5 | 2.5."),
    rerun: Path = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Drive parts (the 12-class taxonomy) with masks in one image, plus the drive's outline and pixel scale."""
    from cellsight.cells.disassembly.parts_image import find_image_parts, parts_overlay
    from cellsight.cells.disassembly.photo import is_photo, read_photo
    from cellsight.io.rerun import log_parts, require_rerun, write_recording

    check_outputs({"parts JSON": out, "overlay": overlay, "recording": rerun}, [source])
    require_rerun(rerun, rerun_spawn)
    loc_cfg = _form_factor_config(form_factor)
    res = find_image_parts(read_photo(source) if is_photo(source) else source, model, loc_cfg)
    write_json(res.doc, out)
    if overlay is not None:
        from cellsight.cells.disassembly.overlay import write_overlay

        write_overlay(parts_overlay(res), overlay)
    write_recording(rerun, rerun_spawn, log_parts, None, res.rgb, res.doc)
    scale = res.doc["scale_px_per_mm"]
    say(f"{len(res.doc['parts'])} part(s) in the {res.doc['image']['width']}x{res.doc['image']['height']} image; "
        + (f"{scale:.3f} px/mm ({res.doc['scale_source']})" if scale is not None else
           f"no scale ({res.doc['drive']['reason']})") + f"; status {res.doc['status']}; wrote {out}")


def _one_hdd(args: tuple) -> str:
    from cellsight.sim.scenes.hdd import write_hdd_scene

    out, seed, i, cfg = args
    return str(write_hdd_scene(out, seed, i, cfg))


def register_sim(sim_app: typer.Typer) -> None:
    from cellsight.cli.sim import RAY_HELP

    @sim_app.command("hdd")
    def sim_hdd(
        n: int = typer.Option(1, "--n", min=1, help="Scenes."),
        seed: int = typer.Option(0, "--seed", min=0),
        out: Path = typer.Option(..., "--out", help="Output folder: scene_NNNNN/{top,rgbd}/, gt.json, gaps.png."),
        start: int = typer.Option(0, "--start", min=0, help="First scene index (split runs across machines)."),
        stages: str = typer.Option(None, "--stages", help="Comma list of stages (default: all)."),
        brands: str = typer.Option(None, "--brands", help="Comma list of brands (default: all 7)."),
        table: str = typer.Option(None, "--table", help="flat, tilted or both (default)."),
        sensor: str = typer.Option("d405", "--sensor", help="Depth sensor of the 45-degree camera."),
        workers: int = typer.Option(1, "--workers", min=1),
        ray: str | None = typer.Option(None, "--ray", metavar="local|ADDRESS", help=RAY_HELP),
        appearance: str = typer.Option("classic", "--appearance", help="classic (the shipped models' look) | "
                                       "randomised (domain randomisation, the training default) | shifted "
                                       "(held-out looks); the ground truth is the same in all three."),
    ) -> None:
        """Simulated hard drives (12 part classes, 7 brands, 6 stages) with gap/part/screw ground truth."""
        from cellsight.sim.scenes.hdd import HddConfig
        from cellsight.sim.sensors import get_sensor

        get_sensor(sensor)
        kw = {k: v for k, v in (("stages", _split(stages)), ("brands", _split(brands)),
                                ("table_states", _split(table))) if v is not None}
        cfg = HddConfig(sensor=sensor, appearance=appearance, **kw)
        out.mkdir(parents=True, exist_ok=True)
        jobs = [(out / f"scene_{i:05d}", seed, i, cfg) for i in range(start, start + n)]
        run_jobs(_one_hdd, jobs, workers, "rendering drives", ray=ray, folders=True)
        say(f"wrote {n} drive scene(s) to {out}")


def register_bench(bench_app: typer.Typer) -> None:
    """The cell's benchmarks: ``bench disassembly-parts``, ``disassembly-screws`` and ``disassembly-gaps``."""
    _register_bench_parts(bench_app)
    _register_bench_screws(bench_app)
    _register_bench_gaps(bench_app)


def _register_bench_parts(bench_app: typer.Typer) -> None:
    @bench_app.command("disassembly-parts")
    def bench_parts(
        out: Path = typer.Option(Path("bench_out/disassembly-parts"), "--out", help="Folder for summary.json."),
        model: Path = typer.Option(None, "--model", help="Parts model folder (default: the shipped one)."),
        variant: str = typer.Option(None, "--variant", help="rgb | rgbxyz (default: the model's own; rgb)."),
        drives: int = typer.Option(60, "--drives", min=1, help="Held-out simulated drives."),
        quick: bool = typer.Option(False, "--quick", help="12 drives instead of --drives."),
        conf: float = typer.Option(0.01, "--conf", min=0.0, max=1.0,
                                   help="Lowest score kept for AP (COCO practice: all detections)."),
        appearance: str = typer.Option("classic", "--appearance", help="classic (in distribution) | shifted "
                                       "(held-out look) | both (side by side, with the gap)."),
    ) -> None:
        """HDD paper Table 1: part mask AP / AP50 / AP75 / AP_s,m,l (0-100) on held-out brands and damage."""
        from cellsight.bench.disassembly_parts import run
        from cellsight.bench.hdd_appearance import appearance_lines, check_appearance

        check_appearance(appearance)
        s = run(out, model, variant, drives, quick, progress=progress, conf=conf, appearance=appearance)
        write_json(s, out / "summary.json")
        _print_parts(s)
        for line in appearance_lines(s, "mask_ap", "mask AP"):
            say(line)
        say(f"summary in {out / 'summary.json'}")


def _print_parts(s: dict[str, Any]) -> None:
    from cellsight.bench.disassembly_parts import PAPER

    say(f"{s['drives']} held-out drives ({', '.join(s['brands'])}; {s['gt_instances']} part instances), "
        f"{s['variant']} model {s['model']}, score threshold {s['conf']}")

    def f(v: float | None) -> str:
        return "   -" if v is None else f"{v:5.1f}"

    say(f"{'set':22s} {'images':>6s} {'AP':>5s} {'AP50':>5s} {'AP75':>5s} {'AP_s':>5s} {'AP_m':>5s} {'AP_l':>5s}")
    for name, e in {"all": {"images": s["drives"], **s}, **s["subsets"]}.items():
        if e["images"]:
            say(f"{name:22s} {e['images']:6d} {f(e['mask_ap'])} {f(e['ap50'])} {f(e['ap75'])} {f(e['ap_s'])} "
                f"{f(e['ap_m'])} {f(e['ap_l'])}")
    say("per class AP: " + ", ".join(f"{k} {f(v['ap']).strip()}" for k, v in s["per_class"].items()))
    say(f"{s['ms_per_image_median']:.0f} ms per {s['image_size'][0]}x{s['image_size'][1]} image (median); "
        "paper mask AP: " + ", ".join(f"{k} {v}" for k, v in PAPER.items()))


def _register_bench_screws(bench_app: typer.Typer) -> None:
    @bench_app.command("disassembly-screws")
    def bench_screws(
        out: Path = typer.Option(Path("bench_out/disassembly-screws"), "--out", help="Folder for summary.json."),
        quick: bool = typer.Option(False, "--quick", help="8 drives instead of --n."),
        n: int = typer.Option(30, "--n", min=1, help="Held-out simulated drives."),
        appearance: str = typer.Option("classic", "--appearance", help="classic (in distribution) | shifted "
                                       "(held-out look) | both (side by side, with the gap)."),
    ) -> None:
        """Screw detection AP@0.5: Hough only vs Hough + CNN ensemble vs all candidates + ensemble."""
        from cellsight.bench.disassembly_screws import run
        from cellsight.bench.hdd_appearance import appearance_lines, check_appearance

        check_appearance(appearance)
        s = run(out, n=n, quick=quick, progress=progress, appearance=appearance)
        write_json(s, out / "summary.json")
        say(f"{s['drives']} held-out drives, {s['gt_screws']} visible screws")
        for look, r in s.get("by_appearance", {s["appearance"]: s}).items():
            say(f"{'variant (' + look + ')':40s} {'AP50':>6s} {'prec':>6s} {'recall':>6s} {'TP':>4s} {'FP':>4s} "
                f"{'FN':>4s} {'ms':>6s}")
            for name, e in r["variants"].items():
                say(f"{name:40s} {e['ap50']:6.3f} {e['precision']:6.3f} {e['recall']:6.3f} {e['tp']:4d} "
                    f"{e['fp']:4d} {e['fn']:4d} {e['ms_median']:6.0f}")
        say(f"full detector at 1200x900: {s['ms_1200x900_median']:.0f} ms (median of 5); paper: detector AP 0.80")
        for line in appearance_lines(s, "ap50", "AP@0.5"):
            say(line)
        say(f"summary in {out / 'summary.json'}")


def _register_bench_gaps(bench_app: typer.Typer) -> None:
    @bench_app.command("disassembly-gaps")
    def bench_gaps(
        out: Path = typer.Option(Path("bench_out/disassembly-gaps"), "--out", help="Folder for summary.json."),
        quick: bool = typer.Option(False, "--quick", help="8 drives instead of --n."),
        n: int = typer.Option(36, "--n", min=1, help="Simulated drives."),
        seed: int = typer.Option(2026, "--seed", min=0, help="Scene seed (defaults were set on seed 0 only)."),
        realdata: Path = typer.Option(Path("../shared/realdata/bin_clutter_phoxi_gqcnn"), "--realdata",
                                      help="PhoXi bin frames to report on (skipped when absent)."),
    ) -> None:
        """HDD paper Tables 3-4: gap precision/recall and volume error, DBSCAN vs HDBSCAN, both views."""
        from cellsight.bench.disassembly_gaps import run, run_realdata

        s = run(out, n=n, seed=seed, quick=quick, progress=progress)
        s["realdata"] = run_realdata(realdata)
        write_json(s, out / "summary.json")
        _print_gaps(s)
        say(f"summary in {out / 'summary.json'}")


def _print_gaps(s: dict[str, Any]) -> None:
    say(f"{'variant':38s} {'view':9s} {'GT':>4s} {'found':>5s} {'FP':>4s} {'prec':>6s} {'recall':>6s} "
        f"{'vol err':>7s} {'ms':>6s}")
    for name, entry in s["variants"].items():
        for view in ("all", "45deg", "top_down"):
            e = entry[view]
            ve = "-" if e["volume_error_mean"] is None else f"{e['volume_error_mean']:.3f}"
            pr, rc = (f"{e[k]:6.3f}" if e[k] is not None else "   n/a" for k in ("precision", "recall"))
            say(f"{name:38s} {view:9s} {e['gt_gaps']:4d} {e['found']:5d} {e['false_positives']:4d} "
                f"{pr} {rc} {ve:>7s} {e['ms_median'] or 0:6.0f}")
    say("paper: 18 of 21 found, precision 0.833 (DBSCAN) / 0.727 (HDBSCAN), mean volume error 0.243")
    for view, e in s["pixel_map"].items():
        if e:
            say(f"pixel->3D ({view}): paper kNN mean {e['paper_knn']['mean_mm']:.2f} mm / median "
                f"{e['paper_knn']['median_mm']:.2f}; ours (z-buffer) mean {e['ours_zbuffer']['mean_mm']:.2f} / "
                f"median {e['ours_zbuffer']['median_mm']:.2f} mm (coverage {e['ours_zbuffer']['coverage']:.3f})")
    if s["realdata"]:
        r = s["realdata"]
        largest = [row["volumes_cm3"][:1] for row in r["rows"]]
        say(f"real PhoXi bin frames: {r['frames']}; gaps per frame {[row['gaps'] for row in r['rows']]}; "
            f"largest volumes (cm3) {largest}")
