"""The per-pixel choice among candidate flows: which of several flows explains each pixel of a pair best, judged
without ground truth.

Each candidate's cost at a pixel is its local census error (:func:`local_census_error`: the soft Hamming distance
of eq. (1)'s census descriptors between I1 and I2 warped back by the flow, optionally plus a colour term, averaged
over a box); the choice takes the lowest (:func:`first_lowest`), or keeps a preferred candidate unless another
beats it by a margin (:func:`preferred_lowest`). :func:`fuse_flows` judges K candidates at once, at the input size
or a smaller one. The estimator's choice among its chains and classical candidates runs here
(:class:`nccflow.inference.settings.Choice`); the label-free figures of :mod:`nccflow.evaluation.labelfree` use
the same census distance to report how well one flow explains a pair.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.warping import backward_warp, in_frame_mask, resize_flow
from ..losses.photometric import census_distance, grey255

__all__ = ["OUT_OF_FRAME_COST", "MAX_COLOUR_WEIGHT", "check_colour_weight", "check_margins", "local_census_error",
           "first_lowest", "preferred_lowest", "fuse_flows"]


# Census cost of a pixel whose flow leaves the frame in the per-pixel comparison of flows: a fifth of the largest
# soft Hamming distance of 7x7 descriptors (49), so that a candidate keeps in-frame answers unless they match badly
# (with a colour term of weight lambda, 255 lambda more: the largest colour difference).
OUT_OF_FRAME_COST = 10.0
# The largest colour weight accepted: beyond it the census term no longer counts in the choice.
MAX_COLOUR_WEIGHT = 1000.0


def check_colour_weight(value, name: str = "colour_weight") -> float:
    """``value`` as the weight of the colour term of :func:`local_census_error`: a float in [0, 1000]
    (:data:`MAX_COLOUR_WEIGHT`), NumPy scalars as their shortest decimal (``np.float32(0.03)`` is 0.03) and -0.0
    as 0.0, so that settings that record it compare equal.

    Raises:
        ValueError: anything else (a bool, a string, None, NaN, a negative or larger number), in one line naming
        ``name``.
    """
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    try:
        weight = float(str(value)) if isinstance(value, np.floating) else float(value) if number else None
    except OverflowError:
        weight = None
    if weight is None or not 0 <= weight <= MAX_COLOUR_WEIGHT:
        raise ValueError(f"{name} must be a number from 0 (census alone) to {MAX_COLOUR_WEIGHT:g}, got {value!r}")
    return weight + 0.0  # -0.0 -> 0.0


def _box_mean(x: Tensor, window: int) -> Tensor:
    """Mean over a window x window box (separable), over the pixels inside the frame at the edges."""
    r = window // 2
    rows = F.avg_pool2d(x, (window, 1), 1, (r, 0), count_include_pad=False)
    return F.avg_pool2d(rows, (1, window), 1, (0, r), count_include_pad=False)


@torch.no_grad()
def local_census_error(image1: Tensor, image2: Tensor, flow: Tensor, window: int = 21,
                       colour_weight: float = 0.0) -> Tensor:
    """Per-pixel census error of a flow: the soft Hamming distance of eq. (1) between the 7x7 census
    descriptors of I1 and of I2 warped back by ``flow`` (:func:`~nccflow.losses.photometric.census_distance`,
    before the robust penalty), :data:`OUT_OF_FRAME_COST` where p + flow(p) leaves the frame, averaged over a
    ``window`` x ``window`` box (edges: over the pixels inside).

    With ``colour_weight`` = lambda > 0, lambda times the mean absolute RGB difference |I1(p) - I2(p + flow(p))|
    (the mean over R, G and B, 0-255 levels; 255 where p + flow(p) leaves the frame) is added before the averaging.
    Census compares only the order of neighbouring grey levels, so on flat, untextured surfaces it cannot tell a
    right flow from a wrong one; the colour term can. ``Estimator(colour_weight=...)`` uses it in its per-pixel
    choices; ``docs/evidence.md`` gives the measurements behind the weight footage-cpu's default inference uses.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].
        flow: (B, 2, H, W) px from image1 to image2, or (K, B, 2, H, W): K candidate flows judged at once
            (image1's census terms computed once; :func:`fuse_flows` judges its candidates so).
        window: odd side of the averaging box, px.
        colour_weight: lambda in [0, 1000] (:func:`check_colour_weight`), census units per level (0-255) of the
            colour difference (the mean over R, G and B of the absolute differences).

    Raises:
        ValueError: a ``colour_weight`` outside that range, or not a number; shapes that do not match.

    Returns:
        (B, 1, H, W) float32, or (K, B, 1, H, W) for K flows; lower is better.
    """
    colour_weight = check_colour_weight(colour_weight)
    if image1.ndim != 4 or image1.shape != image2.shape or flow.ndim not in (4, 5) or \
            tuple(flow.shape[-4:]) != (image1.shape[0], 2, *image1.shape[-2:]):
        raise ValueError(f"local_census_error needs (B, 3, H, W) images and a (B, 2, H, W) or (K, B, 2, H, W) flow "
                         f"of their size, got {tuple(image1.shape)}, {tuple(image2.shape)} and {tuple(flow.shape)}")
    lead = flow.shape[:-3]  # (B,) or (K, B)
    flows = flow.float().reshape(-1, *flow.shape[-3:])
    k = flows.shape[0] // max(1, image1.shape[0])
    warped = backward_warp(image2.float().repeat(k, 1, 1, 1), flows)
    cost = census_distance(grey255(image1.float()), grey255(warped).view(*lead, 1, *flow.shape[-2:]))
    cost = cost.reshape(-1, 1, *flow.shape[-2:])
    inside = in_frame_mask(flows) > 0
    cost = torch.where(inside, cost, torch.full_like(cost, OUT_OF_FRAME_COST))
    if colour_weight:
        colour = (warped - image1.float().repeat(k, 1, 1, 1)).abs().mean(1, keepdim=True) * 255
        cost = cost + colour_weight * torch.where(inside, colour, torch.full_like(colour, 255.0))
    return _box_mean(cost, window).view(*lead, 1, *flow.shape[-2:])


def first_lowest(costs: Tensor) -> Tensor:
    """Index of the lowest of K costs per element, the first of equal ones: ``costs.argmin(0)`` for (K, ...)
    ``costs``, by K - 1 comparisons, since on the CPU argmin over a short leading dimension is many times slower
    (``benchmarks/choice_argmin.txt``). Returns (...) int64."""
    best, pick = costs[0], torch.zeros(costs.shape[1:], dtype=torch.long, device=costs.device)
    for i in range(1, costs.shape[0]):
        better = costs[i] < best
        pick = torch.where(better, i, pick)
        best = torch.where(better, costs[i], best)
    return pick


def check_margins(margins, count: int, name: str = "margins", what: str | None = None) -> tuple[float, ...]:
    """``margins`` as the K - 1 margins of :func:`preferred_lowest` for ``count`` = K candidates: a tuple of floats,
    each in [0, 1), from a list, tuple or 1-D array (an ordered sequence: the order says which margin is whose).

    Raises:
        ValueError: anything else (another length, a value that is not a number in [0, 1)), in one line naming
        ``name`` and saying ``what`` it must be (by default: K - 1 numbers, one per candidate but the last).
    """
    given = margins
    margins = tuple(margins) if isinstance(margins, (list, tuple)) or (
        isinstance(margins, np.ndarray) and margins.ndim == 1) else None
    ok = margins is not None and len(margins) == count - 1 and all(
        isinstance(m, (int, float, np.integer, np.floating)) and not isinstance(m, (bool, np.bool_)) and 0 <= m < 1
        for m in margins)
    if not ok:
        what = what or f"{count - 1} numbers in [0, 1), one per candidate but the preferred last"
        raise ValueError(f"{name} must be {what}, got {given!r}")
    return tuple(float(str(m)) if isinstance(m, np.floating) else float(m) for m in margins)


def preferred_lowest(costs: Tensor, margins, where: Tensor | None = None) -> Tensor:
    """Index per element of K costs where the last candidate is preferred: it is kept unless some other candidate i
    costs less than (1 - margins[i]) times its cost, and then the lowest of those is taken (the first of equal
    ones). With every margin 0 it is the lowest cost, ties going to the preferred candidate.

    A candidate that is a global model of the whole frame (the dominant homography,
    :func:`nccflow.inference.classical.homography_flow`) needs less evidence at a pixel than a per-pixel answer:
    on flat surfaces and on background covered in the second frame every flow costs about the same, and a patch
    search or a network finds a false match that costs a little less than the true motion.

    Args:
        costs: (K, ...) non-negative float costs, lower is better, the preferred candidate last (K >= 1; NaN is not
            expected: :func:`local_census_error` gives finite costs). margins: K - 1 numbers in [0, 1)
            (:func:`check_margins`), the relative margin by which each other candidate must beat the preferred one.
        where: None, or a bool tensor broadcastable to costs[0]: the elements the preference applies to; elsewhere
            the lowest cost, the first of equal ones (:func:`first_lowest`).

    Returns:
        (...) int64.
    """
    margins = check_margins(margins, costs.shape[0])
    if costs.shape[0] == 1:
        return torch.zeros(costs.shape[1:], dtype=torch.long, device=costs.device)
    preferred = costs[-1]
    rivals = torch.stack([torch.where(c < (1 - m) * preferred, c, torch.full_like(c, float("inf")))
                          for c, m in zip(costs[:-1], margins)])
    pick = first_lowest(rivals)
    beaten = torch.isfinite(rivals.gather(0, pick[None]))[0]
    pick = torch.where(beaten, pick, costs.shape[0] - 1)
    return pick if where is None or bool(where.all()) else torch.where(where, pick, first_lowest(costs))


@torch.no_grad()
def fuse_flows(image1: Tensor, image2: Tensor, flows: list[Tensor], window: int = 21,
               size: tuple[int, int] | None = None, colour_weight: float = 0.0, margins=None,
               preferred: Tensor | None = None, applies: list[Tensor | None] | None = None) -> Tensor:
    """Per pixel, the candidate flow with the lowest :func:`local_census_error` (a label-free choice made at one
    resolution, so candidates found at different scales are judged alike); with ``margins``, the last candidate
    unless another beats it by its margin (:func:`preferred_lowest`).

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1]. flows: candidate (B, 2, H, W) flows in px, same size.
        window: side of the box the census error is averaged over (px of the input).
        size: (h, w) to judge at instead of (H, W), normally smaller: the images are area-resized and the flows
            bilinearly resized (their values scaled) to it, the window keeps about its extent in input pixels
            (``window * h // H``, made odd, at least 3), and the choice is brought back to (H, W) by
            nearest-neighbour upsampling; it costs (h w) / (H W) as much. The estimator judges its candidates (the
            starts' chains and the classical flows) so (:class:`nccflow.inference.Estimator`).
        colour_weight: weight of the colour term of :func:`local_census_error` (0: census alone; checked by
            :func:`check_colour_weight`, a ValueError otherwise).
        margins: None for the lowest cost (ties to the first candidate), or K - 1 numbers in [0, 1): the margin by
            which each candidate but the last must beat the last (:func:`preferred_lowest`; a ValueError otherwise).
        preferred: with ``margins``, None (every pair) or a (B,) bool tensor: the pairs on which the last
            candidate is preferred; the others take the lowest cost, as without ``margins``.
        applies: None (every candidate on every pair), or one entry per candidate: None (every pair) or a (B,)
            bool tensor of the pairs it is a candidate on; elsewhere it is never chosen (its cost counts as
            infinite). The pairs ``preferred`` names must be pairs the last candidate applies to.

    Returns:
        (B, 2, H, W) float32 flow; with one candidate, that candidate.
    """
    colour_weight = check_colour_weight(colour_weight)
    if margins is not None:
        margins = check_margins(margins, len(flows))
        n = image1.shape[0]
        if preferred is not None and not (isinstance(preferred, Tensor) and preferred.dtype == torch.bool
                                          and tuple(preferred.shape) == (n,)):
            raise ValueError(f"fuse_flows: preferred must be None or a ({n},) bool tensor, one per pair, got "
                             f"{type(preferred).__name__} {tuple(getattr(preferred, 'shape', ()))}")
    if applies is not None and len(applies) != len(flows):
        raise ValueError(f"fuse_flows: applies must have one entry per candidate ({len(flows)}), got {len(applies)}")
    if len(flows) == 1:
        return flows[0].float()
    h, w = image1.shape[-2:]
    a, b, judged = image1, image2, flows
    if size is not None and tuple(size) != (h, w):
        sh, sw = int(size[0]), int(size[1])
        a = F.interpolate(image1.float(), size=(sh, sw), mode="area")
        b = F.interpolate(image2.float(), size=(sh, sw), mode="area")
        judged = [resize_flow(f.float(), (sh, sw)) for f in flows]
        window = max(3, (window * sh // h) | 1)
    k, n = len(judged), a.shape[0]
    # every candidate at once (K, B, ...): one pass over the census offsets, image1's terms computed once
    costs = local_census_error(a, b, torch.stack([f.float() for f in judged]), window, colour_weight)
    for i, pairs in enumerate(applies or ()):
        if pairs is not None and not bool(pairs.all()):
            off = ~pairs.to(costs.device, torch.bool).view(n, 1, 1, 1)
            costs[i] = torch.where(off, torch.full_like(costs[i], float("inf")), costs[i])
    if margins is None:
        pick = first_lowest(costs)  # (B, 1, h, w)
    else:
        where = None if preferred is None else preferred.to(costs.device, torch.bool).view(n, 1, 1, 1)
        pick = preferred_lowest(costs, margins, where)
    if pick.shape[-2:] != (h, w):
        pick = F.interpolate(pick.float(), size=(h, w), mode="nearest").long()
    out = flows[0].float()
    for i in range(1, k):  # each candidate where it was picked, without stacking K full-size flows
        out = torch.where(pick == i, flows[i].float(), out)
    return out
