"""Steps of the rearrangement loop on their own: a frame's labels from the rack state, the last placed move from
the journal."""

from __future__ import annotations

import numpy as np

from cellsight.core.rack import RackModel
from cellsight.hw.collect import GT_FORMAT, frame_gt, last_placed_move, replay
from cellsight.hw.state import RackState


def test_frame_gt_is_the_state_after_the_moves():
    rack = RackModel.standard()
    s0 = RackState.empty(rack.rows, rack.cols)
    s0.occupancy[0, 0] = s0.occupancy[2, 3] = True
    s1 = s0.moved((0, 0), (4, 9))
    gt = frame_gt(s1, rack, 1, {"src": [0, 0], "dst": [4, 9]})
    truth = np.zeros(rack.shape, int)
    truth[2, 3] = truth[4, 9] = 1
    assert gt == {"format": GT_FORMAT, "step": 1, "rack": rack.name, "rows": rack.rows, "cols": rack.cols,
                  "occupancy": truth.tolist(), "source": "rearrangement journal",
                  "moved_in_previous_step": {"src": [0, 0], "dst": [4, 9]}}  # no types: none known
    assert list(gt) == ["format", "step", "rack", "rows", "cols", "occupancy", "source", "moved_in_previous_step"]


def test_frame_gt_carries_known_types():
    rack = RackModel.standard()
    s = RackState.empty(rack.rows, rack.cols)
    s.occupancy[1, 1] = True
    s.types[1, 1] = "blue_cap"
    gt = frame_gt(s, rack, 0, None)
    assert gt["moved_in_previous_step"] is None and gt["types"] == s.to_json()["types"]
    assert gt["types"][1][1] == "blue_cap"


def test_last_placed_move_follows_the_journal():
    events = [{"event": "move", "step": 0, "src": [0, 0], "dst": [1, 1]}, {"event": "picked", "step": 0},
              {"event": "placed", "step": 0}, {"event": "move", "step": 1, "src": [2, 2], "dst": [3, 3]},
              {"event": "picked", "step": 1}]
    rack = RackModel.standard()
    s0 = RackState.empty(rack.rows, rack.cols)
    s0.occupancy[0, 0] = s0.occupancy[2, 2] = True
    _, done, pending = replay(s0, events)
    assert done == 1 and pending is not None and pending["picked"]
    assert last_placed_move(events, done) == {"src": [0, 0], "dst": [1, 1]}  # the pending move is not placed
    assert last_placed_move(events, 0) is None and last_placed_move([], 0) is None
