"""The one model cache (models/runtime.py): every loaded model of every cell goes through ``cached_model``."""

from __future__ import annotations

import pytest

from cellsight.core.errors import InputError
from cellsight.models import runtime


@pytest.fixture(autouse=True)
def _empty_cache():
    runtime.clear_cache()
    yield
    runtime.clear_cache()


def test_loads_once_per_kind_and_key():
    calls = []

    def load():
        calls.append(1)
        return object()

    a = runtime.cached_model("k", "x", load)
    assert runtime.cached_model("k", "x", load) is a and len(calls) == 1
    assert runtime.cached_model("other", "x", load) is not a and len(calls) == 2


def test_least_recently_used_is_dropped(monkeypatch):
    monkeypatch.setattr(runtime, "CACHE_SIZE", 2)
    a = runtime.cached_model("k", 1, object)
    runtime.cached_model("k", 2, object)
    assert runtime.cached_model("k", 1, object) is a  # 1 is now the most recent
    runtime.cached_model("k", 3, object)  # drops 2
    assert runtime.cached_model("k", 1, object) is a
    assert len(runtime._CACHE) == 2 and ("k", 2) not in runtime._CACHE


def test_a_failed_load_caches_nothing(tmp_path):
    with pytest.raises(InputError, match="model file not found"):
        runtime.cached_model("onnx", "missing", lambda: runtime.OnnxModel(tmp_path / "missing.onnx"))
    assert ("onnx", "missing") not in runtime._CACHE


def test_shipped_models_share_one_session():
    from cellsight.cells.tuberack.learned import SLOT_MODEL_FILE

    assert runtime.shipped(SLOT_MODEL_FILE) is runtime.shipped(SLOT_MODEL_FILE)
