"""Pallet variations: the default scene is unchanged, randomised / shifted ranges are disjoint where documented, and
the ground truth of a varied pallet matches its render."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from cellsight.core.errors import UsageError
from cellsight.hw.sim_pallet import product_for
from cellsight.sim.capture import capture
from cellsight.sim.render import Renderer
from cellsight.sim.scenes.pallet import FIRST_PART_ID, PalletConfig, make_pallet_scene, sensor_rng
from cellsight.sim.scenes.pallet_variation import RANDOMISED, SHIFTED, draw_look, get_variation
from cellsight.sim.sensors import get_sensor

#: Recorded from the code before variations existed (git HEAD of 2026-12-19): scene description (meshes,
#: materials, lights, gt.json), the tiny render's instance ids, and its view ground truth.
DEFAULT_HASHES = ("a6ce588db97c5cabc5981ee3d8c170f65e81249c41c3449f9e199dba12cc2274",
                  "a6ae103f87d41ada35b0ae022fc50e979748400133ebfdd694f7da05da44e4db",
                  "10773e802999846d73f9340816b423edb6b4801b093bf81bc11e21368dc400ec")


def _hashes(ps):
    h = hashlib.sha256()
    sc = ps.build_scene()
    for b in sc.bodies:
        h.update(b.name.encode())
        h.update(np.ascontiguousarray(b.mesh.vertices, np.float64).tobytes())
        h.update(np.ascontiguousarray(b.mesh.triangles).tobytes())
        h.update(np.asarray(b.T_world_body, np.float64).tobytes())
        m = b.material
        h.update(repr((m.albedo, m.specular, m.roughness, m.metallic, m.texture, m.texture_scale_m,
                       m.texture_strength, m.texture_seed, b.class_id, b.instance_id)).encode())
    h.update(repr([(li.kind, li.position, li.direction, li.intensity, li.color) for li in sc.lights]).encode())
    h.update(repr(sc.ambient).encode())
    h.update(json.dumps(ps.ground_truth(), sort_keys=True).encode())
    cap = capture(Renderer(sc), ps.view(0), get_sensor("fm811"), ps.config.render, sensor_rng(ps, 0))
    vgt = ps.view_ground_truth(ps.view(0), cap.instance_ids)
    return (h.hexdigest(), hashlib.sha256(np.ascontiguousarray(cap.instance_ids, np.int64).tobytes()).hexdigest(),
            hashlib.sha256(json.dumps(vgt, sort_keys=True).encode()).hexdigest())


def test_default_variation_is_the_scene_of_before():
    ps = make_pallet_scene(11, 2, PalletConfig(image_scale=0.15, layers=(3, 3), top_remaining=(5, 5)))
    assert ps.look is None and "variation" not in ps.ground_truth() and "journals" not in ps.spec.to_dict()
    assert _hashes(ps) == DEFAULT_HASHES


def _flat(ranges):
    return [(float(lo), float(hi)) for lo, hi in ranges]


def _disjoint(a, b):
    return all(hi_a < lo_b or hi_b < lo_a for lo_a, hi_a in _flat(a) for lo_b, hi_b in _flat(b))


@pytest.mark.parametrize("name", ["diameter_mm", "lobes", "lobe_lift_mm", "lobe_width_mm", "journal_lift_mm",
                                  "head_radius_mm", "tail_radius_mm", "row_pitch_mm", "layer_offset_mm", "jitter_mm",
                                  "yaw_jitter_deg", "separator_mm", "lamp_kelvin", "lamp_level", "ambient",
                                  "noise_scale", "tilt_deg"])
def test_shifted_ranges_are_held_out(name):
    assert _disjoint(getattr(RANDOMISED, name), getattr(SHIFTED, name)), name


def test_shifted_families_and_lengths_are_held_out():
    assert not set(RANDOMISED.finishes) & set(SHIFTED.finishes)
    assert not set(RANDOMISED.decks) & set(SHIFTED.decks)
    assert RANDOMISED.rows[1] < SHIFTED.rows[0] or SHIFTED.rows[1] < RANDOMISED.rows[0]
    rand = [r for rs in RANDOMISED.length_m.values() for r in rs]
    shifted = [r for rs in SHIFTED.length_m.values() for r in rs]
    assert _disjoint(rand, shifted)
    assert min(lo for lo, _ in shifted) == pytest.approx(0.40) and max(hi for _, hi in shifted) == pytest.approx(0.90)


@pytest.mark.parametrize("variation", ["randomised", "shifted"])
def test_draws_stay_in_their_ranges(variation):
    v = get_variation(variation)
    for i in range(20):
        lc = ("short", "medium", "long")[i % 3]
        look = draw_look(variation, 3, i, lc)
        assert any(lo <= look.length_m <= hi for lo, hi in v.length_m[lc])
        d_mm = 1000 * sum(look.diameter_range_m) / 2
        assert any(lo - 1e-6 <= d_mm <= hi + 1e-6 for lo, hi in v.diameter_mm)
        assert any(lo <= look.shaft["lobes"] <= hi for lo, hi in v.lobes)
        assert v.rows[0] <= look.rows <= v.rows[1] and look.finish in v.finishes and look.deck in v.decks
        assert draw_look(variation, 3, i, lc) == look  # own stream: reproducible


def test_unknown_variation_is_a_usage_error():
    with pytest.raises(UsageError, match="unknown pallet variation"):
        make_pallet_scene(0, 0, PalletConfig(variation="wild"))


def test_varied_pallet_ground_truth_matches_its_render():
    ps = make_pallet_scene(5, 1, PalletConfig(variation="shifted", image_scale=0.25, layers=(3, 3),
                                              top_remaining=(4, 6), length_class="long"))
    look, spec = ps.look, ps.spec
    assert spec.length_m == look.length_m and spec.lobes == look.shaft["lobes"]
    assert ps.config.rows == look.rows and ps.config.diameter_m == look.diameter_range_m
    # the stack really has its pitch: layers never interpenetrate, separators fit between them
    assert ps.config.layer_pitch_m >= 2 * (spec.radius_m + spec.lobe_lift_m) + look.separator_m
    view = ps.view(0)
    cap = capture(Renderer(ps.build_scene()), view, ps.sensor(), ps.config.render, sensor_rng(ps, 0))
    ids = np.unique(cap.instance_ids)
    assert set(ids.tolist()) <= {0, 1, 2} | ps.present
    assert (cap.class_ids[cap.instance_ids >= FIRST_PART_ID] == 3).all()
    assert (cap.instance_ids[cap.class_ids == 3] >= FIRST_PART_ID).all()
    vgt = ps.view_ground_truth(view, cap.instance_ids)
    seen = [int(k) for k, p in vgt["parts"].items() if p["visible_px"]]
    assert seen and all(0 < vgt["parts"][str(k)]["visible_fraction"] <= 1 for k in seen)
    gt = ps.ground_truth()
    assert gt["camshaft"]["length_m"] == spec.length_m and gt["variation"]["finish"] == look.finish
    top = max(ps.parts[i].layer for i in ps.present)
    assert all(not ps.covered(i) for i in ps.present if ps.parts[i].layer == top)
    prod = product_for(ps)  # the shifted shaft is verified against its own product
    assert prod.length_mm == (round(spec.length_m * 1000),) * 2
    assert prod.diameter_mm[0] <= spec.diameter_m * 1000 <= prod.diameter_mm[1]
    assert prod.head_diameter_mm == pytest.approx(2000 * spec.head_radius_m, abs=0.1)


def test_noise_scale_reaches_the_sensor():
    ps = make_pallet_scene(5, 0, PalletConfig(variation="shifted"))
    assert ps.sensor().sigma_z(0.8) == pytest.approx(get_sensor("fm811").sigma_z(0.8) * ps.look.noise_scale)
    assert make_pallet_scene(5, 0, PalletConfig()).sensor() == get_sensor("fm811")
