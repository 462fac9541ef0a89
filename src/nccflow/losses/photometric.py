"""Census photometric loss, eq. (1) of the NccFlow paper (the ternary census of UnFlow / UFlow).

The image is turned to grey x 255; every pixel is described by the 7x7 patch of differences to its centre,
each normalised as d / sqrt(0.81 + d^2); two descriptors are compared by the soft Hamming distance
sum d^2 / (0.1 + d^2); the robust penalty rho(x) = (|x| + 0.01)^0.4 is averaged over the mask.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["census_transform", "soft_hamming", "census_loss", "robust_l1", "zero_border"]

_GREY = (0.2989, 0.5870, 0.1140)  # ITU-R BT.601 luma, as tf.image.rgb_to_grayscale
_kernels: dict[tuple, Tensor] = {}


def robust_l1(x: Tensor, eps: float = 0.01, q: float = 0.4) -> Tensor:
    """rho(x) = (|x| + eps)^q, the robust penalty of eq. (1) (eps = 0.01, q = 0.4)."""
    return (x.abs() + eps) ** q


def _patch_kernel(patch: int, like: Tensor) -> Tensor:
    key = (patch, like.dtype, like.device)
    if key not in _kernels:
        _kernels[key] = torch.eye(patch * patch, dtype=like.dtype, device=like.device).view(-1, 1, patch, patch)
    return _kernels[key]


def census_transform(image: Tensor, patch: int = 7) -> Tensor:
    """Soft census descriptor of an RGB image.

    Args:
        image: (B, 3, H, W) RGB in [0, 1].
        patch: side of the square patch (7 in UFlow and the paper).

    Returns:
        (B, patch*patch, H, W) tensor of d / sqrt(0.81 + d^2), d the grey-level (x255) difference between
        each patch pixel and the centre (zero padding at the border, which :func:`zero_border` masks).
    """
    w = torch.tensor(_GREY, dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
    grey = (image * w).sum(1, keepdim=True) * 255.0
    neighbours = F.conv2d(grey, _patch_kernel(patch, grey), padding=patch // 2)
    diff = neighbours - grey
    return diff * torch.rsqrt(0.81 + diff * diff)


def soft_hamming(t1: Tensor, t2: Tensor) -> Tensor:
    """(B, 1, H, W) soft Hamming distance sum_c (t1 - t2)^2 / (0.1 + (t1 - t2)^2) of two census descriptors."""
    d = (t1 - t2) ** 2
    return (d / (0.1 + d)).sum(1, keepdim=True)


def zero_border(mask: Tensor, width: int) -> Tensor:
    """Copy of a (B, 1, H, W) mask with a border of ``width`` pixels set to 0."""
    if width <= 0:
        return mask
    out = torch.zeros_like(mask)
    out[..., width:-width, width:-width] = mask[..., width:-width, width:-width]
    return out


def census_loss(image: Tensor, warped: Tensor, mask: Tensor, patch: int = 7) -> Tensor:
    """Census loss of eq. (1): mean of rho(soft Hamming(census(I1), census(warp(I2)))) over the mask.

    Args:
        image: (B, 3, H, W) first frame in [0, 1].
        warped: (B, 3, H, W) second frame warped back onto the first by the flow.
        mask: (B, 1, H, W) weights (non-occlusion x in-frame validity); its ``patch // 2`` border is zeroed.

    Returns:
        Scalar: sum(rho(hamming) * mask) / (sum(mask) + 1e-6), the mask being treated as a constant.
    """
    mask = zero_border(mask.detach(), patch // 2)
    with torch.no_grad():
        t1 = census_transform(image, patch)
    dist = soft_hamming(t1, census_transform(warped, patch))
    return (robust_l1(dist) * mask).sum() / (mask.sum() + 1e-6)
