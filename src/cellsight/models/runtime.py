"""One small wrapper that loads and runs any of our shipped ONNX models with onnxruntime (CPU)."""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cellsight.core.errors import InputError

MODELS_DIR = Path(__file__).resolve().parent


class OnnxModel:
    """``OnnxModel(path).run(x)`` -> first output as a NumPy array. Sessions use all cores of this machine."""

    def __init__(self, path: str | os.PathLike[str], threads: int | None = None):
        import onnxruntime as ort

        p = Path(path)
        if not p.is_file():
            raise InputError(f"{p}: model file not found (train it with `cellsight train ...`)")
        opts = ort.SessionOptions()
        # No busy-waiting after a run: spinning threads would steal the cores from the NumPy/OpenCV work around it.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for corrupt files
            raise InputError(f"{p}: not a loadable ONNX model ({e.__class__.__name__})") from None
        self.input_name = self.session.get_inputs()[0].name
        self.path = p

    def run(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: np.ascontiguousarray(x, dtype=np.float32)})[0]


T = TypeVar("T")

#: Loaded models kept per process (ONNX sessions, their wrappers): enough for every cell's models at once.
CACHE_SIZE = 16
_CACHE: OrderedDict[tuple[str, Hashable], Any] = OrderedDict()
_LOCK = threading.Lock()


def cached_model(kind: str, key: Hashable, load: Callable[[], T]) -> T:
    """The one model cache: ``load()`` once per (``kind``, ``key``) and process, least recently used dropped past
    ``CACHE_SIZE``. Paths in keys should be resolved by the caller so two spellings share one session. A load that
    raises caches nothing."""
    k = (kind, key)
    with _LOCK:
        if k in _CACHE:
            _CACHE.move_to_end(k)
            return _CACHE[k]
    model = load()
    with _LOCK:
        _CACHE[k] = model
        _CACHE.move_to_end(k)
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    return model


def clear_cache() -> None:
    """Forget every loaded model (tests; a long-running process after its model files changed)."""
    with _LOCK:
        _CACHE.clear()


def shipped(name: str) -> OnnxModel:
    """A model shipped in ``cellsight/models/<name>`` (cached per process)."""
    return cached_model("onnx", str(MODELS_DIR / name), lambda: OnnxModel(MODELS_DIR / name))
