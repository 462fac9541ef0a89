"""Local correlation (cost volume) in pure PyTorch, as used by PWC-Net and UFlow.

For every pixel of the first feature map and every displacement (dx, dy) in [-r, r]^2 the cost is the mean
over channels of f1(p) * f2(p + (dx, dy)), zero outside the frame. The (2r+1)^2 output channels are ordered
row-major over (dy, dx), dy slowest.

:func:`cost_volume` computes it as banded matrix products: for each vertical displacement dy, the image
rows are cut into tiles of ``TILE`` pixels, and one batched matmul multiplies each tile of f1 (T x C) with
the T + 2r pixels of f2 it can reach (C x (T + 2r)); the 2r + 1 diagonals of that T x (T + 2r) product are
the costs of the 2r + 1 horizontal displacements. This does (T + 2r) / (2r + 1) times the multiply-adds of
the shifted-slice loop (2.7x for r = 4, T = 16) but in (2r + 1) large matmuls instead of (2r + 1)^2
elementwise products and reductions over the channels, each of which read and wrote the whole feature map
(for the speed-up at UFlow's finest level, in float32 and bfloat16, see ``benchmarks/model.py``). It is a
custom autograd function whose backward uses the same banded products and saves only the two inputs (in
their tiled and padded layout).
:func:`cost_volume_naive`, plain autograd through the shifted slices, is the reference.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["cost_volume", "cost_volume_naive", "TILE"]

TILE = 16  # pixels per row tile of the banded products


def _layout(f1: Tensor, f2: Tensor, r: int) -> tuple[Tensor, Tensor, int, int]:
    """f1 as (B, H, n, t, C) row tiles and zero-padded f2 as (B, H + 2r, n t + 2r, C), contiguous."""
    b, c, h, w = f1.shape
    t = min(TILE, w)
    n = -(-w // t)
    extra = n * t - w  # pad the width to whole tiles; those columns are cut from the result
    tiles = F.pad(f1, (0, extra)).permute(0, 2, 3, 1).reshape(b, h, n, t, c)
    padded = F.pad(f2, (r, r + extra, r, r)).permute(0, 2, 3, 1).contiguous()
    return tiles, padded, t, n


def _windows(rows: Tensor, n: int, t: int, length: int, start: int = 0) -> Tensor:
    """(B, H, n, length, C) view of (B, H, W', C) rows: for tile j the pixels start + j t ... + length - 1
    (overlapping when length > t: with length t + 2r, the pixels of f2 that tile j reaches)."""
    s = rows.stride()
    return rows.as_strided((rows.shape[0], rows.shape[1], n, length, rows.shape[3]),
                           (s[0], s[1], t * s[2], s[2], s[3]), rows.storage_offset() + start * s[2])


def _diagonals(products: Tensor, k: int) -> Tensor:
    """(..., t, k) view of the k diagonals of (..., t, t + k - 1) products: [i, d] = products[i, i + d]."""
    s = products.stride()
    return products.as_strided((*products.shape[:-1], k), (*s[:-2], s[-2] + s[-1], s[-1]),
                               products.storage_offset())


def _band_forward(f1: Tensor, f2: Tensor, r: int) -> tuple[Tensor, Tensor, Tensor]:
    """The cost volume, and the tiles and padded rows it was computed from (for the backward)."""
    b, c, h, w = f1.shape
    k = 2 * r + 1
    tiles, padded, t, n = _layout(f1, f2, r)
    out = f1.new_empty(b, h, n, t, k, k)  # (..., dy, dx)
    for dy in range(k):
        products = torch.matmul(tiles, _windows(padded[:, dy:dy + h], n, t, t + 2 * r).transpose(-1, -2))
        out[..., dy, :] = _diagonals(products, k)
    out = out.reshape(b, h, n * t, k * k)[:, :, :w].permute(0, 3, 1, 2).div_(c)
    return out.contiguous(memory_format=_format(f1)), tiles, padded


def _format(x: Tensor) -> torch.memory_format:
    return torch.channels_last if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) \
        and not x.is_contiguous() else torch.contiguous_format


class _CostVolume(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f1: Tensor, f2: Tensor, r: int) -> Tensor:
        out, tiles, padded = _band_forward(f1, f2, r)
        ctx.save_for_backward(tiles, padded)
        ctx.r, ctx.shape, ctx.formats = r, f1.shape, (_format(f1), _format(f2))
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        tiles, padded = ctx.saved_tensors
        r = ctx.r
        b, c, h, w = ctx.shape
        k = 2 * r + 1
        n, t = tiles.shape[2:4]
        # The gradient as (B, H, n, t, dy, dx), zero in the padded columns.
        g = F.pad(grad.to(tiles.dtype) / c, (0, n * t - w)).permute(0, 2, 3, 1).reshape(b, h, n, t, k, k)
        need1, need2 = ctx.needs_input_grad[:2]
        g1 = torch.zeros_like(tiles) if need1 else None
        g2 = torch.zeros_like(padded) if need2 else None
        band = tiles.new_zeros(b, h, n, t, t + 2 * r)
        for dy in range(k):
            _diagonals(band, k).copy_(g[..., dy, :])  # the rest of ``band`` stays zero
            if need1:
                g1 += torch.matmul(band, _windows(padded[:, dy:dy + h], n, t, t + 2 * r))
            if need2:
                reach = torch.matmul(band.transpose(-1, -2), tiles)  # (B, H, n, t + 2r, C)
                # Overlap-add the t + 2r reached pixels of every tile in chunks of t (disjoint within a chunk).
                for start in range(0, t + 2 * r, t):
                    span = min(t, t + 2 * r - start)
                    _windows(g2[:, dy:dy + h], n, t, span, start).add_(reach[:, :, :, start:start + span])
        if need1:
            g1 = g1.reshape(b, h, n * t, c)[:, :, :w].permute(0, 3, 1, 2).contiguous(memory_format=ctx.formats[0])
        if need2:
            g2 = g2[:, r:r + h, r:r + w].permute(0, 3, 1, 2).contiguous(memory_format=ctx.formats[1])
        return g1, g2, None


def cost_volume(f1: Tensor, f2: Tensor, max_displacement: int = 4) -> Tensor:
    """(B, (2r+1)^2, H, W) cost volume of two (B, C, H, W) maps, r = ``max_displacement``: output channel
    (dy + r)(2r + 1) + (dx + r) at p is mean_c f1_c(p) f2_c(p + (dx, dy)), zero where p + d is outside.

    Banded matmuls (module docstring), differentiable in both inputs with a custom backward; equal to
    :func:`cost_volume_naive` up to float rounding. Keeps the memory format of ``f1`` (channels-last in,
    channels-last out) and its dtype (under bfloat16 the products accumulate in float32 inside matmul).
    """
    if f1.shape != f2.shape or f1.ndim != 4:
        raise ValueError(f"cost_volume needs two (B, C, H, W) maps of one shape, got {tuple(f1.shape)} and "
                         f"{tuple(f2.shape)}")
    if torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling():
        return cost_volume_naive(f1, f2, max_displacement)  # exporters and compilers: plain ops only
    r = int(max_displacement)
    if not (torch.is_grad_enabled() and (f1.requires_grad or f2.requires_grad)):
        return _band_forward(f1, f2, r)[0]  # inference: no graph
    return _CostVolume.apply(f1, f2, r)


def cost_volume_naive(f1: Tensor, f2: Tensor, max_displacement: int = 4) -> Tensor:
    """The same cost volume as a loop over the (2r+1)^2 shifted slices with plain autograd (the reference
    and the benchmark baseline)."""
    r = max_displacement
    h, w = f1.shape[-2:]
    padded = F.pad(f2, (r, r, r, r))
    out = [(f1 * padded[:, :, dy:dy + h, dx:dx + w]).mean(1) for dy in range(2 * r + 1) for dx in range(2 * r + 1)]
    return torch.stack(out, 1)
