"""Classical flow candidates for the estimator's per-pixel choice: flows that need no network, from OpenCV.

The estimator's option ``classical`` names them (:data:`CLASSICAL`); each candidate competes per pixel with the
network's chains by local census error (:func:`nccflow.evaluation.labelfree.fuse_flows`), then the refinement
runs on the winner. DIS (Kroeger et al. 2016) finds strong expansion and shear that the small network misses at
its working size: a camera driving forward, walls beside it (``docs/real-motion.md``, ``synthetic-driving``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..losses.photometric import grey255
from ..models.fitting import check_images
from .refinement import grey_u8, opencv_threads

__all__ = ["CLASSICAL", "classical_applies", "classical_flow", "dis_flow"]

# The classical candidates the estimator knows, by the name its ``classical`` option takes.
CLASSICAL = ("dis",)
# OpenCV's DIS refuses smaller frames: both sides at least 8 px and one at least 12 px.
DIS_MIN_SIDES = (8, 12)


def classical_applies(name: str, h: int, w: int) -> bool:
    """Whether the candidate ``name`` can run on an (h, w) frame (DIS: :data:`DIS_MIN_SIDES`); the estimator
    leaves it out of the choice where it cannot."""
    return name == "dis" and min(h, w) >= DIS_MIN_SIDES[0] and max(h, w) >= DIS_MIN_SIDES[1]


def _grey_u8(image: Tensor) -> np.ndarray:
    """(3, H, W) RGB in [0, 1] -> (H, W) uint8 grey (BT.601 luma, as the census uses), rounded."""
    return grey_u8(grey255(image[None].float().cpu()))


def dis_flow(image1: Tensor, image2: Tensor) -> Tensor:
    """OpenCV's Dense Inverse Search with its medium preset (patch 8 px, stride 3, coarse-to-fine from a pyramid,
    its own variational refinement), on the grey images at the input resolution, one pair at a time on the CPU.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].

    Returns:
        (B, 2, H, W) float32 flow in px from image1 to image2, on image1's device; OpenCV runs on torch's thread
        count (:func:`~nccflow.inference.refinement.opencv_threads`).

    Raises:
        ValueError: images that are not a batch of float pairs in [0, 1]
            (:func:`~nccflow.models.fitting.check_images`), or frames smaller than DIS takes
            (:data:`DIS_MIN_SIDES`), in one line.
    """
    import cv2

    check_images(image1, image2, "dis_flow")
    b, _, h, w = image1.shape
    if not classical_applies("dis", h, w):
        raise ValueError(f"dis_flow: DIS needs frames with both sides >= {DIS_MIN_SIDES[0]} px and one >= "
                         f"{DIS_MIN_SIDES[1]} px, got {h}x{w}")
    if b == 0:
        return torch.zeros(0, 2, h, w, device=image1.device)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    with opencv_threads():
        flows = [torch.from_numpy(dis.calc(_grey_u8(x), _grey_u8(y), None)).permute(2, 0, 1)
                 for x, y in zip(image1, image2)]
    return torch.stack(flows).to(image1.device)


def classical_flow(name: str, image1: Tensor, image2: Tensor) -> Tensor:
    """The candidate ``name`` (one of :data:`CLASSICAL`) for (B, 3, H, W) pairs in [0, 1]: (B, 2, H, W) px."""
    if name == "dis":
        return dis_flow(image1, image2)
    raise ValueError(f"classical must name candidates of {list(CLASSICAL)}, got {name!r}")
