"""Open-set matching and grouping: exact synthetic cases and a zero-shot run on simulated caps."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.cells.tuberack import localize_rack
from cellsight.cells.tuberack.caps import extract_caps
from cellsight.cells.tuberack.features import NAMES, cap_features
from cellsight.core.errors import UsageError
from cellsight.core.frame import load_frame
from cellsight.core.rack import RackModel
from cellsight.recognize.openset import OpenSetConfig, assign, group_unknowns, match_known
from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan


def test_match_within_the_calibrated_distance_only():
    P = np.array([[0.0, 0.0], [10.0, 0.0]])
    F = np.array([[0.5, 0.5], [9.0, 1.0], [5.0, 5.0], [30.0, 0.0]])
    j, d = match_known(F, P, np.array([0.1, 2.0]), OpenSetConfig(threshold=2.0, spread_factor=3.0))
    assert j.tolist() == [0, 1, -1, -1]
    assert np.allclose(d[:2], [np.hypot(0.5, 0.5), np.hypot(1.0, 1.0)])
    j, _ = match_known(F, np.zeros((0, 2)), np.zeros(0))
    assert (j == -1).all()
    with pytest.raises(UsageError):
        match_known(F, np.zeros((1, 3)), np.zeros(1))


def test_assign_by_tubes_or_by_groups():
    """A look-alike cluster 8 units from a known prototype, its tubes scattered by 2: matched tube by tube, some
    fall inside the limit of 7; matched by their group's mean, none does. The known type's own tubes match both
    ways, and the unknown tubes form one new group."""
    P, spread = np.zeros((1, 2)), np.array([0.5])
    own = np.array([[0.5, 0.3], [-0.4, 0.6], [0.2, -0.7]])
    new = np.array([[8.0, 0.0]]) + np.array([[-2.0, 0.0], [2.0, 0.0], [0.0, 1.5], [-1.5, -1.0], [1.5, -0.5]])
    F = np.concatenate([own, new])
    cfg = OpenSetConfig(threshold=7.0, spread_factor=2.5, group_threshold=7.0, rivals=False)
    j, g = assign(F, P, spread, cfg)
    assert (j[:3] == 0).all() and (j[3:] == 0).any()  # tube by tube: a look-alike tube is absorbed
    # With rivals (the default), the absorbed tube (at 6, 0) lies nearer the centre of the scan's new group than the
    # prototype, and joins the group; the known type's own tubes stay.
    j, g = assign(F, P, spread, OpenSetConfig(threshold=7.0, spread_factor=2.5, group_threshold=7.0))
    assert (j[:3] == 0).all() and (j[3:] == -1).all() and len(set(g[3:])) == 1 and (g[:3] == -1).all()
    j, g = assign(F, P, spread, OpenSetConfig(threshold=7.0, spread_factor=2.5, group_threshold=7.0, order="groups"))
    assert (j[:3] == 0).all() and (j[3:] == -1).all() and len(set(g[3:])) == 1 and (g[:3] == -1).all()
    with pytest.raises(UsageError):
        assign(F, P, spread, OpenSetConfig(order="sideways"))


def test_rivals_only_take_tubes_nearer_a_new_group():
    """Exact case: prototype at 0; the scan's new group {10, 12} has its centre at 11. A matched tube at 5 is nearer
    the prototype (5 < 6) and stays; one at 7 is nearer the group's centre (4 < 7) and joins it; a tube at -3 stays."""
    P, spread = np.zeros((1, 1)), np.array([0.0])
    F = np.array([[-3.0], [5.0], [7.0], [10.0], [12.0]])
    cfg = OpenSetConfig(threshold=8.0, spread_factor=1.0, group_threshold=8.0)
    j, g = assign(F, P, spread, cfg)
    assert j.tolist() == [0, 0, -1, -1, -1] and g[2] == g[3] == g[4] >= 0
    j, _ = assign(F, P, spread, OpenSetConfig(threshold=8.0, spread_factor=1.0, group_threshold=3.5))
    assert j.tolist() == [0, 0, 0, -1, -1]  # the group's centre (11) is 4 away: beyond group_threshold 3.5


@pytest.mark.parametrize("grouping", ["hdbscan", "agglomerative"])
def test_grouping_separates_clear_clusters(grouping):
    rng = np.random.default_rng(0)
    F = np.concatenate([rng.normal(c, 0.3, (5, 4)) for c in (0.0, 10.0, 20.0)])
    labels = group_unknowns(F, OpenSetConfig(grouping=grouping))
    assert len(set(labels)) == 3 and all(len(set(labels[i * 5:(i + 1) * 5])) == 1 for i in range(3))
    assert group_unknowns(F[:1]).tolist() == [0] and len(group_unknowns(F[:0])) == 0
    with pytest.raises(UsageError):
        group_unknowns(F, OpenSetConfig(grouping="kmeans"))


@pytest.fixture(scope="module")
def cap_sets(tmp_path_factory):
    """Features of every tube seen in local views, for two scans sharing tube types (same seed: same catalogue draw
    in different racks is not guaranteed, so scans are made from an explicit type list)."""
    root = tmp_path_factory.mktemp("openset")
    names = ("serum_red_13x100", "serum_red_16x100", "heparin_green_13x75", "lithium_green_13x75")  # look-alikes
    cfg = TubeRackConfig(tubes=(12, 12), types=(4, 4), type_names=names)
    rack = RackModel.standard()
    out = []
    for i in range(2):
        scan = write_tuberack_scan(root / f"s{i}", 5050, i, cfg, local_views=True)  # not the scans SCALE came from
        gt = json.loads((scan / "gt.json").read_text())
        g = load_frame(scan / "global")
        T_wr = g.T_world_camera @ localize_rack(g, rack).T_camera_rack
        F, T = [], []
        for view in sorted((scan / "local").iterdir()):
            r, c = map(int, view.name[1:].split("_c"))
            f = load_frame(view)
            caps = extract_caps(f, rack, T_wr, [(r, c)])
            if caps:
                F.append(cap_features(f.rgb, caps)[0])
                T.append(gt["types"][r][c])
        out.append((np.array(F), T))
    return out


def test_zero_shot_types_on_look_alike_caps(cap_sets):
    (F0, T0), (F1, T1) = cap_sets
    assert F0.shape[1] == len(NAMES) and len(F0) >= 10
    labels = group_unknowns(F0)
    # Each new group is pure: one true type per group (a type may not be split either).
    groups = {k: {t for t, lab in zip(T0, labels) if lab == k} for k in set(labels)}
    assert all(len(v) == 1 for v in groups.values()), groups  # look-alikes are never merged
    # Measured on these held-out scans: one type split in two (the safer error: `cellsight types merge` undoes it).
    assert len(set(T0)) <= len(groups) <= len(set(T0)) + 1
    protos = np.array([F0[labels == k].mean(0) for k in sorted(groups)])
    spreads = np.array([np.sqrt(np.mean(np.sum((F0[labels == k] - protos[i]) ** 2, 1)))
                        for i, k in enumerate(sorted(groups))])
    name = {i: next(iter(groups[k])) for i, k in enumerate(sorted(groups))}
    j, _ = match_known(F1, protos, spreads)
    acc = np.mean([name.get(int(jj)) == t for jj, t in zip(j, T1)])  # a split type still matches one of its parts
    # Only look-alike pairs are in these racks (the hardest case): the greens differ by ~12 degrees of hue, the reds
    # by 2.6 mm of diameter. #5's target is 99 % (BENCHMARKS.md has the measured rate).
    assert acc >= 0.9, (acc, list(zip(j, T1)))


def test_a_look_alike_of_a_known_type_is_new(cap_sets):
    (F0, T0), (F1, T1) = cap_sets
    F, T = np.concatenate([F0, F1]), np.array(T0 + T1)
    for known, new in (("heparin_green_13x75", "lithium_green_13x75"), ("serum_red_13x100", "serum_red_16x100")):
        K = F[T == known]
        proto = K.mean(0, keepdims=True)
        spread = np.array([np.sqrt(np.mean(np.sum((K - proto) ** 2, 1)))])
        j_known, _ = match_known(K, proto, spread)
        j_new, _ = match_known(F[T == new], proto, spread)
        assert (j_known == 0).mean() >= 0.9 and (j_new == -1).all(), (known, j_known, j_new)


def test_view_gains_bring_each_view_to_the_scans_mean_plate():
    from cellsight.cells.tuberack.features import view_gains

    plates = {"a": np.array([0.2, 0.4, 0.8]), "b": np.array([0.8, 0.4, 0.2]), "c": None}
    g = view_gains(plates, strength=1.0)
    mean = np.sqrt(np.array([0.2, 0.4, 0.8]) * np.array([0.8, 0.4, 0.2]))
    np.testing.assert_allclose(g["a"] * [0.2, 0.4, 0.8], mean, rtol=1e-6)
    np.testing.assert_allclose(g["b"] * [0.8, 0.4, 0.2], mean, rtol=1e-6)
    assert g["c"] is None
    half = view_gains(plates)  # the default: half of the correction (the plate's colour itself varies by view)
    np.testing.assert_allclose(half["a"], np.sqrt(g["a"]), rtol=1e-6)
    np.testing.assert_allclose(half["a"] * half["b"], [1.0, 1.0, 1.0], rtol=1e-6)
    assert view_gains({"a": np.ones(3)}) == {"a": None}  # one view: nothing to compare with


def test_hue_ignores_intensity_and_white_highlights():
    from cellsight.cells.tuberack.features import colour_stats

    green = np.array([[0.02, 0.26, 0.065]] * 30, np.float32)
    a = colour_stats(green)
    b = colour_stats(0.3 * green)  # a dimmer lamp
    c = colour_stats(green + 0.05)  # a white highlight added to every channel
    np.testing.assert_allclose(a[:2] / np.linalg.norm(a[:2]), b[:2] / np.linalg.norm(b[:2]), atol=1e-4)
    np.testing.assert_allclose(a[:2] / np.linalg.norm(a[:2]), c[:2] / np.linalg.norm(c[:2]), atol=1e-4)
    np.testing.assert_allclose(a[:3], b[:3], atol=1e-4)  # hue and chroma unchanged; only lightness moves
    grey = colour_stats(np.array([[0.5, 0.52, 0.5]] * 30, np.float32))
    assert np.allclose(grey[:2], 0.0)  # a near-grey cap's hue weighs nothing


def test_clipped_fraction_counts_pixels_with_any_channel_at_the_limit():
    from cellsight.cells.tuberack.features import CLIPPED, clipped_fraction

    rgb = np.full((4, 4, 3), 120, np.uint8)
    rgb[0, :2] = (CLIPPED, CLIPPED, 40)  # a yellow's lit centre: red and green clipped
    mask = np.zeros((4, 4), bool)
    mask[:2] = True
    assert clipped_fraction(rgb, mask) == 0.25
    assert clipped_fraction(rgb, np.zeros((4, 4), bool)) == 0.0


def _vectors(rgb: np.ndarray, geo=(15.2, 30.0, 2.4)) -> np.ndarray:
    from cellsight.cells.tuberack.features import SCALE, colour_stats

    return np.array([np.concatenate([colour_stats(r[:1].astype(np.float32)), colour_stats(r[1:].astype(np.float32)),
                                     geo]) / SCALE for r in rgb], np.float32)


def test_feature_colours_invert_colour_stats_and_gains_act_on_the_colour():
    from cellsight.cells.tuberack.features import feature_colours, with_gain

    rng = np.random.default_rng(0)
    rgb = rng.uniform(0.02, 0.8, (6, 2, 3))
    rgb[:, :, 1] = 0.9  # every region saturated enough (chroma > GREY_CHROMA) for its hue to survive
    F = _vectors(rgb)
    np.testing.assert_allclose(feature_colours(F), rgb, rtol=1e-4)
    gain = np.array([1.4, 1.0, 0.7])
    np.testing.assert_allclose(with_gain(F, gain), _vectors(rgb * gain), atol=2e-3)
    np.testing.assert_array_equal(with_gain(F, gain)[:, 8:], F[:, 8:])  # the geometry does not change


def test_log_chromaticity_of_a_gain_is_a_shift(monkeypatch):
    from cellsight.cells.tuberack import features
    from cellsight.cells.tuberack.features import CHANNEL_FLOOR, log_chromaticity

    px = np.array([0.02, 0.26, 0.065])
    lr, lg, lb = np.log(px + CHANNEL_FLOOR)
    np.testing.assert_allclose(log_chromaticity(px), [lr - lg, lb - lg, (lr + lg + lb) / 3])
    monkeypatch.setattr(features, "CHANNEL_FLOOR", 0.0)
    g = np.log([1.3, 0.9, 0.6])
    np.testing.assert_allclose(log_chromaticity(px * np.exp(g)) - log_chromaticity(px),
                               [g[0] - g[1], g[2] - g[1], g.mean()], atol=1e-12)


def test_register_features_removes_a_scans_cast():
    from cellsight.cells.tuberack.features import register_features
    from cellsight.recognize.register import RegisterConfig

    on = RegisterConfig(enabled=True)

    rng = np.random.default_rng(3)
    # red, green, yellow
    types = np.array([[[0.55, 0.015, 0.02]] * 2, [[0.02, 0.26, 0.065]] * 2, [[0.8, 0.67, 0.06]] * 2])
    geo = [(15.6, 55.0, 0.2), (15.2, 31.0, 2.4), (18.0, 30.0, 0.2)]
    P = np.concatenate([_vectors(types[i:i + 1], geo[i]) for i in range(3)])
    pick = rng.integers(0, 3, 20)
    cast = np.array([1.5, 1.0, 0.55]) * 0.8  # a warm lamp, a darker exposure
    scan = np.concatenate([_vectors(types[i:i + 1] * cast, geo[i]) for i in pick])
    off = np.linalg.norm(scan - P[pick], axis=1)
    assert (off[pick != 0] > 13).all()  # unregistered, no green or yellow tube would match (the red moves least)
    # Registered, every tube lies well within the match limit (13) of its type; not exactly on it, as the channel
    # floor makes a red's dark channels respond less than a pure gain.
    assert np.linalg.norm(register_features(scan, P, on) - P[pick], axis=1).max() < 5
    one = scan[pick == 0]  # one type alone cannot pin a cast: unchanged
    np.testing.assert_array_equal(register_features(one, P, on), one)
    np.testing.assert_array_equal(register_features(scan, P[:0], on), scan)  # an empty library
    np.testing.assert_array_equal(register_features(scan, P), scan)  # off by default


def test_register_features_leaves_a_small_cast_alone():
    """A cast whose colour part lies below ``min_chroma_cast`` (what default light gives: exposure, a little
    white-balance noise) leaves the scan's features exactly as they are; the same scan under a lamp whose colour
    moves log(R / G) by more is registered."""
    from dataclasses import replace

    from cellsight.cells.tuberack.features import register_features, scan_cast
    from cellsight.recognize.register import RegisterConfig

    cfg = RegisterConfig(enabled=True)
    types = np.array([[[0.55, 0.015, 0.02]] * 2, [[0.02, 0.26, 0.065]] * 2, [[0.8, 0.67, 0.06]] * 2])
    geo = [(15.6, 55.0, 0.2), (15.2, 31.0, 2.4), (18.0, 30.0, 0.2)]
    P = np.concatenate([_vectors(types[i:i + 1], geo[i]) for i in range(3)])
    pick = np.array([0, 1, 2, 1, 2, 0, 1, 1, 2, 0, 2, 1])
    # Exposure 0.7 and a 10 % red gain: |log(R / G)| = 0.095 < 0.2, so not registered, though the cast is large
    # in lightness (log 0.7 = -0.36).
    small = np.array([1.1, 1.0, 1.0]) * 0.7
    scan = np.concatenate([_vectors(types[i:i + 1] * small, geo[i]) for i in pick])
    assert np.linalg.norm(scan - P[pick], axis=1).max() > 1  # the scan does lie off its types
    np.testing.assert_array_equal(register_features(scan, P, cfg), scan)
    np.testing.assert_array_equal(scan_cast(scan, P, cfg), 0.0)
    # The estimate itself sees the cast: ungated, it corrects the exposure (log 0.7) and the red.
    c = scan_cast(scan, P, replace(cfg, min_chroma_cast=0.0))
    assert abs(c[0] + np.log(1.1)) < 0.05 and abs(c[1]) < 0.05 and abs(c[2] + np.log(0.7) + np.log(1.1) / 3) < 0.05
    # A 3300 K-like lamp: R / G x 1.5, B / G x 0.6 (|cast| ~ 0.66): registered onto the types.
    warm = np.array([1.5, 1.0, 0.6]) * 0.7
    scan = np.concatenate([_vectors(types[i:i + 1] * warm, geo[i]) for i in pick])
    assert (np.linalg.norm(scan - P[pick], axis=1)[pick != 0] > 13).all()  # no green or yellow would match
    assert np.hypot(*scan_cast(scan, P, cfg)[:2]) > 0.5
    assert np.linalg.norm(register_features(scan, P, cfg) - P[pick], axis=1).max() < 5


def test_register_scan_applies_a_cast_only_when_it_matches_more_tubes():
    """``register_scan``: a large cast that brings the scan's tubes onto their types is removed, and the correction
    returned; the same cast is left in place (features unchanged, zeros returned) when it would not match enough
    more tubes (here: a required gain of more than the whole scan)."""
    from dataclasses import replace

    from cellsight.cells.tuberack.features import register_features, register_scan, scan_cast
    from cellsight.recognize.register import RegisterConfig

    cfg = RegisterConfig(enabled=True)
    types = np.array([[[0.55, 0.015, 0.02]] * 2, [[0.02, 0.26, 0.065]] * 2, [[0.8, 0.67, 0.06]] * 2])
    geo = [(15.6, 55.0, 0.2), (15.2, 31.0, 2.4), (18.0, 30.0, 0.2)]
    P = np.concatenate([_vectors(types[i:i + 1], geo[i]) for i in range(3)])
    spreads = np.zeros(3)
    pick = np.array([0, 1, 2, 1, 2, 0, 1, 1, 2, 0, 2, 1])
    scan = np.concatenate([_vectors(types[i:i + 1] * np.array([1.5, 1.0, 0.6]) * 0.7, geo[i]) for i in pick])
    Fr, c = register_scan(scan, P, spreads, cfg)
    np.testing.assert_array_equal(c, scan_cast(scan, P, cfg))
    np.testing.assert_array_equal(Fr, register_features(scan, P, cfg, c))
    assert np.linalg.norm(Fr - P[pick], axis=1).max() < 5
    F0, c0 = register_scan(scan, P, spreads, replace(cfg, min_matched_gain=1.01))
    np.testing.assert_array_equal(F0, scan)
    np.testing.assert_array_equal(c0, 0.0)
    F1, c1 = register_scan(P[pick], P, spreads, cfg)  # no cast at all: unchanged
    np.testing.assert_array_equal(F1, P[pick])
    np.testing.assert_array_equal(c1, 0.0)
    F2, c2 = register_scan(scan, P[:0], spreads[:0], cfg)  # an empty library
    np.testing.assert_array_equal(F2, scan)
    np.testing.assert_array_equal(c2, 0.0)
    F3, c3 = register_scan(scan, P, spreads)  # off by default
    np.testing.assert_array_equal(F3, scan)
    np.testing.assert_array_equal(c3, 0.0)
