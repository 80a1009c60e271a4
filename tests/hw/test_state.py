"""state.json: round trip, moves, validation errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellsight.core.errors import ConfigError, InputError
from cellsight.hw.state import RackState, load_state, random_state, save_state


def test_round_trip_with_types(tmp_path, rack):
    s = random_state(rack, 7, 0, ["serum_red_13x100", "edta_lavender_13x75"])
    p = save_state(s, tmp_path / "state.json", rack.name)
    back = load_state(p, rack)
    assert np.array_equal(back.occupancy, s.occupancy) and back.types.tolist() == s.types.tolist()
    assert int(back.occupancy.sum()) == 7


def test_empty_rack_and_no_types(tmp_path, rack):
    s = RackState.empty(*rack.shape)
    d = s.to_json()
    assert "types" not in d and sum(map(sum, d["occupancy"])) == 0
    assert load_state(save_state(s, tmp_path / "s.json"), rack).occupied() == []


def test_moved_carries_the_type(rack):
    s = random_state(rack, 3, 1, ["serum_red_13x100"])
    src, dst = s.occupied()[0], s.empty_slots()[0]
    t = s.moved(src, dst)
    assert t.occupancy[dst] and not t.occupancy[src] and t.types[dst] == "serum_red_13x100" and t.types[src] is None
    assert s.occupancy[src]  # the original is unchanged
    with pytest.raises(InputError, match="no tube at slot"):
        s.moved(dst, src)
    with pytest.raises(InputError, match="already occupied"):
        s.moved(src, s.occupied()[1])


@pytest.mark.parametrize("body, fragment", [
    ({"occupancy": [[0, 1], [1, 0]]}, "is 2x2 but rack"),
    ({"occupancy": [[0, 2] * 5] * 5}, "grid of 0/1"),
    ({"occupancy": "#..#"}, "grid of 0/1"),
    ({"rows": 5}, "expected an object with an 'occupancy'"),
    ({"format": "other/9", "occupancy": [[0] * 10] * 5}, "unknown format"),
    ({"rack": "rack_8x12", "occupancy": [[0] * 10] * 5}, "written for rack"),
    ({"occupancy": [[0] * 10] * 5, "types": [["x"] + [None] * 9] + [[None] * 10] * 4}, "slot is empty"),
    ({"occupancy": [[1] * 10] * 5, "types": [[1] * 10] * 5}, "must be a name or null"),
    ({"occupancy": [[1] * 10] * 5, "types": [[None] * 10] * 4}, "rows x cols grid like occupancy"),
])
def test_bad_state_files(tmp_path, rack, body, fragment):
    p = tmp_path / "state.json"
    p.write_text(json.dumps(body))
    with pytest.raises(ConfigError, match=fragment):
        load_state(p, rack)


def test_missing_and_invalid_json(tmp_path, rack):
    with pytest.raises(InputError, match="no such state file"):
        load_state(tmp_path / "nope.json", rack)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_state(tmp_path / "bad.json", rack)


def test_random_state_is_seeded(rack):
    a, b = random_state(rack, 20, 4), random_state(rack, 20, 4)
    assert np.array_equal(a.occupancy, b.occupancy) and int(a.occupancy.sum()) == 20
    with pytest.raises(InputError, match="cannot place 51 tubes"):
        random_state(rack, 51, 0)
