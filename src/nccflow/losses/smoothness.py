"""Edge-aware smoothness, eq. (2) of the NccFlow paper (first and second order, UFlow's edge weighting).

L_smooth(k) = (1/N) sum |grad^k V| * exp(-(mu / 3) sum_c |grad I_c|), mu = 150, evaluated at the flow's
resolution (1/4 in UFlow) with the image resized to it, averaged over the x and y directions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["smoothness_loss", "edge_weights"]


def edge_weights(image: Tensor, edge_constant: float = 150.0, stride: int = 1) -> tuple[Tensor, Tensor]:
    """Edge weights exp(-(mu/3) sum_c |I(p + s) - I(p)|) for stride s along x, (B, 1, H, W-s), and along y,
    (B, 1, H-s, W) (UFlow's ``image_grads`` with its ``stride``)."""
    gx = (image[..., :, stride:] - image[..., :, :-stride]).abs().sum(1, keepdim=True)
    gy = (image[..., stride:, :] - image[..., :-stride, :]).abs().sum(1, keepdim=True)
    return torch.exp(-edge_constant / 3.0 * gx), torch.exp(-edge_constant / 3.0 * gy)


def smoothness_loss(flow: Tensor, image: Tensor, order: int = 1, edge_constant: float = 150.0) -> Tensor:
    """Edge-aware smoothness of eq. (2).

    Args:
        flow: (B, 2, h, w) flow (any resolution; 1/4 in the objective).
        image: (B, 3, H, W) RGB in [0, 1]; resized to (h, w) by area averaging when larger.
        order: 1 (first differences) or 2 (second differences).
        edge_constant: mu of eq. (2).

    Returns:
        Scalar: the mean over pixels and both directions of |grad^k flow| weighted by the edge weights
        (0 exactly for a constant flow, and for a linear one with ``order=2``). As in UFlow, the weight of a
        first difference f(x+1) - f(x) comes from I(x+1) - I(x), and that of a second difference
        f(x+2) - 2 f(x+1) + f(x) from I(x+2) - I(x): the image gradient spans the same pixels as the
        stencil, centred on it, so an image edge on either side of x+1 lowers the penalty.
    """
    if order not in (1, 2):
        raise ValueError(f"smoothness order must be 1 or 2, got {order}")
    if image.shape[-2:] != flow.shape[-2:]:
        image = F.interpolate(image, size=flow.shape[-2:], mode="area")
    wx, wy = edge_weights(image.detach(), edge_constant, stride=order)
    if order == 1:
        dx = flow[..., :, 1:] - flow[..., :, :-1]
        dy = flow[..., 1:, :] - flow[..., :-1, :]
        return 0.5 * ((wx * dx.abs()).mean() + (wy * dy.abs()).mean())
    dxx = flow[..., :, 2:] - 2 * flow[..., :, 1:-1] + flow[..., :, :-2]
    dyy = flow[..., 2:, :] - 2 * flow[..., 1:-1, :] + flow[..., :-2, :]
    return 0.5 * ((wx * dxx.abs()).mean() + (wy * dyy.abs()).mean())
