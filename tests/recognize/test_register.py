"""A scan's colour cast against the library: recovered on synthetic scans, refused where one type cannot pin it."""

from __future__ import annotations

import numpy as np

from cellsight.cells.tuberack.features import CAST_BASIS
from cellsight.recognize.register import RegisterConfig, estimate_cast

ON = RegisterConfig(enabled=True)  # off by default (see RegisterConfig)
D = CAST_BASIS.shape[1]  # the cap features' registration space: 2 x (log R/G, log B/G, log lightness) + geometry


def _protos(rng):
    P = rng.normal(0, 30, (4, D))
    P[:, 6:] = [[0, 0, 0], [0, 0, 30], [20, 20, 0], [20, 0, 30]]  # geometry: two sizes, raised or flat
    return P


def test_recovers_the_cast_of_a_scan():
    rng = np.random.default_rng(0)
    P = _protos(rng)
    cast = np.array([0.3, -0.25, 0.4])  # log R/G, log B/G, log lightness: a warm, brighter scan
    types = rng.integers(0, 4, 30)
    F = P[types] + rng.normal(0, 0.2, (30, D)) + cast @ CAST_BASIS  # noise: 0.2 within-scan sigma
    c = estimate_cast(F, P, CAST_BASIS, ON)
    np.testing.assert_allclose(c, -cast, atol=0.02)  # the correction: minus the cast
    R = F + c @ CAST_BASIS
    assert (np.linalg.norm(R - P[types], axis=1) < 5).all()
    np.testing.assert_allclose(estimate_cast(P[types], P, CAST_BASIS, ON), 0, atol=1e-9)


def test_a_look_alike_majority_does_not_pull_the_cast():
    rng = np.random.default_rng(1)
    P = _protos(rng)[:2]  # the library: two known types
    twin = P[0] + 20 * CAST_BASIS[0] / np.linalg.norm(CAST_BASIS[0])  # a look-alike of type 0: another hue
    X = np.concatenate([np.repeat(P[:1], 3, 0), np.repeat(P[1:2], 4, 0), np.repeat(twin[None], 8, 0)])
    F = X + rng.normal(0, 1, X.shape)
    np.testing.assert_allclose(estimate_cast(F, P, CAST_BASIS, ON), 0, atol=0.02)


def test_no_cast_without_two_types_to_pin_it():
    rng = np.random.default_rng(2)
    P = _protos(rng)
    F = P[[0] * 6] + rng.normal(0, 1, (6, D)) + np.array([0.4, 0.1, 0.0]) @ CAST_BASIS
    assert not estimate_cast(F, P, CAST_BASIS, ON).any()  # one type's tubes could be moved onto any prototype
    assert not estimate_cast(F, P[:1], CAST_BASIS, ON).any()  # a one-type library
    assert not estimate_cast(np.zeros((0, D)), P, CAST_BASIS, ON).any()  # the empty scan
    assert not estimate_cast(F, P, CAST_BASIS).any()  # the default: off
