"""Steps of the trainers on their own: MaskNet's step schedule, the screw classifier's oversampling and ensemble
weight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.core.errors import UsageError
from cellsight.train.masknet import Schedule, lr_at
from cellsight.train.screws import ensemble_weight, oversampled_index


def test_schedule_steps_and_warmup():
    s = Schedule.of(101, epochs=12, batch=8, lr0=0.01, lrf=1e-4)
    assert (s.steps_per_epoch, s.batch, s.total) == (12, 8, 144)
    assert s.warmup == min(max(12, 50), 144 // 5) == 28
    assert Schedule.of(8000, 10, 8, 0.01, 1e-4).warmup == 1000  # one epoch when epochs are long
    with pytest.raises(UsageError, match="fewer than one batch"):
        Schedule.of(7, 1, 8, 0.01, 1e-4)


def test_schedule_learning_rate():
    s = Schedule.of(100, 10, 10, 0.01, 1e-4)  # 100 steps, 20 warm-up
    assert s.lr(0) == pytest.approx(0.01 / 20) and s.lr(19) == pytest.approx(0.01)
    assert s.lr(20) == pytest.approx(0.01)  # cosine starts at the peak
    assert s.lr(60) == pytest.approx(1e-4 + 0.5 * (0.01 - 1e-4) * (1 + math.cos(math.pi * 0.5)))
    assert s.lr(60) == lr_at(60, 100, 20, 0.01, 1e-4)
    assert s.lr(30, time_frac=1.0) == pytest.approx(1e-4)  # the time budget spent: annealed
    assert s.time_frac(30.0) == 0.0
    t = Schedule.of(100, 10, 10, 0.01, 1e-4, time_limit_min=2.0)
    assert t.time_frac(30.0) == 0.25 and t.time_frac(120.0) == 1.0


def test_oversampled_index():
    y = np.array([0, 1, 0, 0, 0, 0, 0, 0, 1, 0], np.float32)  # 2 positives, 8 negatives
    pos, idx, reps = oversampled_index(y)
    np.testing.assert_array_equal(pos, [1, 8])
    assert reps == 2  # 8 / 2 / 2
    np.testing.assert_array_equal(idx, [*range(10), 1, 8])
    assert oversampled_index(np.ones(4, np.float32))[2] == 1  # no negatives: no oversampling
    assert oversampled_index(np.zeros(4, np.float32))[1].tolist() == [0, 1, 2, 3]  # no positives


def test_ensemble_weight_minimises_the_log_loss():
    y = np.array([1.0, 0.0, 1.0, 0.0])
    good, bad = np.array([0.9, 0.1, 0.8, 0.2]), np.array([0.4, 0.6, 0.5, 0.5])
    assert ensemble_weight(good, bad, y) == pytest.approx(0.8)  # the grid's end: both models keep a vote
    assert ensemble_weight(bad, good, y) == pytest.approx(0.2)
    grid = np.linspace(0.0, 1.0, 101)
    w = ensemble_weight(good, bad, y, grid)
    eps = 1e-6
    nll = [-np.mean(y * np.log(v * good + (1 - v) * bad + eps) + (1 - y) * np.log(1 - v * good - (1 - v) * bad + eps))
           for v in grid]
    assert w == grid[int(np.argmin(nll))]
