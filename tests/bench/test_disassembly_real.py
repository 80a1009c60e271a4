"""``cellsight bench disassembly-real`` (issue: measuring on a user's own photos) and its label readers
(``io/labels.py``): COCO / YOLO readers on tiny hand-written files with exact masks and boxes, the bench on two
simulated drives exported with ``--preset hdd`` in both formats, screw P/R against an independent count, box-only
labels, and one-line errors for corrupt labels."""

from __future__ import annotations

import copy
import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from scipy.optimize import linear_sum_assignment

from cellsight.bench.disassembly_real import match_boxes, per_class_ap, screw_boxes
from cellsight.cells.disassembly.photo import PHOTO_SUFFIXES, check_photo
from cellsight.cells.disassembly.results import Screws
from cellsight.cli.main import main
from cellsight.core.classes import HDD, PRESETS, SCREW_CLASS
from cellsight.core.errors import InputError
from cellsight.io.labels import IMAGE_SUFFIXES, ImageLabels, map_class, read_labels

W, H = 40, 32


def run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err


def photo(path: Path, w: int = W, h: int = H) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((h, w, 3), 120, np.uint8))
    return path


def rle_counts(mask: np.ndarray) -> list[int]:
    """Uncompressed COCO RLE counts (column-major runs, starting with zeros), written out by hand."""
    runs = [(v, len(list(g))) for v, g in itertools.groupby(mask.ravel(order="F").astype(int).tolist())]
    counts = [n for _, n in runs]
    return counts if runs[0][0] == 0 else [0, *counts]


# --- readers on hand-written files --------------------------------------------------------------------------------

def test_class_names_map_by_normalised_name_and_aliases():
    assert HDD.names[-1] == "screw" and len(HDD.names) == 13 and HDD.class_map[SCREW_CLASS] == 12
    assert PRESETS["hdd"] is HDD and HDD.names[:12] == PRESETS["hdd-parts"].names
    assert IMAGE_SUFFIXES == PHOTO_SUFFIXES
    cases = {"platter": 4, "Spindle Hub": 5, "spindle-hub": 5, "SCREWS": 13, "screw": 13, "spindle": 5, "hub": 5,
             "head stack": 7, "actuator_arm": 7, "magnet": 8, "ramp": 10, "filter": 12, "cover": 2, "top_cover": 2,
             "disk": 4, "platters": 4, "Air Filter": 12, "table": None, "background": None, "cat": None}
    assert {k: map_class(k) for k in cases} == cases


@pytest.fixture
def coco_files(tmp_path) -> tuple[Path, Path, dict]:
    images = tmp_path / "img"
    photo(images / "a.png")
    photo(images / "b.jpg")
    rle_mask = np.zeros((H, W), bool)
    rle_mask[2:5, 3:7] = True
    rle_mask[10, 30] = True
    str_mask = np.zeros((H, W), bool)
    str_mask[20:30, 0:5] = True
    counts = mask_utils.encode(np.asfortranarray(str_mask.astype(np.uint8)))["counts"].decode()
    doc = {"images": [{"id": 7, "file_name": "a.png", "width": W, "height": H},
                      {"id": 8, "file_name": "sub/b.jpg", "width": W, "height": H}],
           "categories": [{"id": 1, "name": "Platter"}, {"id": 2, "name": "screws"}, {"id": 3, "name": "table"}],
           "annotations": [
               {"image_id": 7, "category_id": 1, "segmentation": [[10, 10, 20, 10, 20, 20, 10, 20]]},
               {"image_id": 7, "category_id": 2, "bbox": [1.5, 2.0, 4.0, 3.0]},                  # box only
               {"image_id": 7, "category_id": 2, "segmentation": {"size": [H, W], "counts": rle_counts(rle_mask)},
                "bbox": [3, 2, 28, 9]},
               {"image_id": 7, "category_id": 3, "bbox": [0, 0, 5, 5]},                          # not ours
               {"image_id": 8, "category_id": 1, "segmentation": {"size": [H, W], "counts": counts}, "iscrowd": 1}]}
    path = tmp_path / "labels.json"
    path.write_text(json.dumps(doc))
    return path, images, {"rle": rle_mask, "str": str_mask}


def test_coco_reader_exact_masks_and_boxes(coco_files):
    path, images, masks = coco_files
    ls = read_labels(path, images, check_photo)
    assert ls.format == "coco" and [im.name for im in ls.images] == ["a.png", "sub/b.jpg"]
    assert ls.categories == {"Platter": "platter", "screws": "screw"} and ls.skipped == {"table": 1}
    assert "'table' x1" in ls.note()
    a, b = ls.images
    assert (a.width, a.height) == (W, H) and a.path == images / "a.png" and b.path == images / "b.jpg"
    assert a.class_ids.tolist() == [4, 13, 13] and a.crowd.tolist() == [False] * 3
    assert a.has_mask.tolist() == [True, False, True]
    m = a.masks()
    square = np.zeros((H, W), bool)
    square[10:20, 10:20] = True  # COCO polygons are in pixel-edge coordinates: [10, 20] covers pixels 10..19
    assert (m[0] == square).all() and not m[1].any() and (m[2] == masks["rle"]).all()
    np.testing.assert_allclose(a.boxes_xyxy, [[10, 10, 20, 20], [1.5, 2, 5.5, 5], [3, 2, 31, 11]])
    assert b.class_ids.tolist() == [4] and b.crowd.tolist() == [True] and (b.masks()[0] == masks["str"]).all()
    np.testing.assert_allclose(b.boxes_xyxy, [[0, 20, 5, 30]])


def test_yolo_reader_exact_masks_and_boxes(tmp_path):
    images = tmp_path / "images" / "train"
    photo(images / "a.png")
    photo(images / "b.png")
    photo(images / "c.png")  # no label file: not scored
    labels = tmp_path / "labels" / "train"
    labels.mkdir(parents=True)
    (tmp_path / "data.yaml").write_text("names:\n  0: Spindle Hub\n  1: screw\n  2: table\n")
    pts = np.array([[10, 8], [19, 8], [19, 15], [10, 15]]) / np.array([W, H])
    (labels / "a.txt").write_text("1 0.5 0.5 0.25 0.5\n\n0 " + " ".join(f"{v:.6f}" for v in pts.ravel()) + "\n"
                                  "2 0.5 0.5 0.1 0.1\n")
    (labels / "b.txt").write_text("")  # an image with nothing on it
    ls = read_labels(labels, images, check_photo)
    assert ls.format == "yolo" and [im.name for im in ls.images] == ["a.png", "b.png"]
    assert ls.categories == {"screw": "screw", "Spindle Hub": "spindle_hub"} and ls.skipped == {"table": 1}
    assert ls.unlabelled_images == 1 and "1 photo(s) without a label file" in ls.note()
    a, b = ls.images
    assert a.class_ids.tolist() == [13, 5] and a.has_mask.tolist() == [False, True] and len(b) == 0
    rect = np.zeros((H, W), bool)
    rect[8:16, 10:20] = True  # cv2.fillPoly at the pixel coordinates: vertices are pixel centres
    assert (a.masks()[1] == rect).all() and not a.masks()[0].any()
    np.testing.assert_allclose(a.boxes_xyxy, [[15, 8, 25, 24], [10, 8, 20, 16]])
    # classes.txt in the labels folder itself is found before the grandparent's data.yaml
    (labels / "classes.txt").write_text("screw\nplatter\ncover\n")
    ls = read_labels(labels, images, check_photo)
    assert ls.images[0].class_ids.tolist() == [4, 13, 2] and ls.skipped == {}


def _coco_case(case: str, doc: dict) -> dict:
    d = copy.deepcopy(doc)
    a = d["annotations"][0]
    if case == "polygon_2_points":
        a["segmentation"] = [[1, 2, 3, 4]]
    elif case == "nan":
        d["annotations"][1]["bbox"][2] = float("nan")
    elif case == "unknown_image":
        d["images"][0]["file_name"] = "missing.png"
    elif case == "image_id":
        a["image_id"] = 99
    elif case == "wrong_size":
        d["images"][0]["width"] = 64
    elif case == "rle_runs":
        d["annotations"][2]["segmentation"]["counts"] = [5, 5]
    elif case == "rle_string":
        d["annotations"][4]["segmentation"]["counts"] = "\x7f\x7f"
    elif case == "outside":
        a["segmentation"] = [[10, 10, 500, 10, 20, 20]]
    elif case == "type":
        d["annotations"] = {"0": a}
    elif case == "nothing_maps":
        d["categories"] = [{"id": c["id"], "name": f"thing{c['id']}"} for c in d["categories"]]
    return d


@pytest.mark.parametrize("case, word", [
    ("polygon_2_points", "annotations[0].segmentation[0]: a polygon needs >= 3 points"),
    ("nan", "annotations[1]: bbox[2] must be finite"),
    ("unknown_image", "images[0].file_name 'missing.png': no such image"),
    ("image_id", "annotations[0].image_id 99 is not in images"),
    ("wrong_size", "images[0]: width x height 64x32 but"),
    ("rle_runs", "the runs cover 10 pixels, not the image's 1280"),
    ("rle_string", "not a valid compressed RLE string"),
    ("outside", "x 500 lies outside the image"),
    ("type", "annotations must be a list, got dict"),
    ("nothing_maps", "no labelled instance of an HDD class"),
])
def test_coco_reader_errors_name_file_and_field(coco_files, case, word):
    path, images, _ = coco_files
    path.write_text(json.dumps(_coco_case(case, json.loads(path.read_text()))))
    with pytest.raises(InputError) as e:
        read_labels(path, images, check_photo)
    assert word in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("line, word", [
    ("0 0.5 0.5 nan 0.1", "line 1: value 3 must be finite"),
    ("0 0.5 0.5 0.1", "got 3 coordinate(s)"),
    ("0 0.1 0.1 0.2 0.1 0.2 0.2 0.3", "got 7 coordinate(s)"),
    ("0 320 200 20 20", "normalised coordinate 320 lies outside"),
    ("4 0.5 0.5 0.1 0.1", "class 4 is not in"),
    ("0.5 0.5 0.5 0.1 0.1", "class must be an integer"),
    ("x 0.5 0.5 0.1 0.1", "not a number"),
])
def test_yolo_reader_errors(tmp_path, line, word):
    photo(tmp_path / "i" / "a.png")
    (tmp_path / "l").mkdir()
    (tmp_path / "l" / "classes.txt").write_text("screw\n")
    (tmp_path / "l" / "a.txt").write_text(line + "\n")
    with pytest.raises(InputError) as e:
        read_labels(tmp_path / "l", tmp_path / "i", check_photo)
    assert word in str(e.value) and "a.txt" in str(e.value)
    (tmp_path / "l" / "a.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    (tmp_path / "l" / "z.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    with pytest.raises(InputError, match="z.txt: no image z"):
        read_labels(tmp_path / "l", tmp_path / "i", check_photo)
    (tmp_path / "l" / "z.txt").unlink()
    (tmp_path / "i" / "a.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="a.png: not a readable image"):
        read_labels(tmp_path / "l", tmp_path / "i", check_photo)
    (tmp_path / "l" / "classes.txt").unlink()
    with pytest.raises(InputError, match="no data.yaml or classes.txt"):
        read_labels(tmp_path / "l", tmp_path / "i", check_photo)


# --- scoring on hand-made labels and detections -------------------------------------------------------------------

def _labels(rows: list[tuple[int, tuple[int, int, int, int], bool, bool]]) -> ImageLabels:
    """One 40x32 image; rows of (class id, box xyxy, has a mask (the filled box), crowd)."""
    rles, boxes = [], []
    for _, (x0, y0, x1, y1), has_mask, _ in rows:
        m = np.zeros((H, W), np.uint8)
        m[y0:y1, x0:x1] = 1
        rles.append(mask_utils.encode(np.asfortranarray(m)) if has_mask else None)
        boxes.append([x0, y0, x1, y1])
    return ImageLabels("x.png", Path("x.png"), W, H, np.array([r[0] for r in rows], np.int64),
                       np.array(boxes, float).reshape(-1, 4), rles, np.array([r[3] for r in rows], bool))


def _det(cls: int, box: tuple[int, int, int, int], score: float) -> dict:
    x0, y0, x1, y1 = box
    m = np.zeros((H, W), np.uint8)
    m[y0:y1, x0:x1] = 1
    rle = mask_utils.encode(np.asfortranarray(m))
    return {"image_id": 1, "category_id": cls, "score": score, "segmentation": rle, "area": float(m.sum()),
            "bbox": [x0, y0, x1 - x0, y1 - y0]}


def test_per_class_ap_box_only_labels_are_ignored_by_the_mask_scoring():
    labels = [_labels([(4, (2, 2, 12, 12), True, False), (4, (20, 2, 30, 12), False, False),
                       (5, (2, 20, 10, 30), False, False)])]
    dets = [_det(4, (2, 2, 12, 12), 0.9), _det(4, (20, 2, 30, 12), 0.8), _det(5, (2, 20, 10, 30), 0.7)]
    segm = per_class_ap(labels, dets, [4, 5, 6], "segm")
    bbox = per_class_ap(labels, dets, [4, 5, 6], "bbox")
    assert segm[4] == pytest.approx((1.0, 1.0)) and segm[5] == (None, None) and segm[6] == (None, None)
    assert bbox[4] == pytest.approx((1.0, 1.0)) and bbox[5] == pytest.approx((1.0, 1.0)) and bbox[6] == (None, None)
    # a detection where nothing is labelled is a false positive: ranked first, precision 2/3 at full recall
    worse = per_class_ap(labels, [_det(4, (30, 20, 38, 30), 0.95), *dets], [4], "bbox")
    assert worse[4] == pytest.approx((2 / 3, 2 / 3), abs=0.01)
    assert per_class_ap(labels, [], [4, 5, 6], "bbox") == {4: (0.0, 0.0), 5: (0.0, 0.0), 6: (None, None)}


def test_match_boxes_one_to_one_and_crowd_ignored():
    gt = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [0, 20, 20, 30]], float)
    crowd = np.array([False, False, True])
    det = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [40, 0, 50, 10], [2, 22, 8, 28]], float)
    assert match_boxes(det, gt, crowd) == (1, 2, 1)  # the double is a FP; the one inside the crowd box is ignored
    assert match_boxes(np.zeros((0, 4)), gt, crowd) == (0, 0, 2)
    assert match_boxes(det, np.zeros((0, 4)), np.zeros(0, bool)) == (0, 4, 0)
    np.testing.assert_allclose(screw_boxes(Screws.from_circles(np.array([[5.0, 6.0]]), np.array([2.0]),
                                                               np.array([0.9]))), [[3.5, 4.5, 7.5, 8.5]])


# --- the bench on exported simulated drives ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """Two simulated drives (lid on, lid off; top camera only) exported with --preset hdd as COCO (RLE and
    polygons) and YOLO, every frame in train."""
    from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

    root = tmp_path_factory.mktemp("real_bench")
    for i, stage in enumerate(("lid_on", "lid_off")):
        cfg = HddConfig(stages=(stage,), table_states=("flat",), damaged_p=0.0, misplaced_p=0.0, sensor="ideal")
        write_hdd_scene(root / "drives" / f"scene_{i:05d}", 11, i, cfg, views=("top",))
    common = ["--preset", "hdd", "--val-fraction", "0"]
    for fmt, out, extra in (("coco", "coco", []), ("coco", "cocop", ["--segmentation", "polygon"]),
                            ("yolo", "yolo", [])):
        assert main(["-q", "export", fmt, str(root / "drives"), "--out", str(root / out), *common, *extra]) == 0
    return root


def bench(capsys, root: Path, images: Path, labels: Path, name: str, *extra: str) -> tuple[dict, str]:
    out = root / "bench" / name
    rc, o, e = run(capsys, ["bench", "disassembly-real", "--images", str(images), "--labels", str(labels), "--out",
                            str(out), *extra])
    assert rc == 0, o + e
    return json.loads((out / "summary.json").read_text()), o


def metrics(s: dict) -> dict:
    return {"parts": s["parts"], "screws": s["screws"],
            "per_image": [{k: v for k, v in r.items() if not k.startswith("ms_")} for r in s["per_image"]]}


def gt_screw_boxes(frame: Path, min_pixels: int = 50) -> np.ndarray:
    """Pixel-edge boxes of the screws in the simulator's label images (majority class, >= min_pixels visible, as
    the exporter keeps them)."""
    inst = cv2.imread(str(frame / "instances.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
    cls = cv2.imread(str(frame / "classes.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
    boxes = []
    for iid in np.unique(inst[inst > 0]):
        m = inst == iid
        values, n = np.unique(cls[m], return_counts=True)
        if values[np.argmax(n)] == SCREW_CLASS and m.sum() >= min_pixels:
            ys, xs = np.nonzero(m)
            boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return np.array(boxes, float).reshape(-1, 4)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None] - inter)


def test_bench_on_exported_drives(exported, tmp_path, capsys):
    coco, _ = bench(capsys, exported, exported / "cocop" / "images" / "train",
                    exported / "cocop" / "annotations" / "instances_train.json", "cocop", "--seed", "5")
    yolo, text = bench(capsys, exported, exported / "yolo" / "images" / "train", exported / "yolo" / "labels" / "train",
                       "yolo")
    # the same drives in both formats (polygons without holes in both): the same numbers
    assert metrics(coco) == metrics(yolo)
    assert coco["labels"]["format"] == "coco" and yolo["labels"]["format"] == "yolo" and coco["seed"] == 5
    assert {"command", "date", "machine", "per_image", "ms_parts_median"} <= set(coco)
    assert "--seed 5" in coco["command"] and coco["machine"]["cpu"] and len(coco["per_image"]) == 2
    p, sc = coco["parts"], coco["screws"]
    assert p["per_class"]["pcb"]["mask_ap"] is None and p["per_class"]["pcb"]["box_ap"] is None  # not in view
    present = [v for v in p["per_class"].values() if v["instances"]]
    assert len(present) == p["classes_with_mask_labels"] >= 8
    assert p["mask_ap"] == round(float(np.mean([v["mask_ap"] for v in present])), 2)
    assert p["box_ap50"] >= 50 and sc["labelled"] >= 8  # a broken detector or a misread label file cannot pass
    assert "mean (present)" in text and "n/a" in text and "screws:" in text and "AP@0.5" in text

    # screw P/R against an independent count: `disassembly screws` on each photo, matched to the simulator's masks
    tp = fp = fn = 0
    for im in coco["per_image"]:
        out = tmp_path / f"{im['image']}.json"
        assert main(["-q", "disassembly", "screws", str(exported / "cocop" / "images" / "train" / im["image"]),
                     "--out", str(out)]) == 0
        det = np.array([s["box_xyxy"] for s in json.loads(out.read_text())["screws"]], float).reshape(-1, 4) + 0.5
        gt = gt_screw_boxes(exported / "drives" / im["image"].split("__")[0] / "top")
        iou = box_iou(det, gt) if len(det) and len(gt) else np.zeros((len(det), len(gt)))
        r, k = linear_sum_assignment(-iou)
        hit = int((iou[r, k] >= 0.5).sum())
        assert (im["screws_tp"], im["screws_fp"], im["screws_fn"]) == (hit, len(det) - hit, len(gt) - hit)
        tp, fp, fn = tp + hit, fp + len(det) - hit, fn + len(gt) - hit
    assert (sc["tp"], sc["fp"], sc["fn"]) == (tp, fp, fn) and sc["labelled"] == tp + fn
    assert sc["precision"] == round(tp / max(tp + fp, 1), 4) and sc["recall"] == round(tp / (tp + fn), 4)
    assert sc["recall"] >= 0.5 and sc["ap50"] is not None

    # the exact (RLE) masks, boxes kept and masks dropped: box AP as before, mask AP n/a
    doc = json.loads((exported / "coco" / "annotations" / "instances_train.json").read_text())
    for a in doc["annotations"]:
        del a["segmentation"]
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps(doc))
    s, text = bench(capsys, exported, exported / "coco" / "images" / "train", boxes, "boxes")
    assert s["parts"]["mask_ap"] is None and s["parts"]["classes_with_mask_labels"] == 0
    assert all(v["mask_ap"] is None and v["mask_instances"] == 0 for v in s["parts"]["per_class"].values())
    assert {k: v["box_ap"] for k, v in s["parts"]["per_class"].items()} == \
        {k: v["box_ap"] for k, v in p["per_class"].items()}
    assert s["screws"] == sc and s["labels"]["box_only_instances"] == s["labels"]["instances"]


@pytest.mark.parametrize("case", ["bad_json", "polygon_2_points", "unknown_image"])
def test_corrupt_labels_exit_3_one_line(exported, tmp_path, capsys, case):
    doc = json.loads((exported / "cocop" / "annotations" / "instances_train.json").read_text())
    path = tmp_path / "labels.json"
    if case == "bad_json":
        path.write_text(json.dumps(doc)[:200])
    elif case == "polygon_2_points":
        doc["annotations"][3]["segmentation"] = [[10.0, 10.0, 30.0, 30.0]]
        path.write_text(json.dumps(doc))
    else:
        doc["images"][1]["file_name"] = "scene_00009__top.png"
        path.write_text(json.dumps(doc))
    rc, o, e = run(capsys, ["bench", "disassembly-real", "--images", str(exported / "cocop" / "images" / "train"),
                            "--labels", str(path), "--out", str(tmp_path / "out")])
    lines = [ln for ln in (o + e).splitlines() if ln.strip()]
    assert rc == 3 and len(lines) == 1 and lines[0].startswith(f"error: {path}")
    assert {"bad_json": "not valid JSON", "polygon_2_points": "annotations[3].segmentation[0]: a polygon needs",
            "unknown_image": "'scene_00009__top.png': no such image"}[case] in lines[0]
    assert not (tmp_path / "out" / "summary.json").exists()
