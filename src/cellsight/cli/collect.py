"""``cellsight collect ...`` (labelled data from a robot cell) and ``cellsight record`` (frames from a camera)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import check_outputs, output_dir, output_errors, say, write_json, write_text

app = typer.Typer(help="Collect labelled data with a robot cell (simulated or real; see docs/hardware.md).",
                  no_args_is_help=True)


def _rack(path: Path | None):
    from cellsight.core.rack import RackModel

    return RackModel.from_yaml(path) if path is not None else RackModel.standard()


@app.command("rearrange")
def rearrange(
    out: Path = typer.Option(..., "--out", help="Dataset folder (rerun the same command to resume)."),
    initial: Path = typer.Option(..., "--initial", help="state.json: the rack's known initial state."),
    steps: int = typer.Option(..., "--steps", min=1, help="Moves; the run writes steps + 1 frames."),
    camera: str = typer.Option("sim", "--camera", help="sim | realsense"),
    arm: str = typer.Option("sim", "--arm", help="sim | xarm"),
    rack: Path | None = typer.Option(None, "--rack", help="rack.yaml (default: the standard 5x10)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seeds the moves (and, in simulation, the cell)."),
    cell: Path | None = typer.Option(None, "--cell", help="cell.yaml for hardware (IP, poses, hand-eye)."),
    sim_setting: str = typer.Option("train", "--sim-setting", help="Simulated look: train | shifted."),
    depth_only: bool = typer.Option(False, "--depth-only", help="Simulation: render depth only (faster)."),
) -> None:
    """Capture, move a random tube to a random empty slot, capture, ...: every frame labelled by the journal."""
    from cellsight.hw.cell import CellConfig, open_cell
    from cellsight.hw.collect import Journal, collect_rearrange, replay
    from cellsight.hw.state import load_state

    check_outputs({}, [initial, rack, cell], {"dataset folder": out})
    model = _rack(rack)
    state0 = load_state(initial, model)
    cfg = CellConfig.from_yaml(cell)
    if camera != "sim" and cell is None:
        from cellsight.core.errors import UsageError

        raise UsageError("real hardware needs --cell cell.yaml (see docs/hardware.md)")
    # In simulation the cell is rebuilt as the journal left it (completed moves, a tube in the gripper).
    events = Journal(out / "journal.jsonl").read() if (out / "collect.json").exists() else []
    moves, picked = [], None
    for e in events:
        if e["event"] == "move":
            cur = e
        elif e["event"] == "picked":
            picked = cur["src"]
        elif e["event"] == "placed":
            moves.append((cur["src"], cur["dst"]))
            picked = None
    _, done, _ = replay(state0, events)
    c = open_cell(camera, arm, model, state0, cfg, seed, sim_setting, moves, picked, depth_only)
    settings = {"camera": camera, "arm": arm}
    if camera == "sim":
        settings.update(sim_setting=sim_setting, depth_only=depth_only)
    try:
        with output_errors(out):
            res = collect_rearrange(c.camera, c.arm, model, state0, steps, out, seed, c.capture_pose, settings, say)
    finally:
        c.close()
    mean = sum(res.motion_s) / len(res.motion_s) if res.motion_s else 0.0
    say(f"{'resumed: ' if res.resumed else ''}{res.frames} labelled frames in {out / 'frames'} "
        f"({res.captured_now} captured now, {res.steps_done}/{steps} moves; arm time {mean:.1f} s per move)")


@app.command("random-state")
def random_state_cmd(
    out: Path = typer.Option(..., "--out", help="state.json to write."),
    tubes: int = typer.Option(20, "--tubes", min=0),
    rack: Path | None = typer.Option(None, "--rack", help="rack.yaml (default: the standard 5x10)."),
    seed: int = typer.Option(0, "--seed", min=0),
    types: str | None = typer.Option(None, "--types", help="Comma-separated tube type names to draw from."),
) -> None:
    """Write a random initial state (for simulation, or as a layout to set up by hand)."""
    from cellsight.hw.state import random_state

    check_outputs({"state JSON": out}, [rack])
    model = _rack(rack)
    s = random_state(model, tubes, seed, [t.strip() for t in types.split(",")] if types else None)
    write_json(s.to_json(model.name), out)  # what hw.state.save_state writes, atomically
    say(f"wrote {out}: {tubes} tubes in a {model.rows}x{model.cols} rack")


def record(
    out: Path = typer.Option(..., "--out", help="Folder for frame folders 000000, 000001, ..."),
    camera: str = typer.Option("sim", "--camera", help="realsense | sim"),
    n: int = typer.Option(1, "--n", min=1, help="Frames to record."),
    interval: float = typer.Option(0.0, "--interval", min=0.0, help="Seconds between frames."),
    serial: str | None = typer.Option(None, "--serial", help="RealSense serial (default: the first device)."),
    width: int | None = typer.Option(None, "--width", min=1, max=16384, help="RealSense stream width (default 848)."),
    height: int | None = typer.Option(None, "--height", min=1, max=16384, help="RealSense stream height (default "
                                      "480)."),
    preset: str = typer.Option("High Accuracy", "--preset", help="RealSense visual preset name."),
    rack: Path | None = typer.Option(None, "--rack", help="Simulation: rack.yaml."),
    initial: Path | None = typer.Option(None, "--initial", help="Simulation: state.json (default: random)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Simulation: seed of the cell."),
    sim_setting: str = typer.Option("train", "--sim-setting", help="Simulation: train | shifted."),
) -> None:
    """Record frame folders from a camera; every analysis command reads them as it reads simulated ones."""
    import time

    import yaml

    from cellsight.core.errors import UsageError
    from cellsight.core.files import write_folder_atomic
    from cellsight.core.frame import save_frame

    if camera not in ("realsense", "sim"):
        raise UsageError(f"unknown camera {camera!r}; choose realsense or sim")
    if camera == "sim" and (width is not None or height is not None):
        raise UsageError("--width and --height set the RealSense stream; the simulated camera renders at its own size")
    check_outputs({}, [rack, initial], {"recording folder": out})
    if camera == "realsense":
        from cellsight.hw.realsense import RealSenseCamera

        cam = RealSenseCamera(serial, width or 848, height or 480, preset=preset or None)
    else:
        from cellsight.hw.sim import SimCamera, SimRackWorld
        from cellsight.hw.state import load_state, random_state

        model = _rack(rack)
        st = load_state(initial, model) if initial else random_state(model, model.rows * model.cols // 2, seed)
        cam = SimCamera(SimRackWorld(model, st, seed, sim_setting))  # type: ignore[assignment]
    try:
        output_dir(out)
        if camera == "sim":
            write_text(out / "rack.yaml", yaml.safe_dump(model.to_dict(), sort_keys=False))  # as RackModel.to_yaml
        for i in range(n):
            if i and interval:
                time.sleep(interval)
            frame = cam.capture()
            with output_errors(out):
                p = write_folder_atomic(out / f"{i:06d}", lambda tmp: save_frame(frame, tmp))  # noqa: B023
            say(f"wrote {p}")
    finally:
        cam.close()
    write_json({"camera": camera, "frames": n}, out / "record.json")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="collect")
    root.command("record")(record)
