"""Census photometric loss, eq. (1) of the NccFlow paper (the ternary census of UnFlow / UFlow).

The image is turned to grey x 255; every pixel is described by the 7x7 patch of differences to its centre,
each normalised as d / sqrt(0.81 + d^2); two descriptors are compared by the soft Hamming distance
sum d^2 / (0.1 + d^2); the robust penalty rho(x) = (|x| + 0.01)^0.4 is averaged over the mask.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["census_transform", "soft_hamming", "census_loss", "census_distance", "census_distance_naive", "grey255",
           "robust_l1", "zero_border"]

_GREY = (0.2989, 0.5870, 0.1140)  # ITU-R BT.601 luma, as tf.image.rgb_to_grayscale
_kernels: dict[tuple, Tensor] = {}
_CENSUS_CHUNK = 1 << 24  # elements of the half of the terms census_distance stores at once (64 MB in float32)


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
    grey = grey255(image)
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


def grey255(image: Tensor) -> Tensor:
    """(B, 3, H, W) RGB in [0, 1] -> (B, 1, H, W) grey level in [0, 255] (ITU-R BT.601 luma, as UFlow's census
    uses); linear, so the grey difference of two images is ``grey255(a - b)``."""
    w = torch.tensor(_GREY, dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
    return (image * w).sum(1, keepdim=True) * 255.0


def census_distance(grey1: Tensor, grey2: Tensor, patch: int = 7) -> Tensor:
    """Per-pixel soft Hamming distance of the soft census descriptors of two grey images, the inside of eq. (1)
    before the robust penalty: equal to ``soft_hamming(census_transform(I1), census_transform(I2))`` for the RGB
    images of these grey levels, without a (B, patch^2, H, W) descriptor tensor.

    Each offset o and its opposite -o give the same term, shifted: the difference to the centre at p for -o is
    minus the one at p - o for o, the descriptor d / sqrt(0.81 + d^2) is odd and the term depends on the
    difference of two descriptors squared. So the terms of half the offsets are computed, on the frame grown by
    the patch radius, and the other half read from them; the sum runs over the offsets in the order of the patch
    (row by row), so in float32 and float64 the result is bit for bit that of computing every offset
    (:func:`census_distance_naive`; in bfloat16 a vectorised and a scalar square root may differ by one unit in
    the last place). The stored half stays under ``_CENSUS_CHUNK`` elements (64 MB in float32): larger inputs
    are split along their first dimension, then into bands of rows with the patch radius of overlap. ``grey2``
    may carry leading dimensions that ``grey1`` lacks (K candidates judged against one first image): ``grey1``'s
    differences are then computed once.

    Args:
        grey1: (B, 1, H, W) grey levels in 0-255 (zero padding outside the frame).
        grey2: (B, 1, H, W), or (K, B, 1, H, W), grey levels in 0-255: the same H and W, leading dimensions that
            broadcast with ``grey1``'s.
        patch: odd side of the census patch.

    Returns:
        The broadcast shape of the two ((B, 1, H, W) or (K, B, 1, H, W)), distances in [0, patch^2).

    Raises:
        ValueError: an even or non-positive ``patch``, or inputs that are not at least 4-D with equal H and W.
    """
    if isinstance(patch, bool) or not isinstance(patch, int) or patch < 1 or patch % 2 == 0:
        raise ValueError(f"census_distance: patch must be an odd positive int, got {patch!r}")
    if grey1.ndim < 4 or grey2.ndim < 4 or grey1.shape[-2:] != grey2.shape[-2:]:
        raise ValueError(f"census_distance needs (..., B, 1, H, W) grey images of one H and W, got "
                         f"{tuple(grey1.shape)} and {tuple(grey2.shape)}")
    r = patch // 2
    h, w = grey1.shape[-2:]
    shape = torch.broadcast_shapes(grey1.shape, grey2.shape)
    if r == 0 or 0 in shape:
        return torch.zeros(shape, dtype=torch.promote_types(grey1.dtype, grey2.dtype), device=grey1.device)
    per_row = (patch * patch // 2) * math.prod(shape[1:-2]) * (w + 2 * r)  # stored elements per row of one item
    step = max(1, _CENSUS_CHUNK // (per_row * (h + r)))
    if shape[0] > step:  # split along the first dimension
        def part(x: Tensor, i: int) -> Tensor:
            return x[i:i + step] if x.ndim == len(shape) and x.shape[0] == shape[0] else x

        return torch.cat([census_distance(part(grey1, i), part(grey2, i), patch) for i in range(0, shape[0], step)])
    rows = _CENSUS_CHUNK // per_row - r
    if not r < rows < h:
        return _census_from_half_the_offsets(grey1, grey2, r, shape)
    # one item is too large: bands of ``rows`` rows, each computed with r rows of its neighbours above and below
    bands = []
    for y in range(0, h, rows):
        top, bottom = max(0, y - r), min(h, y + rows + r)
        band = _census_from_half_the_offsets(grey1[..., top:bottom, :], grey2[..., top:bottom, :], r,
                                             (*shape[:-2], bottom - top, w))
        bands.append(band[..., y - top:y - top + min(rows, h - y), :])
    return torch.cat(bands, -2)


def _census_from_half_the_offsets(grey1: Tensor, grey2: Tensor, r: int, shape: tuple[int, ...]) -> Tensor:
    """:func:`census_distance` of a patch of radius r >= 1 for inputs of broadcast ``shape``, in one piece."""
    h, w = grey1.shape[-2:]
    # rows padded by r and columns by 2r: the centres q run over rows [-r, h) and columns [-r, w + r) of the frame,
    # every p - o that the opposite offsets read, and q + o stays inside the padding
    p1, p2 = F.pad(grey1, (2 * r, 2 * r, r, r)), F.pad(grey2, (2 * r, 2 * r, r, r))
    centre = (..., slice(0, h + r), slice(r, w + 3 * r))
    c1, c2 = p1[centre], p2[centre]
    half = {}
    for oy in range(r + 1):
        for ox in range(-r, r + 1):
            if oy > 0 or ox > 0:
                at = (..., slice(oy, oy + h + r), slice(r + ox, r + ox + w + 2 * r))
                d1, d2 = p1[at] - c1, p2[at] - c2
                e = (d1 * torch.rsqrt(0.81 + d1 * d1) - d2 * torch.rsqrt(0.81 + d2 * d2)) ** 2
                half[oy, ox] = e / (0.1 + e)  # at centre q: index (q_y + r, q_x + r)
    ham = torch.zeros(shape, dtype=half[0, 1].dtype, device=grey1.device)
    for oy in range(-r, r + 1):
        for ox in range(-r, r + 1):
            if (oy, ox) in half:  # the term at p itself
                ham += half[oy, ox][..., r:r + h, r:r + w]
            elif (oy, ox) != (0, 0):  # the opposite offset's term at p + (oy, ox); the centre's term is 0
                ham += half[-oy, -ox][..., r + oy:r + oy + h, r + ox:r + ox + w]
    return ham


def census_distance_naive(grey1: Tensor, grey2: Tensor, patch: int = 7) -> Tensor:
    """The same distance as :func:`census_distance` computed the plain way, every offset of the patch in turn on
    (B, 1, H, W) grey levels (the reference of the tests and the benchmark baseline; bit for bit equal)."""
    r, (h, w) = patch // 2, grey1.shape[-2:]
    p1, p2 = F.pad(grey1, (r, r, r, r)), F.pad(grey2, (r, r, r, r))
    ham = torch.zeros_like(grey1)
    for dy in range(patch):
        for dx in range(patch):
            d1, d2 = p1[..., dy:dy + h, dx:dx + w] - grey1, p2[..., dy:dy + h, dx:dx + w] - grey2
            e = (d1 * torch.rsqrt(0.81 + d1 * d1) - d2 * torch.rsqrt(0.81 + d2 * d2)) ** 2
            ham += e / (0.1 + e)
    return ham


class _CensusLoss(torch.autograd.Function):
    """sum(rho(soft Hamming(census(g1), census(g2))) * weight), fused over the patch offsets.

    The forward is :func:`census_distance` (half the offsets' terms stored at a time, within ``_CENSUS_CHUNK``),
    so no (B, patch^2, H, W) descriptor tensor is ever stored; the backward recomputes each offset's descriptors
    and scatters the gradient of ``g2`` in place. Several times faster and lighter than autograd through
    :func:`census_transform`.
    """

    @staticmethod
    def forward(ctx, g1: Tensor, g2: Tensor, weight: Tensor, patch: int) -> Tensor:
        ham = census_distance(g1, g2, patch)
        ctx.save_for_backward(g1, g2, weight, ham)
        ctx.patch = patch
        return (robust_l1(ham) * weight).sum()

    @staticmethod
    def backward(ctx, grad: Tensor):
        g1, g2, weight, ham = ctx.saved_tensors
        patch = ctx.patch
        r = patch // 2
        h, w = g1.shape[-2:]
        p1, p2 = F.pad(g1, (r, r, r, r)), F.pad(g2, (r, r, r, r))
        upstream = grad * weight * 0.4 * (ham + 0.01) ** -0.6
        grad_p2 = torch.zeros_like(p2)
        grad_centre = torch.zeros_like(g2)
        for dy in range(patch):
            for dx in range(patch):
                d1 = p1[..., dy:dy + h, dx:dx + w] - g1
                d2 = p2[..., dy:dy + h, dx:dx + w] - g2
                s2 = 0.81 + d2 * d2
                diff = d2 * torch.rsqrt(s2) - d1 * torch.rsqrt(0.81 + d1 * d1)
                e = diff * diff
                dd2 = upstream * 0.2 * diff / (0.1 + e) ** 2 * 0.81 * torch.rsqrt(s2) / s2
                grad_p2[..., dy:dy + h, dx:dx + w] += dd2
                grad_centre -= dd2
        return None, grad_p2[..., r:r + h, r:r + w] + grad_centre, None, None


def census_loss(image: Tensor, warped: Tensor, mask: Tensor, patch: int = 7) -> Tensor:
    """Census loss of eq. (1): mean of rho(soft Hamming(census(I1), census(warp(I2)))) over the mask.

    Args:
        image: (B, 3, H, W) first frame in [0, 1] (treated as a constant).
        warped: (B, 3, H, W) second frame warped back onto the first by the flow (differentiable).
        mask: (B, 1, H, W) weights (non-occlusion x in-frame validity); its ``patch // 2`` border is zeroed.

    Returns:
        Scalar: the batch mean of sum(rho(hamming) * mask) / (sum(mask) + 1e-6) per image, the mask being
        treated as a constant.
        Equal to composing :func:`census_transform`, :func:`soft_hamming` and :func:`robust_l1`, computed
        by a fused autograd function.
    """
    mask = zero_border(mask.detach(), patch // 2)
    # Normalised per image, then averaged over the batch: a batch split across processes (DDP) then gives
    # the same loss and gradient as the whole batch in one process.
    weight = mask / (mask.sum((1, 2, 3), keepdim=True) + 1e-6) / mask.shape[0]
    return _CensusLoss.apply(grey255(image.detach()), grey255(warped), weight, patch)
