"""MaskNet: RGB + XYZ instance segmentation (dual ViT + URD, AFF fusion, DAN-refined YOLO-style head)."""

from cellsight.segment.masknet.config import ABLATIONS, LITE, PAPER, PRESETS, MaskNetConfig, get_config

__all__ = ["ABLATIONS", "LITE", "PAPER", "PRESETS", "MaskNetConfig", "get_config"]
