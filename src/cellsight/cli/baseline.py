"""``cellsight bench yolo-baseline``: the optional ultralytics YOLO11n-seg baseline (``make baseline-env``)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import progress, say


def register_bench(bench_app: typer.Typer) -> None:
    """Add ``cellsight bench yolo-baseline``."""

    @bench_app.command("yolo-baseline")
    def yolo_baseline(
        train_data: list[Path] = typer.Option(..., "--train-data", help="Labelled training frames (repeatable), "
                                              "e.g. models_out/masknet/data/train."),
        minutes: float = typer.Option(50.0, "--minutes", min=0.1, help="CPU training budget (ultralytics `time`)."),
        out: Path = typer.Option(Path("bench_out/yolo-baseline"), "--out", help="Folder for summary.json, the "
                                 "export, the ultralytics run and predictions.json."),
        eval_data: list[Path] = typer.Option(None, "--eval-data", help="Labelled frames to score on (repeatable); "
                                             "default: `bench masknet`'s held-out pallets, rendered under --out."),
        eval_pallets: int = typer.Option(20, "--eval-pallets", min=1, help="Held-out pallets without --eval-data."),
        val_data: list[Path] = typer.Option(None, "--val-data", help="Validation frames (repeatable), e.g. "
                                            "models_out/masknet/data/val; default: --val-fraction of the scenes."),
        val_fraction: float = typer.Option(0.1, "--val-fraction", min=0.0, max=0.95),
        imgsz: int = typer.Option(384, "--imgsz", min=32, help="Input size (MaskNet lite's long side)."),
        batch: int = typer.Option(16, "--batch", min=1),
        seed: int = typer.Option(0, "--seed", min=0),
        threads: int = typer.Option(0, "--threads", min=0, help="Torch threads (0: OMP_NUM_THREADS, else all cores)."),
        preset: str = typer.Option("pallet", "--preset", help="Class set of the export (pallet or hdd-parts)."),
    ) -> None:
        """YOLO11n-seg from its YAML, trained on the same export and CPU budget as MaskNet, scored like it.

        Skips (exit 0, summary status "skipped") when the baseline venv is not installed."""
        from cellsight.bench.yolo_baseline import NOT_INSTALLED, run
        from cellsight.cli.common import write_json
        from cellsight.core.classes import PRESETS
        from cellsight.core.errors import UsageError

        if preset not in PRESETS:
            raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        s = run(train_data, minutes, out, eval_data or None, eval_pallets, val_data or None, val_fraction, imgsz,
                batch, seed, threads, preset, progress=progress, log=say)
        write_json(s, out / "summary.json")
        if s["status"] == "skipped":
            say(NOT_INSTALLED)
            return
        r, t = s["yolo11n-seg"], s["train"]
        say(f"YOLO11n-seg ({t['epochs_run']} epochs, {t['train_s']:.0f} s of a {minutes:g} min budget, imgsz "
            f"{imgsz}): P {r['precision']:.4f}  R {r['recall']:.4f}  F1 {r['f1']:.4f} at IoU 0.6 (conf "
            f"{r['conf']}), best F1 {r['best_f1']:.4f}@{r['best_f1_conf']}, mAP50 {r['map50'] or 0:.4f}, "
            f"mAP50:95 {r['map'] or 0:.4f}; {r['ms_per_frame_median']} ms/frame (PyTorch, CPU) on "
            f"{s['eval']['frames']} frames")
        say(f"summary in {out / 'summary.json'}; predictions for `bench masknet --yolo` in "
            f"{out / 'predictions.json'}")
