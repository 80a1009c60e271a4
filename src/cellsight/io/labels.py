"""A user's own labels for ``cellsight bench disassembly-real``: COCO instance JSON or YOLO txt (boxes or polygons)
-> per-image ground truth in the HDD taxonomy (``core.classes``: the parts 1-12, screw 13).

- **COCO**: one JSON file with ``images`` (id, file_name, width, height), ``annotations`` (image_id, category_id,
  ``bbox`` [x, y, w, h], ``segmentation`` as polygons ``[[x1, y1, x2, y2, ...], ...]`` or RLE with ``counts`` a list
  or a compressed string, ``iscrowd`` 0/1) and ``categories`` (id, name). Every listed image is scored (one without
  annotations counts its detections as false positives); ``iscrowd: 1`` marks a region the scoring ignores.
- **YOLO**: a folder of ``<image stem>.txt``, one instance a line, normalised to 0-1: ``cls cx cy w h`` (a box) or
  ``cls x1 y1 x2 y2 x3 y3 ...`` (a polygon of >= 3 points; rasterised as ultralytics does, ``cv2.fillPoly`` at the
  rounded pixel coordinates). Class names from ``data.yaml`` (``names`` a list or an index -> name mapping) or
  ``classes.txt`` (one a line) in the folder, its parent or its grandparent (``labels/train/`` of an ultralytics
  layout). Image sizes from the image files' headers. Photos without a ``.txt`` are not scored (counted in
  ``unlabelled_images``); an empty ``.txt`` is an image with nothing on it.

Category names map to our classes by normalised name (``map_class``); names that map to nothing are skipped and
counted in ``LabelSet.skipped``. A box-only instance (COCO without ``segmentation``, a YOLO box) keeps its box and
has no mask. Boxes are ``[x0, y0, x1, y1]`` in COCO's pixel-edge coordinates (pixel (x, y) spans [x, x + 1]); the
box of a YOLO polygon is its rasterised mask's. Every bad input is an InputError / ConfigError naming the file and
the field; sizes are bounded (images by the caller's ``image_size`` check, files and counts by the ``MAX_*``
limits below).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from cellsight.core.classes import PART_CLASSES, SCREW_CLASS
from cellsight.core.errors import ConfigError, InputError, read_float, read_floats, read_int
from cellsight.core.files import check_yaml_nesting, read_json

#: Limits on what a label set may hold (a drive photo has a few dozen instances; these are far above that).
MAX_LABEL_FILE_BYTES = 256 * 1024 * 1024   # one COCO JSON
MAX_TXT_BYTES = 16 * 1024 * 1024           # one YOLO .txt, data.yaml or classes.txt
MAX_IMAGES = 20_000
MAX_INSTANCES_PER_IMAGE = 5_000
MAX_POLYGON_POINTS = 100_000               # all polygons of one instance together
#: Coordinates may stray this far outside the image (annotation tools' rounding) and are clipped; further out is an
#: error (pixel coordinates in a YOLO file, normalised ones in COCO's would show up here or as tiny masks).
OUTSIDE_TOLERANCE_FRAC = 0.01
OUTSIDE_TOLERANCE_PX = 2.0

#: Image files looked for beside YOLO labels (``cells.disassembly.photo.PHOTO_SUFFIXES``: io sits below the cells).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: (width, height) of an image file from its header; InputError when it is unreadable or out of bounds (the bench
#: passes ``cells.disassembly.photo.check_photo``).
ImageSize = Callable[[Path], tuple[int, int]]

#: Our class names (taxonomy id by name): the 12 parts and the screw.
CLASS_IDS = {**{name: cid for cid, name in PART_CLASSES.items()}, "screw": SCREW_CLASS}
CLASS_NAMES = {v: k for k, v in CLASS_IDS.items()}
#: Other names people give our classes (after ``normalise_name``).
ALIASES = {
    "screws": "screw", "torx": "screw", "spindle": "spindle_hub", "hub": "spindle_hub", "spindle_motor": "spindle_hub",
    "head_stack_assembly": "head_stack", "hsa": "head_stack", "actuator_arm": "head_stack", "actuator": "head_stack",
    "magnet": "actuator_magnet", "vcm_magnet": "actuator_magnet", "ramp": "parking_ramp", "filter": "air_filter",
    "cover": "lid", "top_cover": "lid", "disk": "platter", "disc": "platter", "flex": "flex_cable",
    "platter_clamp": "clamp", "disk_clamp": "clamp", "board": "pcb", "controller_board": "pcb",
}


def normalise_name(name: str) -> str:
    """Lower case, spaces and hyphens to underscores (runs collapsed), no leading/trailing underscores."""
    return re.sub(r"[\s\-_]+", "_", name.strip().lower()).strip("_")


def map_class(name: str) -> int | None:
    """Taxonomy id (1-13) of a label category name, or None: our names, ``ALIASES`` and plurals of either
    ("Spindle Hub" -> 5, "screws" -> 13, "disks" -> 4, "table" -> None)."""
    n = normalise_name(name)
    for cand in (n, n[:-1] if n.endswith("s") else None):
        if cand is not None:
            cand = ALIASES.get(cand, cand)
            if cand in CLASS_IDS:
                return CLASS_IDS[cand]
    return None


@dataclass
class ImageLabels:
    """Ground truth of one image: ``class_ids`` (N,) int64 taxonomy ids, ``boxes_xyxy`` (N, 4) float64 pixel edges,
    ``rles`` (N) pycocotools compressed RLE (``counts`` bytes) or None for a box-only instance, ``crowd`` (N,) bool
    (regions the scoring ignores). ``name``: the image's name in the labels; ``path``: the photo."""

    name: str
    path: Path
    width: int
    height: int
    class_ids: np.ndarray
    boxes_xyxy: np.ndarray
    rles: list[dict[str, Any] | None]
    crowd: np.ndarray

    def __len__(self) -> int:
        return len(self.class_ids)

    @property
    def has_mask(self) -> np.ndarray:
        return np.array([r is not None for r in self.rles], bool)

    def masks(self) -> np.ndarray:
        """(N, H, W) bool; a box-only instance's mask is all False."""
        out = np.zeros((len(self), self.height, self.width), bool)
        for k, r in enumerate(self.rles):
            if r is not None:
                out[k] = mask_utils.decode(r).astype(bool)
        return out


@dataclass
class LabelSet:
    """What ``read_labels`` read: ``format`` "coco" | "yolo", the images in order, the category names that mapped
    (label name -> our class name), every category name of the labels, instances skipped per unmapped name, photos
    without labels (YOLO)."""

    source: Path
    format: str
    images: list[ImageLabels]
    categories: dict[str, str]
    names: list[str] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    unlabelled_images: int = 0

    @property
    def instances(self) -> int:
        return sum(len(i) for i in self.images)

    def note(self) -> str | None:
        """One line on what was left out, or None."""
        parts = []
        if self.skipped:
            parts.append(f"skipped {sum(self.skipped.values())} instance(s) of categories that are not HDD classes ("
                         + ", ".join(f"{k!r} x{v}" for k, v in sorted(self.skipped.items())) + ")")
        if self.unlabelled_images:
            parts.append(f"{self.unlabelled_images} photo(s) without a label file not scored")
        return "; ".join(parts) or None


def read_labels(labels: str | Path, images: str | Path, image_size: ImageSize) -> LabelSet:
    """COCO JSON (``labels`` a file) or YOLO txt (``labels`` a folder) for the photos in ``images``, each photo
    checked by ``image_size``; see the module docstring. InputError when nothing maps to an HDD class."""
    labels, images = Path(labels), Path(images)
    if not images.is_dir():
        raise InputError(f"{images}: no such image folder (--images)")
    if labels.is_dir():
        ls = read_yolo(labels, images, image_size)
    elif labels.is_file():
        ls = read_coco(labels, images, image_size)
    else:
        raise InputError(f"{labels}: no such label file or folder (--labels: a COCO JSON file or a folder of YOLO "
                         ".txt files)")
    if not ls.categories:
        names = ", ".join(repr(n) for n in ls.names[:12]) + (", ..." if len(ls.names) > 12 else "") or "none"
        raise InputError(f"{labels}: no labelled instance of an HDD class (category names: {names}); expected "
                         f"names like {', '.join(list(CLASS_IDS)[:4])}, screw")
    return ls


# --- geometry shared by both formats --------------------------------------------------------------------------------

def _check_inside(values: np.ndarray, size: float, what: str, src: str) -> np.ndarray:
    """``values`` clipped to [0, size] when within the tolerance, else ConfigError."""
    tol = OUTSIDE_TOLERANCE_PX + OUTSIDE_TOLERANCE_FRAC * size
    if len(values) and (values.min() < -tol or values.max() > size + tol):
        bad = values[np.argmax(np.maximum(-values, values - size))]
        raise ConfigError(f"{src}: {what} {bad:g} lies outside the image (0-{size:g})")
    return np.clip(values, 0, size)


def _box(x0: float, y0: float, x1: float, y1: float, w: int, h: int, src: str) -> np.ndarray:
    xs = _check_inside(np.array([x0, x1]), w, "x", src)
    ys = _check_inside(np.array([y0, y1]), h, "y", src)
    if xs[1] <= xs[0] or ys[1] <= ys[0]:
        raise ConfigError(f"{src}: the box has no area inside the {w}x{h} image")
    return np.array([xs[0], ys[0], xs[1], ys[1]], np.float64)


def _mask_box(rle: dict[str, Any], src: str) -> np.ndarray:
    if mask_utils.area(rle) == 0:
        raise ConfigError(f"{src}: covers no pixel of the image")
    x, y, bw, bh = (float(v) for v in mask_utils.toBbox(rle))
    return np.array([x, y, x + bw, y + bh], np.float64)


def _rle_string_counts(s: str) -> list[int] | None:
    """Counts of a COCO compressed RLE string (pycocotools' rleFrString in Python, so that a malformed string is
    refused here instead of reaching the C decoder), or None when malformed."""
    counts: list[int] = []
    p, n = 0, len(s)
    while p < n:
        x = k = 0
        more = True
        while more:
            if p >= n or k > 12:
                return None
            c = ord(s[p]) - 48
            if not 0 <= c < 64:
                return None
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _rle(seg: dict[str, Any], w: int, h: int, src: str) -> dict[str, Any]:
    size = seg.get("size")
    if not isinstance(size, list) or len(size) != 2:
        raise ConfigError(f"{src}.size must be [height, width], got {size!r}"[:200])
    rh, rw = (read_int(v, f"size[{i}]", src, 1) for i, v in enumerate(size))
    if (rh, rw) != (h, w):
        raise ConfigError(f"{src}.size is [{rh}, {rw}] but the image is {w}x{h} (size is [height, width])")
    raw = seg.get("counts")
    if isinstance(raw, str):
        counts = _rle_string_counts(raw)
        if counts is None:
            raise ConfigError(f"{src}.counts is not a valid compressed RLE string")
    elif isinstance(raw, list):
        if len(raw) > 2 * h * w + 1:
            raise ConfigError(f"{src}.counts has {len(raw)} runs, more than the image has pixels")
        counts = [read_int(v, f"counts[{i}]", src, 0) for i, v in enumerate(raw)]
    else:
        raise ConfigError(f"{src}.counts must be a list of run lengths or a compressed RLE string")
    if any(c < 0 for c in counts) or sum(counts) != h * w:
        raise ConfigError(f"{src}.counts: the runs cover {sum(counts)} pixels, not the image's {h * w}")
    return mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)


def _polygons(seg: list[Any], w: int, h: int, src: str) -> dict[str, Any]:
    """One RLE of an annotation's polygons (``src``: "FILE: annotations[i]")."""
    polys = []
    for j, poly in enumerate(seg):
        where = f"{src}.segmentation[{j}]"
        if not isinstance(poly, list):
            raise ConfigError(f"{where} must be a list of numbers x1, y1, x2, y2, ... (segmentation is a list of "
                              "polygons)")
        if len(poly) % 2 or len(poly) < 6:
            raise ConfigError(f"{where}: a polygon needs >= 3 points (an even count of >= 6 numbers), got "
                              f"{len(poly)} number(s)")
        if sum(len(p) for p in polys) + len(poly) > 2 * MAX_POLYGON_POINTS:
            raise ConfigError(f"{src}: more than {MAX_POLYGON_POINTS} polygon points in one instance")
        xy = np.array(read_floats(poly, f"segmentation[{j}]", src), np.float64).reshape(-1, 2)
        xy[:, 0] = _check_inside(xy[:, 0], w, "x", where)
        xy[:, 1] = _check_inside(xy[:, 1], h, "y", where)
        polys.append(xy.ravel().tolist())
    return mask_utils.merge(mask_utils.frPyObjects(polys, h, w))


# --- COCO ----------------------------------------------------------------------------------------------------------

def _items(doc: dict[str, Any], key: str, src: Path) -> list[dict[str, Any]]:
    v = doc.get(key)
    if not isinstance(v, list):
        raise ConfigError(f"{src}: {key} must be a list, got {type(v).__name__}")
    for i, item in enumerate(v):
        if not isinstance(item, dict):
            raise ConfigError(f"{src}: {key}[{i}] must be an object, got {type(item).__name__}")
    return v


def _find_image(images: Path, file_name: str) -> Path | None:
    for p in (images / file_name, images / Path(file_name).name):
        if p.is_file():
            return p
    return None


def _crowd(v: Any, src: str) -> bool:
    if isinstance(v, bool):
        return v
    return bool(read_int(v, "iscrowd", src, 0, 1))


def _coco_images(doc: dict[str, Any], path: Path, images: Path, image_size: ImageSize) -> dict[int, dict[str, Any]]:
    """Image id -> what is known of the image (name, photo, size) and its instances so far (none)."""
    imgs = _items(doc, "images", path)
    if len(imgs) > MAX_IMAGES:
        raise ConfigError(f"{path}: {len(imgs)} images, more than the limit of {MAX_IMAGES}")
    by_id: dict[int, dict[str, Any]] = {}
    for i, im in enumerate(imgs):
        src = f"{path}: images[{i}]"
        iid = read_int(im.get("id"), "id", src)
        if iid in by_id:
            raise ConfigError(f"{src}.id {iid} is used twice")
        fn = im.get("file_name")
        if not isinstance(fn, str) or not fn:
            raise ConfigError(f"{src}.file_name must be a non-empty string")
        w, h = read_int(im.get("width"), "width", src, 1), read_int(im.get("height"), "height", src, 1)
        photo = _find_image(images, fn)
        if photo is None:
            raise InputError(f"{src}.file_name {fn!r}: no such image in {images}")
        pw, ph = image_size(photo)
        if (pw, ph) != (w, h):
            raise ConfigError(f"{src}: width x height {w}x{h} but {photo} is {pw}x{ph}")
        by_id[iid] = {"name": fn, "path": photo, "w": w, "h": h, "cls": [], "box": [], "rle": [], "crowd": []}
    return by_id


def _coco_instance(a: dict[str, Any], w: int, h: int, src: str) -> tuple[np.ndarray, dict[str, Any] | None, bool]:
    """(box xyxy px, RLE or None for a box-only instance, crowd) of one annotation (``src``: "FILE: annotations[i]")."""
    seg = a.get("segmentation")
    if isinstance(seg, dict):
        rle = _rle(seg, w, h, f"{src}.segmentation")
    elif isinstance(seg, list) and seg:
        rle = _polygons(seg, w, h, src)
    elif seg is None or seg == []:
        rle = None
    else:
        raise ConfigError(f"{src}.segmentation must be a list of polygons or an RLE object, got {type(seg).__name__}")
    if rle is not None and mask_utils.area(rle) == 0:
        raise ConfigError(f"{src}.segmentation covers no pixel of the image")
    if a.get("bbox") is not None:
        x, y, bw, bh = read_floats(a["bbox"], "bbox", src, 4)
        if bw <= 0 or bh <= 0:
            raise ConfigError(f"{src}.bbox: width and height must be > 0, got {bw:g} x {bh:g}")
        box = _box(x, y, x + bw, y + bh, w, h, f"{src}.bbox")
    elif rle is not None:
        box = _mask_box(rle, f"{src}.segmentation")
    else:
        raise ConfigError(f"{src}: needs a bbox or a segmentation")
    return box, rle, _crowd(a.get("iscrowd", 0), src)


def read_coco(path: Path, images: Path, image_size: ImageSize) -> LabelSet:
    """A COCO instance JSON file (see the module docstring)."""
    if path.stat().st_size > MAX_LABEL_FILE_BYTES:
        raise InputError(f"{path}: {path.stat().st_size / 2**20:.0f} MiB exceeds the label file limit "
                         f"({MAX_LABEL_FILE_BYTES // 2**20} MiB)")
    doc = read_json(path, "no such label file")
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a COCO object with images, annotations and categories")
    cats: dict[int, str] = {}
    for i, c in enumerate(_items(doc, "categories", path)):
        cid = read_int(c.get("id"), f"categories[{i}].id", str(path))
        if not isinstance(c.get("name"), str):
            raise ConfigError(f"{path}: categories[{i}].name must be a string")
        if cid in cats:
            raise ConfigError(f"{path}: categories[{i}].id {cid} is used twice")
        cats[cid] = c["name"]
    ours = {cid: map_class(name) for cid, name in cats.items()}
    by_id = _coco_images(doc, path, images, image_size)
    skipped: dict[str, int] = {}
    used: dict[str, str] = {}
    for i, a in enumerate(_items(doc, "annotations", path)):
        src = f"{path}: annotations[{i}]"
        iid = read_int(a.get("image_id"), "image_id", src)
        if iid not in by_id:
            raise ConfigError(f"{src}.image_id {iid} is not in images")
        cid = read_int(a.get("category_id"), "category_id", src)
        if cid not in cats:
            raise ConfigError(f"{src}.category_id {cid} is not in categories")
        ours_id = ours[cid]
        if ours_id is None:
            skipped[cats[cid]] = skipped.get(cats[cid], 0) + 1
            continue
        im = by_id[iid]
        if len(im["cls"]) >= MAX_INSTANCES_PER_IMAGE:
            raise ConfigError(f"{src}: more than {MAX_INSTANCES_PER_IMAGE} instances in image {iid}")
        box, rle, crowd = _coco_instance(a, im["w"], im["h"], src)
        for key, v in (("cls", ours_id), ("box", box), ("rle", rle), ("crowd", crowd)):
            im[key].append(v)
        used[cats[cid]] = CLASS_NAMES[ours_id]
    return LabelSet(path, "coco", [_image(d) for d in by_id.values()], used, list(cats.values()), skipped)


def _image(d: dict[str, Any]) -> ImageLabels:
    return ImageLabels(d["name"], d["path"], d["w"], d["h"], np.array(d["cls"], np.int64),
                       np.array(d["box"], np.float64).reshape(-1, 4), list(d["rle"]), np.array(d["crowd"], bool))


# --- YOLO ----------------------------------------------------------------------------------------------------------

def _read_text(path: Path) -> str:
    if path.stat().st_size > MAX_TXT_BYTES:
        raise InputError(f"{path}: larger than {MAX_TXT_BYTES // 2**20} MiB; not a label file")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def _yaml_names(path: Path) -> dict[int, str]:
    import yaml

    text = _read_text(path)
    check_yaml_nesting(text, str(path))
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e.__class__.__name__})") from None
    names = doc.get("names") if isinstance(doc, dict) else None
    if isinstance(names, list):
        names = dict(enumerate(names))
    if not isinstance(names, dict) or not names:
        raise ConfigError(f"{path}: names must be a list of class names or an index -> name mapping")
    out = {}
    for k, v in names.items():
        idx = read_int(k, "names (index)", str(path), 0)
        if not isinstance(v, str):
            raise ConfigError(f"{path}: names[{idx}] must be a string, got {v!r}"[:200])
        out[idx] = v
    return out


def yolo_names(folder: Path) -> tuple[dict[int, str], Path]:
    """Class names by index from ``data.yaml`` / ``data.yml`` or ``classes.txt`` in ``folder``, its parent or its
    grandparent (nearest first), and the file they came from."""
    for d in (folder, folder.parent, folder.parent.parent):
        for name in ("data.yaml", "data.yml"):
            if (d / name).is_file():
                return _yaml_names(d / name), d / name
        if (d / "classes.txt").is_file():
            lines = [ln.strip() for ln in _read_text(d / "classes.txt").splitlines()]
            while lines and not lines[-1]:
                lines.pop()
            if not lines:
                raise ConfigError(f"{d / 'classes.txt'}: no class names")
            return dict(enumerate(lines)), d / "classes.txt"
    raise InputError(f"{folder}: no data.yaml or classes.txt with the class names in the folder, its parent or its "
                     "grandparent")


def _yolo_line(tokens: list[str], w: int, h: int, src: str) -> tuple[int, np.ndarray, dict[str, Any] | None]:
    """(class index, box xyxy px, RLE or None) of one label line."""
    try:
        vals = [float(t) for t in tokens]
    except ValueError:
        raise ConfigError(f"{src}: not a number in {' '.join(tokens)[:60]!r}") from None
    cls = read_int(vals[0], "class", src, 0)
    v = np.array([read_float(x, f"value {k + 1}", src) for k, x in enumerate(vals[1:])], np.float64)
    if len(v) == 4:
        cx, cy, bw, bh = v
        if bw <= 0 or bh <= 0:
            raise ConfigError(f"{src}: box width and height must be > 0, got {bw:g} x {bh:g}")
        _check_inside(np.array([cx, cy]), 1.0, "normalised coordinate", src)
        return cls, _box((cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h, w, h, src), None
    if len(v) < 6 or len(v) % 2:
        raise ConfigError(f"{src}: expected 'class cx cy w h' (a box) or 'class x1 y1 x2 y2 x3 y3 ...' (a polygon of "
                          f">= 3 points), got {len(v)} coordinate(s)")
    if len(v) > 2 * MAX_POLYGON_POINTS:
        raise ConfigError(f"{src}: more than {MAX_POLYGON_POINTS} polygon points")
    xy = _check_inside(v, 1.0, "normalised coordinate", src).reshape(-1, 2) * np.array([w, h], np.float64)
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [np.round(xy).astype(np.int32)], 1)
    rle = mask_utils.encode(np.asfortranarray(m))
    return cls, _mask_box(rle, src), rle


def read_yolo(folder: Path, images: Path, image_size: ImageSize) -> LabelSet:
    """A folder of YOLO txt labels (see the module docstring)."""
    names, names_file = yolo_names(folder)
    txts = sorted(p for p in folder.glob("*.txt") if p.name != "classes.txt" and p.is_file())
    if not txts:
        raise InputError(f"{folder}: no .txt label files")
    if len(txts) > MAX_IMAGES:
        raise ConfigError(f"{folder}: {len(txts)} label files, more than the limit of {MAX_IMAGES}")
    photos: dict[str, Path] = {}
    for p in sorted(images.iterdir()):
        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
            if p.stem in photos:
                raise InputError(f"{images}: {photos[p.stem].name} and {p.name} share the stem {p.stem!r}; which one "
                                 f"does {p.stem}.txt label?")
            photos[p.stem] = p
    ours = {k: map_class(n) for k, n in names.items()}
    skipped: dict[str, int] = {}
    used: dict[str, str] = {}
    out = []
    for txt in txts:
        photo = photos.get(txt.stem)
        if photo is None:
            raise InputError(f"{txt}: no image {txt.stem}{{{','.join(IMAGE_SUFFIXES)}}} in {images}")
        w, h = image_size(photo)
        d: dict[str, Any] = {"name": photo.name, "path": photo, "w": w, "h": h, "cls": [], "box": [], "rle": [],
                             "crowd": []}
        for ln_no, line in enumerate(_read_text(txt).splitlines(), start=1):
            tokens = line.split()
            if not tokens:
                continue
            src = f"{txt}: line {ln_no}"
            k, box, rle = _yolo_line(tokens, w, h, src)
            if k not in names:
                raise ConfigError(f"{src}: class {k} is not in {names_file} ({len(names)} names)")
            cid = ours[k]
            if cid is None:
                skipped[names[k]] = skipped.get(names[k], 0) + 1
                continue
            if len(d["cls"]) >= MAX_INSTANCES_PER_IMAGE:
                raise ConfigError(f"{src}: more than {MAX_INSTANCES_PER_IMAGE} instances in one image")
            d["cls"].append(cid)
            d["box"].append(box)
            d["rle"].append(rle)
            d["crowd"].append(False)
            used[names[k]] = CLASS_NAMES[cid]
        out.append(_image(d))
    labelled = {t.stem for t in txts}
    return LabelSet(folder, "yolo", out, used, list(names.values()), skipped,
                    sum(1 for s in photos if s not in labelled))
