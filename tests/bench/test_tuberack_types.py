"""The tube-types benchmark's appearance rows: both side by side with the gap; unknown appearances refused."""

from __future__ import annotations

import pytest

from cellsight.bench import tuberack_types as tt
from cellsight.core.errors import UsageError


def _fake(reps, progress, seed, appearance, cells):
    m, n = (1.0, 0.98) if appearance == "default" else (0.7, 0.9)
    return {"matching_accuracy": m, "new_type_accuracy": n, "worst_cell": {"matching": m - 0.1, "new_type": n - 0.2},
            "appearance": appearance, "eval_seed": seed, "cells": [list(c) for c in cells], "rows": []}


def test_both_appearances_side_by_side_with_the_gap(monkeypatch):
    monkeypatch.setattr(tt, "run", _fake)
    s = tt.run_appearances(("default", "shifted"), cells=tt.QUICK_CELLS)
    assert s["matching_accuracy"] == 1.0 and set(s["appearances"]) == {"default", "shifted"}
    assert s["gap"] == {"matching_accuracy": 0.3, "new_type_accuracy": 0.08, "worst_matching": 0.3,
                        "worst_new_type": 0.08}
    assert s["eval_seed"] == tt.EVAL_SEED and s["cells"] == [[2, 10], [3, 20], [4, 30]]
    one = tt.run_appearances(("shifted",))
    assert "gap" not in one and one["appearance"] == "shifted" and len(one["cells"]) == 9


def test_unknown_appearance_is_refused(monkeypatch):
    monkeypatch.setattr(tt, "run", _fake)
    with pytest.raises(UsageError, match="unknown appearance night"):
        tt.run_appearances(("night",))
    with pytest.raises(UsageError):
        tt.run_appearances(())
