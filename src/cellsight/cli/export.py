"""``cellsight export coco|yolo``: labelled frame folders (simulator output) as training sets for other frameworks."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import check_outputs, output_errors, say

app = typer.Typer(help="Export labelled frames (instances.png + classes.png) to COCO or YOLO-seg.",
                  no_args_is_help=True)

_SRC = typer.Argument(..., help="Frame folders, or folders searched for them (camera.json + instances.png + "
                                "classes.png).")
_OUT = typer.Option(..., "--out", help="Output folder (images/, annotations/ or labels/, data.yaml).")
_PRESET = typer.Option("pallet", "--preset", help="Class set: pallet (camshaft), hdd-parts (12 part classes) or "
                       "hdd (12 part classes + screw).")
_MIN_PIXELS = typer.Option(50, "--min-pixels", min=1, help="Drop instances with fewer visible pixels.")
_VAL = typer.Option(0.2, "--val-fraction", min=0.0, max=0.95, help="Share of scenes (parent folders) held out.")
_SEED = typer.Option(0, "--seed", min=0, help="Seed of the train/val split.")
_LINK = typer.Option(False, "--link", help="Symlink the images instead of copying them.")
_OVERWRITE = typer.Option(False, "--overwrite", help="Replace a previous export in --out.")


def _frames(src: list[Path], preset: str, out: Path):
    from cellsight.core.classes import PRESETS
    from cellsight.core.errors import NoDataError, UsageError
    from cellsight.io.labelled import find_frames

    if preset not in PRESETS:
        raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    frames = find_frames(src)
    if not frames:
        raise NoDataError(f"no labelled frame folders (camera.json + instances.png + classes.png) under "
                          f"{', '.join(map(str, src))}")
    check_outputs({}, [*src, *frames], {"export folder": out})
    return frames, PRESETS[preset]


def _report(kind: str, s) -> None:
    parts = ", ".join(f"{s.images[k]} {k} images / {s.instances[k]} instances" for k in s.images)
    say(f"{kind}: {parts} in {s.out}")


@app.command("coco")
def coco(
    src: list[Path] = _SRC, out: Path = _OUT, preset: str = _PRESET, min_pixels: int = _MIN_PIXELS,
    val_fraction: float = _VAL, seed: int = _SEED,
    segmentation: str = typer.Option("rle", "--segmentation", help="rle (exact) or polygon (outer contours)."),
    link: bool = _LINK, overwrite: bool = _OVERWRITE,
) -> None:
    """COCO instance segmentation: images/{train,val}/ and annotations/instances_{train,val}.json."""
    from cellsight.io.coco import export_coco

    frames, p = _frames(src, preset, out)
    with output_errors(out):
        s = export_coco(frames, out, p, min_pixels, val_fraction, seed, segmentation, link, overwrite)
    _report("COCO", s)


@app.command("yolo")
def yolo(
    src: list[Path] = _SRC, out: Path = _OUT, preset: str = _PRESET, min_pixels: int = _MIN_PIXELS,
    val_fraction: float = _VAL, seed: int = _SEED, link: bool = _LINK, overwrite: bool = _OVERWRITE,
) -> None:
    """YOLO-seg (ultralytics): images/ and labels/ per split with normalised polygons, plus data.yaml."""
    from cellsight.io.yolo import export_yolo

    frames, p = _frames(src, preset, out)
    with output_errors(out):
        s = export_yolo(frames, out, p, min_pixels, val_fraction, seed, link, overwrite)
    _report("YOLO-seg", s)
