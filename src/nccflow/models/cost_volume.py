"""Local correlation (cost volume) in pure PyTorch, as used by PWC-Net and UFlow.

For every pixel of the first feature map and every displacement (dx, dy) in [-r, r]^2 the cost is the mean
over channels of f1(p) * f2(p + (dx, dy)), zero outside the frame. The (2r+1)^2 output channels are ordered
row-major over (dy, dx), dy slowest.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["cost_volume", "cost_volume_naive"]


def cost_volume(f1: Tensor, f2: Tensor, max_displacement: int = 4) -> Tensor:
    """(B, (2r+1)^2, H, W) cost volume of two (B, C, H, W) feature maps, r = ``max_displacement``.

    Each row of displacements is one broadcast multiply against a strided view of the padded second map
    (``Tensor.unfold``: no copy), so the work is 2r+1 kernels instead of (2r+1)^2 shifted slices.
    """
    r = max_displacement
    b, c, h, w = f1.shape
    padded = F.pad(f2, (r, r, r, r))
    rows = []
    for dy in range(2 * r + 1):
        band = padded[:, :, dy:dy + h].unfold(3, w, 1)  # (B, C, H, 2r+1, W) view over the x-shifts
        rows.append(torch.einsum("bchw,bchkw->bkhw", f1, band) / c)
    return torch.cat(rows, 1)


def cost_volume_naive(f1: Tensor, f2: Tensor, max_displacement: int = 4) -> Tensor:
    """The same cost volume as a loop over the (2r+1)^2 shifted slices (reference and benchmark baseline)."""
    r = max_displacement
    h, w = f1.shape[-2:]
    padded = F.pad(f2, (r, r, r, r))
    out = [(f1 * padded[:, :, dy:dy + h, dx:dx + w]).mean(1) for dy in range(2 * r + 1) for dx in range(2 * r + 1)]
    return torch.stack(out, 1)
