"""Classical depth segmenter: accuracy against simulator ground truth, metric thresholds, empty and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.errors import InputError, NoDataError, UsageError
from cellsight.core.frame import RGBDFrame
from cellsight.segment import SEGMENTERS, DepthSegmenter, get_segmenter
from cellsight.segment.metrics import f1_score, match_label_image
from cellsight.sim.capture import capture
from cellsight.sim.render import Renderer
from cellsight.sim.scenes.pallet import PalletConfig, make_pallet_scene, sensor_rng
from cellsight.sim.sensors import get_sensor

#: Seeds never used while tuning the segmenter.
SEED = 7100


def frames(n: int, config: PalletConfig):
    for i in range(n):
        ps = make_pallet_scene(SEED, i, config)
        r = Renderer(ps.build_scene())
        for st in (0, 1):
            v = ps.view(st)
            yield ps, v, capture(r, v, get_sensor("fm811"), ps.config.render, sensor_rng(ps, st))


@pytest.fixture(scope="module")
def half_res_frames():
    cfg = PalletConfig(image_scale=0.5, top_remaining=(3, 13), length_class="long")
    return list(frames(3, cfg))


def test_f1_on_unseen_frames(half_res_frames):
    tp = fp = fn = 0
    for ps, view, cap in half_res_frames:
        inst = DepthSegmenter().segment(cap.frame)
        gt = ps.view_ground_truth(view, cap.instance_ids)
        visible = {int(k): p["visible_fraction"] for k, p in gt["parts"].items() if p["visible_px"]}
        m = match_label_image(inst.masks, cap.instance_ids, visible)
        tp, fp, fn = tp + m["tp"], fp + m["fp"], fn + m["fn"]
        assert inst.masks.shape[1:] == cap.instance_ids.shape and np.all((inst.scores > 0) & (inst.scores <= 1))
    assert tp >= 40 and f1_score(tp, fp, fn) >= 0.95, (tp, fp, fn)


def test_match_counts_ignore_barely_visible_parts():
    ids = np.zeros((10, 10), np.uint16)
    ids[:, :5], ids[:, 5:] = 3, 4
    pred = np.stack([ids == 3, ids == 4, np.zeros_like(ids, bool)])
    pred[2, 0, 0] = True
    assert match_label_image(pred[:2], ids, {3: 0.9, 4: 0.2}) == {"tp": 1, "fp": 0, "fn": 0, "ignored": 1}
    assert match_label_image(pred[:1], ids, {3: 0.9, 4: 0.9}) == {"tp": 1, "fp": 0, "fn": 1, "ignored": 0}
    assert f1_score(1, 0, 1) == pytest.approx(2 / 3)


def test_empty_pallet_has_no_instances():
    cfg = PalletConfig(layers=(0, 0), top_remaining=(0, 0), image_scale=0.5)
    (_, _, cap), _ = list(frames(1, cfg))
    inst = DepthSegmenter().segment(cap.frame)
    assert len(inst) == 0 and inst.masks.shape == (0, 480, 640)


def test_nan_only_and_rgb_only_frames_are_input_errors():
    K = CameraIntrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    with pytest.raises(NoDataError, match="nothing in view"):
        DepthSegmenter().segment(RGBDFrame(K, depth_m=np.full((48, 64), np.nan, np.float32)))
    with pytest.raises(InputError, match="needs depth"):
        DepthSegmenter().segment(RGBDFrame(K, rgb=np.zeros((48, 64, 3), np.uint8)))


def test_registry():
    assert "depth" in SEGMENTERS and isinstance(get_segmenter("depth"), DepthSegmenter)
    with pytest.raises(UsageError, match="unknown segmenter"):
        get_segmenter("nope")


@pytest.mark.parametrize("name", ["camshaft_any", "camshaft_short", "camshaft_medium", "camshaft_long"])
def test_thresholds_from_the_shipped_products_are_todays(name):
    from cellsight.cells.depalletize.pipeline import PlanConfig, segmenter_for
    from cellsight.cells.depalletize.product import load_product
    from cellsight.segment.depth import DepthSegmenterConfig

    p = load_product(name)
    assert DepthSegmenterConfig.for_shaft(p.diameter_mm, p.length_mm, p.head_diameter_mm) == DepthSegmenterConfig()
    assert segmenter_for(PlanConfig(product=p)).config == DepthSegmenterConfig()
    assert segmenter_for(PlanConfig()).config == DepthSegmenterConfig()


def test_thresholds_follow_the_product_size():
    from cellsight.segment.depth import DepthSegmenterConfig

    thin = DepthSegmenterConfig.for_shaft((36.0, 39.0), (400.0, 400.0), 74.0)
    thick = DepthSegmenterConfig.for_shaft((50.0, 52.0), (880.0, 880.0), 72.0)
    assert thin.band_mm < DepthSegmenterConfig().band_mm < thick.band_mm
    assert thin.min_length_m < 0.12 and thin.min_relief_mm < 3.0 < thick.min_relief_mm
    assert 15.0 <= thin.step_mm <= 20.0 and thick.max_width_m >= 0.101
