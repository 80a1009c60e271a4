"""Rack state: which slots hold a tube and, optionally, of which type; the ``state.json`` of ``cellsight collect``.

state.json (format ``cellsight-rack-state/1``)::

    {
      "format": "cellsight-rack-state/1",
      "rack": "rack_5x10",                       # optional: checked against rack.yaml's name when given
      "occupancy": [[0, 1, ...], ...],           # rows x cols of 0/1, row 0 / col 0 as in rack.yaml
      "types": [[null, "serum_red_13x100", ...], ...]   # optional: rows x cols, a name where occupied, else null
    }

Types are free-form names on real hardware; in the simulator they must be names of the tube catalogue
(``cellsight.sim.scenes.tube_types``), and slots without a type get the simulator's default type.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import ConfigError, InputError
from cellsight.core.rack import RackModel
from cellsight.hw.base import Slot

FORMAT = "cellsight-rack-state/1"


@dataclass
class RackState:
    """occupancy (rows, cols) bool; types (rows, cols) object array of str or None (None everywhere = unknown)."""

    occupancy: np.ndarray
    types: np.ndarray

    def __post_init__(self) -> None:
        self.occupancy = np.asarray(self.occupancy, bool)
        self.types = np.asarray(self.types, object)
        if self.occupancy.ndim != 2 or self.types.shape != self.occupancy.shape:
            raise ConfigError("rack state: occupancy and types must be rows x cols grids of the same shape")

    @classmethod
    def empty(cls, rows: int, cols: int) -> RackState:
        return cls(np.zeros((rows, cols), bool), np.full((rows, cols), None, object))

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape  # type: ignore[return-value]

    def copy(self) -> RackState:
        return RackState(self.occupancy.copy(), self.types.copy())

    def occupied(self) -> list[Slot]:
        return [(int(r), int(c)) for r, c in np.argwhere(self.occupancy)]

    def empty_slots(self) -> list[Slot]:
        return [(int(r), int(c)) for r, c in np.argwhere(~self.occupancy)]

    def moved(self, src: Slot, dst: Slot) -> RackState:
        """A new state with the tube of ``src`` in ``dst``; raises if src is empty or dst is full."""
        if not self.occupancy[src]:
            raise InputError(f"rack state: no tube at slot {src} to move")
        if self.occupancy[dst]:
            raise InputError(f"rack state: slot {dst} is already occupied")
        s = self.copy()
        s.occupancy[src], s.occupancy[dst] = False, True
        s.types[dst], s.types[src] = s.types[src], None
        return s

    def to_json(self, rack_name: str | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {"format": FORMAT}
        if rack_name:
            d["rack"] = rack_name
        d["occupancy"] = self.occupancy.astype(int).tolist()
        if any(t is not None for t in self.types.ravel()):
            d["types"] = [[t if o else None for t, o in zip(tr, orow)] for tr, orow in zip(self.types.tolist(),
                                                                                          self.occupancy.tolist())]
        return d

    @classmethod
    def from_json(cls, d: Any, rack: RackModel | None = None, source: str = "state.json") -> RackState:
        if not isinstance(d, dict) or "occupancy" not in d:
            raise ConfigError(f"{source}: expected an object with an 'occupancy' grid (rows x cols of 0/1)")
        if d.get("format", FORMAT) != FORMAT:
            raise ConfigError(f"{source}: unknown format {d.get('format')!r} (expected {FORMAT})")
        try:
            occ = np.asarray(d["occupancy"])
        except ValueError:
            occ = np.zeros(0)
        if occ.ndim != 2 or occ.dtype == object or not np.isin(occ, (0, 1)).all():
            raise ConfigError(f"{source}: occupancy must be a rows x cols grid of 0/1")
        if rack is not None:
            if occ.shape != rack.shape:
                raise ConfigError(f"{source}: occupancy is {occ.shape[0]}x{occ.shape[1]} but rack {rack.name} is "
                                  f"{rack.rows}x{rack.cols}")
            if d.get("rack") not in (None, rack.name):
                raise ConfigError(f"{source}: written for rack {d['rack']!r}, not {rack.name!r}")
        types = np.full(occ.shape, None, object)
        if d.get("types") is not None:
            t = d["types"]
            if (not isinstance(t, list) or len(t) != occ.shape[0]
                    or any(not isinstance(r, list) or len(r) != occ.shape[1] for r in t)):
                raise ConfigError(f"{source}: types must be a rows x cols grid like occupancy")
            for r, row in enumerate(t):
                for c, name in enumerate(row):
                    if name is not None and not isinstance(name, str):
                        raise ConfigError(f"{source}: types[{r}][{c}] must be a name or null")
                    if name is not None and not occ[r, c]:
                        raise ConfigError(f"{source}: types[{r}][{c}] names a tube but the slot is empty")
                    types[r, c] = name
        return cls(occ.astype(bool), types)


def load_state(path: str | os.PathLike[str], rack: RackModel | None = None) -> RackState:
    from cellsight.core.files import read_json

    p = Path(path)
    d = read_json(p, "no such state file (see docs/hardware.md for the state.json format)")
    return RackState.from_json(d, rack, str(p))


def save_state(state: RackState, path: str | os.PathLike[str], rack_name: str | None = None) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(state.to_json(rack_name), indent=1) + "\n")
    return p


def random_state(rack: RackModel, tubes: int, seed: int, type_names: list[str] | None = None) -> RackState:
    """A state with ``tubes`` tubes in random slots (seeded), types drawn from ``type_names`` when given."""
    n = rack.rows * rack.cols
    if not 0 <= tubes <= n:
        raise InputError(f"cannot place {tubes} tubes in a rack of {n} slots")
    rng = np.random.default_rng([seed, 41])
    s = RackState.empty(rack.rows, rack.cols)
    for i in rng.choice(n, tubes, replace=False):
        r, c = divmod(int(i), rack.cols)
        s.occupancy[r, c] = True
        if type_names:
            s.types[r, c] = type_names[int(rng.integers(len(type_names)))]
    return s
