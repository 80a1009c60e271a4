"""The steps of ``estimate_grasp`` on their own, against exact geometry: the horizontal axis frame, the
cross-sections, the axis fit of a synthetic cylinder, the head end and the axis line's re-parametrisation."""

from __future__ import annotations

import numpy as np
import pytest

from cellsight.cells.depalletize.grasp import (
    AxisLine,
    CrossSections,
    cross_sections,
    fit_axis,
    head_at_low_end,
    horizontal_axes,
)


def test_horizontal_axes_of_a_tilted_line_of_points():
    rng = np.random.default_rng(0)
    up = np.array([0.0, 0.0, -2.0])  # not unit: normalised
    d = np.array([0.6, 0.8, 0.3])  # along the shaft, tilted out of the horizontal plane
    P = np.outer(rng.uniform(-0.3, 0.3, 400), d) + rng.normal(scale=1e-4, size=(400, 3)) + [0.1, -0.2, 0.9]
    u, e, w = horizontal_axes(P, up)
    np.testing.assert_allclose(u, [0, 0, -1])
    assert abs(e @ u) < 1e-12 and np.linalg.norm(e) == pytest.approx(1.0)
    np.testing.assert_allclose(abs(e @ np.array([0.6, 0.8, 0.0])), 1.0, atol=1e-5)  # the horizontal direction
    np.testing.assert_allclose(w, np.cross(u, e))


def test_cross_sections_exact_slices():
    s = np.array([0.0, 0.005, 0.019, 0.021, 0.03, 0.039, 0.0395, 0.04, 0.041, 0.05, 0.06])
    t = np.array([-1.0, 1.0, 0.5, -2.0, 2.0, 0.0, 0.1, 3.0, -3.0, 0.2, 0.3])
    sec = cross_sections(s, t, 0.02)
    np.testing.assert_array_equal(sec.b_idx, [0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 3])
    np.testing.assert_array_equal(sec.tmin, [-1.0, -2.0, -3.0, 0.3])
    np.testing.assert_array_equal(sec.tmax, [1.0, 2.0, 3.0, 0.3])
    np.testing.assert_array_equal(sec.width, [2.0, 4.0, 6.0, 0.0])
    np.testing.assert_allclose(sec.smid, [0.024 / 3, 0.1295 / 4, 0.131 / 3, 0.06])
    np.testing.assert_array_equal(sec.ok, [False, False, False, False])  # fewer than 5 points each
    many = cross_sections(np.repeat(s[:3], 5), np.repeat(t[:3], 5), 0.02)
    np.testing.assert_array_equal(many.ok, [True])


def _cylinder_points(r: float, ta: float, tb: float, ha: float, hb: float, n: int = 4000, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (s, t, h) on the upper half of a cylinder of radius r around t = ta + tb s, h = ha + hb s."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, 0.4, n)
    phi = rng.uniform(-0.45 * np.pi, 0.45 * np.pi, n)  # angle from the top
    return s, ta + tb * s + r * np.sin(phi), ha + hb * s + r * np.cos(phi)


def test_fit_axis_recovers_a_cylinder_axis_exactly():
    r, ta, tb, ha, hb = 0.022, 0.013, 0.05, -0.81, 0.02
    s, t, h = _cylinder_points(r, ta, tb, ha, hb)
    fa, fb, fha, fhb, wmed = fit_axis(s, t, h, cross_sections(s, t, 0.02), r, 0.12)
    # Slice mid-points of a symmetric silhouette lie on the axis (up to the sampling of the slice edges); lowering
    # the body points through the circle of the right radius puts them on it too (up to the error across).
    assert fa == pytest.approx(ta, abs=2e-4) and fb == pytest.approx(tb, abs=1e-3)
    assert fha == pytest.approx(ha, abs=1e-5) and fhb == pytest.approx(hb, abs=1e-4)
    assert wmed == pytest.approx(2 * r * np.sin(0.45 * np.pi), abs=5e-4)


def _sections(widths: list[float]) -> CrossSections:
    w = np.array(widths)
    n = len(w)
    return CrossSections(np.arange(n), -w / 2, w / 2, np.arange(n) * 0.02, w, np.ones(n, bool))


def test_head_end_is_the_wider_end():
    body = [0.04] * 10
    assert head_at_low_end(_sections([0.06, 0.04] + body + [0.04, 0.04]), 0.04) == (True, True)
    assert head_at_low_end(_sections([0.04, 0.04] + body + [0.04, 0.06]), 0.04) == (True, False)
    assert head_at_low_end(_sections([0.04] * 14), 0.04) == (False, False)  # plain cylinder: no head
    assert head_at_low_end(_sections([0.06] + body + [0.06]), 0.04) == (False, False)  # both ends alike


def test_axis_line_top_and_flip():
    e, w, u = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0])
    a = AxisLine(e, w, u, 0.01, 0.1, -0.8, 0.05, 0.02)
    p = a.top(0.3)
    np.testing.assert_allclose(p, [0.3, 0.01 + 0.1 * 0.3, -(-0.8 + 0.05 * 0.3 + 0.02)])
    assert a.top_height(0.3) == pytest.approx(p @ u)
    f = a.flipped()
    for sv in (-0.2, 0.0, 0.3):  # the same line, walked the other way
        np.testing.assert_allclose(f.top(-sv), a.top(sv), atol=1e-15)
        assert f.top_height(-sv) == pytest.approx(a.top_height(sv))
    np.testing.assert_array_equal(f.e, -e)
