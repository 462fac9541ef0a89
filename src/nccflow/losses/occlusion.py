"""Occlusion estimation from a forward-backward flow pair (Section IV-A of the paper; UFlow's variants).

Masks follow the package convention: (B, 1, H, W) floats, 1 = visible (non-occluded). All masks are computed
without gradient.

* ``wang``: range map of the backward flow (Wang et al., CVPR 2018): every pixel of frame 2 splats a unit
  weight bilinearly at its backward-flow target in frame 1; pixels of frame 1 that receive nothing are
  occluded: visible = clip(count, 0, 1).
* ``brox``: forward-backward check (Sundaram, Brox, Keutzer 2010): occluded where
  |f + b_w|^2 > 0.01 (|f|^2 + |b_w|^2) + 0.5, with b_w the backward flow warped to frame 1.
* ``none``: everything visible.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.warping import backward_warp, pixel_grid

__all__ = ["OCCLUSION_METHODS", "range_map", "wang_visibility", "brox_visibility", "visibility"]

OCCLUSION_METHODS = ("wang", "brox", "none")


def range_map(flow: Tensor) -> Tensor:
    """(B, 1, H, W) number of source pixels that ``flow`` moves onto each target pixel, splatted bilinearly.

    Args:
        flow: (B, 2, H, W) flow in pixels (for occlusion of frame 1, the backward flow of frame 2).
    """
    b, _, h, w = flow.shape
    with torch.no_grad():
        pos = pixel_grid(b, h, w, flow) + flow.detach()
        x0, y0 = pos[:, 0].floor(), pos[:, 1].floor()
        counts = flow.new_zeros(b, h * w)
        for dx in (0, 1):
            for dy in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                weight = (1 - (pos[:, 0] - xi).abs()) * (1 - (pos[:, 1] - yi).abs())
                inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
                weight = torch.where(inside, weight, torch.zeros_like(weight))
                index = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long()
                counts.scatter_add_(1, index.view(b, -1), weight.view(b, -1))
    return counts.view(b, 1, h, w)


def wang_visibility(backward_flow: Tensor) -> Tensor:
    """Visibility of frame 1 from the range map of the backward flow: clip(count, 0, 1)."""
    return range_map(backward_flow).clamp(0.0, 1.0)


def brox_visibility(forward_flow: Tensor, backward_flow: Tensor) -> Tensor:
    """Visibility of frame 1 by the forward-backward check |f + b_w|^2 <= 0.01 (|f|^2 + |b_w|^2) + 0.5."""
    with torch.no_grad():
        f = forward_flow.detach()
        bw = backward_warp(backward_flow.detach(), f)
        diff = ((f + bw) ** 2).sum(1, keepdim=True)
        bound = 0.01 * ((f**2).sum(1, keepdim=True) + (bw**2).sum(1, keepdim=True)) + 0.5
        return (diff <= bound).to(f.dtype)


def visibility(forward_flow: Tensor, backward_flow: Tensor, method: str = "wang") -> Tensor:
    """(B, 1, H, W) visibility mask of frame 1 (1 = non-occluded) by ``method`` in :data:`OCCLUSION_METHODS`."""
    if method == "wang":
        return wang_visibility(backward_flow)
    if method == "brox":
        return brox_visibility(forward_flow, backward_flow)
    if method == "none":
        return torch.ones_like(forward_flow[:, :1]).detach()
    raise ValueError(f"occlusion method must be one of {OCCLUSION_METHODS}, got {method!r}")
