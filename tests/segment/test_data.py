"""segment/data.py: XYZ maps, labelled frame loading, frame discovery and the augmented dataset."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cellsight.core.camera import CameraIntrinsics
from cellsight.core.classes import HDD_PART_CLASSES, HDD_PART_NAMES, PALLET, PRESETS
from cellsight.core.errors import InputError
from cellsight.core.geometry import xyz_map
from cellsight.io.labelled import find_frames, load_sample
from cellsight.segment.data import DEPTH_NOISE_M, XYZ_SCALE_M, InstanceDataset, jitter_colour, normalise_xyz
from cellsight.sim.scenes.pallet import PalletConfig, write_pallet_scene

CAM = {"width": 32, "height": 24, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "depth_scale": 0.001}


def write_labelled(path: Path, instances: np.ndarray, classes: np.ndarray, depth_mm: np.ndarray | None = None,
                   seed: int = 0) -> Path:
    """A labelled frame folder written by hand: random RGB, depth in mm (0 = invalid), uint16 label images."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    (path / "camera.json").write_text(json.dumps(CAM))
    h, w = instances.shape
    cv2.imwrite(str(path / "rgb.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    if depth_mm is None:
        depth_mm = rng.integers(800, 1200, (h, w)).astype(np.uint16)
    cv2.imwrite(str(path / "depth.png"), depth_mm.astype(np.uint16))
    cv2.imwrite(str(path / "instances.png"), instances.astype(np.uint16))
    cv2.imwrite(str(path / "classes.png"), classes.astype(np.uint16))
    return path


def toy_labels() -> tuple[np.ndarray, np.ndarray]:
    """Instance 3: 6x5 block of class 3 with 4 class-1 pixels (majority 3); instance 4: class 3, 6 px (small);
    instance 5: 4x4 of class 2 (not a target); instance 7: 3x10 class 3."""
    inst = np.zeros((24, 32), np.uint16)
    cls = np.zeros((24, 32), np.uint16)
    inst[2:7, 3:9], cls[2:7, 3:9] = 3, 3
    cls[2, 3:7] = 1
    inst[10, 0:6], cls[10, 0:6] = 4, 3
    inst[15:19, 20:24], cls[15:19, 20:24] = 5, 2
    inst[20:23, 12:22], cls[20:23, 12:22] = 7, 3
    return inst, cls


@pytest.fixture(scope="module")
def pallet_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("seg_pallets")
    cfg = PalletConfig(layers=(2, 2), top_remaining=(5, 5), image_scale=0.25)
    write_pallet_scene(root / "pallet_00000", 7400, 0, cfg)
    return root


def test_xyz_map_zero_for_invalid_and_matches_backprojection():
    K = CameraIntrinsics(width=4, height=3, fx=2.0, fy=2.0, cx=1.5, cy=1.0)
    depth = np.full((3, 4), 2.0, np.float32)
    depth[0, 0], depth[1, 1] = np.nan, 0.0
    xyz = xyz_map(depth, K)
    assert xyz.shape == (3, 4, 3) and xyz.dtype == np.float32
    assert np.all(xyz[0, 0] == 0) and np.all(xyz[1, 1] == 0)
    np.testing.assert_allclose(xyz[2, 3], [(3 - 1.5) * 2 / 2, (2 - 1.0) * 2 / 2, 2.0])
    assert int((xyz[..., 2] > 0).sum()) == 10


def test_normalise_xyz_centres_on_median_and_scales():
    xyz = np.zeros((2, 3, 3), np.float32)
    xyz[0, :, 2] = [1.0, 1.1, 1.2]
    xyz[1, 0] = [0.1, 0.2, 1.3]
    n = normalise_xyz(xyz)
    valid = xyz[..., 2] > 0
    med = np.median(xyz[valid], axis=0)
    np.testing.assert_allclose(n[valid], (xyz[valid] - med) / XYZ_SCALE_M, atol=1e-6)
    assert np.all(n[~valid] == 0)
    assert np.all(normalise_xyz(np.zeros((2, 2, 3), np.float32)) == 0)  # all invalid


def test_load_sample_majority_class_min_pixels_and_class_map(tmp_path):
    inst, cls = toy_labels()
    f = write_labelled(tmp_path / "f", inst, cls)
    s = load_sample(f, {3: 0, 2: 1}, min_pixels=10)
    assert s.instance_ids.tolist() == [3, 5, 7]  # 4 is too small
    assert s.class_ids.tolist() == [0, 1, 0]
    assert s.masks.shape == (3, 24, 32) and s.masks.dtype == bool
    np.testing.assert_array_equal(s.masks[0], inst == 3)
    np.testing.assert_array_equal(s.boxes_xyxy[0], [3, 2, 9, 7])
    np.testing.assert_array_equal(s.boxes_xyxy[2], [12, 20, 22, 23])
    assert s.rgb.shape == (24, 32, 3) and s.rgb.dtype == np.uint8 and s.xyz.dtype == np.float32
    assert s.source == f and s.valid.all()
    only_3 = load_sample(f, PALLET.class_map, min_pixels=1)
    assert only_3.instance_ids.tolist() == [3, 4, 7] and only_3.class_ids.tolist() == [0, 0, 0]


def test_load_sample_empty_and_invalid_depth(tmp_path):
    inst = np.zeros((24, 32), np.uint16)
    depth = np.full((24, 32), 1000, np.uint16)
    depth[:, :5] = 0
    s = load_sample(write_labelled(tmp_path / "e", inst, inst, depth), {3: 0})
    assert len(s) == 0 and s.masks.shape == (0, 24, 32) and s.boxes_xyxy.shape == (0, 4)
    assert not s.valid[:, :5].any() and s.valid[:, 5:].all() and np.all(s.xyz[:, :5] == 0)


def test_load_sample_without_depth(tmp_path):
    inst, cls = toy_labels()
    f = write_labelled(tmp_path / "rgb_only", inst, cls)
    (f / "depth.png").unlink()
    s = load_sample(f, {3: 0}, min_pixels=10)
    assert s.instance_ids.tolist() == [3, 7] and not s.valid.any() and np.all(s.xyz == 0)
    a = InstanceDataset([f], {3: 0}, size=(16, 12), augment=True, min_pixels=10).sample(0, 1)
    assert np.all(a.xyz == 0) and not a.valid.any() and len(a) == 2


def test_load_sample_bad_inputs(tmp_path):
    inst, cls = toy_labels()
    f = write_labelled(tmp_path / "bad_size", inst, cls)
    cv2.imwrite(str(f / "instances.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(InputError, match="instances.png is 10x10 but camera.json says 32x24"):
        load_sample(f, {3: 0})
    g = write_labelled(tmp_path / "no_rgb", inst, cls)
    (g / "rgb.png").unlink()
    with pytest.raises(InputError, match="need rgb.png"):
        load_sample(g, {3: 0})
    h = write_labelled(tmp_path / "rgb_classes", inst, cls)
    cv2.imwrite(str(h / "classes.png"), np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(InputError, match="single-channel"):
        load_sample(h, {3: 0})


def test_find_frames_sorted_unique_and_errors(tmp_path):
    inst, cls = toy_labels()
    for name in ("b/station1", "b/station0", "a/x/top", "c"):
        write_labelled(tmp_path / "root" / name, inst, cls)
    (tmp_path / "root" / "d").mkdir()
    (tmp_path / "root" / "d" / "camera.json").write_text("{}")  # not labelled
    found = find_frames(tmp_path / "root")
    assert [p.relative_to(tmp_path / "root").as_posix() for p in found] == ["a/x/top", "b/station0", "b/station1", "c"]
    assert find_frames([tmp_path / "root" / "b", str(tmp_path / "root")]) == found  # overlapping roots
    assert find_frames(tmp_path / "root" / "c") == [tmp_path / "root" / "c"]  # a frame folder itself
    assert find_frames(tmp_path / "root" / "d") == []
    with pytest.raises(InputError, match="no such folder"):
        find_frames(tmp_path / "nope")
    with pytest.raises(InputError, match="expected a folder"):
        find_frames(tmp_path / "root" / "c" / "rgb.png")


def test_presets():
    assert PALLET.class_map == {3: 0} and PALLET.names == ("camshaft",)
    assert HDD_PART_CLASSES == {i: i - 1 for i in range(1, 13)}
    assert HDD_PART_NAMES[0] == "base" and HDD_PART_NAMES[11] == "air_filter" and len(HDD_PART_NAMES) == 12
    assert set(PRESETS) == {"pallet", "hdd-parts", "hdd"}
    assert PRESETS["hdd"].names[:12] == HDD_PART_NAMES and PRESETS["hdd"].names[12] == "screw"


def test_jitter_identity_and_range():
    rgb = np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    np.testing.assert_array_equal(jitter_colour(rgb, 1.0, 1.0, 1.0).astype(int), rgb.astype(int))
    grey = np.full((4, 4, 3), 100, np.uint8)
    assert np.all(jitter_colour(grey, 1.15, 1.0, 0.85) == 115)


def test_pallet_frames_load(pallet_root):
    frames = find_frames(pallet_root)
    assert [f.name for f in frames] == ["station0", "station1"]
    for f in frames:
        s = load_sample(f, PALLET.class_map, min_pixels=20)
        cls = cv2.imread(str(f / "classes.png"), cv2.IMREAD_UNCHANGED)
        assert len(s) >= 5 and np.all(s.class_ids == 0)
        assert s.masks.sum(axis=0).max() == 1  # disjoint
        assert np.all(s.masks.reshape(len(s), -1).sum(axis=1) >= 20)
        assert np.mean(cls[s.masks.any(axis=0)] == 3) > 0.99
        assert np.all(s.instance_ids >= 3)


def test_dataset_resize_determinism_and_flip(pallet_root):
    frames = find_frames(pallet_root)
    plain = InstanceDataset(frames, PALLET.class_map, size=(80, 60), normalise=False)
    aug = InstanceDataset(frames, PALLET.class_map, size=(80, 60), augment=True, seed=3, normalise=False,
                          cache=True)
    assert len(aug) == 2
    p = plain.sample(0)
    assert p.rgb.shape == (60, 80, 3) and p.xyz.shape == (60, 80, 3) and p.masks.shape[1:] == (60, 80)
    assert p.valid.shape == (60, 80) and len(p.boxes_xyxy) == len(p.class_ids) == len(p)
    a1, a2 = aug.sample(0, epoch=1), aug.sample(0, epoch=1)
    for k in ("rgb", "xyz", "masks", "class_ids", "boxes_xyxy"):
        np.testing.assert_array_equal(getattr(a1, k), getattr(a2, k))
    flips = []
    for epoch in range(8):
        a = aug.sample(0, epoch)
        flipped = bool(np.array_equal(a.masks, p.masks[:, :, ::-1]))
        assert flipped or np.array_equal(a.masks, p.masks)
        flips.append(flipped)
        ref = p.xyz[:, ::-1] if flipped else p.xyz
        valid = ref[..., 2] > 0
        sign = -1.0 if flipped else 1.0
        np.testing.assert_array_equal(a.xyz[..., 0], sign * ref[..., 0])  # X mirrored, not recomputed
        np.testing.assert_array_equal(a.xyz[..., 1], ref[..., 1])
        dz = a.xyz[..., 2][valid] - ref[..., 2][valid]
        assert abs(dz.std() - DEPTH_NOISE_M) < 0.002 and np.all(a.xyz[..., 2][~valid] == 0)
        w = a.boxes_xyxy[:, 2] - a.boxes_xyxy[:, 0]
        np.testing.assert_allclose(w, p.boxes_xyxy[:, 2] - p.boxes_xyxy[:, 0])
        ref_rgb = p.rgb[:, ::-1] if flipped else p.rgb
        assert np.abs(a.rgb.astype(float).mean() - ref_rgb.astype(float).mean()) < 0.35 * ref_rgb.mean()
    assert any(flips) and not all(flips)
    assert not np.array_equal(aug.sample(0, 0).rgb, aug.sample(0, 1).rgb)


def test_dataset_normalised_native_size_and_bad_args(pallet_root):
    frames = find_frames(pallet_root)
    ds = InstanceDataset(frames, PALLET.class_map)
    s = ds[1]
    assert s.size == (320, 240)
    med = np.median(s.xyz[s.valid], axis=0)
    np.testing.assert_allclose(med, 0, atol=1e-3)
    assert np.all(s.xyz[~s.valid] == 0)
    with pytest.raises(IndexError):
        ds.sample(2)
    with pytest.raises(InputError, match="size"):
        InstanceDataset(frames, PALLET.class_map, size=(0, 10))
