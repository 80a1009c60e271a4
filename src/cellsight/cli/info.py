"""``cellsight info FRAME``: what a frame folder holds."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape

from cellsight.cli.common import check_outputs, say, write_json
from cellsight.core.frame import load_frame
from cellsight.core.stats import frame_summary


def register(app: typer.Typer) -> None:
    @app.command("info")
    def info(
        frame_dir: Path = typer.Argument(..., help="Frame folder (camera.json + rgb.png/depth.png) or .npz."),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
        out: Path | None = typer.Option(None, "--out", help="Also write the summary to this JSON file."),
    ) -> None:
        """Intrinsics, image sizes and depth statistics of a frame."""
        frame_files = [frame_dir / n for n in ("camera.json", "rgb.png", "depth.png", "meta.json")]
        check_outputs({"summary JSON": out}, [frame_dir, *(frame_files if frame_dir.is_dir() else [])])
        s = frame_summary(load_frame(frame_dir))
        s["path"] = str(frame_dir)
        write_json(s, out)
        if as_json:
            typer.echo(json.dumps(s, indent=1))
            return
        K = s["intrinsics"]
        parts = [p for p, ok in (("rgb", s["has_rgb"]), ("depth", s["has_depth"])) if ok]
        say(f"[bold]{escape(str(frame_dir))}[/bold]: {s['width']}x{s['height']} {' + '.join(parts)}"
            f"{', posed' if s['has_pose'] else ''}")
        say(f"  intrinsics fx={K['fx']:.2f} fy={K['fy']:.2f} cx={K['cx']:.2f} cy={K['cy']:.2f}"
            f"  (HFOV {s['hfov_deg']:.1f} deg)")
        if "depth" in s:
            d = s["depth"]
            if d["median_m"] is None:
                say("  depth: no valid pixels")
            else:
                say(f"  depth: {100 * d['valid_fraction']:.1f} % valid, min {d['min_m']:.4f} m, "
                    f"median {d['median_m']:.4f} m, max {d['max_m']:.4f} m (scale {s['depth_scale']:g})")
        if "rgb_mean" in s:
            say(f"  rgb mean {s['rgb_mean']}")
