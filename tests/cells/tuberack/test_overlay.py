"""The occupancy overlay: image format, the fitted outline where the pose puts it, and results without a rack."""

from __future__ import annotations

import cv2
import numpy as np

from cellsight.cells.tuberack import draw_occupancy, estimate_occupancy
from cellsight.core.frame import RGBDFrame
from cellsight.core.geometry import project_points, transform_points

OUTLINE_BGR = (255, 200, 0)


def plain(frame: RGBDFrame) -> np.ndarray:
    return cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)


def test_overlay_format_and_outline(d405_scans, rack):
    scan = d405_scans[0]
    rgb_before = scan.frame.rgb.copy()
    res = scan.geometric
    img = draw_occupancy(scan.frame, rack, res)
    h, w = scan.frame.shape
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    assert np.array_equal(scan.frame.rgb, rgb_before)  # the frame is not drawn on
    base = plain(scan.frame)
    changed = np.any(img != base, axis=2)
    assert changed.sum() > 1000
    # The outline (top-plate rectangle, drawn through the fitted pose) is where the pose projects it.
    sx, sy, top = rack.size_mm[0] / 2000, rack.size_mm[1] / 2000, rack.top_height_mm / 1000
    corners = np.array([[-sx, -sy, top], [sx, -sy, top], [sx, sy, top], [-sx, sy, top]])
    uv, _ = project_points(transform_points(res.pose.T_camera_rack, corners), scan.frame.intrinsics)
    is_outline = np.all(img == OUTLINE_BGR, axis=2)
    for k in range(4):
        a, b = uv[k], uv[(k + 1) % 4]
        for t in (0.25, 0.5, 0.75):
            u, v = np.round(a + t * (b - a)).astype(int)
            assert 0 <= u < w and 0 <= v < h
            assert is_outline[v - 1:v + 2, u - 1:u + 2].any(), (k, t, (u, v))
    # Far from the drawing (image corner below the label, outside the rack) the frame is untouched.
    inside = cv2.pointPolygonTest(uv.astype(np.float32), (float(w - 3), float(h - 3)), False) < 0
    assert inside and not changed[h - 6:, w - 6:].any()


def test_overlay_marks_slots_and_caps(d405_scans, rack):
    scan = d405_scans[0]
    img = draw_occupancy(scan.frame, rack, scan.geometric)
    assert scan.geometric.occupancy.any() and not scan.geometric.occupancy.all()
    assert np.all(img == (60, 220, 60), axis=2).sum() > 100  # occupied slots
    assert np.all(img == (0, 0, 255), axis=2).sum() > 20  # cap centres


def test_overlay_of_no_rack_and_error_results(table_only_frame, d405_scans, rack):
    res = estimate_occupancy(table_only_frame, rack, "geometric")
    assert res.status == "no_rack"
    img = draw_occupancy(table_only_frame, rack, res)
    assert img.shape == (*table_only_frame.shape, 3) and img.dtype == np.uint8
    assert np.any(img != plain(table_only_frame))  # at least the status label
    f = d405_scans[0].frame
    rgb_only = RGBDFrame(f.intrinsics, f.rgb)
    err = estimate_occupancy(rgb_only, rack, "auto")
    assert err.status == "error" and err.pose is None
    img = draw_occupancy(rgb_only, rack, err)
    assert img.shape == (*f.shape, 3) and img.dtype == np.uint8
    assert np.any(img != plain(f))


def test_overlay_on_a_depth_only_frame(d405_scans, rack):
    scan = d405_scans[1]
    f = RGBDFrame(scan.frame.intrinsics, None, scan.frame.depth_m)
    img = draw_occupancy(f, rack, scan.geometric)
    assert img.shape == (*f.shape, 3) and img.dtype == np.uint8
    assert np.all(img == OUTLINE_BGR, axis=2).sum() > 100
