"""Depth Anything V2 (relative depth from RGB) through Hugging Face ``transformers``, from a local folder only.

cellsight never downloads weights: pass a folder holding ``config.json``, the weights and
``preprocessor_config.json`` (e.g. a snapshot of depth-anything/Depth-Anything-V2-Small-hf copied from a machine
with internet). Embed once, query many: construct once, then call ``relative_depth`` per image.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cellsight.core.errors import InputError, UsageError


class DepthAnything:
    """``DepthAnything(path).relative_depth(rgb)`` -> (H, W) float32 relative inverse depth (larger = nearer),
    resized to the input image. Affine-invariant: compare it after normalisation, not as metres."""

    def __init__(self, model_path: str | os.PathLike[str], threads: int | None = None):
        try:
            import torch
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation
        except ImportError:
            raise UsageError("Depth Anything needs the `depth` extra: pip install 'cellsight[depth]'") from None
        p = Path(model_path)
        if not (p / "config.json").is_file():
            raise InputError(f"{p}: not a local model folder (config.json missing); cellsight does not download "
                             "weights — copy a Depth Anything V2 snapshot here")
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        if threads:
            torch.set_num_threads(threads)
        try:
            self.processor = AutoImageProcessor.from_pretrained(str(p), local_files_only=True)
            self.model = AutoModelForDepthEstimation.from_pretrained(str(p), local_files_only=True).eval()
        except Exception as e:  # transformers / safetensors raise many types for a bad folder
            raise InputError(f"{p}: cannot load the model ({e.__class__.__name__}: {str(e)[:120]})") from None
        self._torch = torch

    def relative_depth(self, rgb: np.ndarray) -> np.ndarray:
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        inputs = self.processor(images=rgb, return_tensors="pt")
        with self._torch.no_grad():
            pred = self.model(**inputs).predicted_depth  # (1, h, w)
        out = self._torch.nn.functional.interpolate(pred[:, None], size=rgb.shape[:2], mode="bicubic",
                                                    align_corners=False)
        return out[0, 0].numpy().astype(np.float32)


def save_tiny_random(path: str | os.PathLike[str], image_size: int = 56, seed: int = 0) -> Path:
    """Write a tiny, randomly initialised Depth Anything model + processor to ``path`` (for tests and demos of
    the loading code; its outputs are meaningless)."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=image_size, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                              fusion_hidden_size=16, head_hidden_size=8, patch_size=14)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(p))
    DPTImageProcessor(do_resize=True, size={"height": image_size, "width": image_size}, keep_aspect_ratio=False,
                      ensure_multiple_of=14, do_pad=False).save_pretrained(str(p))
    return p
