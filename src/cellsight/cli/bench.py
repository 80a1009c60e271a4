"""``cellsight bench ...``: reproduce paper tables and measure speed (see BENCHMARKS.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import say, write_json

app = typer.Typer(help="Benchmarks (see BENCHMARKS.md).", no_args_is_help=True)


@app.command("sim")
def sim(
    out: Path = typer.Option(Path("bench_out/sim"), "--out", help="Folder for summary.json."),
    quick: bool = typer.Option(False, "--quick", help="Fewer frames (same code path)."),
    frames: int = typer.Option(20, "--frames", min=1, help="Frames per run."),
    runs: int = typer.Option(3, "--runs", min=1, help="Runs; the median is reported."),
    sensor: str = typer.Option("d405", "--sensor", help="Sensor model."),
) -> None:
    """Simulator speed: 640x480 global view of a full 5x10 rack (RGB + depth + labels)."""
    from cellsight.bench.sim import bench_sim

    s = bench_sim(frames=min(frames, 5) if quick else frames, runs=runs, sensor=sensor)
    write_json(s, out / "summary.json")
    say(f"sim bench on {s['machine']['cpu']} ({s['machine']['cores']} cores), {s['triangles']} triangles, "
        f"{s['resolution'][0]}x{s['resolution'][1]}, sensor {s['sensor']}:")
    for name, m in s["modes"].items():
        say(f"  {name:18s} {m['ms_per_frame']:7.1f} ms/frame  {m['fps']:6.1f} fps  (runs {m['runs_ms']})")
    say(f"  scene build + BVH {s['scene_build_s']:.2f} s; target {s['target_fps']:.0f} fps (full); "
        f"summary in {out / 'summary.json'}")
