"""Local correlation (cost volume) in pure PyTorch, as used by PWC-Net and UFlow.

For every pixel of the first feature map and every displacement (dx, dy) in [-r, r]^2 the cost is the mean
over channels of f1(p) * f2(p + (dx, dy)), zero outside the frame. The (2r+1)^2 output channels are ordered
row-major over (dy, dx), dy slowest.

:func:`cost_volume` is a custom autograd function: its forward writes each displacement straight into the
output and saves only the two inputs, and its backward accumulates in place into two gradient buffers. Plain
autograd through the (2r+1)^2 shifted slices (:func:`cost_volume_naive`) instead keeps a graph node per
shift and materialises a zero-padded full-size gradient for every one of them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["cost_volume", "cost_volume_naive"]


class _CostVolume(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f1: Tensor, f2: Tensor, r: int) -> Tensor:
        b, c, h, w = f1.shape
        padded = F.pad(f2, (r, r, r, r))
        k = 2 * r + 1
        out = f1.new_empty(b, k * k, h, w)
        for dy in range(k):
            for dx in range(k):
                torch.sum(f1 * padded[:, :, dy:dy + h, dx:dx + w], 1, out=out[:, dy * k + dx])
        out.div_(c)
        ctx.save_for_backward(f1, padded)
        ctx.r = r
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        f1, padded = ctx.saved_tensors
        r = ctx.r
        b, c, h, w = f1.shape
        k = 2 * r + 1
        grad = grad / c
        g1 = torch.zeros_like(f1) if ctx.needs_input_grad[0] else None
        g2 = torch.zeros_like(padded) if ctx.needs_input_grad[1] else None
        for dy in range(k):
            for dx in range(k):
                gk = grad[:, dy * k + dx:dy * k + dx + 1]
                if g1 is not None:
                    g1.addcmul_(gk, padded[:, :, dy:dy + h, dx:dx + w])
                if g2 is not None:
                    g2[:, :, dy:dy + h, dx:dx + w].addcmul_(gk, f1)
        if g2 is not None:
            g2 = g2[:, :, r:r + h, r:r + w]
        return g1, g2, None


def cost_volume(f1: Tensor, f2: Tensor, max_displacement: int = 4) -> Tensor:
    """(B, (2r+1)^2, H, W) cost volume of two (B, C, H, W) feature maps, r = ``max_displacement``.

    Differentiable in both inputs (custom backward, see the module docstring); equal to
    :func:`cost_volume_naive` up to float rounding.
    """
    if f1.shape != f2.shape or f1.ndim != 4:
        raise ValueError(f"cost_volume needs two (B, C, H, W) maps of one shape, got {tuple(f1.shape)} and "
                         f"{tuple(f2.shape)}")
    if torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling():
        return cost_volume_naive(f1, f2, max_displacement)  # exporters and compilers: plain ops only
    if not (torch.is_grad_enabled() and (f1.requires_grad or f2.requires_grad)):
        # Inference: the shifted-slice loop is as fast, and no graph is built either way.
        with torch.no_grad():
            return cost_volume_naive(f1, f2, max_displacement)
    return _CostVolume.apply(f1, f2, int(max_displacement))


def cost_volume_naive(f1: Tensor, f2: Tensor, max_displacement: int = 4) -> Tensor:
    """The same cost volume as a loop over the (2r+1)^2 shifted slices with plain autograd (the reference
    and the benchmark baseline)."""
    r = max_displacement
    h, w = f1.shape[-2:]
    padded = F.pad(f2, (r, r, r, r))
    out = [(f1 * padded[:, :, dy:dy + h, dx:dx + w]).mean(1) for dy in range(2 * r + 1) for dx in range(2 * r + 1)]
    return torch.stack(out, 1)
