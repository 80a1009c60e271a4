"""One small wrapper that loads and runs any of our shipped ONNX models with onnxruntime (CPU)."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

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


@lru_cache(maxsize=8)
def shipped(name: str) -> OnnxModel:
    """A model shipped in ``cellsight/models/<name>`` (cached per process)."""
    return OnnxModel(MODELS_DIR / name)
