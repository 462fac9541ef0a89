"""Label-free quality figures: how well a flow explains a pair of frames when there is no ground truth.

For a pair (I1, I2) and the forward and backward flows f, b of one method, per image:

- ``census``: the census loss of eq. (1) (soft Hamming distance of 7x7 census descriptors, robust penalty
  rho) between I1 and I2 warped back by f, over the pixels that are visible (forward-backward check,
  :func:`~nccflow.losses.occlusion.brox_visibility`) and land inside the frame. Lower is better.
- ``photo``: the mean absolute grey-level difference (0-255) between I1 and the warped I2 over the same
  pixels. Lower is better.
- ``fb``: the mean forward-backward inconsistency |f(p) + b(p + f(p))| in pixels over the pixels that land
  inside the frame. Lower is better (a flow that is consistent both ways).
- ``occluded``: the fraction of pixels that are not visible or leave the frame. Not better or worse by
  itself; a method that explains the pair with few occlusions is preferred when the errors tie.
- ``crossings`` / ``blocked`` (per 1000 visible pixels): how often the forward flow violates the paper's
  non-intersection and non-blocking conditions (:func:`~nccflow.losses.geometric.geometry_violations`).

Caveat: a model trained with the census loss optimises the first figure directly, so it is a fair measure
between models and adaptations of this package, and a biased one against classical methods (compare them by
``photo`` and ``fb`` as well, and by end-point error where ground truth exists).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.warping import backward_warp, in_frame_mask
from ..losses.geometric import geometry_violations
from ..losses.occlusion import brox_visibility
from ..losses.photometric import census_loss, grey255

__all__ = ["LABEL_FREE_KEYS", "label_free_metrics", "compare_label_free"]

LABEL_FREE_KEYS = ("census", "photo", "fb", "occluded", "crossings", "blocked")


@torch.no_grad()
def label_free_metrics(image1: Tensor, image2: Tensor, forward_flow: Tensor, backward_flow: Tensor) -> list[dict]:
    """The figures of the module docstring for a batch.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].
        forward_flow: (B, 2, H, W) flow from image1 to image2 in pixels; backward_flow: from image2 to image1.

    Returns:
        One dict per image with the keys of :data:`LABEL_FREE_KEYS` (floats).
    """
    image1, image2 = image1.float(), image2.float()
    fw, bw = forward_flow.float().to(image1.device), backward_flow.float().to(image1.device)
    inside = in_frame_mask(fw)
    visible = brox_visibility(fw, bw) * inside
    warped = backward_warp(image2, fw)
    photo = grey255(image1 - warped).abs()
    inconsistency = (fw + backward_warp(bw, fw)).norm(dim=1, keepdim=True)
    violations = geometry_violations(fw, visible)
    rows = []
    for i in range(image1.shape[0]):
        v, n = visible[i:i + 1], float(visible[i].sum())
        rows.append({
            "census": float(census_loss(image1[i:i + 1], warped[i:i + 1], v)),
            "photo": float((photo[i] * v[0]).sum()) / max(n, 1.0),
            "fb": float((inconsistency[i] * inside[i]).sum()) / max(float(inside[i].sum()), 1.0),
            "occluded": 1.0 - n / v[0].numel(),
            "crossings": 1000.0 * float(violations["crossings"][i]) / max(n, 1.0),
            "blocked": 1000.0 * float(violations["blocked"][i]) / max(n, 1.0),
        })
    return rows


@torch.no_grad()
def compare_label_free(image1: Tensor, image2: Tensor, flows_a: tuple[Tensor, Tensor],
                       flows_b: tuple[Tensor, Tensor]) -> tuple[dict, dict]:
    """Census, photometric and forward-backward figures of two methods on one batch, over the pixels that
    **both** find visible and in frame, so that neither wins by declaring pixels occluded (the figures of
    :func:`label_free_metrics` are each over the method's own visible pixels, which is not a fair judge between
    an estimator and its adapted copy).

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].
        flows_a, flows_b: (forward, backward) flows of each method, (B, 2, H, W) px.

    Returns:
        Two dicts (method a, method b), each with ``census`` (eq. (1) over the common visible pixels), ``photo``
        (mean |grey difference|, 0-255, same pixels), ``fb`` (mean forward-backward inconsistency in px over the
        pixels in frame for that method) and ``occluded`` (the method's own fraction), batch means.
    """
    image1, image2 = image1.float(), image2.float()
    parts, masks = [], []
    for fw, bw in (flows_a, flows_b):
        fw, bw = fw.float().to(image1.device), bw.float().to(image1.device)
        inside = in_frame_mask(fw)
        masks.append(brox_visibility(fw, bw) * inside)
        warped = backward_warp(image2, fw)
        inconsistency = (fw + backward_warp(bw, fw)).norm(dim=1, keepdim=True)
        parts.append((warped, float((inconsistency * inside).sum() / inside.sum().clamp(min=1.0))))
    common = masks[0] * masks[1]
    n = float(common.sum().clamp(min=1.0))
    rows = []
    for (warped, fb), own in zip(parts, masks):
        photo = grey255(image1 - warped).abs()
        rows.append({"census": float(census_loss(image1, warped, common)), "photo": float((photo * common).sum()) / n,
                     "fb": fb, "occluded": 1.0 - float(own.mean())})
    return rows[0], rows[1]
