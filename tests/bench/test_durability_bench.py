"""bench durability: real kill -9 of collect rearrange and tuberack analyze, then the checks of what is on disk."""

from __future__ import annotations

import json

import pytest

from cellsight.bench import durability as dur
from cellsight.core.errors import UsageError


def test_one_kill_of_each_command_leaves_whole_files_and_the_same_result(tmp_path):
    s = dur.run(tmp_path / "d", kills=1, seed=3, steps=1, scans=1)
    for c in ("collect", "analyze"):
        r = s[c]
        assert len(r["points"]) == 1 and r["half_written"] == 0 and r["temp_files_left"] == 0
        assert r["different_after_rerun"] == 0, r["points"]
    assert json.loads((tmp_path / "d" / "summary.json").read_text())["kills"] == 1
    with pytest.raises(UsageError, match="not empty"):
        dur.run(tmp_path / "d", kills=1)
    with pytest.raises(UsageError, match="--command"):
        dur.run(tmp_path / "e", commands=["serve"])


def test_the_checks_see_half_written_frames_and_a_corrupt_journal(tmp_path):
    ds = tmp_path / "ds"
    (ds / "frames" / "000000").mkdir(parents=True)
    (ds / "frames" / "000000" / "camera.json").write_text("{}")
    names, problems = dur._frames_on_disk(ds)
    assert names == ["000000"] and problems == ["000000: FileNotFoundError"]
    (ds / "journal.jsonl").write_text('{"event": "move"}\n{"ev\n{"event": "placed"}\n{"torn')
    assert dur._journal_problems(ds / "journal.jsonl") == ["journal line 2 corrupt"]


def test_kill_times_are_seeded_and_after_start_up():
    import numpy as np

    a = dur._kill_times(np.random.default_rng(1), 5, 10.0, 2.0)
    assert a == dur._kill_times(np.random.default_rng(1), 5, 10.0, 2.0)
    assert all(2.0 <= t <= 9.8 for t in a)
