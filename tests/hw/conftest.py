"""Small simulated cells for the hardware tests: 160x120 depth-only renders of the standard rack."""

from __future__ import annotations

from dataclasses import replace

import pytest

from cellsight.core.rack import RackModel
from cellsight.hw.sim import SimArm, SimCamera, SimRackWorld, get_setting
from cellsight.hw.state import random_state

SMALL = replace(get_setting("train"), image_size=(160, 120), rgb=False)


@pytest.fixture
def rack() -> RackModel:
    return RackModel.standard()


def _make_cell(rack: RackModel, seed: int = 3, tubes: int = 12, fail_at: int | None = None, moves=(),
               picked=None):
    world = SimRackWorld(rack, random_state(rack, tubes, seed), seed, SMALL)
    for src, dst in moves:
        world.put(tuple(dst), world.remove(tuple(src)))
    held = world.remove(tuple(picked)) if picked is not None else None
    arm = SimArm(world, fail_at=fail_at, holding=held)
    return world, SimCamera(world, arm), arm


@pytest.fixture
def make_cell():
    """Factory: (world, camera, arm) as the CLI builds them, replaying completed ``moves`` like a resumed run."""
    return _make_cell
