"""Part segmentation for the disassembly cell: ``train/parts.py`` (tiny MaskNet, 1 epoch, 2 tiny drives), parts in
the predicate document (fields, masks, 3-D centres), ``bench disassembly-parts`` summary keys and scales, and the
held-out split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from cellsight.bench.disassembly_parts import eval_scene_config, resolve_model  # noqa: E402
from cellsight.bench.disassembly_parts import run as run_bench  # noqa: E402
from cellsight.cells.disassembly.parts import load_parts_model  # noqa: E402
from cellsight.cells.disassembly.predicates import FORMAT, AnalyzeConfig, analyze, load_scene  # noqa: E402
from cellsight.core.classes import PART_CLASSES  # noqa: E402
from cellsight.core.errors import InputError, UsageError  # noqa: E402
from cellsight.core.rle import decode_mask  # noqa: E402
from cellsight.segment.masknet.config import get_config  # noqa: E402
from cellsight.sim.scenes.hdd import HddConfig, make_hdd_scene, write_hdd_scene  # noqa: E402
from cellsight.train import parts as tp  # noqa: E402

TINY = get_config("lite").with_(dim=32, depth=2, heads=2, taps=(1, 2), urd_channels=4, widths=(8, 16, 16, 32),
                                head_width=16, n_masks=8, dan_levels=(32,))


def tiny_model(root: Path, variant: str) -> Path:
    out = root / f"parts_{variant}"
    tp.train(out, variant, drives=2, epochs=1, batch=1, input_size=(128, 96), time_limit_min=None, workers=1,
             model_config=TINY, log=lambda *a: None)
    # An untrained model scores below the shipped threshold: keep every candidate so the fields can be checked.
    meta = json.loads((out / "masknet.json").read_text())
    meta["decode"]["conf"] = 0.0
    (out / "masknet.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("parts")
    return {v: tiny_model(root, v) for v in ("rgb", "rgbxyz")}


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A lid-off drive on the tilted table, both cameras, 256 x 192."""
    cfg = HddConfig(stages=("lid_off",), brands=("brand_a",), table_states=("tilted",), image_size=(256, 192),
                    sensor="ideal", damaged_p=0.0, misplaced_p=0.0)
    return write_hdd_scene(tmp_path_factory.mktemp("scene") / "s", 3, 0, cfg)


def test_training_writes_model_card_and_only_the_variants_camera(models):
    for variant, view in (("rgb", "top"), ("rgbxyz", "rgbd")):
        out = models[variant]
        for f in ("masknet.onnx", "masknet.json", "MODEL_CARD.md", "metrics.json", "checkpoint.pt"):
            assert (out / f).is_file(), f
        drives = sorted((out / "data").iterdir())
        assert [d.name for d in drives] == ["drive_00000", "drive_00001"]
        assert all((d / view / "rgb.png").is_file() and not (d / ({"top", "rgbd"} - {view}).pop()).exists()
                   for d in drives)
        m = json.loads((out / "metrics.json").read_text())
        assert m["parts"]["variant"] == variant and m["parts"]["heldout_brands"] == ["brand_f", "brand_g"]
        assert m["config"]["modalities"] == variant and m["config"]["input_size"] == [128, 96]
        assert m["config"]["class_names"] == [PART_CLASSES[k] for k in sorted(PART_CLASSES)]
        assert m["train_frames"] == 1 and m["val_frames"] == 1 and m["onnx_torch_max_abs_diff"] < 1e-3
        card = (out / "MODEL_CARD.md").read_text()
        assert "HDD part segmentation" in card and "brand_f" in card and "bent_lid" in card
        assert f"--variant {variant}" in card and "camshaft" not in card and "pallet" not in card


def test_training_split_holds_out_brands_and_bent_lids():
    cfg = tp.training_scene_config((128, 96))
    idx = tp.training_indices(40, tp.TRAIN_SEED, cfg)
    scenes = [make_hdd_scene(tp.TRAIN_SEED, i, cfg) for i in idx]
    assert len(idx) == 40 and idx == sorted(set(idx))
    assert {s.brand.name for s in scenes} <= set(tp.TRAIN_BRANDS) and not set(tp.HELDOUT_BRANDS) & set(tp.TRAIN_BRANDS)
    assert all(s.damaged != tp.HELDOUT_DAMAGE for s in scenes)
    # Every lid_on drive bent: exactly those indices are skipped.
    bent = HddConfig(stages=("lid_on", "bay"), brands=tp.TRAIN_BRANDS, damaged_p=1.0, image_size=(128, 96))
    idx = tp.training_indices(6, 0, bent)
    skipped = set(range(idx[-1] + 1)) - set(idx)
    assert skipped and skipped == {i for i in range(idx[-1] + 1) if make_hdd_scene(0, i, bent).stage == "lid_on"}
    # The benchmark draws the held-out side: other brands only, bent lids included.
    ev = eval_scene_config((128, 96))
    assert set(ev.brands) == set(tp.HELDOUT_BRANDS) and ev.damaged_p > tp.TRAIN_DAMAGED_P


def check_part(p: dict, shape: tuple[int, int], image: str) -> None:
    assert set(p) >= {"id", "class", "class_id", "score", "image", "box_xyxy", "center_px", "area_px", "mask"}
    assert PART_CLASSES[p["class_id"]] == p["class"] and 0 <= p["score"] <= 1 and p["image"] == image
    m = decode_mask(p["mask"])
    assert m.shape == shape and m.sum() == p["area_px"] > 0
    x1, y1, x2, y2 = p["box_xyxy"]
    u, v = p["center_px"]
    # mask pixels lie in the (float) box cut to whole pixels; the centre is in pixel-index units
    assert 0 <= x1 <= u + 1 and u <= x2 <= shape[1] and 0 <= y1 <= v + 1 and v <= y2 <= shape[0]


def test_predicates_rgbd_parts_have_3d_centres(models, scene):
    rgbd, top = load_scene(scene)
    doc = analyze(rgbd, top, AnalyzeConfig(parts_models=(models["rgbxyz"],), screws=False))
    assert doc["format"] == FORMAT and doc["version"] == 1 and "parts" not in doc["absent"]
    assert doc["parts_models"][0]["variant"] == "rgbxyz" and doc["parts_models"][0]["image"] == "rgbd"
    assert len(doc["parts"]) > 0 and [p["id"] for p in doc["parts"]] == list(range(len(doc["parts"])))
    gt = json.loads((scene / "gt.json").read_text())
    T_wd = np.array(gt["T_world_drive"])
    for p in doc["parts"]:
        check_part(p, (192, 256), "rgbd")
        assert "center_camera_m" in p and "center_world_m" in p
        # A part's 3-D centre lies on the drive or the table under it (depth is the frame's own).
        c = np.linalg.inv(T_wd) @ np.r_[p["center_world_m"], 1.0]
        assert np.all(np.abs(c[:2]) < 0.35) and -0.01 < c[2] < 0.04
        assert 0.2 < p["center_camera_m"][2] < 0.6
    assert "parts" in doc["timing_ms"]


def test_predicates_top_parts_lifted_through_pixel_map(models, scene):
    rgbd, top = load_scene(scene)
    doc = analyze(rgbd, top, AnalyzeConfig(parts_models=(models["rgb"], models["rgbxyz"]), screws=False))
    images = [m["image"] for m in doc["parts_models"]]
    assert images == ["top", "rgbd"]
    on_top = [p for p in doc["parts"] if p["image"] == "top"]
    assert on_top and all("center_camera_m" not in p for p in on_top)
    for p in on_top:
        check_part(p, (192, 256), "top")
    lifted = [p for p in on_top if "center_world_m" in p]
    assert len(lifted) >= 0.5 * len(on_top)
    # Without a top camera the rgb model runs on the RGB-D frame's colour image.
    doc = analyze(rgbd, None, AnalyzeConfig(parts_models=(models["rgb"],), screws=False))
    assert doc["parts_models"][0]["image"] == "rgbd" and all(p["image"] == "rgbd" for p in doc["parts"])


class FrameOracle:
    """Ground-truth part masks of one frame folder as predictions (any frame given)."""

    def __init__(self, frame_dir: Path):
        from cellsight.segment.masknet.config import MaskNetConfig

        self.frame_dir, self.config = frame_dir, MaskNetConfig(class_names=tp.HDD_PARTS.names)

    def segment(self, frame):
        from cellsight.core.instances import Instances, masks_to_boxes
        from cellsight.io.labelled import load_sample

        s = load_sample(self.frame_dir, tp.HDD_PARTS.class_map)
        return Instances(masks_to_boxes(s.masks), masks=s.masks, scores=np.ones(len(s), np.float32),
                         class_ids=s.class_ids)


def test_part_centres_in_3d_match_exact_depth(scene):
    """With the true masks, the 3-D centre lifted through the kNN pixel map (top frame) lies within a few mm of the
    one from the top camera's exact depth, and the RGB-D frame's centres are the mask's own back-projected depth."""
    import cv2

    from cellsight.cells.disassembly.parts import PartsModel, detect_parts
    from cellsight.cells.disassembly.pixel3d import fit_pixel_map
    from cellsight.core.geometry import backproject_depth, transform_points

    rgbd, top = load_scene(scene)
    P = transform_points(rgbd.T_world_camera, rgbd.xyz()[rgbd.valid_depth()])
    pmap = fit_pixel_map(P, top.intrinsics, top.T_world_camera)
    parts = detect_parts(PartsModel(scene / "top", "rgb", FrameOracle(scene / "top")), top, "top", pmap)
    assert len(parts) == len(parts.masks) and parts.image == "top"
    parts = parts.to_json()
    depth = cv2.imread(str(scene / "top" / "depth_gt.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * 1e-4
    xyz_w = transform_points(top.T_world_camera, backproject_depth(depth, top.intrinsics).reshape(-1, 3))
    errs = {}
    for p in parts:
        m = decode_mask(p["mask"]).reshape(-1)
        ref = np.median(xyz_w[m & (depth.reshape(-1) > 0)], axis=0)
        if "center_world_m" in p:
            errs[p["class"]] = np.linalg.norm(np.array(p["center_world_m"]) - ref) * 1000
    assert len(parts) >= 5 and len(errs) == len(parts)
    # The base's walls and floor are partly unseen by the 45-degree camera: its centre is over the part it sees.
    assert errs.pop("base") < 30.0 and max(errs.values()) < 3.0, errs
    parts = detect_parts(PartsModel(scene / "rgbd", "rgbxyz", FrameOracle(scene / "rgbd")), rgbd, "rgbd").to_json()
    xyz = rgbd.xyz()
    for p in parts:
        m = decode_mask(p["mask"]) & rgbd.valid_depth()
        assert np.allclose(p["center_camera_m"], np.median(xyz[m], axis=0), atol=1e-5)


def test_predicates_without_parts_model_keep_parts_absent(scene):
    rgbd, top = load_scene(scene)
    doc = analyze(rgbd, top, AnalyzeConfig(parts_models=(), screws=False))
    assert "parts" in doc["absent"] and "parts" not in doc and "parts" in doc["absent_reasons"]


def test_bench_summary_keys_and_scales(models, tmp_path):
    s = run_bench(tmp_path / "bench", models["rgbxyz"], None, drives=3, image_size=(256, 192))
    assert s["variant"] == "rgbxyz" and s["drives"] == 3 and s["brands"] == ["brand_f", "brand_g"]
    for k in ("mask_ap", "ap50", "ap75", "ap_s", "ap_m", "ap_l"):
        assert k in s and (s[k] is None or 0.0 <= s[k] <= 100.0)
    assert s["mask_ap"] is not None and s["scale"] == "COCO 0-100"
    assert list(s["per_class"]) == [PART_CLASSES[k] for k in sorted(PART_CLASSES)]
    assert all(v["ap"] is None or 0 <= v["ap"] <= 100 for v in s["per_class"].values())
    assert set(s["subsets"]) == {"clean", "damaged", "bent_lid", "occluded"}
    assert sum(e["images"] for e in s["by_brand"].values()) == 3 and s["ms_per_image_median"] > 0
    assert s["gt_instances"] > 0 and (tmp_path / "bench" / "pr_curves.png").is_file()
    gts = [json.loads(p.read_text()) for p in sorted((tmp_path / "bench" / "scenes").glob("*/gt.json"))]
    assert len(gts) == 3 and {g["brand"] for g in gts} <= {"brand_f", "brand_g"}


class Oracle:
    """Segments a bench frame by reading its own ground truth (frame meta gives the scene index)."""

    def __init__(self, root: Path, view: str, drop_class: int | None = None):
        self.root, self.view, self.drop = root, view, drop_class

    def segment(self, frame):
        from cellsight.core.classes import HDD_PARTS
        from cellsight.core.instances import Instances, masks_to_boxes
        from cellsight.io.labelled import load_sample

        s = load_sample(self.root / "scenes" / f"drive_{frame.meta['scene_index']:05d}" / self.view,
                        HDD_PARTS.class_map)
        keep = s.class_ids != self.drop
        m = s.masks[keep]
        return Instances(masks_to_boxes(m), masks=m, scores=np.full(len(m), 0.9, np.float32),
                         class_ids=s.class_ids[keep])


def test_bench_scores_ground_truth_as_100(models, tmp_path):
    """The scoring path itself: ground truth fed back as predictions scores 100 everywhere; dropping the base
    class leaves its AP at 0 and the others at 100."""
    out = tmp_path / "oracle"
    s = run_bench(out, models["rgb"], "rgb", drives=6, image_size=(256, 192), segmenter=Oracle(out, "top"))
    assert s["mask_ap"] == s["ap50"] == s["ap75"] == 100.0
    assert all(v["ap"] in (None, 100.0) for v in s["per_class"].values()) and s["per_class"]["base"]["ap"] == 100
    s = run_bench(out, models["rgb"], "rgb", drives=6, image_size=(256, 192), segmenter=Oracle(out, "top", 0))
    assert s["per_class"]["base"]["ap"] == 0.0 and 0 < s["mask_ap"] < 100
    assert all(v["ap"] in (None, 100.0) for k, v in s["per_class"].items() if k != "base")


def test_bad_model_folders_and_variants(models, tmp_path):
    with pytest.raises(InputError, match="no such parts model folder"):
        load_parts_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a parts model folder"):
        load_parts_model(tmp_path / "empty")
    with pytest.raises(UsageError, match="is the rgbxyz variant"):
        resolve_model(models["rgbxyz"], "rgb")
    with pytest.raises(UsageError, match="--variant must be one of"):
        resolve_model(models["rgb"], "depth")
    with pytest.raises(UsageError, match="--variant must be one of"):
        tp.train(tmp_path / "x", "rgbd", drives=2)
    with pytest.raises(UsageError, match="multiple of 32"):
        tp.train(tmp_path / "x", "rgb", drives=2, input_size=(100, 75))
