"""The drives' appearance (``sim/scenes/hdd_appearance.py``, issue #22 item 3): the classic look renders exactly as
before the option existed, the look never changes the ground truth, and the shifted look's settings are disjoint
from the randomised (training) ones."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.core.errors import UsageError
from cellsight.sim.scenes import hdd_appearance as ha
from cellsight.sim.scenes import hdd_textures as tx
from cellsight.sim.scenes.hdd import HddConfig, make_hdd_scene, write_hdd_scene

#: Digests of two tiny scenes (seed 5, both cameras, 160 x 120) rendered by the code before ``appearance`` existed
#: (decoded pixels of every PNG + the bytes of every JSON file; see ``_digest``).
CLASSIC_DIGESTS = {("lid_on", 0): "364be15b988fd60536f8ca7a954464ceaf17ed330fc240984e9b04c005df1b9f",
                   ("lid_off", 1): "15b76be827e3b7d4d927db52655bb176a298c732e3c3366ae1ad1f51df69259c"}
GT_IMAGES = ("gaps.png", "top/instances.png", "top/classes.png", "top/depth_gt.png", "rgbd/instances.png",
             "rgbd/classes.png")


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode())
            h.update(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).tobytes() if p.suffix == ".png" else p.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("stage,index", list(CLASSIC_DIGESTS))
def test_classic_renders_byte_identical_to_before(tmp_path, stage, index):
    p = write_hdd_scene(tmp_path / "s", 5, index, HddConfig(stages=(stage,), image_size=(160, 120)))
    assert _digest(p) == CLASSIC_DIGESTS[(stage, index)]


@pytest.fixture(scope="module")
def looks(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("looks")
    return {a: write_hdd_scene(root / a, 7, 2, HddConfig(stages=("lid_off",), image_size=(160, 120), appearance=a))
            for a in ha.APPEARANCES}


def test_ground_truth_is_the_same_in_every_appearance(looks):
    def gt(a: str) -> dict:
        d = json.loads((looks[a] / "gt.json").read_text())
        assert ("appearance" in d) == (a != "classic")
        d.pop("appearance", None)
        return d

    assert gt("randomised") == gt("classic") == gt("shifted")
    for name in GT_IMAGES:
        ref = cv2.imread(str(looks["classic"] / name), cv2.IMREAD_UNCHANGED)
        for a in ("randomised", "shifted"):
            assert np.array_equal(cv2.imread(str(looks[a] / name), cv2.IMREAD_UNCHANGED), ref), (a, name)
    rgb = {a: cv2.imread(str(p / "top" / "rgb.png")).astype(int) for a, p in looks.items()}
    assert np.abs(rgb["randomised"] - rgb["classic"]).mean() > 5 and np.abs(rgb["shifted"] - rgb["classic"]).mean() > 5


def test_geometry_is_the_same_without_rendering():
    for a in ("randomised", "shifted"):
        s0, s1 = make_hdd_scene(3, 4, HddConfig()), make_hdd_scene(3, 4, HddConfig(appearance=a))
        assert s1.look is not None and s1.look.name == a and s0.look is None
        assert [(b.instance_id, b.class_id) for b in s0.scene.bodies] == \
            [(b.instance_id, b.class_id) for b in s1.scene.bodies]
        for b0, b1 in zip(s0.scene.bodies, s1.scene.bodies):
            assert np.array_equal(b0.T_world_body, b1.T_world_body)
            assert np.array_equal(b0.mesh.vertices, b1.mesh.vertices)
        assert s0.ground_truth() == s1.ground_truth()


def test_unknown_appearance_is_a_usage_error():
    with pytest.raises(UsageError, match="unknown appearance 'fancy'"):
        HddConfig(appearance="fancy")


def _disjoint(a: tuple[tuple[float, float], ...], b: tuple[tuple[float, float], ...]) -> bool:
    return all(hi1 < lo2 or hi2 < lo1 for lo1, hi1 in a for lo2, hi2 in b)


def test_shifted_ranges_are_disjoint_from_the_training_ones():
    r, s = ha.RANDOMISED, ha.SHIFTED
    assert not set(r.backgrounds) & set(s.backgrounds) and set(s.backgrounds) == set(tx.SHIFTED_BACKGROUNDS)
    assert r.lighting != s.lighting
    for name in ("lamp_kelvin", "exposure", "gamma"):
        assert _disjoint(getattr(r, name), getattr(s, name)), name
    for name in ("wb_error", "s_curve", "vignette", "jpeg_quality"):
        assert _disjoint((getattr(r, name),), (getattr(s, name),)), name
    # The draws land where the ranges say: no shifted scene looks like a training one in these settings.
    rng = np.random.default_rng(0)
    dr = [ha.draw_look(r, rng) for _ in range(40)]
    ds = [ha.draw_look(s, rng) for _ in range(40)]
    assert max(d.vignette for d in dr) < min(d.vignette for d in ds)
    assert {d.background for d in dr}.isdisjoint({d.background for d in ds})
    assert all(d.s_curve == 0 for d in dr) and all(d.s_curve >= 0.15 for d in ds)
    assert all(d.jpeg_quality is not None and d.jpeg_quality <= 50 for d in ds)
    assert all(d.jpeg_quality is None or d.jpeg_quality >= 60 for d in dr)
    assert all(any(li.kind == "directional" for li in d.lights) for d in ds)
    assert all(li.kind == "point" for d in dr for li in d.lights)


def test_textures_have_the_documented_shapes():
    rng = np.random.default_rng(0)
    for fam in tx.BACKGROUNDS:
        img = tx.background(fam, rng, n=64)
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 0
    assert tx.label(rng).shape == (360, 560, 3)
    for drive in tx.SCREW_DRIVES:
        head = tx.screw_head(rng, np.full(3, 180.0), drive, tx.PAINTS[0])
        assert head.shape == (64, 64, 3) and head.min() < 20  # the recess is dark
    with pytest.raises(ValueError, match="unknown background"):
        tx.background("marble", rng)


def test_camera_response_keeps_the_size_and_darkens_the_corners():
    rgb = np.full((60, 80, 3), 128, np.uint8)
    look = ha.draw_look(ha.SHIFTED, np.random.default_rng(1))
    out = ha.camera_response(rgb, look)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert out[0, 0].mean() < out[30, 40].mean()
