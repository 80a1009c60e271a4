"""``cellsight train parts``: MaskNet (the shared segmentation family) on simulated hard drives for the 12 part
classes of ``sim/scenes/hdd_parts.py`` (preset ``hdd-parts``), in two variants:

- ``rgb``: the monocular top camera's frames (``top/``), one ViT branch (``modalities="rgb"``);
- ``rgbxyz``: the 45-degree RGB-D camera's frames (``rgbd/``), RGB + back-projected XYZ branches fused by AFF.

Split (the benchmark, ``bench/disassembly_parts.py``, draws the held-out side): training drives come from
``TRAIN_SEED`` with the five ``TRAIN_BRANDS`` only; ``HELDOUT_BRANDS`` (brand_f, brand_g) and the held-out damage
setting ``HELDOUT_DAMAGE`` (a bent lid) never appear in training: scene indices whose draw gives a bent lid are
skipped. Training drives are damaged (a missing part) with p = 0.05 (the HDD paper's 5 % damaged devices) and have a
removed part lying on top with p = 0.05; all six stages and both table states are drawn.

Frames are rendered at the model's input size (4:3, e.g. 512 x 384), so no resizing happens in training; the
model resizes any frame at inference (the benchmark feeds 1024 x 768 renders).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cellsight.core.classes import HDD_PARTS
from cellsight.core.errors import UsageError
from cellsight.io.labelled import find_frames
from cellsight.segment.masknet.config import MaskNetConfig, get_config
from cellsight.sim.scenes.hdd_parts import BRAND_NAMES

TRAIN_SEED = 530_000
TRAIN_BRANDS = BRAND_NAMES[:5]
HELDOUT_BRANDS = BRAND_NAMES[5:]
HELDOUT_DAMAGE = "bent_lid"
TRAIN_DAMAGED_P = 0.05  # the HDD paper: 5 % of its 500 annotated devices were damaged
TRAIN_MISPLACED_P = 0.05
#: The look of the training drives (``sim/scenes/hdd_appearance.py``): domain randomisation by default. The
#: shipped models were trained on ``classic`` (``--appearance classic`` reproduces them).
TRAIN_APPEARANCE = "randomised"
#: variant -> (camera view the frames come from, MaskNet modalities)
VARIANTS = {"rgb": ("top", "rgb"), "rgbxyz": ("rgbd", "rgbxyz")}
DEFAULT_INPUT_SIZE = (512, 384)  # (W, H): the drives' 4:3 aspect, multiples of 32
#: Defaults sized for <= 60 min on 2 cores: ~0.1-0.5 s per drive to render (2 workers) + a 52-minute training budget.
#: With ``cellsight train parts``'s default ``--backbone cnn`` they are the shipped model's recipe (mask AP 69.5 on
#: the held-out drives, BENCHMARKS.md).
DEFAULT_DRIVES = 1000
DEFAULT_EPOCHS = 28
DEFAULT_TIME_LIMIT_MIN = None  # epoch-bounded by default: the same command gives the same weights anywhere


def check_variant(variant: str) -> tuple[str, str]:
    """(view, modalities) of a variant; UsageError for an unknown one."""
    if variant not in VARIANTS:
        raise UsageError(f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    return VARIANTS[variant]


def parts_config(variant: str, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE,
                 base: str | MaskNetConfig = "lite", backbone: str | None = None) -> MaskNetConfig:
    """MaskNet config of a parts variant: ``base`` (lite) with the 12 part classes, the variant's modalities and
    ``input_size`` (W, H; multiples of 32); ``backbone`` (vit | cnn) replaces the base's."""
    _, modalities = check_variant(variant)
    cfg = get_config(base) if isinstance(base, str) else base
    backbone = backbone or cfg.backbone
    name = f"parts-{variant}" + ("-cnn" if backbone == "cnn" else "")
    return cfg.with_(name=name, class_names=HDD_PARTS.names, modalities=modalities, backbone=backbone,
                     input_size=(int(input_size[0]), int(input_size[1])))


def training_scene_config(image_size: tuple[int, int] = DEFAULT_INPUT_SIZE, sensor: str = "d405",
                          appearance: str = TRAIN_APPEARANCE) -> Any:
    from cellsight.sim.scenes.hdd import HddConfig

    return HddConfig(brands=TRAIN_BRANDS, damaged_p=TRAIN_DAMAGED_P, misplaced_p=TRAIN_MISPLACED_P,
                     image_size=image_size, sensor=sensor, appearance=appearance)


def training_indices(n: int, seed: int = TRAIN_SEED, config: Any = None) -> list[int]:
    """The first ``n`` scene indices of ``seed`` whose drive is not in the held-out damage setting (a bent lid).
    Building a scene without rendering it costs ~15 ms, so the filter is cheap."""
    from dataclasses import replace

    from cellsight.sim.scenes.hdd import make_hdd_scene

    # The look never changes the drive: filter on the classic scene (no textures to draw, ~15 ms a scene).
    config = replace(config or training_scene_config(), appearance="classic")
    out, i = [], 0
    while len(out) < n:
        if make_hdd_scene(seed, i, config).damaged != HELDOUT_DAMAGE:
            out.append(i)
        i += 1
    return out


def _render(job: tuple[Path, int, int, Any, str]) -> str:
    from cellsight.sim.scenes.hdd import write_hdd_scene

    out, seed, i, cfg, view = job
    return str(write_hdd_scene(out, seed, i, cfg, views=(view,)))


def simulate_drives(root: str | Path, n: int, variant: str, image_size: tuple[int, int] = DEFAULT_INPUT_SIZE,
                    seed: int = TRAIN_SEED, workers: int = 1, progress: Callable | None = None,
                    ray: str | None = None, appearance: str = TRAIN_APPEARANCE) -> list[Path]:
    """Render ``n`` training drives (only the variant's camera) as ``root/drive_NNNNN/{top|rgbd}/``; drives already
    there (gt.json written) are kept, so a second call or ``--resume`` reuses them. Returns the frame folders.
    The drives render in ``workers`` processes, or as Ray tasks with ``ray`` (local or a cluster address; the
    files come back here), the same bytes either way: drive k is seeded from (seed, its index) only."""
    from cellsight.dist.files import map_folder_jobs
    from cellsight.dist.jobs import ticker

    view, _ = check_variant(variant)
    root = Path(root)
    cfg = training_scene_config(image_size, appearance=appearance)
    jobs = [(root / f"drive_{k:05d}", seed, i, cfg, view) for k, i in enumerate(training_indices(n, seed, cfg))
            if not (root / f"drive_{k:05d}" / "gt.json").is_file()]
    if jobs:
        desc = f"rendering {len(jobs)} drives ({view} camera, seed {seed})"
        map_folder_jobs(_render, jobs, workers=workers, ray=ray, on_done=ticker(progress, len(jobs), desc))
    frames = [p for p in find_frames(root) if p.name == view and p.parent.name < f"drive_{n:05d}"]
    return frames


def train(out_dir: str | Path, variant: str = "rgb", drives: int = DEFAULT_DRIVES, epochs: int = DEFAULT_EPOCHS,
          batch: int = 8, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE,
          time_limit_min: float | None = DEFAULT_TIME_LIMIT_MIN, resume: bool = False, seed: int = 0,
          workers: int = 2, model_config: MaskNetConfig | None = None, render_size: tuple[int, int] | None = None,
          backbone: str | None = None, progress: Callable | None = None, log: Callable = print,
          ray: str | None = None, command: str | None = None, appearance: str = TRAIN_APPEARANCE,
          init: str | Path | None = None, lr0: float = 0.01) -> dict[str, Any]:
    """Simulate ``drives`` training drives under ``out_dir/data``, train MaskNet on them (validation: the last
    10 % of the drives) and write ``masknet.onnx``, ``masknet.json``, ``metrics.json`` (with a ``parts`` entry: the
    split) and a parts MODEL_CARD.md into ``out_dir``. ``model_config`` replaces the lite base (tests use a tiny
    one); its input size is replaced by ``input_size``. ``render_size`` (W, H) renders the drives at another size
    than the input (the dataset then resizes them as inference does; memory grows with its area). ``ray`` renders
    the drives as Ray tasks (``simulate_drives``); training runs here. ``init``: continue from these weights (a
    ``checkpoint.pt`` or ``masknet.pt``; their configuration is used) with a fresh optimiser and peak rate ``lr0``.
    Returns the metrics."""
    from cellsight.train.masknet import train as train_masknet

    view, _ = check_variant(variant)
    if drives < 2:
        raise UsageError(f"--drives must be at least 2 (one for validation), got {drives}")
    cfg = parts_config(variant, input_size, model_config or "lite", backbone)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rsize = tuple(render_size) if render_size else cfg.input_size
    frames = simulate_drives(out / "data", drives, variant, rsize, TRAIN_SEED, workers, progress, ray, appearance)
    t_render = time.time() - t0
    log(f"{len(frames)} {view} frames rendered or reused in {t_render:.0f} s "
        f"({t_render / max(drives, 1):.2f} s per drive)")
    data = [out / "data" / f"drive_{k:05d}" for k in range(drives)]  # the first ``drives`` (more may be cached)
    m = train_masknet(out, cfg, epochs=epochs, batch=batch, lr0=lr0, seed=seed, data_dirs=data,
                      preset=HDD_PARTS, resume=resume, time_limit_min=time_limit_min, progress=progress, log=log,
                      command=command, init=Path(init) if init else None)
    m["parts"] = {"variant": variant, "view": view, "drives": drives, "train_seed": TRAIN_SEED,
                  "brands": list(TRAIN_BRANDS), "heldout_brands": list(HELDOUT_BRANDS),
                  "heldout_damage": HELDOUT_DAMAGE, "damaged_p": TRAIN_DAMAGED_P, "misplaced_p": TRAIN_MISPLACED_P,
                  "image_size": list(rsize), "render_s": round(t_render, 1), "workers": workers,
                  "appearance": appearance}
    (out / "metrics.json").write_text(json.dumps(m, indent=1) + "\n")
    write_parts_card(out / "MODEL_CARD.md", m)
    return m


def write_parts_card(path: Path, m: dict[str, Any]) -> None:
    """MODEL_CARD.md of a parts model from its metrics (``train`` output)."""
    c, p = m["config"], m["parts"]
    last = m["history"][-1] if m["history"] else {}
    w, h = c["input_size"]
    inputs = (f"`rgb` (1, 3, {h}, {w}) 0-255 and `xyz` (1, 3, {h}, {w}) (back-projected depth, centred on the "
              "median point, / 0.25 m)" if c["modalities"] == "rgbxyz" else f"`rgb` (1, 3, {h}, {w}) 0-255")
    cam = ("the monocular top camera (`top/`)" if p["view"] == "top"
           else "the 45-degree D405-like RGB-D camera (`rgbd/`)")
    trunk = (f"ViT d = {c['dim']}, {c['depth']} layers, patch {c['patch']}" if c.get("backbone", "vit") == "vit"
             else f"CNN backbone, widths {'/'.join(map(str, c['widths']))} at strides 4-32")
    bb = f" --backbone {c.get('backbone', 'vit')}"
    if m.get("time_limit_min") is not None:
        bb += f" --time-limit {m['time_limit_min']:g}"
    cmd = m.get("command") or f"cellsight train parts --variant {p['variant']} --drives {p['drives']} --epochs " \
                              f"{m['epochs']}{bb}"
    path.write_text(f"""# masknet.onnx — HDD part segmentation, `{p['variant']}` variant (MaskNet {c['name']})

- **Task**: instance masks of the 12 hard-drive part classes ({', '.join(c['class_names'])}) in frames of {cam}.
  Inputs: {inputs}; any frame is resized to the input size. Decode with `cellsight.segment.masknet.infer`
  (`MaskNetSegmenter(folder).segment(frame)`); used by `cellsight disassembly analyze` (parts in the predicates).
- **Architecture**: MaskNet {c['name']} ({trunk}, modalities
  {c['modalities']}, fusion {c['fusion']}, DAN {'on' if c['dan'] else 'off'}); {m['params'] / 1e6:.2f} M parameters;
  ONNX {m['onnx_bytes'] / 1e6:.1f} MB.
- **Data**: {p['drives']} simulated drives of seed {p['train_seed']} ({m['train_frames']} training + {m['val_frames']}
  validation frames, the last 10 %), rendered at {p['image_size'][0]} x {p['image_size'][1]}; brands
  {', '.join(p['brands'])}; all six stages, flat and tilted table; damaged (missing part) p = {p['damaged_p']},
  removed part on top p = {p['misplaced_p']}. Held out for `cellsight bench disassembly-parts`: brands
  {', '.join(p['heldout_brands'])} and the damage setting `{p['heldout_damage']}` (bent lid).
  Augmentation: horizontal flip p = 0.5, colour jitter +-15 %, depth noise sigma 0.01 m (rgbxyz).
- **Training**: `{cmd}`:
  SGD momentum {m['momentum']} (Nesterov), weight decay {m['weight_decay']}, lr {m['lr0']} -> {m['lrf']}, batch
  {m['batch']}, {m['epochs_run']} epochs run, seed {m['seed']}, torch {m['torch']}, CPU; rendering {p['render_s']} s +
  training {m['train_s'] / 60:.1f} min, {m['date']}.
- **Validation** (last epoch, IoU 0.6): F1 {last.get('val_f1', float('nan'))}, mean best mask IoU
  {last.get('val_mean_iou', float('nan'))}. Held-out COCO mask AP: `cellsight bench disassembly-parts`
  (BENCHMARKS.md).
- **ONNX parity** with PyTorch: max abs difference {m['onnx_torch_max_abs_diff']:.2e}.
- **Limits**: simulated drives only; not evaluated on real images.
""")


#: Fine-tuning on a user's labelled photos (``cellsight train parts --finetune``): fewer, gentler steps than training.
FINETUNE_EPOCHS = 30
FINETUNE_LR0 = 0.002


def label_sets(source: str | Path, images: str | Path | None = None) -> list[tuple[Path, Path]]:
    """(labels, images folder) pairs of a fine-tuning source: a COCO export folder (``annotations/instances_<split>
    .json`` with ``images/<split>/``, as ``cellsight export coco`` writes it), a COCO JSON file (its images in
    ``images``, else beside it) or a YOLO labels folder (``images`` required)."""
    from cellsight.core.errors import InputError

    src = Path(source)
    if src.is_dir() and (src / "annotations").is_dir():
        pairs = []
        for js in sorted((src / "annotations").glob("*.json")):
            split = js.stem.removeprefix("instances_")
            folder = Path(images) if images else next(
                (d for d in (src / "images" / split, src / "images", src) if d.is_dir()), src)
            pairs.append((js, folder))
        if not pairs:
            raise InputError(f"{src / 'annotations'}: no COCO JSON file")
        return pairs
    if src.is_file():
        return [(src, Path(images) if images else src.parent)]
    if src.is_dir():
        if images is None:
            raise UsageError(f"{src}: a folder of YOLO labels needs --images (the photos' folder)")
        return [(src, Path(images))]
    raise InputError(f"{src}: no such label file or folder (--finetune)")


def frames_from_labels(source: str | Path, out: str | Path, images: str | Path | None = None
                       ) -> tuple[list[Path], dict[str, int]]:
    """Write each labelled photo of ``source`` as a labelled frame folder under ``out`` (rgb.png, a nominal
    camera.json, instances.png, classes.png with our taxonomy ids), the way the training data reads simulated drives.
    Box-only instances carry no mask and are left out; photos left with no mask are skipped. Returns (frame
    folders, counts)."""
    import numpy as np

    from cellsight.cells.disassembly.photo import check_photo, read_photo
    from cellsight.core.camera import CameraIntrinsics
    from cellsight.core.errors import InputError
    from cellsight.core.files import write_image
    from cellsight.core.frame import RGBDFrame, save_frame
    from cellsight.io.labels import read_labels

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    frames, counts = [], {"photos": 0, "instances": 0, "box_only": 0, "skipped_photos": 0}
    for labels, folder in label_sets(source, images):
        for im in read_labels(labels, folder, check_photo).images:
            counts["photos"] += 1
            keep = [k for k in range(len(im)) if im.rles[k] is not None and not im.crowd[k]]
            counts["box_only"] += int((~im.has_mask).sum())
            if not keep:
                counts["skipped_photos"] += 1
                continue
            masks = im.masks()
            inst = np.zeros((im.height, im.width), np.uint16)
            cls = np.zeros((im.height, im.width), np.uint16)
            for n, k in enumerate(sorted(keep, key=lambda k: -int(masks[k].sum())), start=1):  # small ones on top
                inst[masks[k]] = n
                cls[masks[k]] = int(im.class_ids[k])
            counts["instances"] += len(keep)
            d = out / f"{len(frames):05d}_{Path(im.name).stem[:60]}"
            d.mkdir(parents=True, exist_ok=True)
            rgb = read_photo(im.path)
            if rgb.shape[:2] != (im.height, im.width):
                raise InputError(f"{im.path}: {rgb.shape[1]}x{rgb.shape[0]} but its labels say "
                                 f"{im.width}x{im.height}")
            f = float(max(im.width, im.height))  # nominal: a photo has no calibration; only the RGB is used
            K = CameraIntrinsics(im.width, im.height, f, f, (im.width - 1) / 2, (im.height - 1) / 2)
            save_frame(RGBDFrame(K, rgb, None), d)  # camera.json + rgb.png, each written atomically
            write_image(d / "instances.png", inst)
            write_image(d / "classes.png", cls)
            frames.append(d)
    if len(frames) < 2:
        raise InputError(f"{source}: {len(frames)} photo(s) with part masks; fine-tuning needs at least 2 (one "
                         "validates)")
    return frames, counts


def default_init() -> Path:
    """The shipped rgb parts model's weights (``masknet.pt``), the start of a fine-tune."""
    from cellsight.cells.disassembly.parts import MODELS_DIR
    from cellsight.core.errors import InputError
    from cellsight.train.masknet import WEIGHTS_FILE

    p = MODELS_DIR / "parts_rgb" / WEIGHTS_FILE
    if not p.is_file():
        raise InputError(f"{p}: the shipped parts model has no weights to fine-tune; pass --init CHECKPOINT "
                         "(a checkpoint.pt or masknet.pt of `cellsight train parts`)")
    return p


def finetune(out_dir: str | Path, source: str | Path, images: str | Path | None = None, init: str | Path | None = None,
             epochs: int = FINETUNE_EPOCHS, batch: int = 4, lr0: float = FINETUNE_LR0, seed: int = 0,
             progress: Callable | None = None, log: Callable = print, command: str | None = None) -> dict[str, Any]:
    """Fine-tune a parts model (default: the shipped rgb one) on a user's labelled photos (``label_sets``): the
    photos become labelled frame folders in ``out_dir/finetune_data`` (the last 10 % validate), then MaskNet
    continues from ``init``'s weights and configuration with a fresh optimiser. Writes the model folder as
    ``train`` does; returns the metrics (with a ``finetune`` entry)."""
    from cellsight.train.masknet import train as train_masknet

    init_path = Path(init) if init else default_init()
    out = Path(out_dir)
    data = out / "finetune_data"
    if data.exists():  # the photos are converted afresh each run: the labels may have changed
        import shutil

        shutil.rmtree(data)
    t0 = time.time()
    frames, counts = frames_from_labels(source, data, images)
    log(f"{len(frames)} labelled photos ({counts['instances']} part masks; {counts['box_only']} box-only instances "
        f"and {counts['skipped_photos']} photos without masks left out) in {time.time() - t0:.0f} s")
    m = train_masknet(out, "lite", epochs=epochs, batch=batch, lr0=lr0, seed=seed, data_dirs=[data],
                      preset=HDD_PARTS, init=init_path, progress=progress, log=log, command=command)
    m["finetune"] = {"source": str(source), "images": str(images) if images else None, **counts,
                     "frames": len(frames)}
    (out / "metrics.json").write_text(json.dumps(m, indent=1) + "\n")
    return m
