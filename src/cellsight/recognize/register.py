"""A scan's colour cast against the type library: the one offset that the scan's light, exposure and white balance
add to the colour features of all its tubes, estimated from the tubes that lie on the library's prototypes.

In the cap features' registration space (``cells.tuberack.features.registration_space``: log chromaticities and a
log lightness of each region, then the geometry) a change of the light's colour, the camera's white balance or its
exposure multiplies each channel by a gain, which adds the same vector ``c @ basis`` to every tube of a scan.
Matching such a scan against prototypes built under other light fails once the cast exceeds the match limit; the
differences between the scan's own tubes do not change.

``estimate_cast`` is a robust registration: every (tube, prototype) pair proposes the cast that puts the tube on
the prototype; the proposal with the smallest truncated loss sum_i min(d_i, inlier)^2 (d_i = tube i's distance to
its nearest prototype after the cast) wins and is refined on its inliers (the median cast over them). The geometry
components (diameter, height from depth, which no light changes) take part in the distances, so a tube only votes for
prototypes of its own size. A cast is returned only when its inliers cover ``min_types`` distinct prototypes: the
tubes of one type can be moved onto any prototype, but the configuration of two or more types pins the cast (a
look-alike moved onto its twin would take the other types' tubes off theirs). Otherwise the cast is 0.

The cast under the light the features were calibrated on is estimation noise about 0, and removing noise moves tubes
off their types; the caller applies only a cast whose colour part is at least ``RegisterConfig.min_chroma_cast``
(``features.scan_cast``) and which matches more of the scan's tubes (``min_matched_gain``, ``features.register_scan``).
Under other light (the shifted appearance) the cast is large, but one gain per scan is not
the whole story: the lamp, a second light and the ambient term are of different colours, and how much of each a cap
gets changes from cap to cap (position, neighbours' shadows), so the same type's hue still spreads by ~6 degrees
within a scan after the best gain (measured with the true types on the calibration scans; matching with that oracle
gain: 83 / 91 % on seeds 940000 / 945000, quick protocol).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RegisterConfig:
    # Off by default (opt-in: ``AnalyzeConfig(register=RegisterConfig(enabled=True))``). Always applied (session 9)
    # it raised the shifted appearance's matching on the tube-types benchmark (seed 930000) from 52.0 to 78.8 % but
    # cost the default appearance 4.1 points of matching and 6.5 of new-type accuracy: under default light the
    # estimated cast is noise about 0 (not precise to the 0.9 degrees of hue the matching works in), and removing
    # it moved tubes off their types. With the two gates below (session 10) the benchmark's one run per appearance
    # (seed 930000, full) gave default 99.7 / 96.9 % matching / new-type (worst cells 96.9 / 78.3 %) and shifted
    # 78.0 / 83.5 % (worst 62.1 / 68.0 %): far less harm to the default row than before, still below its 99 / 97 %,
    # so it stays off. (A look-alike pulled onto its twin by a spurious cast counts as "more tubes matched".)
    enabled: bool = False
    # The least colour part of a cast that is removed: |(a, b)|, the cast's log(R / G) and log(B / G) components
    # (``cells.tuberack.features.register_features``); a smaller cast leaves the scan as it is. Measured on the
    # calibration scans only (seeds 940000 and 945000, the quick Table III protocol, 18 later racks per appearance):
    # under default light the casts' colour part had an RMS of 0.065 and a maximum of 0.17, under the shifted
    # appearance 16 of 18 lay above 0.2 (median 0.5). 0.2 is ~3x the default RMS. In the offline replay of those
    # scans, gate 0 / 0.15 / 0.2 / 0.3 gave the default rows 100 / 99.6 / 99.6 / 99.6 % matching (940000; 100 % on
    # 945000) and 97.6 / 100 / 100 / 100 % new-type, the shifted rows 79.2 / 79.2 / 79.2 / 76.9 % (940000) and
    # 95.1 / 95.1 / 91.6 / 91.6 % (945000) matching.
    min_chroma_cast: float = 0.2
    # ... and only when it brings at least this fraction of the scan's tubes more within the match limit of a
    # prototype (``cells.tuberack.features.register_scan``). On the full Table III protocol of the calibration seed
    # 940000 under default light, 4 of 54 casts had a colour part above 0.2 (up to 0.40): every one of them matched
    # no more tubes than no correction (a look-alike pulled onto its twin), and applying them cost the default row
    # 1.9 points of matching and 1.7 of new-type accuracy (worst cells 89.8 / 90.9 %); under the shifted appearance
    # 94 of 108 casts were above 0.2, and most matched many more tubes. With both gates the default row of 940000
    # is that of no registration (99.9 / 100 %), and the shifted rows are 79.5 / 90.7 % (940000) and 85.2 / 90.1 %
    # (945000) matching / new-type, against 52.4 / 94.0 % and 49.7 / 94.6 % without registration.
    min_matched_gain: float = 0.1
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
