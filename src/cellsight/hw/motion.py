"""A simulated arm with an in-hand camera, with the motion-time model of a UFactory xArm Lite 6.

Assumed figures (Lite 6 datasheet: max TCP speed 500 mm/s, repeatability +-0.2 mm; the rest are our choices for a
camera-carrying motion, documented here so benchmarks can be reproduced and changed):

- Cartesian straight-line moves with a trapezoidal speed profile: v_max = 250 mm/s (half the datasheet maximum, a
  typical safe speed near lab equipment), a = 1 000 mm/s^2.
- Settling + capture at each view: 0.25 s (vibration to decay below a pixel at the in-hand camera, plus exposure).
- Positioning error: the reached pose deviates by the repeatability, 0.2 mm, and the camera's tilt noise of the
  simulated scene.

Motion time of a move of length d: t = d / v + v / a when d >= v^2 / a, else 2 sqrt(d / a).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MotionModel:
    v_max_m_s: float = 0.25
    accel_m_s2: float = 1.0
    settle_s: float = 0.25

    def move_time(self, d_m: float) -> float:
        """Time (s) of a straight move of ``d_m`` metres from rest to rest."""
        v, a = self.v_max_m_s, self.accel_m_s2
        if d_m <= 0:
            return 0.0
        if d_m >= v * v / a:
            return d_m / v + v / a
        return 2.0 * math.sqrt(d_m / a)

    def path_time(self, points: Sequence[Sequence[float]], start: Sequence[float] | None = None,
                  back_to_start: bool = False) -> float:
        """Total time to visit ``points`` in order (settling at each), optionally from/to ``start``."""
        P = [np.asarray(p, float) for p in points]
        if start is not None:
            P = [np.asarray(start, float)] + P
        t = 0.0
        for a, b in zip(P[:-1], P[1:]):
            t += self.move_time(float(np.linalg.norm(b - a))) + self.settle_s
        if start is not None and back_to_start and len(P) > 1:
            t += self.move_time(float(np.linalg.norm(P[-1] - P[0])))
        if start is None and P:
            t += self.settle_s  # the first view is captured too
        return t


@dataclass
class TimedArm:
    """Keeps the camera position and the accumulated motion time; ``move_to`` returns the move's duration."""

    model: MotionModel = field(default_factory=MotionModel)
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    elapsed_s: float = 0.0
    moves: int = 0

    def move_to(self, p: Sequence[float]) -> float:
        p = np.asarray(p, float)
        dt = self.model.move_time(float(np.linalg.norm(p - self.position))) + self.model.settle_s
        self.position = p
        self.elapsed_s += dt
        self.moves += 1
        return dt
