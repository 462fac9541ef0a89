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

from .losses.geometric import geometry_violations
from .losses.occlusion import brox_visibility
from .losses.photometric import census_loss
from .warping import backward_warp, in_frame_mask

__all__ = ["LABEL_FREE_KEYS", "label_free_metrics"]

LABEL_FREE_KEYS = ("census", "photo", "fb", "occluded", "crossings", "blocked")
_GREY = torch.tensor([0.2989, 0.5870, 0.1140]).view(1, 3, 1, 1)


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
    grey = _GREY.to(image1.device)
    photo = ((image1 - warped) * grey).sum(1, keepdim=True).abs() * 255.0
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
