"""``cellsight sim ...``: render simulated scenes with ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from cellsight.cli.common import output_dir, output_errors, run_jobs, say
from cellsight.core.errors import UsageError

app = typer.Typer(help="Render simulated RGB-D scenes with ground truth.", no_args_is_help=True)

#: ``--ray`` on every command whose scenes / trials are independent jobs (sim, bench, train); docs/ray.md.
RAY_HELP = "Run the jobs as Ray tasks: local (a local cluster) or a cluster ADDRESS (ray://host:10001 or auto)."


def ray_option() -> Any:
    """The ``--ray`` option (default: no Ray)."""
    return typer.Option(None, "--ray", metavar="local|ADDRESS", help=RAY_HELP)


def parse_range(text: str, name: str, lo: int = 0, hi: int | None = None) -> tuple[int, int]:
    """'10:50' -> (10, 50); '7' -> (7, 7). Raises UsageError on anything else."""
    try:
        parts = [int(p) for p in text.split(":")]
    except ValueError:
        raise UsageError(f"--{name} must be N or MIN:MAX (integers), got {text!r}") from None
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or parts[0] > parts[1] or parts[0] < lo or (hi is not None and parts[1] > hi):
        bound = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise UsageError(f"--{name} must be N or MIN:MAX with MIN <= MAX within {bound}, got {text!r}")
    return parts[0], parts[1]


def _one_scan(args: tuple) -> str:
    from cellsight.sim.scenes.tuberack import write_tuberack_scan

    out, seed, i, config, rack, local = args
    return str(write_tuberack_scan(out, seed, i, config, rack, local))


def one_pallet(args: tuple) -> str:
    """A ``sim pallet`` job (module level, for worker processes and Ray tasks): (out, seed, index, PalletConfig)."""
    from cellsight.sim.scenes.pallet import write_pallet_scene

    out, seed, i, cfg = args
    return str(write_pallet_scene(out, seed, i, cfg))


@app.command("tuberack")
def tuberack(
    n: int = typer.Option(1, "--n", min=1, help="Number of scenes."),
    seed: int = typer.Option(0, "--seed", min=0, help="Run seed; scene i is seeded from (seed, i)."),
    out: Path = typer.Option(..., "--out", help="Output folder; scene i goes to OUT/scene_{i:05d}/."),
    tubes: str = typer.Option("10:50", "--tubes", help="Tubes per rack, N or MIN:MAX."),
    types: str = typer.Option("1:4", "--types", help="Tube types per rack, N or MIN:MAX."),
    type_names: str | None = typer.Option(None, "--type-names", help="Comma-separated catalogue names to draw from."),
    local_views: bool = typer.Option(False, "--local-views", help="Also render a local view above each tube."),
    sensor: str = typer.Option("d405", "--sensor", help="Depth sensor model: d405, ideal, nerian, fm811."),
    rack_yaml: Path | None = typer.Option(None, "--rack", help="rack.yaml (default: the standard 5x10 rack)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Parallel worker processes."),
    start: int = typer.Option(0, "--start", min=0, help="Index of the first scene (to split runs across machines)."),
    ray: str | None = ray_option(),
) -> None:
    """Tube-rack scans: global view, optional local views, rack.yaml and gt.json per scene."""
    from cellsight.core.rack import RackModel
    from cellsight.sim.scenes.tube_types import get_types
    from cellsight.sim.scenes.tuberack import TubeRackConfig
    from cellsight.sim.sensors import get_sensor

    rack = RackModel.from_yaml(rack_yaml) if rack_yaml else RackModel.standard()
    names = tuple(s.strip() for s in type_names.split(",") if s.strip()) if type_names else None
    get_types(list(names) if names else None)
    get_sensor(sensor)
    cfg = TubeRackConfig(
        tubes=parse_range(tubes, "tubes", 0, rack.rows * rack.cols),
        types=parse_range(types, "types", 1, len(names) if names else len(get_types(None))),
        type_names=names, sensor=sensor,
    )
    if names and cfg.types[0] > len(names):
        raise UsageError(f"--types asks for at least {cfg.types[0]} types but --type-names lists {len(names)}")
    output_dir(out, inputs=[rack_yaml])
    jobs = [(out / f"scene_{i:05d}", seed, i, cfg, rack, local_views) for i in range(start, start + n)]
    with output_errors(out):
        run_jobs(_one_scan, jobs, workers, "rendering tube racks", ray=ray, folders=True)
    via = f", Ray {ray}" if ray else ""
    say(f"wrote {n} tube-rack scan(s) to {out} (sensor {sensor}{', with local views' if local_views else ''}{via})")


@app.command("handeye")
def handeye(
    n: int = typer.Option(15, "--n", min=3, help="Robot poses."),
    mode: str = typer.Option("eye_in_hand", "--mode", help="eye_in_hand | eye_to_hand"),
    seed: int = typer.Option(0, "--seed", min=0),
    out: Path = typer.Option(..., "--out", help="Output: frames/NNN/, poses.json, board.yaml, gt.json."),
) -> None:
    """A simulated hand-eye calibration run with a ChArUco board."""
    from cellsight.calib.handeye import MODES
    from cellsight.sim.scenes.board import simulate_handeye

    if mode not in MODES:
        raise UsageError(f"unknown mode {mode!r}; choose eye_in_hand or eye_to_hand")
    output_dir(out)
    run = simulate_handeye(n, mode, seed)
    with output_errors(out):
        run.write(out)
    say(f"wrote {n} {mode} calibration views to {out}")
