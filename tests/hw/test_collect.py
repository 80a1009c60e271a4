"""The rearrangement loop: labels match the simulator, interrupted runs resume with no lost or mislabelled frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.core.errors import UsageError
from cellsight.core.frame import load_frame
from cellsight.hw import HardwareError
from cellsight.hw.collect import Journal, choose_move, collect_rearrange, dataset_frames, replay
from cellsight.hw.state import RackState, random_state

STEPS = 5


def run(make_cell, rack, out, steps=STEPS, fail_at=None, hook=None):
    """One invocation as the CLI makes it: the cell is rebuilt from the journal (completed moves, held tube)."""
    events = Journal(out / "journal.jsonl").read()
    moves, picked, cur = [], None, None
    for e in events:
        if e["event"] == "move":
            cur = e
        elif e["event"] == "picked":
            picked = cur["src"]
        elif e["event"] == "placed":
            moves.append((cur["src"], cur["dst"]))
            picked = None
    world, cam, arm = make_cell(rack, fail_at=fail_at, moves=moves, picked=picked)
    initial = random_state(rack, 12, 3)
    return collect_rearrange(cam, arm, rack, initial, steps, out, 3, cam.capture_pose(), {"camera": "sim"},
                             after_journal=hook)


def snapshot(out):
    """(gt.json bodies, depth arrays) of every frame, in order."""
    items = dataset_frames(out)
    return [gt for _, gt in items], [np.nan_to_num(load_frame(d).depth_m, nan=-1) for d, _ in items]




def test_labels_match_the_simulator(make_cell, rack, tmp_path):
    res = run(make_cell, rack, tmp_path / "ds")
    assert res.frames == STEPS + 1 and res.steps_done == STEPS and not res.resumed
    items = dataset_frames(tmp_path / "ds")
    assert [gt["step"] for _, gt in items] == list(range(STEPS + 1))
    for d, gt in items:
        truth = json.loads((d / "meta.json").read_text())["sim"]["occupancy"]
        assert gt["occupancy"] == truth  # the journal's label is the simulator's truth
        assert (d / "camera.json").is_file() and len(gt["occupancy"]) == rack.rows
    occ = [np.asarray(gt["occupancy"]) for _, gt in items]
    for a, b in zip(occ[:-1], occ[1:]):
        assert (a != b).sum() == 2 and a.sum() == b.sum()  # one tube moved per step
    assert len(res.motion_s) == STEPS and all(t > 1 for t in res.motion_s)
    # Rerunning a finished run does nothing; growing --steps continues it.
    again = run(make_cell, rack, tmp_path / "ds")
    assert again.resumed and again.captured_now == 0
    more = run(make_cell, rack, tmp_path / "ds", steps=STEPS + 2)
    assert more.captured_now == 2 and more.frames == STEPS + 3


@pytest.fixture
def uninterrupted(make_cell, rack, tmp_path):
    run(make_cell, rack, tmp_path / "ref")
    return snapshot(tmp_path / "ref")


def assert_same(a, b):
    assert a[0] == b[0]
    for x, y in zip(a[1], b[1]):
        assert np.array_equal(x, y)


@pytest.mark.parametrize("fail_at", [0, 3, 6])  # pick of step 0, place of step 1, pick of step 3
def test_arm_fault_stops_and_resumes(make_cell, rack, tmp_path, uninterrupted, fail_at):
    out = tmp_path / "ds"
    with pytest.raises(HardwareError, match=r"step \d+: .* failed .*arm stopped"):
        run(make_cell, rack, out, fail_at=fail_at)
    partial = dataset_frames(out)
    assert len(partial) == fail_at // 2 + 1  # the frames before the failed move, nothing half-written
    res = run(make_cell, rack, out)
    assert res.resumed and res.frames == STEPS + 1
    assert_same(snapshot(out), uninterrupted)


class Crash(BaseException):
    """A kill: not an Exception, so nothing in the loop may swallow it."""


@pytest.mark.parametrize("event, step", [("move", 0), ("move", 2), ("picked", 1), ("placed", 3)])
def test_crash_after_a_journal_write_resumes(make_cell, rack, tmp_path, uninterrupted, event, step):
    def hook(e, k):
        if (e, k) == (event, step):
            raise Crash

    out = tmp_path / "ds"
    with pytest.raises(Crash):
        run(make_cell, rack, out, hook=hook)
    res = run(make_cell, rack, out)
    assert res.resumed and res.frames == STEPS + 1
    assert_same(snapshot(out), uninterrupted)


def test_torn_journal_line_and_half_written_frame(make_cell, rack, tmp_path, uninterrupted):
    out = tmp_path / "ds"

    def hook(e, k):
        if (e, k) == ("move", 2):
            raise Crash

    with pytest.raises(Crash):
        run(make_cell, rack, out, hook=hook)
    with open(out / "journal.jsonl", "a") as f:
        f.write('{"event": "pla')  # killed mid-write
    (out / "frames" / ".000009.tmp").mkdir()  # a frame folder killed mid-write
    run(make_cell, rack, out)
    assert not list((out / "frames").glob(".*"))
    assert_same(snapshot(out), uninterrupted)


def test_corrupt_journal_refused_before_anything_is_written(make_cell, rack, tmp_path):
    """A journal corrupt before its last line refuses the resumed run, and the refused run changes nothing: not
    collect.json (whose steps a longer run would grow), not the journal, no frame."""
    from cellsight.core.errors import InputError

    out = tmp_path / "ds"
    run(make_cell, rack, out, steps=2)
    lines = (out / "journal.jsonl").read_text().splitlines()
    (out / "journal.jsonl").write_text("\n".join([lines[0], "{not json", *lines[1:]]) + "\n")
    before = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    world, cam, arm = make_cell(rack)
    with pytest.raises(InputError, match="line 2 is corrupt"):
        collect_rearrange(cam, arm, rack, random_state(rack, 12, 3), 4, out, 3, cam.capture_pose(), {"camera": "sim"})
    assert {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == before


def test_mismatched_rerun_and_foreign_folder(make_cell, rack, tmp_path):
    out = tmp_path / "ds"
    run(make_cell, rack, out, steps=1)
    world, cam, arm = make_cell(rack)
    with pytest.raises(UsageError, match="collected with seed = 3, not 4"):
        collect_rearrange(cam, arm, rack, random_state(rack, 12, 3), 2, out, 4, cam.capture_pose(),
                          {"camera": "sim"})
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    with pytest.raises(UsageError, match="not empty"):
        collect_rearrange(cam, arm, rack, random_state(rack, 12, 3), 2, tmp_path / "other", 3)


def test_replay_and_choose_move(rack):
    s = random_state(rack, 4, 0)
    src, dst = choose_move(s, 0, 0)
    assert choose_move(s, 0, 0) == (src, dst) and s.occupancy[src] and not s.occupancy[dst]
    ev = [{"event": "move", "step": 0, "src": list(src), "dst": list(dst)}, {"event": "picked", "step": 0}]
    st, done, pending = replay(s, ev)
    assert done == 0 and pending["picked"] and np.array_equal(st.occupancy, s.occupancy)
    st, done, pending = replay(s, ev + [{"event": "placed", "step": 0}])
    assert done == 1 and pending is None and st.occupancy[dst]
    with pytest.raises(UsageError, match="at least one tube and one empty slot"):
        choose_move(RackState.empty(*rack.shape), 0, 0)
