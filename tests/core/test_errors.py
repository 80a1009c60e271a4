"""The strict number readers of core.errors: what each accepts, and the one-line messages naming file and field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellsight.core.errors import ConfigError, InputError, read_float, read_floats, read_int


def test_config_error_is_bad_input():
    assert issubclass(ConfigError, InputError) and ConfigError.exit_code == 3


@pytest.mark.parametrize("value, expected", [(3, 3), (3.0, 3), (np.int64(7), 7), (np.float32(2.0), 2)])
def test_read_int_accepts_integers(value, expected):
    v = read_int(value, "rows", "f.yaml")
    assert v == expected and type(v) is int


@pytest.mark.parametrize("value", [True, np.bool_(True), "3", 2.7, math.inf, math.nan, None, [3], b"3"])
def test_read_int_refuses_the_rest(value):
    with pytest.raises(ConfigError, match="^f.yaml: rows must be an integer, got "):
        read_int(value, "rows", "f.yaml")


def test_read_int_range():
    assert read_int(64, "rows", "f", 1, 64) == 64
    with pytest.raises(ConfigError, match="^f: rows must be between 1 and 64, got 65$"):
        read_int(65, "rows", "f", 1, 64)


@pytest.mark.parametrize("value, message", [
    ("1.5", "must be a number, got '1.5'"), (False, "must be a number, got False"),
    (math.nan, "must be finite, got nan"),
    (-math.inf, "must be finite, got -inf"), (10**400, "must be finite, got inf"), ({}, "must be a number, got {}"),
])
def test_read_float_refuses(value, message):
    with pytest.raises(ConfigError, match=f"^cam.json: fx {message}"):
        read_float(value, "fx", "cam.json")


def test_read_float_and_floats():
    assert read_float(np.float32(0.5), "x", "f") == 0.5 and read_float(2, "x", "f") == 2.0
    with pytest.raises(ConfigError, match="^f: pitch must be >= 2 mm, got 1 mm$"):
        read_float(1, "pitch", "f", lo=2, unit=" mm")
    assert read_floats([1, 2.5], "p", "f", 2) == (1.0, 2.5)
    with pytest.raises(ConfigError, match=r"^f: p must have 3 values, got 2$"):
        read_floats([1, 2], "p", "f", 3)
    with pytest.raises(ConfigError, match=r"^f: p\[1\] must be finite, got nan$"):
        read_floats((1, math.nan), "p", "f")
    with pytest.raises(ConfigError, match="^f: p must be a list of numbers, got 'ab'$"):
        read_floats("ab", "p", "f")
    long = "x" * 100
    with pytest.raises(ConfigError) as ei:
        read_float(long, "p", "f")
    assert len(str(ei.value)) < 80  # long values are shortened in the message
