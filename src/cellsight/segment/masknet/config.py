"""MaskNet configurations: every size of the model in one frozen dataclass (no torch import here).

``paper`` is the depalletizing paper's model (two ViT-20 branches, d = 768, patch 16, taps after layers 4/8/12/16/20,
960 x 960 input) for GPU users; ``lite`` keeps the same structure at a size that trains on 2 CPU cores in under an
hour. Ablation switches (the paper's Table 4): ``backbone="cnn"`` (a small conv net instead of ViT + URD),
``fusion="add"|"concat"`` instead of AFF, ``dan=False``, ``modalities="rgb"`` (one branch, no XYZ).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from cellsight.core.errors import UsageError

BACKBONES = ("vit", "cnn")
FUSIONS = ("aff", "add", "concat")
MODALITIES = ("rgbxyz", "rgb")


@dataclass(frozen=True)
class MaskNetConfig:
    name: str = "lite"
    class_names: tuple[str, ...] = ("camshaft",)
    input_size: tuple[int, int] = (384, 288)  # (W, H); both multiples of 32 and of the patch size
    backbone: str = "vit"
    fusion: str = "aff"
    dan: bool = True
    modalities: str = "rgbxyz"
    # ViT branch (each modality has its own)
    patch: int = 16
    dim: int = 96
    depth: int = 6
    heads: int = 3
    mlp_ratio: float = 2.0
    taps: tuple[int, ...] = (2, 4, 6)  # 1-based layers whose tokens feed the URD modules
    urd_channels: int = 8  # channels of each tap after the URD reshape to H/2 x W/2 (paper: 1024 = 16 x 8 x 8)
    # pyramid / neck / head
    widths: tuple[int, int, int, int] = (32, 48, 96, 160)  # channels at strides 4, 8, 16, 32
    dan_levels: tuple[int, ...] = (16, 32)  # strides whose head input is refined by a DAN module
    proto_stride: int = 2  # 4 (YOLO) or 2 (finer mask borders)
    n_masks: int = 16  # mask prototypes (and coefficients per detection)
    head_width: int = 48
    head_convs: int = 1  # 3x3 conv layers in each head branch (YOLO: 2)
    # training assignment (YOLO11's task-aligned assigner)
    topk: int = 10
    align_alpha: float = 0.5
    align_beta: float = 6.0
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise UsageError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.fusion not in FUSIONS:
            raise UsageError(f"fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.modalities not in MODALITIES:
            raise UsageError(f"modalities must be one of {MODALITIES}, got {self.modalities!r}")
        w, h = self.input_size
        for v in (w, h):
            if v % 32 or v % self.patch:
                raise UsageError(f"input size {w}x{h} must be a multiple of 32 and of the patch ({self.patch})")
        if self.patch % 2 or self.dim % self.heads:
            raise UsageError("patch must be even and dim a multiple of heads")
        if not self.taps or max(self.taps) > self.depth or min(self.taps) < 1:
            raise UsageError(f"taps {self.taps} must lie in 1..{self.depth}")
        if self.proto_stride not in (2, 4):
            raise UsageError(f"proto_stride must be 2 or 4, got {self.proto_stride}")
        if not set(self.dan_levels) <= {8, 16, 32}:
            raise UsageError("dan_levels are strides among 8, 16, 32")

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def uses_xyz(self) -> bool:
        return self.modalities == "rgbxyz"

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MaskNetConfig:
        d = dict(d)
        for k in ("class_names", "input_size", "taps", "widths", "dan_levels"):
            if k in d:
                d[k] = tuple(d[k])
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})

    def with_(self, **kw: Any) -> MaskNetConfig:
        return replace(self, **kw)


LITE = MaskNetConfig()
PAPER = MaskNetConfig(name="paper", input_size=(960, 960), dim=768, depth=20, heads=12, mlp_ratio=4.0,
                      taps=(4, 8, 12, 16, 20), urd_channels=16, widths=(64, 128, 256, 512), dan_levels=(8, 16, 32),
                      n_masks=32, head_width=128, head_convs=2, proto_stride=4)
#: lite at a square 640 x 640 input (YOLO's usual size): patch 32 keeps the ViT at 400 tokens per branch (lite has
#: 432), so attention stays cheap enough for >= 10 FPS on 2 CPU cores.
LITE640 = LITE.with_(name="lite640", input_size=(640, 640), patch=32)
PRESETS = {"lite": LITE, "lite640": LITE640, "paper": PAPER}

#: Table 4 ablations at lite scale: name -> overrides of the lite config.
ABLATIONS: dict[str, dict[str, Any]] = {
    "full": {},
    "cnn_backbone": {"backbone": "cnn"},
    "fusion_add": {"fusion": "add"},
    "fusion_concat": {"fusion": "concat"},
    "no_dan": {"dan": False},
    "rgb_only": {"modalities": "rgb"},
    "proto_stride4": {"proto_stride": 4},
}


def get_config(name: str, **overrides: Any) -> MaskNetConfig:
    """A preset (``lite`` | ``paper``) with an optional ablation (``name+ablation``, e.g. ``lite+no_dan``)."""
    base, _, abl = name.partition("+")
    if base not in PRESETS:
        raise UsageError(f"unknown MaskNet config {base!r}; choose one of {', '.join(PRESETS)}")
    if abl and abl not in ABLATIONS:
        raise UsageError(f"unknown ablation {abl!r}; choose one of {', '.join(ABLATIONS)}")
    cfg = PRESETS[base].with_(**ABLATIONS.get(abl, {}))
    return cfg.with_(name=name, **overrides) if abl or overrides else cfg
