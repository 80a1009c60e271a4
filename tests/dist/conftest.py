"""One local Ray cluster (2 CPUs) for the tests of this folder, started once and shut down after them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="package")
def ray_local():
    ray = pytest.importorskip("ray")
    from cellsight.dist.jobs import ray_session

    # The workers unpickle the test modules' job functions by name: give them this folder on their path (the
    # raylet and its workers inherit this process's environment).
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), *([old] if old else [])])
    try:
        with ray_session("local", workers=2):
            yield ray
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old
    assert not ray.is_initialized()
