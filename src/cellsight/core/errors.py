"""Error hierarchy (the CLI turns these into one line on stderr and the class's exit code), and the strict readers
of numbers from configuration files that raise it."""

from __future__ import annotations

import math
import numbers


class CellsightError(Exception):
    """Base class of every error cellsight raises on purpose."""

    exit_code = 1


class UsageError(CellsightError):
    """The call itself is wrong (bad option combination, unknown method name)."""

    exit_code = 2


class InputError(CellsightError):
    """An input file or array is missing, unreadable or inconsistent."""

    exit_code = 3


class ConfigError(InputError):
    """A configuration file (rack.yaml, camera.json, ...) is invalid."""


class NoDataError(InputError):
    """The input is valid but holds nothing to work on (e.g. every depth pixel invalid)."""


# Strict readers for the numbers of configuration files (camera.json, rack.yaml, .npz fields, pose files). json and
# yaml hand us whatever the file says: bools (True is an int in Python), strings, NaN/Infinity (json accepts both),
# 2.7 where an integer is meant. Each reader accepts only what it documents and names the file and the field.


def _shown(value: object) -> str:
    r = repr(value)
    return r if len(r) <= 40 else r[:37] + "..."


def _check_range(v: float, field: str, source: str, lo: float | None, hi: float | None, unit: str) -> None:
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        if lo is not None and hi is not None:
            bound = f"between {lo:g} and {hi:g}{unit}"
        else:
            bound = f">= {lo:g}{unit}" if lo is not None else f"<= {hi:g}{unit}"
        raise ConfigError(f"{source}: {field} must be {bound}, got {v if isinstance(v, int) else f'{v:g}'}{unit}")


def read_int(value: object, field: str, source: str, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int. Accepts ints and integral floats (``640.0``); refuses bools, strings, fractions (``2.7``
    is not silently truncated), NaN/inf and values outside ``[lo, hi]``, with ConfigError "<source>: <field> ..."."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{source}: {field} must be an integer, got {_shown(value)}")
    if isinstance(value, numbers.Integral):
        v = int(value)
    else:
        f = float(value)
        if not (math.isfinite(f) and f.is_integer()):
            raise ConfigError(f"{source}: {field} must be an integer, got {_shown(value)}")
        v = int(f)
    _check_range(v, field, source, lo, hi, "")
    return v


def read_float(value: object, field: str, source: str, lo: float | None = None, hi: float | None = None,
               unit: str = "") -> float:
    """``value`` as a finite float within ``[lo, hi]``; refuses bools, strings, NaN/inf with ConfigError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{source}: {field} must be a number, got {_shown(value)}")
    try:
        v = float(value)
    except OverflowError:  # an int too large for a float
        v = math.inf
    if not math.isfinite(v):
        raise ConfigError(f"{source}: {field} must be finite, got {v}")
    _check_range(v, field, source, lo, hi, unit)
    return v


def read_floats(value: object, field: str, source: str, n: int | None = None, lo: float | None = None,
                hi: float | None = None, unit: str = "") -> tuple[float, ...]:
    """A list of ``n`` (any number when None) finite floats, each within ``[lo, hi]``."""
    if not isinstance(value, list | tuple):
        what = f"a list of {n} numbers" if n is not None else "a list of numbers"
        raise ConfigError(f"{source}: {field} must be {what}, got {_shown(value)}")
    if n is not None and len(value) != n:
        raise ConfigError(f"{source}: {field} must have {n} values, got {len(value)}")
    return tuple(read_float(v, f"{field}[{i}]", source, lo, hi, unit) for i, v in enumerate(value))
