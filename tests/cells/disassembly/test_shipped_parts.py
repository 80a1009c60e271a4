"""The shipped parts models (``cellsight/models/parts_rgb`` and ``parts_rgbxyz``) on held-out simulated drives: what
``disassembly analyze`` runs by default must still segment the 12 part classes (no torch needed: ONNX Runtime
only)."""

from __future__ import annotations

from cellsight.bench.disassembly_parts import run as run_bench
from cellsight.cells.disassembly.parts import find_parts_models, load_parts_model


def test_shipped_rgb_model_segments_heldout_drives(tmp_path):
    folders = find_parts_models()
    assert folders, "no parts model shipped in cellsight/models"
    pm = load_parts_model(folders[0])
    assert pm.variant == "rgb"
    # One drive per stage of the benchmark's held-out brands (its first 6 drives), at the benchmark's 1024 x 768.
    s = run_bench(tmp_path / "bench", folders[0], "rgb", drives=6)
    # Measured on these 6 drives (23 parts): mask AP 68.9 (all 60 drives: 69.5); a broken model scores near 0.
    assert s["mask_ap"] >= 55.0, s["mask_ap"]
    assert s["per_class"]["base"]["ap50"] >= 80.0


def test_shipped_rgbxyz_model_segments_heldout_drives(tmp_path):
    folders = [f for f in find_parts_models() if f.name == "parts_rgbxyz"]
    assert folders, "no rgbxyz parts model shipped in cellsight/models"
    assert load_parts_model(folders[0]).variant == "rgbxyz"
    s = run_bench(tmp_path / "bench", folders[0], "rgbxyz", drives=6)  # the 45-degree RGB-D frames
    # Measured on these 6 drives: mask AP 86.1 (all 60 drives: 74.4); a broken model scores near 0.
    assert s["mask_ap"] >= 70.0, s["mask_ap"]
    assert s["per_class"]["base"]["ap50"] >= 80.0
