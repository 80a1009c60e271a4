"""A scan's colour cast against the type library: the one offset that the scan's light, exposure and white balance
add to the colour features of all its tubes, estimated from the tubes that lie on the library's prototypes.

Cap features of version cap-v4 (``cells.tuberack.features``) are log chromaticities and a log lightness: a change of
the light's colour, the camera's white balance or its exposure multiplies each channel by a gain, which adds the same
vector ``c @ basis`` to every tube of a scan. Matching such a scan against prototypes built under other light fails
once the cast exceeds the match limit; the differences between the scan's own tubes do not change.

``estimate_cast`` is a robust registration: every (tube, prototype) pair proposes the cast that puts the tube on
the prototype; the proposal with the smallest truncated loss sum_i min(d_i, inlier)^2 (d_i = tube i's distance to
its nearest prototype after the cast) wins and is refined on its inliers (the median cast over them). The geometry
components (diameter, height from depth, which no light changes) take part in the distances, so a tube only votes for
prototypes of its own size. A cast is returned only when its inliers cover ``min_types`` distinct prototypes: the
tubes of one type can be moved onto any prototype, but the configuration of two or more types pins the cast (a
look-alike moved onto its twin would take the other types' tubes off theirs). Otherwise the cast is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegisterConfig:
    # Off by default: on the tube-types benchmark (seed 930000, full runs) it raised the shifted appearance's matching
    # from 52.0 to 78.8 % but lowered its new-type accuracy from 93.8 to 83.0 %, and cost the default appearance 4.1
    # points of matching and 6.5 of new-type accuracy (95.9 / 93.5 % against 100 / 100 %): its cast, estimated in
    # coarse units, is not precise to the 0.9 degrees of hue the matching works in (BENCHMARKS.md, tube types).
    enabled: bool = False
    # A tube within this distance (scaled units, one = one within-scan sigma) of a prototype counts for a cast; the
    # open-set match limit (OpenSetConfig.threshold).
    inlier: float = 13.0
    min_types: int = 2
    iterations: int = 4


def _nearest(F: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    D = np.linalg.norm(F[:, None, :] - P[None], axis=2)
    j = D.argmin(axis=1)
    return j, D[np.arange(len(F)), j]


def estimate_cast(F: np.ndarray, prototypes: np.ndarray, basis: np.ndarray, config: RegisterConfig = RegisterConfig()
                  ) -> np.ndarray:
    """The correction c (k,) that best puts the scan's features F (N, d) on the library's prototypes (M, d): minus
    the scan's cast, in the units of ``basis`` (k, d), a cast moving a feature vector by ``cast @ basis``. Register
    with ``F + c @ basis``. Zeros when disabled, with fewer than ``min_types`` prototypes, or when no correction
    brings tubes of ``min_types`` distinct prototypes within ``inlier``."""
    B = np.asarray(basis, np.float64)
    F = np.asarray(F, np.float64).reshape(len(F), B.shape[1])
    P = np.asarray(prototypes, np.float64).reshape(len(prototypes), B.shape[1])
    zero = np.zeros(len(B))
    if not config.enabled or len(F) == 0 or len(P) < config.min_types:
        return zero
    to_cast = B.T @ np.linalg.inv(B @ B.T)  # (d, k): least-squares cast of a feature difference
    C = np.concatenate([zero[None], ((P[None] - F[:, None]).reshape(-1, F.shape[1])) @ to_cast])
    loss = np.array([np.minimum(_nearest(F + c @ B, P)[1], config.inlier) ** 2 for c in C]).sum(axis=1)
    loss += 1e-6 * np.linalg.norm(C, axis=1)  # ties: the smaller cast
    c = C[int(np.argmin(loss))]
    for _ in range(config.iterations):
        j, d = _nearest(F + c @ B, P)
        inl = d <= config.inlier
        if len(np.unique(j[inl])) < config.min_types:
            return zero
        c = np.median((P[j[inl]] - F[inl]) @ to_cast, axis=0)
    j, d = _nearest(F + c @ B, P)
    return c if len(np.unique(j[d <= config.inlier])) >= config.min_types else zero
