"""Error hierarchy. The CLI turns these into one line on stderr and the class's exit code."""

from __future__ import annotations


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
