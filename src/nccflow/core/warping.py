"""Warping and resizing of images and flow fields (differentiable, pure PyTorch).

Flow is (B, 2, H, W) in pixels, channel 0 = x, 1 = y. Backward warping samples the second frame at
p + f(p) with bilinear interpolation, as in Section IV-A of the paper.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["pixel_grid", "backward_warp", "in_frame_mask", "resize_flow"]


def pixel_grid(b: int, h: int, w: int, like: Tensor) -> Tensor:
    """(B, 2, H, W) pixel coordinates (x, y) of every pixel, dtype and device of ``like``."""
    ys = torch.arange(h, dtype=like.dtype, device=like.device)
    xs = torch.arange(w, dtype=like.dtype, device=like.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy]).unsqueeze(0).expand(b, -1, -1, -1)


def backward_warp(image: Tensor, flow: Tensor) -> Tensor:
    """Sample ``image`` at p + flow(p) with bilinear interpolation (zeros outside the frame).

    Args:
        image: (B, C, H, W) tensor (an image, features or a flow field).
        flow: (B, 2, H, W) flow in pixels.

    Returns:
        (B, C, H, W) warped tensor of ``image``'s dtype; differentiable in both arguments. The grid is
        built and sampled in float32 (also under autocast).
    """
    b, _, h, w = flow.shape
    # The sampling positions stay float32 whatever the dtype of the image (mixed precision): in bfloat16 a
    # coordinate of 255 has a resolution of 1 px. The sampling itself runs in float32, outside autocast.
    flow32 = flow.float()
    xs = torch.arange(w, dtype=torch.float32, device=flow.device).view(1, 1, w)
    ys = torch.arange(h, dtype=torch.float32, device=flow.device).view(1, h, 1)
    # align_corners=True maps -1 and 1 to the centres of the first and last pixels; the pixel's coordinate is
    # broadcast, not stacked into a (B, 2, H, W) grid first (the same sums, a quarter less memory traffic)
    gx = 2.0 * (flow32[:, 0] + xs) / max(w - 1, 1) - 1.0
    gy = 2.0 * (flow32[:, 1] + ys) / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    with torch.autocast(image.device.type, enabled=False):
        out = F.grid_sample(image.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.to(image.dtype)


def in_frame_mask(flow: Tensor) -> Tensor:
    """(B, 1, H, W) float mask, 1 where p + flow(p) lands inside the frame (no gradient)."""
    b, _, h, w = flow.shape
    with torch.no_grad():
        coords = pixel_grid(b, h, w, flow) + flow
        ok = (coords[:, 0] >= 0) & (coords[:, 0] <= w - 1) & (coords[:, 1] >= 0) & (coords[:, 1] <= h - 1)
    return ok.unsqueeze(1).to(flow.dtype)


def resize_flow(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinearly resize a (B, 2, H, W) flow to ``size`` = (H', W'), scaling u by W'/W and v by H'/H."""
    h, w = flow.shape[-2:]
    if (h, w) == tuple(size):
        return flow
    out = F.interpolate(flow, size=size, mode="bilinear", align_corners=False)
    # Python scalars, not a constant tensor: no host-to-device copy (a synchronisation on a GPU) per call.
    return torch.stack([out[:, 0] * (size[1] / w), out[:, 1] * (size[0] / h)], 1)
