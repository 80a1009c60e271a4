"""``cellsight tuberack ...``: the tube-rack cell."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import (
    check_outputs,
    output_dir,
    output_errors,
    rerun_option,
    rerun_spawn_option,
    say,
    write_json,
    write_png,
)

app = typer.Typer(help="Tube-rack cell: rack localisation and slot occupancy.", no_args_is_help=True)


def find_rack_yaml(frame_dir: Path, rack: Path | None) -> Path | None:
    """--rack if given, else rack.yaml in the frame folder or its scan folder (FRAME/.. or FRAME/../..)."""
    if rack is not None:
        return rack
    for cand in (frame_dir / "rack.yaml", frame_dir.parent / "rack.yaml", frame_dir.parent.parent / "rack.yaml"):
        if cand.is_file():
            return cand
    return None


def load_rack(frame_dir: Path, rack: Path | None):
    """The RackModel for a frame or scan folder (see ``find_rack_yaml``), else the standard 5x10 rack."""
    from cellsight.core.rack import RackModel

    path = find_rack_yaml(frame_dir, rack)
    return RackModel.from_yaml(path) if path else RackModel.standard()


#: Exit code of a result that cannot be trusted (status no_rack, degenerate or error; the JSON says which): the
#: input could not give an answer, as for bad input.
UNTRUSTED_EXIT = 3


def fail(status: str, message: str) -> None:
    """One line on stderr for a non-ok result, then exit ``UNTRUSTED_EXIT``."""
    typer.echo(f"{status}: {message}", err=True)
    raise typer.Exit(UNTRUSTED_EXIT)


@app.command("occupancy")
def occupancy(
    frame_dir: Path = typer.Argument(..., help="Frame folder (or .npz) of a view from above the rack."),
    rack: Path | None = typer.Option(None, "--rack", help="rack.yaml (default: the scan's, else the standard 5x10)."),
    out: Path | None = typer.Option(None, "--out", help="Write the result JSON here."),
    overlay: Path | None = typer.Option(None, "--overlay", help="Write a PNG with the fitted grid and occupancy."),
    method: str = typer.Option("auto", "--method", help="geometric | learned (slot model; any grid) | frame (the "
                               "paper's whole-frame model; 5x10 racks only) | auto"),
    depth_model: Path | None = typer.Option(None, "--depth-model", help="Local Depth Anything V2 folder (RGB-only "
                                            "frames, learned method); default $CELLSIGHT_DEPTH_ANYTHING."),
    rerun: Path | None = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Localise the rack and decide which slots hold a tube."""
    import open3d  # noqa: F401  (imported here so the reported timings are the algorithm's, not the import's)

    from cellsight.cells.tuberack import draw_occupancy, estimate_occupancy
    from cellsight.core.frame import load_frame
    from cellsight.io.rerun import log_occupancy, require_rerun, write_recording

    check_outputs({"result JSON": out, "overlay": overlay, "recording": rerun}, [frame_dir, rack])
    require_rerun(rerun, rerun_spawn)
    model = load_rack(frame_dir, rack)
    frame = load_frame(frame_dir)
    res = estimate_occupancy(frame, model, method, depth_model=depth_model)
    data = res.to_json()
    data["frame"] = str(frame_dir)
    data["rack"] = model.name
    write_json(data, out)
    if overlay is not None:
        write_png(overlay, draw_occupancy(frame, model, res))
    write_recording(rerun, rerun_spawn, log_occupancy, frame, data, model)
    if res.status != "ok":
        fail(res.status, res.message)
    n = f"{int(res.occupancy.sum())}/{res.occupancy.size} slots occupied"
    if res.pose is None:
        say(f"{res.method} ({res.timing_ms['occupancy']:.0f} ms, no rack pose from this method): {n}")
    else:
        q = res.pose.quality
        say(f"rack {model.name} found (grid correlation {q.get('ecc')}, {res.timing_ms['localize']:.0f} ms + "
            f"{res.timing_ms['occupancy']:.0f} ms): {n}")
    for r, row in enumerate(res.occupancy):
        say(f"  row {r}  " + " ".join("#" if x else "." for x in row))


@app.command("analyze")
def analyze(
    scan: Path = typer.Argument(..., help="Scan folder (global/ + local/<name>/) or a single frame folder."),
    rack: Path | None = typer.Option(None, "--rack", help="rack.yaml (default: the scan's, else the standard 5x10)."),
    library: Path | None = typer.Option(None, "--library", help="Type library (SQLite); created when missing."),
    out: Path | None = typer.Option(None, "--out", help="Write the result JSON here."),
    scan_id: str | None = typer.Option(None, "--scan-id", help="Id stored with the observations (default: path)."),
    rerun: Path | None = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Occupancy, cap measurements and tube types (zero-shot, growing the library)."""
    import open3d  # noqa: F401  (timings below are the algorithm's, not the import's)

    from cellsight.cells.tuberack.analyze import analyze_scan, load_scan
    from cellsight.io.rerun import log_analysis, require_rerun, write_recording

    check_outputs({"result JSON": out, "type library": library, "recording": rerun}, [scan, rack])
    require_rerun(rerun, rerun_spawn)
    model = load_rack(scan, rack)
    # The library is opened (and created) by analyze_scan only once the scan has a trustworthy result.
    res = analyze_scan(scan, model, library, scan_id)
    write_json(res, out)
    if rerun is not None or rerun_spawn:
        write_recording(rerun, rerun_spawn, log_analysis, *load_scan(scan), res, model)
    if res["status"] != "ok":
        fail(res["status"], res["message"])
    occupied = [s for s in res["slots"] if s["occupied"]]
    new = sorted({s["type_id"] for s in occupied if s.get("new_type")})
    n_types = len({s.get("type_id") for s in occupied if s.get("type_id") is not None})
    source = f"{res['local_views']} local views" if res["local_views"] else "the global view"
    say(f"{len(occupied)} tubes, {res['caps_found']} caps measured from {source}"
        + (f"; {n_types} types" if library is not None else "") + (f", new type ids {new}" if new else "")
        + f" ({res['timing_ms']['total']:.0f} ms)")
    for r in range(res["rows"]):
        row = {s["col"]: s for s in res["slots"] if s["row"] == r}
        cells = []
        for c in range(res["cols"]):
            s = row[c]
            cells.append(" ." if not s["occupied"] else f"{s['type_id']:2d}" if s.get("type_id") is not None else " #")
        say(f"  row {r} " + " ".join(cells))


@app.command("scan")
def scan(
    out: Path = typer.Option(..., "--out", help="Scan folder to write."),
    sim: bool = typer.Option(False, "--sim", help="Run the loop in the simulator (the only backend so far)."),
    seed: int = typer.Option(0, "--seed", min=0),
    index: int = typer.Option(0, "--index", min=0),
    tubes: str = typer.Option("10:50", "--tubes", help="Tubes in the simulated rack, N or MIN:MAX."),
    types: str = typer.Option("1:4", "--types", help="Tube types, N or MIN:MAX."),
    planner: str = typer.Option("planned", "--planner", help="planned (few views, short tour) | raster (per slot)"),
    rerun: Path | None = rerun_option(),
    rerun_spawn: bool = rerun_spawn_option(),
) -> None:
    """Active scan: global view, occupancy, view planning, in-hand views; writes a scan folder + motion time."""
    from cellsight.cli.sim import parse_range
    from cellsight.core.errors import UsageError
    from cellsight.hw.sim_scan import simulated_scan
    from cellsight.io.rerun import recording, require_rerun
    from cellsight.sim.scenes.tuberack import TubeRackConfig

    if not sim:
        raise UsageError("only the simulated scan exists so far: pass --sim (real robots: see docs/tuberack.md)")
    cfg = TubeRackConfig(tubes=parse_range(tubes, "tubes", 0, 50), types=parse_range(types, "types", 1))
    check_outputs({"recording": rerun}, [], {"scan folder": out})
    require_rerun(rerun, rerun_spawn)
    output_dir(out, "scan folder")
    with output_errors(out), recording(rerun, rerun_spawn) as rec:
        s = simulated_scan(out, seed, index, cfg, planner=planner, recorder=rec)
    say(f"{planner} scan: {s['views']} local views, robot motion {s['motion_s']:.1f} s "
        f"(global view: {s['status']}); wrote {out}")
