"""bench disassembly-gaps: no vacuous figures (issue 24) - a row without ground truth has no recall, one without
detections no precision; both are null in summary.json and print as n/a."""

from __future__ import annotations

from cellsight.bench.disassembly_gaps import summarise


def _row(tp, fp, fn):
    return {"tp": tp, "fp": fp, "fn": fn, "vol_err": [0.1] * tp, "ms": 5.0}


def test_rows_without_ground_truth_or_detections_give_null_not_one():
    none = summarise([_row(0, 0, 0)])
    assert none["precision"] is None and none["recall"] is None and none["volume_error_mean"] is None
    only_fp = summarise([_row(0, 2, 0)])
    assert only_fp["precision"] == 0.0 and only_fp["recall"] is None
    only_fn = summarise([_row(0, 0, 3)])
    assert only_fn["precision"] is None and only_fn["recall"] == 0.0
    s = summarise([_row(3, 1, 1), _row(0, 0, 0)])
    assert (s["precision"], s["recall"]) == (0.75, 0.75) and s["gt_gaps"] == 4
    assert summarise([])["ms_median"] is None
