"""A MaskNet model folder's ONNX weights back into PyTorch, for fine-tuning a model that was shipped as ONNX only.

The exporter folds each BatchNorm into the convolution before it (``W' = W * g / sqrt(var + eps)``, ``b' = beta -
mean * g / sqrt(var + eps)``) and renames those weights. ``masknet_from_onnx`` undoes that:

1. the folder's config builds the PyTorch model; weights the export kept by name are copied by name;
2. the folded convolutions are found by exporting the fresh model the same way: the k-th Conv node of both graphs
   is the same layer (same code and config), and the fresh export's folded weight identifies its module (its values
   are the module's weights over ``sqrt(1 + eps)``);
3. each BatchNorm is re-initialised from data: with the folded weights in place and the BatchNorm an identity plus
   the folded bias, the model computes exactly the exported function; its inputs' per-channel mean and variance over
   ``frames`` become the running statistics, and ``gamma = sqrt(var + eps)``, ``beta = mean + b'`` keep the function
   unchanged in eval mode and close to it in training mode (batch statistics near the running ones);
4. a parity check against onnxruntime on a frame refuses anything that does not reproduce the export.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cellsight.core.errors import InputError
from cellsight.segment.masknet.config import MaskNetConfig

#: Largest accepted difference between the rebuilt model and the ONNX file (relative to the output's scale).
PARITY_TOLERANCE = 1e-3


def _conv_bn_pairs(model: Any) -> list[tuple[Any, Any]]:
    """(Conv2d, BatchNorm2d) pairs that follow each other in a Sequential; every BatchNorm must be in one."""
    import torch.nn as nn

    pairs = []
    for mod in model.modules():
        if isinstance(mod, nn.Sequential):
            kids = list(mod.children())
            pairs += [(a, b) for a, b in zip(kids, kids[1:])
                      if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d)]
    n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    if len(pairs) != n_bn:
        raise InputError(f"{n_bn - len(pairs)} BatchNorm layer(s) do not follow a convolution; cannot unfold")
    return pairs


def _conv_nodes(path: Path) -> tuple[list[tuple[str, str | None]], dict[str, np.ndarray]]:
    """(weight, bias) initializer names of every Conv node in graph order, and the initializers."""
    import onnx
    from onnx import numpy_helper

    try:
        m = onnx.load(str(path))
    except Exception as e:  # noqa: BLE001 - a missing, truncated or foreign file
        raise InputError(f"{path}: not a loadable ONNX model ({e.__class__.__name__})") from None
    init = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    convs = [(n.input[1], n.input[2] if len(n.input) > 2 else None) for n in m.graph.node if n.op_type == "Conv"]
    return convs, init


def masknet_from_onnx(folder: str | Path, frames: Sequence[Any], seed: int = 0) -> tuple[Any, MaskNetConfig]:
    """(PyTorch MaskNet, its config) with the weights of ``folder``'s masknet.onnx (see the module docstring).
    ``frames``: InstanceTargets (a few training frames) for the BatchNorm statistics and the parity check."""
    import torch

    from cellsight.segment.masknet.model import build_masknet
    from cellsight.train.masknet import _parity, export_onnx, to_batch

    folder = Path(folder)
    try:
        cfg = MaskNetConfig.from_dict(json.loads((folder / "masknet.json").read_text())["config"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"{folder / 'masknet.json'}: not a MaskNet model config ({e.__class__.__name__})") from None
    if not frames:
        raise InputError("unfolding BatchNorm needs at least one frame")
    torch.manual_seed(seed)
    model = build_masknet(cfg).eval()
    pairs = _conv_bn_pairs(model)
    shipped, s_init = _conv_nodes(folder / "masknet.onnx")
    with tempfile.TemporaryDirectory() as tmp:
        export_onnx(model, cfg, Path(tmp) / "fresh.onnx")
        fresh, f_init = _conv_nodes(Path(tmp) / "fresh.onnx")
    if len(fresh) != len(shipped):
        raise InputError(f"{folder / 'masknet.onnx'}: {len(shipped)} convolutions, but its config builds "
                         f"{len(fresh)}")
    state = model.state_dict()
    with torch.no_grad():
        for name, value in s_init.items():  # weights the export kept by name
            if name in state and tuple(state[name].shape) == value.shape:
                state[name].copy_(torch.from_numpy(value.copy()))
        folded: dict[int, tuple[Any, np.ndarray]] = {}  # id(bn) -> (bn, folded bias)
        for (sw, sb), (fw, _) in zip(shipped, fresh, strict=True):
            if fw in state:
                continue  # a convolution without BatchNorm: copied by name above
            w_fresh = f_init[fw]
            match = [(c, b) for c, b in pairs if tuple(c.weight.shape) == w_fresh.shape and np.allclose(
                c.weight.numpy() / np.sqrt(1 + b.eps), w_fresh, rtol=1e-4, atol=1e-7)]
            if len(match) != 1 or s_init[sw].shape != w_fresh.shape or sb is None:
                raise InputError(f"{folder / 'masknet.onnx'}: cannot place folded convolution {sw}")
            conv, bn = match[0]
            conv.weight.copy_(torch.from_numpy(s_init[sw].copy()))
            folded[id(bn)] = (bn, s_init[sb].copy())
        if len(folded) != len(pairs):
            raise InputError(f"{folder / 'masknet.onnx'}: {len(folded)} folded convolutions for {len(pairs)} "
                             "BatchNorm layers")
        stats: dict[int, list[Any]] = {}
        for bn, bias in folded.values():  # identity + folded bias: the exported function exactly
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(bias))

        def hook(mod: Any, inp: tuple[Any, ...], _out: Any) -> None:
            x = inp[0].detach().double()
            stats.setdefault(id(mod), []).append((x.mean((0, 2, 3)), (x * x).mean((0, 2, 3)), x[:, 0].numel()))

        handles = [bn.register_forward_hook(hook) for bn, _ in folded.values()]
        try:
            for s in frames:
                rgb, xyz, _ = to_batch([s], cfg)
                model(rgb, xyz)
        finally:
            for h in handles:
                h.remove()
        for key, (bn, bias) in folded.items():
            n = sum(c for _, _, c in stats[key])
            mean = sum(m * c for m, _, c in stats[key]) / n
            var = (sum(q * c for _, q, c in stats[key]) / n - mean * mean).clamp_min(1e-6)
            bn.running_mean.copy_(mean.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.copy_((mean + torch.from_numpy(bias).double()).float())
    model.eval()
    diff = _parity(model, cfg, folder / "masknet.onnx", frames[0])
    rgb, xyz, _ = to_batch([frames[0]], cfg)
    with torch.no_grad():
        scale = max(float(o.abs().max()) for o in model(rgb, xyz))
    if not diff <= PARITY_TOLERANCE * max(scale, 1.0):
        raise InputError(f"{folder / 'masknet.onnx'}: the rebuilt model differs from the ONNX by {diff:.3g}")
    return model, cfg


def weights_from_onnx(folder: str | Path, frames: Sequence[Any], out: str | Path | None = None) -> Path:
    """Write ``folder``'s ONNX weights as ``masknet.pt`` (``out``, default beside it) for ``--init`` / fine-tuning."""
    from cellsight.train.masknet import WEIGHTS_FILE, write_weights

    folder = Path(folder)
    model, cfg = masknet_from_onnx(folder, frames)
    try:
        history = json.loads((folder / "metrics.json").read_text()).get("history", [])
    except (OSError, ValueError):
        history = []
    return write_weights(model, cfg, Path(out) if out else folder / WEIGHTS_FILE, len(history), history)
