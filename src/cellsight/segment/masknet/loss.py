"""MaskNet training loss: YOLO11's task-aligned assignment, then class (BCE on IoU-aware targets), box (GIoU) and
mask (per-pixel BCE + dice inside the ground-truth box, at prototype resolution) terms.

Assignment per image: an anchor point is a candidate for a ground-truth instance when it lies on the instance's
mask (thin or diagonal parts keep only anchors on the part itself, unlike a box test); among candidates the ``topk``
with the largest alignment ``score^alpha * IoU^beta`` are positives; an anchor claimed by several instances goes to
the one its box overlaps most. Class targets are the alignment normalised per instance to its best IoU. Anchors on
*ignored* instances (e.g. shafts less than half visible) get no class loss: neither positives nor negatives.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cellsight.segment.masknet.config import MaskNetConfig


@dataclass
class Target:
    """One image's ground truth at the model's input size: boxes (n, 4) xyxy px, classes (n,), masks (n, H, W)
    float/bool, ``ignore`` (H, W) bool or None."""

    boxes: torch.Tensor
    classes: torch.Tensor
    masks: torch.Tensor
    ignore: torch.Tensor | None = None


def box_iou_pairwise(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(n, 4) x (m, 4) xyxy -> (n, m) IoU."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(-1)
    return inter / (area_a[:, None] + area_b[None] - inter + 1e-9)


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Element-wise GIoU of (P, 4) boxes."""
    lt, rb = torch.maximum(a[:, :2], b[:, :2]), torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = (a[:, 2:] - a[:, :2]).prod(-1) + (b[:, 2:] - b[:, :2]).prod(-1) - inter + 1e-9
    hull = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])).prod(-1) + 1e-9
    iou = inter / union
    return iou - (hull - union) / hull


def sample_masks(masks: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(n, H, W) masks at (A, 2) pixel points -> (n, A) bool."""
    h, w = masks.shape[-2:]
    x = points[:, 0].long().clamp(0, w - 1)
    y = points[:, 1].long().clamp(0, h - 1)
    return masks[:, y, x] > 0.5


def assign(cfg: MaskNetConfig, cls: torch.Tensor, boxes: torch.Tensor, points: torch.Tensor, t: Target
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One image. Returns (gt index per anchor (A,), -1 for negatives; class target scores (A, C); candidate-free
    instances count). No gradients."""
    A, C = cls.shape
    n = len(t.boxes)
    gt_idx = torch.full((A,), -1, dtype=torch.long)
    scores_t = torch.zeros((A, C))
    if n == 0:
        return gt_idx, scores_t, torch.tensor(0)
    with torch.no_grad():
        inside = sample_masks(t.masks, points)  # (n, A)
        empty = ~inside.any(1)
        if empty.any():  # tiny instance between anchor points: its nearest stride-8 anchor to the box centre
            c = (t.boxes[empty, :2] + t.boxes[empty, 2:]) / 2
            d = torch.cdist(c, points)
            inside[empty, d.argmin(1)] = True
        s = torch.sigmoid(cls)[:, t.classes].T  # (n, A)
        iou = box_iou_pairwise(t.boxes, boxes)  # (n, A)
        align = s.pow(cfg.align_alpha) * iou.pow(cfg.align_beta) * inside
        k = min(cfg.topk, A)
        top = align.topk(k, dim=1).indices
        pos = torch.zeros_like(inside)
        pos.scatter_(1, top, True)
        pos &= inside
        multi = pos.sum(0) > 1
        if multi.any():
            best = (iou * pos).argmax(0)
            pos[:, multi] = False
            pos[best[multi], multi.nonzero().squeeze(1)] = True
        a_idx = pos.any(0)
        gt_idx[a_idx] = pos[:, a_idx].float().argmax(0)
        align = align * pos
        iou_p = iou * pos
        norm = align / (align.amax(1, keepdim=True) + 1e-9) * iou_p.amax(1, keepdim=True)  # (n, A)
        tgt = norm.amax(0)  # (A,)
        scores_t[a_idx, t.classes[gt_idx[a_idx]]] = tgt[a_idx]
    return gt_idx, scores_t, empty.sum()


def masknet_loss(cfg: MaskNetConfig, out: tuple[torch.Tensor, ...], points: torch.Tensor, targets: list[Target],
                 weights: tuple[float, float, float] = (1.0, 5.0, 5.0)) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss over the batch and its parts (cls, box, mask) as floats."""
    cls, boxes, coef, protos = out
    B, A, C = cls.shape
    K, ph, pw = protos.shape[1:]
    H, W = cfg.input_size[1], cfg.input_size[0]
    sx, sy = pw / W, ph / H
    l_cls = cls.new_zeros(())
    l_box = cls.new_zeros(())
    l_mask = cls.new_zeros(())
    norm_total = 0.0
    n_pos_total = 0
    for b in range(B):
        t = targets[b]
        gt_idx, scores_t, _ = assign(cfg, cls[b].detach(), boxes[b].detach(), points, t)
        w_cls = torch.ones((A, 1))
        if t.ignore is not None:
            ign = sample_masks(t.ignore[None].float(), points)[0] & (gt_idx < 0)
            w_cls[ign] = 0.0
        bce = F.binary_cross_entropy_with_logits(cls[b], scores_t, reduction="none") * w_cls
        norm = float(scores_t.sum().clamp(min=1.0))
        norm_total += norm
        l_cls = l_cls + bce.sum()
        pos = gt_idx >= 0
        if not pos.any():
            continue
        g = gt_idx[pos]
        wt = scores_t[pos].sum(1)
        l_box = l_box + ((1 - giou(boxes[b][pos], t.boxes[g])) * wt).sum()
        # masks at prototype resolution, inside the GT box
        small = F.interpolate(t.masks[None].float(), size=(ph, pw), mode="area")[0]  # (n, ph, pw)
        logits = (coef[b][pos] @ protos[b].reshape(K, -1)).reshape(-1, ph, pw)
        tm = small[g]
        bx = t.boxes[g] * torch.tensor([sx, sy, sx, sy])
        ys = torch.arange(ph, dtype=torch.float32)[None, :, None] + 0.5
        xs = torch.arange(pw, dtype=torch.float32)[None, None, :] + 0.5
        m = 1.0
        crop = ((xs >= bx[:, 0, None, None] - m) & (xs <= bx[:, 2, None, None] + m)
                & (ys >= bx[:, 1, None, None] - m) & (ys <= bx[:, 3, None, None] + m)).float()
        area = crop.sum((1, 2)).clamp(min=1.0)
        pix = F.binary_cross_entropy_with_logits(logits, tm, reduction="none") * crop
        p = torch.sigmoid(logits) * crop
        dice = 1 - (2 * (p * tm).sum((1, 2)) + 1) / (p.sum((1, 2)) + (tm * crop).sum((1, 2)) + 1)
        l_mask = l_mask + ((pix.sum((1, 2)) / area + dice) * wt).sum()
        n_pos_total += int(pos.sum())
    norm_total = max(norm_total, 1.0)
    parts = (l_cls / norm_total, l_box / norm_total, l_mask / norm_total)
    total = sum(w * p for w, p in zip(weights, parts))
    return total, {"cls": float(parts[0].detach()), "box": float(parts[1].detach()), "mask": float(parts[2].detach()),
                   "pos": n_pos_total}
