"""Classical flow candidates for the estimator's per-pixel choice: flows that need no network, from OpenCV.

The estimator's option ``classical`` names them (:data:`CLASSICAL`); each candidate competes per pixel with the
network's chains by local census error (:func:`nccflow.evaluation.labelfree.fuse_flows`), then the refinement
runs on the winner. DIS (Kroeger et al. 2016) finds strong expansion and shear that the small network misses at
its working size: a camera driving forward, walls beside it (``docs/real-motion.md``, ``synthetic-driving``).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

from ..losses.photometric import grey255

__all__ = ["CLASSICAL", "classical_flow", "dis_flow"]

# The classical candidates the estimator knows, by the name its ``classical`` option takes.
CLASSICAL = ("dis",)


def _grey_u8(image: Tensor) -> np.ndarray:
    """(3, H, W) RGB in [0, 1] -> (H, W) uint8 grey (BT.601 luma, as the census uses)."""
    return grey255(image[None].float().cpu())[0, 0].round().clamp(0, 255).to(torch.uint8).numpy()


def dis_flow(image1: Tensor, image2: Tensor) -> Tensor:
    """OpenCV's Dense Inverse Search with its medium preset (patch 8 px, stride 3, coarse-to-fine from a pyramid,
    its own variational refinement), on the grey images at the input resolution, one pair at a time on the CPU.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].

    Returns:
        (B, 2, H, W) float32 flow in px from image1 to image2, on image1's device.
    """
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    flows = [torch.from_numpy(dis.calc(_grey_u8(a), _grey_u8(b), None)).permute(2, 0, 1)
             for a, b in zip(image1, image2)]
    return torch.stack(flows).to(image1.device)


def classical_flow(name: str, image1: Tensor, image2: Tensor) -> Tensor:
    """The candidate ``name`` (one of :data:`CLASSICAL`) for (B, 3, H, W) pairs in [0, 1]: (B, 2, H, W) px."""
    if name == "dis":
        return dis_flow(image1, image2)
    raise ValueError(f"classical must name candidates of {list(CLASSICAL)}, got {name!r}")
