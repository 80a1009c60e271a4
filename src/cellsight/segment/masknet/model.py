"""MaskNet in PyTorch (imported by training and export only; inference runs the exported ONNX graph).

Structure, following the depalletizing paper:

- **Branches**: one per modality (RGB, and the XYZ map: back-projected camera coordinates, pixel-aligned with RGB).
  A ViT branch embeds ``patch x patch`` patches (a learned position embedding, interpolated when the input size
  changes) and runs ``depth`` pre-norm transformer layers; the tokens after each layer in ``taps`` go through a
  **URD** module: drop the class token, a linear layer to ``urd_channels * (patch/2)^2`` per token, reshape to an
  H/2 x W/2 x ``urd_channels`` map (pixel shuffle). The taps' maps are concatenated, a 1x1 conv mixes them, and
  strided 3x3 convs build the pyramid at strides 4, 8, 16, 32. The ``cnn`` ablation builds the same pyramid with
  plain strided conv blocks instead.
- **AFF** (attentional feature fusion) blends the two pyramids level by level: M = sigmoid(local(X + Y) +
  global(X + Y)), fused = 2 (X * M + Y * (1 - M)); ``local`` is a 1x1 bottleneck conv per pixel, ``global`` the same
  on the globally pooled statistics. Ablations: ``add`` (X + Y) and ``concat`` (1x1 conv of [X, Y]).
- **Neck**: YOLO-style top-down then bottom-up path (upsample / strided conv + concat + conv block) over strides 8,
  16, 32.
- **DAN** modules refine the head inputs at ``dan_levels``: spatial self-attention (query/key at C/8) and channel
  self-attention, each added back with a learnable weight (alpha, beta) initialised to zero.
- **Head**: decoupled per level: class logits, box (left, top, right, bottom distances from the cell centre, in
  stride units through softplus) and ``n_masks`` mask coefficients; **prototypes** at stride 4 from the neck's
  stride-8 output upsampled and the fused stride-4 map (``proto_stride=2``: then upsampled once more and joined
  with a shallow stride-2 conv on the raw inputs). Masks are sigmoid(coefficients . prototypes).

``forward`` returns (cls_logits (B, A, C), boxes_xyxy (B, A, 4) input pixels, coefficients (B, A, K),
prototypes (B, K, H/s, W/s), s = ``proto_stride``); A runs over the anchor points of strides 8, 16, 32
(``anchor_points``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from cellsight.segment.masknet.config import MaskNetConfig

STRIDES = (8, 16, 32)


def conv_bn(cin: int, cout: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, k // 2, bias=False), nn.BatchNorm2d(cout), nn.SiLU(inplace=True))


class Block(nn.Module):
    """Two 3x3 conv-BN-SiLU with a residual (a light stand-in for YOLO11's C3k2 block)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.inp = conv_bn(cin, cout, 1)
        self.body = nn.Sequential(conv_bn(cout, cout), conv_bn(cout, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.inp(x)
        return x + self.body(x)


class TransformerLayer(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.n1, self.n2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        hid = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hid), nn.GELU(), nn.Linear(hid, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.n1(x)).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        x = x + self.proj(a)
        return x + self.mlp(self.n2(x))


class URD(nn.Module):
    """Tokens (B, 1 + h*w, d) -> (B, c, h*r, w*r) map at H/2 (r = patch / 2): drop the class token, linear,
    pixel-shuffle reshape."""

    def __init__(self, dim: int, channels: int, patch: int):
        super().__init__()
        self.r = patch // 2
        self.channels = channels
        self.lin = nn.Linear(dim, channels * self.r * self.r)

    def forward(self, tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
        t = self.lin(tokens[:, 1:])  # (B, h*w, c*r*r)
        b = t.shape[0]
        t = t.transpose(1, 2).reshape(b, self.channels * self.r * self.r, h, w)
        return F.pixel_shuffle(t, self.r)


class ViTBranch(nn.Module):
    def __init__(self, cin: int, cfg: MaskNetConfig):
        super().__init__()
        self.cfg = cfg
        p, d = cfg.patch, cfg.dim
        w, h = cfg.input_size
        self.grid = (h // p, w // p)
        self.embed = nn.Conv2d(cin, d, p, p)
        self.cls = nn.Parameter(torch.zeros(1, 1, d))
        self.pos = nn.Parameter(torch.randn(1, 1 + self.grid[0] * self.grid[1], d) * 0.02)
        self.layers = nn.ModuleList(TransformerLayer(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d)
        self.urds = nn.ModuleList(URD(d, cfg.urd_channels, p) for _ in cfg.taps)
        c = cfg.widths
        self.mix = conv_bn(cfg.urd_channels * len(cfg.taps), c[0], 1)
        self.down = nn.ModuleList([conv_bn(c[0], c[0], 3, 2)] + [conv_bn(c[i], c[i + 1], 3, 2) for i in range(3)])

    def _pos(self, h: int, w: int) -> torch.Tensor:
        if (h, w) == self.grid:
            return self.pos
        g = self.pos[:, 1:].reshape(1, *self.grid, -1).permute(0, 3, 1, 2)
        g = F.interpolate(g, size=(h, w), mode="bicubic", align_corners=False).permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([self.pos[:, :1], g], 1)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        t = self.embed(x)
        b, d, h, w = t.shape
        t = torch.cat([self.cls.expand(b, -1, -1), t.flatten(2).transpose(1, 2)], 1) + self._pos(h, w)
        maps = []
        for i, layer in enumerate(self.layers, start=1):
            t = layer(t)
            if i in self.cfg.taps:
                tt = self.norm(t) if i == self.cfg.depth else t
                maps.append(self.urds[len(maps)](tt, h, w))
        f = self.mix(torch.cat(maps, 1))  # stride 2
        feats = []
        for down in self.down:
            f = down(f)
            feats.append(f)
        return feats  # strides 4, 8, 16, 32


class CNNBranch(nn.Module):
    """Ablation: a plain strided conv pyramid with the same output widths."""

    def __init__(self, cin: int, cfg: MaskNetConfig):
        super().__init__()
        c = cfg.widths
        self.stem = nn.Sequential(conv_bn(cin, c[0] // 2, 3, 2), conv_bn(c[0] // 2, c[0], 3, 2), Block(c[0], c[0]))
        self.stages = nn.ModuleList(nn.Sequential(conv_bn(c[i], c[i + 1], 3, 2), Block(c[i + 1], c[i + 1]))
                                    for i in range(3))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f = self.stem(x)
        feats = [f]
        for s in self.stages:
            f = s(f)
            feats.append(f)
        return feats


class AFF(nn.Module):
    def __init__(self, c: int, r: int = 4):
        super().__init__()
        m = max(c // r, 8)
        self.local = nn.Sequential(nn.Conv2d(c, m, 1, bias=False), nn.BatchNorm2d(m), nn.ReLU(inplace=True),
                                   nn.Conv2d(m, c, 1, bias=False), nn.BatchNorm2d(c))
        # the global branch works on one pooled vector per image: no BatchNorm (batch statistics of 1x1 maps)
        self.glob = nn.Sequential(nn.Conv2d(c, m, 1), nn.ReLU(inplace=True), nn.Conv2d(m, c, 1))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        s = x + y
        m = torch.sigmoid(self.local(s) + self.glob(s.mean((2, 3), keepdim=True)))
        return 2 * (x * m + y * (1 - m))


class Fuse(nn.Module):
    def __init__(self, c: int, kind: str):
        super().__init__()
        self.kind = kind
        if kind == "aff":
            self.op = AFF(c)
        elif kind == "concat":
            self.op = conv_bn(2 * c, c, 1)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if self.kind == "aff":
            return self.op(x, y)
        if self.kind == "concat":
            return self.op(torch.cat([x, y], 1))
        return x + y


class DAN(nn.Module):
    """Dual attention: position (spatial) + channel self-attention, each scaled by a zero-initialised weight."""

    def __init__(self, c: int):
        super().__init__()
        q = max(c // 8, 4)
        self.q, self.k, self.v = nn.Conv2d(c, q, 1), nn.Conv2d(c, q, 1), nn.Conv2d(c, c, 1)
        self.alpha = nn.Parameter(torch.zeros(1))
        self.beta = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        q = self.q(x).flatten(2).transpose(1, 2)  # (B, N, q)
        k = self.k(x).flatten(2).transpose(1, 2)
        v = self.v(x).flatten(2).transpose(1, 2)  # (B, N, C)
        pam = F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1),
                                             scale=1.0).squeeze(1)  # DANet: softmax(Q K^T) V, no 1/sqrt(d)
        pam = pam.transpose(1, 2).reshape(b, c, h, w)
        f = x.flatten(2)  # (B, C, N)
        energy = f @ f.transpose(1, 2)
        att = torch.softmax(energy.amax(-1, keepdim=True) - energy, -1)  # DANet's channel attention
        cam = (att @ f).reshape(b, c, h, w)
        return x + self.alpha * pam + self.beta * cam


class Neck(nn.Module):
    """Top-down then bottom-up over strides 8, 16, 32 (YOLO's PAN), widths of the pyramid."""

    def __init__(self, widths: tuple[int, int, int, int]):
        super().__init__()
        _, c3, c4, c5 = widths
        self.td4 = Block(c5 + c4, c4)
        self.td3 = Block(c4 + c3, c3)
        self.d3 = conv_bn(c3, c3, 3, 2)
        self.bu4 = Block(c3 + c4, c4)
        self.d4 = conv_bn(c4, c4, 3, 2)
        self.bu5 = Block(c4 + c5, c5)

    def forward(self, p3: torch.Tensor, p4: torch.Tensor, p5: torch.Tensor) -> list[torch.Tensor]:
        t4 = self.td4(torch.cat([F.interpolate(p5, size=p4.shape[-2:], mode="nearest"), p4], 1))
        n3 = self.td3(torch.cat([F.interpolate(t4, size=p3.shape[-2:], mode="nearest"), p3], 1))
        n4 = self.bu4(torch.cat([self.d3(n3), t4], 1))
        n5 = self.bu5(torch.cat([self.d4(n4), p5], 1))
        return [n3, n4, n5]


class Head(nn.Module):
    def __init__(self, cin: int, cfg: MaskNetConfig):
        super().__init__()
        w = cfg.head_width

        def branch(cout: int) -> nn.Sequential:
            convs = [conv_bn(cin if i == 0 else w, w) for i in range(cfg.head_convs)]
            return nn.Sequential(*convs, nn.Conv2d(w, cout, 1))

        self.cls, self.box, self.coef = branch(cfg.num_classes), branch(4), branch(cfg.n_masks)
        nn.init.constant_(self.cls[-1].bias, -math.log((1 - 0.01) / 0.01))  # prior p = 0.01

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.cls(x), self.box(x), self.coef(x)


def anchor_points(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (A, 2) in input pixels and their strides (A,), over strides 8, 16, 32 in that order."""
    pts, strides = [], []
    for s in STRIDES:
        ys, xs = np.mgrid[0:height // s, 0:width // s]
        pts.append(np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], 1) * s)
        strides.append(np.full(xs.size, s, np.float32))
    return np.concatenate(pts).astype(np.float32), np.concatenate(strides)


class MaskNet(nn.Module):
    def __init__(self, cfg: MaskNetConfig):
        super().__init__()
        self.cfg = cfg
        branch = ViTBranch if cfg.backbone == "vit" else CNNBranch
        self.rgb = branch(3, cfg)
        self.xyz = branch(3, cfg) if cfg.uses_xyz else None
        c = cfg.widths
        self.fuse = nn.ModuleList(Fuse(ci, cfg.fusion) for ci in c) if cfg.uses_xyz else None
        self.neck = Neck(c)
        self.dans = nn.ModuleDict({str(s): DAN(ci) for s, ci in zip(STRIDES, c[1:]) if cfg.dan and s in cfg.dan_levels})
        self.heads = nn.ModuleList(Head(ci, cfg) for ci in c[1:])
        k = cfg.n_masks
        self.proto_in = conv_bn(c[1], c[0], 1)
        if cfg.proto_stride == 2:
            # fine prototypes: the stride-4 features upsampled and joined with a shallow stride-2 stem on the raw
            # inputs (RGB and XYZ edges), so mask borders are placed at twice the resolution
            c2 = max(c[0] // 2, 8)
            self.proto = nn.Sequential(conv_bn(c[0], c[0]), conv_bn(c[0], c2, 1))
            self.stem = conv_bn(6 if cfg.uses_xyz else 3, c2, 3, 2)
            self.fine = nn.Sequential(conv_bn(c2, c2), nn.Conv2d(c2, k, 1))
        else:
            self.proto = nn.Sequential(conv_bn(c[0], c[0]), conv_bn(c[0], c[0]), nn.Conv2d(c[0], k, 1))
        pts, strides = anchor_points(*cfg.input_size)
        self.register_buffer("points", torch.from_numpy(pts), persistent=False)
        self.register_buffer("strides", torch.from_numpy(strides)[:, None], persistent=False)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1) * 255, persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1) * 255, persistent=False)

    def forward(self, rgb: torch.Tensor, xyz: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``rgb`` (B, 3, H, W) 0-255 floats; ``xyz`` (B, 3, H, W) normalised XYZ (``segment.data.normalise_xyz``)."""
        x_rgb = (rgb - self.mean) / self.std
        f = self.rgb(x_rgb)
        if self.xyz is not None:
            g = self.xyz(xyz)
            f = [fu(a, b) for fu, a, b in zip(self.fuse, f, g)]
        p2, p3, p4, p5 = f
        levels = self.neck(p3, p4, p5)
        cls, box, coef = [], [], []
        for s, x, head in zip(STRIDES, levels, self.heads):
            if str(s) in self.dans:
                x = self.dans[str(s)](x)
            c, b, m = head(x)
            cls.append(c.flatten(2))
            box.append(b.flatten(2))
            coef.append(m.flatten(2))
        cls = torch.cat(cls, 2).transpose(1, 2)
        ltrb = F.softplus(torch.cat(box, 2).transpose(1, 2)) * self.strides
        boxes = torch.cat([self.points - ltrb[..., :2], self.points + ltrb[..., 2:]], -1)
        coef = torch.cat(coef, 2).transpose(1, 2)
        up = F.interpolate(self.proto_in(levels[0]), size=p2.shape[-2:], mode="bilinear", align_corners=False)
        protos = self.proto(up + p2)
        if self.cfg.proto_stride == 2:
            raw = torch.cat([x_rgb, xyz], 1) if self.xyz is not None else x_rgb
            fine = F.interpolate(protos, scale_factor=2.0, mode="bilinear", align_corners=False) + self.stem(raw)
            protos = self.fine(fine)
        return cls, boxes, coef, protos


def build_masknet(cfg: MaskNetConfig) -> MaskNet:
    return MaskNet(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
