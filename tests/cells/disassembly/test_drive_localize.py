"""Drive localisation (``cells/disassembly/localize.py``): scale within 3 % and orientation within 2 degrees on
simulated top views (flat table, also rotated by small angles) and on synthetic rectangles of a drive's aspect
ratio on textured backgrounds; no outline (and no scale) on images that hold no drive."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from cellsight.cells.disassembly.localize import FORM_FACTORS_MM, LocalizeConfig, locate_drive
from cellsight.core.errors import InputError, UsageError
from cellsight.core.frame import load_frame
from cellsight.core.geometry import project_points, transform_points
from cellsight.sim.scenes.hdd import HddConfig, write_hdd_scene

SCALE_TOL, ANGLE_TOL_DEG = 0.03, 2.0


def angle_diff(a: float, b: float) -> float:
    return (a - b + 90.0) % 180.0 - 90.0


def top_view_truth(scene) -> tuple[np.ndarray, float, float]:
    """(top RGB, true px per mm, true long-side angle) of a simulated scene: the drive's top rectangle (147 x 101.6
    mm at its surface height) projected into the top camera (its camera.json and T_world_camera)."""
    gt = json.loads((scene / "gt.json").read_text())
    f = load_frame(scene / "top", check_depth=False)
    h, (L, W) = gt["surface_height_mm"] / 1000, FORM_FACTORS_MM["3.5"]
    c = np.array([[-L, -W, 0], [L, -W, 0], [L, W, 0], [-L, W, 0]]) / 2000 + [0, 0, h]
    pc = transform_points(np.linalg.inv(f.T_world_camera) @ np.array(gt["T_world_drive"]), c)
    uv, _ = project_points(pc, f.intrinsics)
    sides = np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1)
    scale = (sides[[0, 2]].mean() / L + sides[[1, 3]].mean() / W) / 2
    e = uv[1] - uv[0]
    return f.rgb, float(scale), math.degrees(math.atan2(e[1], e[0]))


@pytest.fixture(scope="module")
def flat_scenes(tmp_path_factory):
    """`sim hdd --n 3 --seed 1 --table flat`: three drives at different stages on the flat table."""
    root = tmp_path_factory.mktemp("loc")
    cfg = HddConfig(table_states=("flat",))
    return [write_hdd_scene(root / f"scene_{i:05d}", 1, i, cfg) for i in range(3)]


def rotate(rgb: np.ndarray, deg: float) -> np.ndarray:
    """``rgb`` turned by ``deg`` about its centre (positive: clockwise on screen), the background reflected."""
    h, w = rgb.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -deg, 1.0)
    return cv2.warpAffine(rgb, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("extra_deg", [0.0, 3.5, -7.0])
def test_simulated_top_views(flat_scenes, extra_deg):
    for scene in flat_scenes:
        rgb, scale, angle = top_view_truth(scene)
        d = locate_drive(rotate(rgb, extra_deg) if extra_deg else rgb)
        assert d.found, (scene, d.reason)
        assert d.form_factor == "3.5" and "3.5" in d.form_factors_fitting
        assert abs(d.scale_px_per_mm / scale - 1) <= SCALE_TOL, (scene, d.scale_px_per_mm, scale)
        assert abs(angle_diff(d.angle_deg, angle + extra_deg)) <= ANGLE_TOL_DEG, (scene, d.angle_deg, angle)


def test_tilted_table_top_view_has_no_outline(tmp_path):
    """Seen at 45 degrees the outline is foreshortened: no form factor fits, so no scale is made up."""
    scene = write_hdd_scene(tmp_path / "s", 1, 0, HddConfig(table_states=("tilted",), image_size=(512, 384)))
    d = locate_drive(load_frame(scene / "top", check_depth=False).rgb)
    assert not d.found and d.scale_px_per_mm is None and "aspect ratio" in d.reason


def textured_background(rng, h: int, w: int, kind: str) -> np.ndarray:
    """Wood-like grain, value-noise cloth or a speckled mat, in a random colour."""
    base = rng.uniform(60, 200, 3)
    if kind == "wood":
        y = np.arange(h)[:, None] + 6 * np.sin(np.arange(w)[None] / 37.0)
        t = 0.5 + 0.5 * np.sin(y / 3.1 + rng.uniform(0, 6)) * np.sin(y / 17.0)
    elif kind == "cloth":
        t = cv2.resize(rng.random((h // 8, w // 8)), (w, h), interpolation=cv2.INTER_CUBIC)
    else:
        t = rng.random((h, w))
    img = base[None, None] * (0.75 + 0.5 * t[..., None]) + rng.normal(0, 4, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def draw_drive(rng, kind: str, form: str, deg: float, length_px: float, shadow: bool):
    """A plain rectangle of ``form``'s aspect ratio (light metal with some texture) on a textured background;
    returns the image, the true px per mm."""
    h, w = 600, 800
    img = textured_background(rng, h, w, kind)
    L, W = FORM_FACTORS_MM[form]
    rect = ((w / 2 + rng.uniform(-40, 40), h / 2 + rng.uniform(-30, 30)), (length_px, length_px * W / L), deg)
    pts = cv2.boxPoints(rect)
    if shadow:  # a darker copy of the background, offset to the lower right
        sh = np.zeros((h, w), np.uint8)
        cv2.fillPoly(sh, [np.round(pts + [12, 10]).astype(np.int32)], 255)
        img[sh > 0] = (img[sh > 0] * 0.55).astype(np.uint8)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(pts * 8).astype(np.int32)], 255, lineType=cv2.LINE_AA, shift=3)
    metal = np.clip(rng.uniform(170, 225) + rng.normal(0, 6, (h, w, 1)), 0, 255) * np.ones(3)
    a = (mask.astype(np.float32) / 255)[..., None]
    return (img * (1 - a) + metal * a).astype(np.uint8), length_px / L


@pytest.mark.parametrize("kind", ["wood", "cloth", "mat"])
@pytest.mark.parametrize("form", ["3.5", "2.5"])
def test_synthetic_rectangles_on_textured_backgrounds(kind, form):
    rng = np.random.default_rng(0)
    for deg in (0.0, 4.0, -9.0, 17.0):
        for shadow in (False, True):
            img, scale = draw_drive(rng, kind, form, deg, rng.uniform(300, 520), shadow)
            d = locate_drive(img, LocalizeConfig(form_factor=form))
            assert d.found, (kind, form, deg, shadow, d.reason)
            assert abs(d.scale_px_per_mm / scale - 1) <= SCALE_TOL, (kind, form, deg, shadow, d.scale_px_per_mm)
            assert abs(angle_diff(d.angle_deg, deg)) <= ANGLE_TOL_DEG, (kind, form, deg, shadow, d.angle_deg)


def test_auto_form_factor_prefers_3_5_and_reports_both():
    """The two form factors' aspect ratios differ by 1 %: under auto both fit and 3.5" is taken."""
    img, scale = draw_drive(np.random.default_rng(1), "cloth", "3.5", 3.0, 450, False)
    d = locate_drive(img)
    assert d.found and d.form_factor == "3.5" and set(d.form_factors_fitting) == {"3.5", "2.5"}
    assert abs(d.scale_px_per_mm / scale - 1) <= SCALE_TOL
    j = d.to_json()
    assert j["found"] and len(j["corners_px"]) == 4 and j["scale_px_per_mm"] == round(d.scale_px_per_mm, 5)


def _not_drives():
    rng = np.random.default_rng(2)
    bg = textured_background(rng, 480, 640, "cloth")
    disc = bg.copy()
    cv2.circle(disc, (320, 240), 150, (220, 220, 220), -1)
    square = bg.copy()
    cv2.rectangle(square, (170, 90), (470, 390), (220, 220, 220), -1)
    cut = bg.copy()
    cv2.rectangle(cut, (-60, 100), (400, 420), (220, 220, 220), -1)  # runs off the left edge
    tiny = bg.copy()
    cv2.rectangle(tiny, (300, 230), (330, 250), (220, 220, 220), -1)
    return {"noise": rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), "uniform": np.full((480, 640, 3), 128,
            np.uint8), "background": bg, "disc": disc, "square": square, "cut_by_border": cut, "tiny": tiny,
            "one_pixel": np.zeros((1, 1, 3), np.uint8)}


@pytest.mark.parametrize("name", list(_not_drives()))
def test_no_drive_gives_no_scale(name):
    d = locate_drive(_not_drives()[name])
    assert not d.found and d.scale_px_per_mm is None and d.form_factor is None and d.reason
    assert d.to_json()["scale_px_per_mm"] is None


def test_bad_arguments():
    with pytest.raises(InputError, match="uint8"):
        locate_drive(np.zeros((50, 50), np.uint8))
    with pytest.raises(UsageError, match="form factor"):
        LocalizeConfig(form_factor="5.25")
