"""Fixtures of the service tests (helpers in service_helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from service_helpers import start_server  # noqa: E402


@pytest.fixture(scope="session")
def rack_frame(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated tube-rack global view (848x480 D405-like)."""
    from cellsight.sim.scenes.tuberack import TubeRackConfig, write_tuberack_scan

    out = tmp_path_factory.mktemp("svc_rack")
    write_tuberack_scan(out / "scan", 11, 0, TubeRackConfig(tubes=(20, 20), types=(2, 2)))
    return out / "scan" / "global"


@pytest.fixture()
def server(tmp_path: Path):
    from cellsight.service.vision import ServiceConfig

    run = start_server(ServiceConfig(data=tmp_path / "data", seed=3))
    yield run
    run.stop()
