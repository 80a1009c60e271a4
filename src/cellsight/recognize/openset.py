"""Open-set assignment: match features to known type prototypes within a calibrated distance, group the rest into
new types.

Distances are Euclidean in the scaled feature space of ``features.py`` (one unit ~ one cross-scan sigma). A tube
matches the nearest known type when its distance is within ``max(threshold, spread_factor x spread)`` of that type's
prototype; otherwise it is unknown. Unknowns are grouped by average-linkage agglomerative clustering cut at
``group_threshold`` (the default: every group is a new type, a lone tube included) or by HDBSCAN (scikit-learn; the
paper's choice — its noise points become single-tube types). On four simulated scans of the two look-alike pairs
(serum red 13x100 / 16x100, heparin / lithium green), average linkage recovered the true grouping in all four
(adjusted Rand 1.0); HDBSCAN reached 0.66-1.0 (with 2-4 tubes per type its density estimate is fragile), which is
the paper's own finding that a more flexible clustering was needed.

Rivals (``OpenSetConfig.rivals``, on by default): after the tube-by-tube match, a matched tube that lies nearer the
centre of one of the scan's new groups than its prototype joins that group. A scan's own tubes share its lighting
and camera, so the colour cast that moves a whole scan against the library (what brought lithium-green caps within
heparin-green's limit) does not move them against each other. On the calibration scans (seeds 940 000 / 945 000,
the offline Table III protocol, limit 13) it took the new-type accuracy from 100 / 99.4 % to 100 / 100 %, at a cost
in matching of 0 / 0.2 points (100 / 99.96 -> 100 / 99.75 %).

``OpenSetConfig.order = "groups"`` groups a scan's tubes first and matches each group's mean instead. On the
calibration racks (the tube-types benchmark protocol with seed 940 000, one repetition) it did slightly worse than the
default "tubes": 97.6 % matching / 94.3 % new-type against 98.3 % / 95.2 % (a group can pull a stray tube of
another type along with it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellsight.core.errors import UsageError


@dataclass(frozen=True)
class OpenSetConfig:
    # Calibrated on simulated racks of seeds 940 000 and 945 000 (12 of 30 tubes each; not the benchmark's 930 000)
    # in cap-v3 units (one unit = one cross-scan sigma): a tube lies a median ~3 units from its type's mean, p95 ~7,
    # at most ~10 (a cap in a neighbour's shadow); the look-alikes' means lie ~20 (greens) and ~24 (reds) apart. In
    # the offline Table III protocol a limit of 12 / 13 / 14 gave matching 99.8 / 99.96 / 99.96 % and new-type
    # 99.7 / 99.4 / 99.1 % on 945 000 (100 % and >= 99.9 % on 940 000).
    threshold: float = 13.0
    spread_factor: float = 2.5  # a type whose own tubes spread more gets a wider limit
    grouping: str = "agglomerative"  # or "hdbscan"
    group_threshold: float = 13.0
    # "tubes": each tube is matched on its own, the unmatched ones are grouped (the paper's order). "groups": the
    # scan's tubes are grouped first and each group's mean is matched, so n tubes of a type average their noise.
    order: str = "tubes"
    # With "tubes": a matched tube that lies nearer the centre of one of this scan's new groups than its type's
    # prototype (and within ``group_threshold`` of that centre) joins the group (see ``assign``).
    rivals: bool = True


def match_known(F: np.ndarray, prototypes: np.ndarray, spreads: np.ndarray, config: OpenSetConfig = OpenSetConfig()
                ) -> tuple[np.ndarray, np.ndarray]:
    """(index of the matched prototype or -1, distance to the nearest prototype) for each row of F (N, d)."""
    F = np.asarray(F, np.float32)
    if len(prototypes) == 0 or len(F) == 0:
        return np.full(len(F), -1), np.full(len(F), np.inf)
    F = F.reshape(len(F), -1)
    P = np.asarray(prototypes, np.float32)
    if P.shape[1] != F.shape[1]:
        raise UsageError(f"features have {F.shape[1]} components but the library's prototypes {P.shape[1]}")
    D = np.linalg.norm(F[:, None, :] - P[None], axis=2)
    j = D.argmin(axis=1)
    d = D[np.arange(len(F)), j]
    limit = np.maximum(config.threshold, config.spread_factor * np.asarray(spreads, float)[j])
    return np.where(d <= limit, j, -1), d


def group_unknowns(F: np.ndarray, config: OpenSetConfig = OpenSetConfig()) -> np.ndarray:
    """Group labels 0..g-1 for the rows of F (each group = one new type)."""
    F = np.asarray(F, np.float32)
    if len(F) == 0:
        return np.zeros(0, int)
    F = F.reshape(len(F), -1)
    if len(F) == 1:
        return np.zeros(1, int)
    if config.grouping == "agglomerative":
        from sklearn.cluster import AgglomerativeClustering

        return AgglomerativeClustering(n_clusters=None, distance_threshold=config.group_threshold,
                                       linkage="average").fit_predict(F)
    if config.grouping == "hdbscan":
        from sklearn.cluster import HDBSCAN

        labels = HDBSCAN(min_cluster_size=2, min_samples=1, copy=True).fit_predict(F)
        nxt = labels.max() + 1
        for i in np.flatnonzero(labels < 0):  # noise -> a type of its own
            labels[i] = nxt
            nxt += 1
        return labels
    raise UsageError(f"unknown grouping {config.grouping!r}; choose agglomerative or hdbscan")


def _rival_groups(F: np.ndarray, P: np.ndarray, j: np.ndarray, groups: np.ndarray, config: OpenSetConfig
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Matched tubes that lie nearer a new group's centre (this scan's) than their prototype join that group.

    Tubes of one scan share its lighting and camera, so their distances to each other are free of the colour cast
    that separates a scan from the library's earlier ones: a look-alike tube that the cast brought within the
    known type's limit still lies nearer the other tubes of its own (new) type in the same scan."""
    labels = np.unique(groups[groups >= 0])
    C = np.stack([F[groups == g].mean(axis=0) for g in labels])
    matched = np.flatnonzero(j >= 0)
    d_known = np.linalg.norm(F[matched] - P[j[matched]], axis=1)
    D = np.linalg.norm(F[matched][:, None, :] - C[None], axis=2)
    k = D.argmin(axis=1)
    move = (D[np.arange(len(matched)), k] < d_known) & (D[np.arange(len(matched)), k] <= config.group_threshold)
    j, groups = j.copy(), groups.copy()
    j[matched[move]], groups[matched[move]] = -1, labels[k[move]]
    return j, groups


def assign(F: np.ndarray, prototypes: np.ndarray, spreads: np.ndarray, config: OpenSetConfig = OpenSetConfig()
           ) -> tuple[np.ndarray, np.ndarray]:
    """(index of the matched prototype or -1, new-type group or -1) for each row of F, in ``config.order``."""
    F = np.asarray(F, np.float32).reshape(len(F), -1)
    if config.order == "tubes":
        j, _ = match_known(F, prototypes, spreads, config)
        unknown = np.flatnonzero(j < 0)
        groups = np.full(len(F), -1)
        if len(unknown):
            groups[unknown] = group_unknowns(F[unknown], config)
            if config.rivals and (j >= 0).any():
                j, groups = _rival_groups(F, np.asarray(prototypes, np.float32).reshape(len(prototypes), -1), j,
                                          groups, config)
        return j, groups
    if config.order == "groups":
        labels = group_unknowns(F, config)
        j = np.full(len(F), -1)
        for g in np.unique(labels):
            sel = labels == g
            j[sel] = match_known(F[sel].mean(axis=0, keepdims=True), prototypes, spreads, config)[0][0]
        return j, np.where(j < 0, labels, -1)
    raise UsageError(f"unknown order {config.order!r}; choose tubes or groups")
