"""RackModel: rack.yaml round trip, strict field types, and the physical bounds that keep typos from allocating."""

from __future__ import annotations

import dataclasses

import pytest

from cellsight.core.errors import ConfigError, InputError
from cellsight.core.rack import MAX_RACK_SIZE_MM, MAX_SLOTS_PER_SIDE, PITCH_RANGE_MM, RackModel

STD = RackModel.standard()


def _d(**kw):
    return {**STD.to_dict(), **kw}


def test_standard_rack_round_trips_through_yaml(tmp_path):
    assert STD.shape == (5, 10)
    assert RackModel.from_yaml(STD.to_yaml(tmp_path / "rack.yaml")) == STD
    assert RackModel.from_dict(_d(rows=5.0)) == STD  # an integral float is an integer


@pytest.mark.parametrize("override, message", [
    ({"rows": 2.7}, "rows must be an integer, got 2.7"),
    ({"cols": "10"}, "cols must be an integer, got '10'"),
    ({"rows": True}, "rows must be an integer, got True"),
    ({"rows": 0}, f"rows must be between 1 and {MAX_SLOTS_PER_SIDE}"),
    ({"cols": MAX_SLOTS_PER_SIDE + 1}, f"cols must be between 1 and {MAX_SLOTS_PER_SIDE}, got 65"),
    ({"pitch_mm": [float("nan"), 21.0]}, r"pitch_mm\[0\] must be finite, got nan"),
    ({"pitch_mm": [20.5]}, "pitch_mm must have 2 values, got 1"),
    ({"pitch_mm": 20.5}, "pitch_mm must be a list of 2 numbers"),
    ({"pitch_mm": [1.0, 21.0], "slot_diameter_mm": 0.5}, r"pitch_mm\[0\] must be between 2 and 200 mm, got 1 mm"),
    ({"size_mm": [222.0, 118.0]}, "size_mm must have 3 values, got 2"),
    ({"size_mm": [22000.0, 118.0, 56.0]}, r"size_mm\[0\] must be between 0 and 2000 mm, got 22000 mm"),
    ({"size_mm": [100.0, 118.0, 56.0]}, r"size_mm \[100.0, 118.0, 56.0\] is smaller than the slot grid"),
    ({"slot_diameter_mm": 30.0}, "slot_diameter_mm must be positive and not exceed the pitch"),
    ({"top_height_mm": float("inf")}, "top_height_mm must be finite"),
    ({"top_height_mm": 60.0}, "top_height_mm 60 is above the rack's height"),
    ({"base_height_mm": 52.0}, "need 0 <= base_height_mm < top_height_mm"),
    ({"name": {"a": 1}}, "name must be a string"),
])
def test_bad_fields_name_the_file_and_the_field(override, message):
    with pytest.raises(ConfigError, match="^rack.yaml: " + message):
        RackModel.from_dict(_d(**override), "rack.yaml")


def test_missing_fields_and_non_mappings():
    d = _d()
    del d["rows"], d["size_mm"]
    with pytest.raises(ConfigError, match="missing field\\(s\\) rows, size_mm"):
        RackModel.from_dict(d)
    with pytest.raises(ConfigError, match="expected a mapping"):
        RackModel.from_dict([1, 2])  # type: ignore[arg-type]


def test_direct_construction_is_checked_too():
    with pytest.raises(ConfigError, match="rows must be an integer"):
        dataclasses.replace(STD, rows=2.7)
    with pytest.raises(ConfigError, match="size_mm must have 3 values"):
        dataclasses.replace(STD, size_mm=(222.0, 118.0))


def test_bounds_are_physical():
    lo, hi = PITCH_RANGE_MM
    assert lo <= min(STD.pitch_mm) and max(STD.pitch_mm) <= hi and max(STD.size_mm) <= MAX_RACK_SIZE_MM
    big = RackModel.from_dict(_d(rows=64, cols=64, pitch_mm=[30.0, 30.0], size_mm=[1950.0, 1950.0, 56.0]))
    assert big.shape == (64, 64)  # the largest accepted grid


def test_yaml_file_errors(tmp_path):
    with pytest.raises(InputError, match="no such rack file"):
        RackModel.from_yaml(tmp_path / "missing.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00\x01rows")
    with pytest.raises(ConfigError, match="not a text file"):
        RackModel.from_yaml(tmp_path / "bin.yaml")
    (tmp_path / "bad.yaml").write_text("rows: [1,\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        RackModel.from_yaml(tmp_path / "bad.yaml")
    (tmp_path / "bom.yaml").write_text("\ufeff" + STD.to_yaml(tmp_path / "x.yaml").read_text(), encoding="utf-8")
    assert RackModel.from_yaml(tmp_path / "bom.yaml") == STD
