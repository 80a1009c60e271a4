"""``cellsight train ...``: reproduce our shipped models (needs the `train` extra: `make train-env`)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import progress, say
from cellsight.cli.sim import ray_option
from cellsight.core.errors import UsageError

app = typer.Typer(help="Train the models we ship (PyTorch on the CPU; exported to ONNX).", no_args_is_help=True)


def command_line() -> str:
    """This invocation as a shell command (recorded in model cards so a run can be repeated)."""
    import shlex
    import sys

    return "cellsight " + shlex.join(sys.argv[1:])


def parse_layers(text: str) -> tuple[int, int]:
    """``--layers MIN:MAX`` -> (MIN, MAX), or a one-line usage error."""
    lo, sep, hi = text.partition(":")
    if not (sep and lo.strip().isdigit() and hi.strip().isdigit() and 1 <= int(lo) <= int(hi)):
        raise UsageError(f"--layers must be MIN:MAX with 1 <= MIN <= MAX, got {text!r}")
    return int(lo), int(hi)


def _need_torch() -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UsageError("training needs PyTorch: run `make train-env` (or pip install 'cellsight[train]')") from None


@app.command("occupancy")
def occupancy(
    out: Path = typer.Option(Path("models_out/occupancy"), "--out", help="Folder for the ONNX model and its card."),
    design: str = typer.Option("slots", "--design", help="slots: the rack-aligned slot model (frames with depth); "
                               "frame: the paper's whole-frame CNN (the route for RGB-only frames)."),
    scenes: int | None = typer.Option(None, "--scenes", min=10, help="Training scans (default 800; 2400 for "
                                      "--design frame)."),
    val: int = typer.Option(240, "--val", min=10, help="Validation scans."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Epochs (default 6; 14 for --design frame)."),
    seed: int = typer.Option(0, "--seed", min=0),
    finetune: list[Path] | None = typer.Option(None, "--finetune", help="Continue training the shipped slot model "
                                               "on recorded frames (DATASET_DIR of `cellsight collect`; repeatable)."),
    holdout: float = typer.Option(0.2, "--holdout", min=0.01, max=0.9, help="--finetune: held-out share (whole "
                                  "episodes when there are several)."),
    lr: float | None = typer.Option(None, "--lr", help="Peak learning rate (default 2e-3; 5e-4 with --finetune)."),
) -> None:
    """Learned occupancy on simulated depth: the slot model (about 10 minutes on 2 cores) or the paper's
    whole-frame CNN (about 25 minutes); or with --finetune: the shipped slot model fine-tuned on recorded frames,
    with before/after accuracy on a held-out split."""
    if design not in ("slots", "frame"):
        raise UsageError(f"unknown --design {design!r}; choose slots or frame")
    _need_torch()
    if finetune:
        if design != "slots":
            raise UsageError("--finetune continues the slot model; leave out --design frame")
        from cellsight.train.occupancy import finetune as run_finetune

        if out == Path("models_out/occupancy"):
            out = Path("models_out/occupancy_finetuned")
        m = run_finetune(finetune, out, epochs or 6, lr=lr or 5e-4, holdout=holdout, seed=seed,
                         progress=progress, log=say)
        say(f"wrote {out / 'occupancy_slots.onnx'}: held-out per-slot accuracy "
            f"{m['before']['heldout_slot_accuracy']:.4f} (shipped) -> {m['after']['heldout_slot_accuracy']:.4f} "
            f"(fine-tuned on {m['train_frames']} frames, {m['heldout_frames']} held out: {m['split']})")
        return
    if design == "slots":
        from cellsight.train.occupancy import train_slots

        m = train_slots(out, scenes or 800, val, epochs or 6, lr=lr or 2e-3, seed=seed, progress=progress, log=say)
        name, dest = "occupancy_slots.onnx", "occupancy_slots"
    else:
        from cellsight.train.occupancy import train

        m = train(out, scenes or 2400, val, epochs or 14, lr=lr or 2e-3, seed=seed, progress=progress, log=say)
        name, dest = "occupancy_cnn.onnx", "occupancy"
    say(f"wrote {out / name} ({m['onnx_bytes'] / 1e6:.2f} MB): val slot accuracy {m['val_slot_accuracy']:.4f}, "
        f"exact match {m['val_exact_match']:.3f}; copy the folder's files to src/cellsight/models/{dest}/ to ship it")


def _check_train_appearance(appearance: str) -> None:
    """Training looks: the shifted one is held out for `bench disassembly-parts/-screws --appearance shifted`."""
    if appearance not in ("randomised", "classic"):
        raise UsageError(f"--appearance must be randomised or classic (shifted is held out for the benchmarks), "
                         f"got {appearance!r}")


@app.command("screws")
def screws(
    out: Path = typer.Option(Path("models_out/screws"), "--out", help="Folder for the two ONNX models and the card."),
    drives: int = typer.Option(240, "--drives", min=4, help="Training drives (simulated)."),
    val: int = typer.Option(40, "--val", min=2, help="Validation drives."),
    epochs: int = typer.Option(36, "--epochs", min=1, help="Epochs per classifier model."),
    centers: bool = typer.Option(True, "--centers/--no-centers", help="Train the centre-heatmap network first "
                                 "(the third candidate source and a second score)."),
    center_epochs: int = typer.Option(30, "--center-epochs", min=1),
    centers_from: Path | None = typer.Option(None, "--centers-from", help="Reuse the heatmap network of this "
                                             "model folder instead of training one."),
    seed: int = typer.Option(0, "--seed", min=0),
    appearance: str = typer.Option("randomised", "--appearance", help="Look of the simulated drives: randomised "
                                   "(domain randomisation) | classic (the shipped models' data)."),
) -> None:
    """Screw detector models on simulated drives: the centre-heatmap network, then the screw / artefact CNN
    ensemble on the candidates of every source (about 30 minutes on 2 cores, plus rendering on a fresh run)."""
    _need_torch()
    from cellsight.train.screws import train

    _check_train_appearance(appearance)
    m = train(out, drives, val, epochs, seed=seed, centers=centers, center_epochs=center_epochs,
              centers_from=centers_from, progress=progress, log=say, command=command_line(), appearance=appearance)
    cm = m["val_confusion"]
    nets = "screw_centers.onnx, screw_cnn_a.onnx and screw_cnn_b.onnx" if centers else \
        "screw_cnn_a.onnx and screw_cnn_b.onnx"
    say(f"wrote {nets} to {out}: classifier validation accuracy {m['val_accuracy_ensemble']:.4f} "
        f"(TP {cm['tp']}, TN {cm['tn']}, FP {cm['fp']}, FN {cm['fn']}); copy them with MODEL_CARD.md and "
        f"metrics.json to src/cellsight/models/screws/ to ship them")


@app.command("masknet")
def masknet(
    out: Path = typer.Option(Path("models_out/masknet"), "--out", help="Folder for masknet.onnx, masknet.json, card."),
    config: str = typer.Option("lite", "--config", help="lite | paper, optionally +ablation (e.g. lite+no_dan)."),
    pallets: int = typer.Option(320, "--pallets", min=2, help="Simulated training pallets (two frames each)."),
    val: int = typer.Option(24, "--val", min=1, help="Simulated validation pallets."),
    data: list[Path] = typer.Option(None, "--data", help="Train on these labelled frame folders instead."),
    preset: str = typer.Option("pallet", "--preset", help="Classes of --data: pallet | hdd-parts."),
    epochs: int = typer.Option(18, "--epochs", min=1),
    batch: int = typer.Option(8, "--batch", min=1),
    time_limit: float | None = typer.Option(None, "--time-limit", min=1.0,
                                            help="Minutes of training: the learning rate anneals by elapsed time "
                                                 "too, and training stops when it is spent."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt."),
    init: Path = typer.Option(None, "--init", help="Fine-tune: start from this checkpoint.pt's weights and config "
                                                   "(fresh optimiser and schedule)."),
    layers: str = typer.Option("1:10", "--layers", help="Layer range MIN:MAX of the simulated training pallets."),
    train_seed: int = typer.Option(None, "--train-seed", min=0, help="Seed of the simulated training pallets "
                                                              "(default 410000)."),
    sim_data: Path = typer.Option(None, "--sim-data", help="Folder for the simulated pallets (default OUT/data); "
                                                           "reused when it already holds the same pallets."),
    lr0: float = typer.Option(0.01, "--lr0", min=1e-6, help="Peak learning rate (annealed to 0.0001)."),
    seed: int = typer.Option(0, "--seed", min=0),
    variation: str = typer.Option("default", "--variation", help="Simulated pallets: default (the shipped model's) "
                                  "| randomised (shafts, finish, layers, light: docs/simulator.md); shifted is held "
                                  "out for the benchmarks."),
) -> None:
    """MaskNet instance segmentation (RGB + XYZ) on simulated camshaft pallets; lite trains in under an hour."""
    _need_torch()
    from cellsight.core.classes import PRESETS
    from cellsight.train.masknet import TRAIN_SEED, train

    if preset not in PRESETS:
        raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    if variation not in ("default", "randomised"):
        raise UsageError(f"--variation must be default or randomised (shifted is held out), got {variation!r}")
    m = train(out, config, pallets, val, epochs=epochs, batch=batch, lr0=lr0, seed=seed, data_dirs=data or None,
              preset=PRESETS[preset], resume=resume, time_limit_min=time_limit, layers=parse_layers(layers),
              train_seed=TRAIN_SEED if train_seed is None else train_seed, sim_data=sim_data, init=init,
              command=command_line(), progress=progress, log=say, variation=variation)
    last = m["history"][-1]
    say(f"wrote {out}/masknet.onnx ({m['params'] / 1e6:.2f} M parameters, {m['train_s'] / 60:.1f} min): validation "
        f"F1 {last['val_f1']:.3f}, mean mask IoU {last['val_mean_iou']:.3f}; copy masknet.onnx, masknet.json, "
        f"MODEL_CARD.md and metrics.json to src/cellsight/models/masknet/ to ship it")


@app.command("parts")
def parts(
    variant: str = typer.Option("rgb", "--variant", help="rgb (top camera, RGB only) | rgbxyz (45-degree RGB-D)."),
    out: Path = typer.Option(None, "--out", help="Folder for masknet.onnx, the card and data/ "
                             "(default models_out/parts_VARIANT)."),
    drives: int = typer.Option(1000, "--drives", min=2, help="Simulated training drives (one frame each)."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Epochs (default 28; 30 with --finetune)."),
    batch: int = typer.Option(8, "--batch", min=1, help="Batch (with --finetune: at most 4)."),
    size: str = typer.Option("512x384", "--size", help="Model input (and training render) size WxH, multiples "
                             "of 32."),
    render_size: str = typer.Option(None, "--render-size", help="Render the drives at WxH instead of --size "
                                    "(resized for training as at inference)."),
    time_limit: float | None = typer.Option(None, "--time-limit", min=0.1,
                                            help="A safety net: stop after this many minutes of training (rendering "
                                                 "not counted; the learning rate then anneals by elapsed time too, so "
                                                 "the weights depend on the machine). Default: --epochs bound it."),
    resume: bool = typer.Option(False, "--resume", help="Reuse OUT/data and continue from OUT/checkpoint.pt."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes rendering the drives."),
    ray: str | None = ray_option(),
    seed: int = typer.Option(0, "--seed", min=0),
    backbone: str = typer.Option("cnn", "--backbone", help="cnn (a strided conv pyramid; the shipped model, fewer "
                                 "FLOPs per step on a CPU) | vit (MaskNet's ViT + URD branches)."),
    appearance: str = typer.Option("randomised", "--appearance", help="Look of the simulated drives: randomised "
                                   "(domain randomisation) | classic (the shipped models' data)."),
    finetune: Path = typer.Option(None, "--finetune", help="Fine-tune on your own labelled photos instead: a COCO "
                                  "export folder (annotations/ + images/), a COCO JSON file or a YOLO labels folder "
                                  "(docs/disassembly.md)."),
    images: Path = typer.Option(None, "--images", help="--finetune: the photos' folder (default: beside the labels)."),
    init: Path = typer.Option(None, "--init", help="Start from this checkpoint.pt / masknet.pt (its config) with a "
                              "fresh optimiser; with --finetune the default is the shipped rgb model's masknet.pt."),
    lr0: float = typer.Option(None, "--lr0", min=1e-6, help="Peak learning rate (default 0.01; 0.002 with "
                              "--finetune)."),
) -> None:
    """MaskNet for the 12 HDD part classes on simulated drives (5 training brands; 2 brands and bent lids held
    out for `bench disassembly-parts`); bounded by --epochs (about an hour on 2 cores for the rgb defaults). With
    --finetune: the shipped model fine-tuned on a few dozen labelled photos of your drives (minutes)."""
    from cellsight.train.parts import FINETUNE_EPOCHS, FINETUNE_LR0, check_variant

    if finetune is not None:
        if variant != "rgb":
            raise UsageError("--finetune continues the rgb model (plain photos); leave out --variant")
        _need_torch()
        from cellsight.train.parts import finetune as run_finetune

        out = out or Path("models_out/parts_rgb_finetuned")
        m = run_finetune(out, finetune, images, init, epochs or FINETUNE_EPOCHS, min(batch, 4), lr0 or FINETUNE_LR0,
                         seed, progress=progress, log=say, command=command_line())
        last = m["history"][-1]
        say(f"wrote {out}/masknet.onnx, fine-tuned on {m['finetune']['frames']} photos in {m['train_s'] / 60:.1f} min: "
            f"validation F1 {last['val_f1']:.3f}, mean mask IoU {last['val_mean_iou']:.3f}; use it with --model {out}")
        return
    if images is not None:
        raise UsageError("--images goes with --finetune")
    epochs = epochs or 28
    check_variant(variant)
    _check_train_appearance(appearance)
    out = out or Path(f"models_out/parts_{variant}")
    def wxh(text: str, name: str) -> tuple[int, int]:
        try:
            w, h = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise UsageError(f"{name} must be WxH (e.g. 512x384), got {text!r}") from None
        if w < 32 or h < 32:
            raise UsageError(f"{name} must be at least 32x32, got {text!r}")
        return w, h

    in_size = wxh(size, "--size")
    rsize = wxh(render_size, "--render-size") if render_size else None
    _need_torch()
    from cellsight.train.parts import train

    m = train(out, variant, drives, epochs, batch=batch, input_size=in_size, time_limit_min=time_limit,
              resume=resume, seed=seed, workers=workers, render_size=rsize, backbone=backbone, progress=progress,
              log=say, ray=ray, command=command_line(), appearance=appearance, init=init, lr0=lr0 or 0.01)
    last = m["history"][-1]
    say(f"wrote {out}/masknet.onnx ({variant}, {m['params'] / 1e6:.2f} M parameters, {m['onnx_bytes'] / 1e6:.1f} MB; "
        f"rendering {m['parts']['render_s']:.0f} s + training {m['train_s'] / 60:.1f} min): validation F1 "
        f"{last['val_f1']:.3f}, mean mask IoU {last['val_mean_iou']:.3f}; copy masknet.onnx, masknet.json, "
        f"MODEL_CARD.md and metrics.json to src/cellsight/models/parts_{variant}/ to ship it")
