"""``cellsight export coco|yolo``: files, exact masks back from COCO, polygons back from YOLO, splits, errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from pycocotools.coco import COCO

from cellsight.cli.main import main
from cellsight.core.classes import PALLET
from cellsight.io.coco import split_frames
from cellsight.io.labelled import find_frames, load_sample
from cellsight.io.yolo import mask_to_yolo, merge_polygons
from cellsight.sim.scenes.pallet import PalletConfig, write_pallet_scene


@pytest.fixture(scope="module")
def pallets(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export_pallets")
    cfg = PalletConfig(layers=(2, 2), top_remaining=(6, 6), image_scale=0.25)
    for i in range(2):
        write_pallet_scene(root / f"pallet_{i:05d}", 7410, i, cfg)
    return root


def run(capsys, argv: list[str]) -> tuple[int, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out + cap.err


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def fill(poly_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    img = np.zeros(shape, np.uint8)
    cv2.fillPoly(img, [np.round(poly_px).astype(np.int32)], 1)
    return img.astype(bool)


def test_coco_rle_masks_exact_and_split_by_pallet(pallets, tmp_path, capsys):
    out = tmp_path / "coco"
    rc, text = run(capsys, ["export", "coco", str(pallets), "--out", str(out), "--val-fraction", "0.5"])
    assert rc == 0, text
    assert "1 val images" not in text and "2 val images" in text  # both stations of one pallet
    splits = {}
    for split in ("train", "val"):
        coco = COCO(str(out / "annotations" / f"instances_{split}.json"))
        assert [c["name"] for c in coco.loadCats(coco.getCatIds())] == ["camshaft"]
        for img in coco.loadImgs(coco.getImgIds()):
            frame = Path(img["frame"])
            splits.setdefault(split, set()).add(frame.parent.name)
            assert (out / "images" / split / img["file_name"]).read_bytes() == (frame / "rgb.png").read_bytes()
            assert img["file_name"] == f"{frame.parent.name}__{frame.name}.png"
            s = load_sample(frame, PALLET.class_map)
            anns = coco.loadAnns(coco.getAnnIds(imgIds=img["id"]))
            assert len(anns) == len(s) >= 5
            for a, m in zip(anns, s.masks, strict=True):
                np.testing.assert_array_equal(coco.annToMask(a).astype(bool), m)
                assert a["area"] == int(m.sum()) and a["category_id"] == 1 and a["iscrowd"] == 0
                x, y, w, h = a["bbox"]
                ys, xs = np.nonzero(m)
                assert (x, y, x + w, y + h) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert len(splits["train"]) == len(splits["val"]) == 1 and splits["train"] != splits["val"]
    again = tmp_path / "coco2"
    assert main(["-q", "export", "coco", str(pallets), "--out", str(again), "--val-fraction", "0.5"]) == 0
    for split in ("train", "val"):
        a = json.loads((out / "annotations" / f"instances_{split}.json").read_text())
        b = json.loads((again / "annotations" / f"instances_{split}.json").read_text())
        assert a["annotations"] == b["annotations"] and [i["file_name"] for i in a["images"]] == [
            i["file_name"] for i in b["images"]]


def test_coco_polygons_close_to_masks(pallets, tmp_path):
    out = tmp_path / "poly"
    assert main(["-q", "export", "coco", str(pallets), "--out", str(out), "--val-fraction", "0",
                 "--segmentation", "polygon", "--link"]) == 0
    assert not (out / "annotations" / "instances_val.json").exists()
    coco = COCO(str(out / "annotations" / "instances_train.json"))
    assert len(coco.getImgIds()) == 4
    for img in coco.loadImgs(coco.getImgIds()):
        assert (out / "images" / "train" / img["file_name"]).is_symlink()
        s = load_sample(img["frame"], PALLET.class_map)
        for a, m in zip(coco.loadAnns(coco.getAnnIds(imgIds=img["id"])), s.masks, strict=True):
            assert isinstance(a["segmentation"], list)
            assert iou(coco.annToMask(a).astype(bool), m) > 0.95  # COCO pixel-edge polygons


def test_yolo_labels_rasterise_back_to_masks(pallets, tmp_path, capsys):
    out = tmp_path / "yolo"
    rc, text = run(capsys, ["export", "yolo", str(pallets), "--out", str(out), "--val-fraction", "0.5",
                            "--seed", "1"])
    assert rc == 0, text
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert data["names"] == {0: "camshaft"} and data["train"] == "images/train" and data["val"] == "images/val"
    assert Path(data["path"]) == out.resolve()
    frames = {f"{f.parent.name}__{f.name}": f for f in find_frames(pallets)}
    n = single = 0
    for split in ("train", "val"):
        labels = sorted((out / "labels" / split).glob("*.txt"))
        assert [p.stem for p in labels] == sorted(p.stem for p in (out / "images" / split).glob("*.png"))
        for lab in labels:
            s = load_sample(frames[lab.stem], PALLET.class_map)
            h, w = s.masks.shape[1:]
            lines = lab.read_text().splitlines()
            assert len(lines) == len(s)
            for line, m in zip(lines, s.masks, strict=True):
                vals = line.split()
                assert vals[0] == "0" and len(vals) % 2 == 1
                xy = np.array(vals[1:], float).reshape(-1, 2)
                assert xy.min() >= 0 and xy.max() <= 1
                back = fill(xy * [w, h], (h, w))
                assert np.all(back[m])  # every piece covered; bridges between pieces add thin lines only
                if cv2.connectedComponents(m.astype(np.uint8))[0] == 2:
                    assert iou(back, m) > 0.99
                    single += 1
                n += 1
    assert n >= 20 and single >= 10


def test_merge_polygons_covers_every_piece():
    mask = np.zeros((40, 60), bool)
    mask[5:20, 5:25] = True
    mask[25:35, 30:55] = True
    mask[2:6, 50:58] = True
    poly = mask_to_yolo(mask)
    assert poly is not None
    back = fill(poly * [60, 40], (40, 60))
    assert np.all(back[mask]) and (back & ~mask).sum() <= 2 * 12  # two short bridges
    square = np.array([[0, 0], [3, 0], [3, 3], [0, 3]], float)
    merged = merge_polygons([square, square + 10])
    assert len(merged) == 4 + 5 + 1
    assert mask_to_yolo(np.zeros((5, 5), bool)) is None
    speck = np.zeros((5, 5), bool)
    speck[2, 2] = True
    assert mask_to_yolo(speck) is None


def test_split_frames_rules(tmp_path):
    frames = [tmp_path / f"p{i}" / f"s{k}" for i in range(5) for k in range(2)]
    s = split_frames(frames, 0.4, seed=0)
    assert len(s["val"]) == 4 and {f.parent for f in s["val"]}.isdisjoint({f.parent for f in s["train"]})
    assert split_frames(frames, 0.4, seed=0) == s and split_frames(frames, 0.0)["val"] == []
    assert len(split_frames(frames, 0.01)["val"]) == 2  # at least one scene
    one = [tmp_path / "p" / f"s{k}" for k in range(4)]
    assert len(split_frames(one, 0.5)["val"]) == 2  # a single scene: frames are split
    assert split_frames(one[:1], 0.5)["val"] == []


def test_hdd_parts_preset_on_handmade_frame(tmp_path, capsys):
    f = tmp_path / "drive" / "top"
    f.mkdir(parents=True)
    (f / "camera.json").write_text(json.dumps({"width": 32, "height": 24, "fx": 30.0, "fy": 30.0, "cx": 15.5,
                                                "cy": 11.5, "depth_scale": 0.001}))
    cv2.imwrite(str(f / "rgb.png"), np.full((24, 32, 3), 90, np.uint8))
    cv2.imwrite(str(f / "depth.png"), np.full((24, 32), 400, np.uint16))
    inst, cls = np.zeros((24, 32), np.uint16), np.zeros((24, 32), np.uint16)
    inst[:, :], cls[:, :] = 1, 14  # table: not a part
    inst[2:12, 2:14], cls[2:12, 2:14] = 2, 2  # lid
    inst[14:22, 20:30], cls[14:22, 20:30] = 5, 12  # air filter
    inst[14:17, 2:5], cls[14:17, 2:5] = 6, 13  # screw: not a part
    cv2.imwrite(str(f / "instances.png"), inst)
    cv2.imwrite(str(f / "classes.png"), cls)
    out = tmp_path / "y"
    rc, text = run(capsys, ["export", "yolo", str(f), "--out", str(out), "--preset", "hdd-parts"])
    assert rc == 0, text
    lines = (out / "labels" / "train" / "top.txt").read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == ["1", "11"]
    assert yaml.safe_load((out / "data.yaml").read_text())["names"][11] == "air_filter"


def test_errors_are_one_line(pallets, tmp_path, capsys):
    rc, text = run(capsys, ["export", "coco", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert rc == 3 and "no such folder" in text and len(text.strip().splitlines()) == 1
    (tmp_path / "empty").mkdir()
    rc, text = run(capsys, ["export", "yolo", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert rc == 3 and "no labelled frame folders" in text and len(text.strip().splitlines()) == 1
    rc, text = run(capsys, ["export", "yolo", str(pallets), "--out", str(tmp_path / "o"), "--preset", "cars"])
    assert rc == 2 and "--preset must be one of pallet, hdd-parts" in text
    rc, text = run(capsys, ["export", "coco", str(pallets), "--out", str(tmp_path / "o"), "--segmentation", "x"])
    assert rc == 2 and "segmentation must be rle or polygon" in text
    rc, _ = run(capsys, ["export", "coco", str(pallets), "--out", str(tmp_path / "o"), "--val-fraction", "1.5"])
    assert rc == 2
    out = tmp_path / "again"
    assert main(["-q", "export", "yolo", str(pallets), "--out", str(out)]) == 0
    rc, text = run(capsys, ["export", "yolo", str(pallets), "--out", str(out)])
    assert rc == 2 and "pass --overwrite" in text
    (out / "labels" / "train" / "stale.txt").write_text("0 0 0 1 0 1 1\n")
    rc, text = run(capsys, ["export", "yolo", str(pallets), "--out", str(out), "--overwrite"])
    assert rc == 0 and not (out / "labels" / "train" / "stale.txt").exists()
