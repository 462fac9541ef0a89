"""Data augmentation for unsupervised flow training, after UFlow.

* Photometric (:class:`PhotometricAugmentation`): random colour-channel permutation, hue rotation,
  brightness, contrast, saturation and Gaussian noise, the same for both frames of a pair. The network sees
  the augmented images; the losses see the originals.
* Geometric (:func:`random_geometric`): resize to the training size, horizontal / vertical flips, random
  scaling and a random crop, applied to both frames and, when present, to the ground-truth flow, validity and
  occlusion consistently (flip negates the flow component, resizing and scaling scale the flow values).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["PhotometricConfig", "PhotometricAugmentation", "GeometricConfig", "random_geometric"]


@dataclass(frozen=True)
class PhotometricConfig:
    """Ranges of the photometric augmentation (probability 0 or a zero range switches a part off)."""

    prob_channel_swap: float = 0.5
    max_hue_delta: float = 0.5  # fraction of a full turn of the hue circle, +-
    brightness_delta: float = 0.1  # additive, +-
    contrast_range: tuple[float, float] = (0.8, 1.2)
    saturation_range: tuple[float, float] = (0.8, 1.2)
    max_noise_std: float = 0.02

    def to_dict(self) -> dict:
        return asdict(self)


_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_RGB = torch.linalg.inv(_YIQ)


class PhotometricAugmentation:
    """Callable ``(image1, image2, generator=None) -> (aug1, aug2)`` on (B, 3, H, W) RGB in [0, 1].

    The parameters are drawn per batch element and shared by the two frames.
    """

    def __init__(self, config: PhotometricConfig | None = None) -> None:
        self.config = config or PhotometricConfig()

    def __call__(self, image1: Tensor, image2: Tensor, generator: torch.Generator | None = None):
        cfg = self.config
        b = image1.shape[0]
        dev, dt = image1.device, image1.dtype

        def uniform(lo, hi, *shape):
            return lo + (hi - lo) * torch.rand(b, *shape, generator=generator).to(dev, dt)

        x = torch.stack([image1, image2], 1)  # (B, 2, 3, H, W)
        if cfg.prob_channel_swap > 0:
            perms = torch.stack([torch.randperm(3, generator=generator) for _ in range(b)]).to(dev)
            swap = torch.rand(b, generator=generator).to(dev) < cfg.prob_channel_swap
            perms = torch.where(swap[:, None], perms, torch.arange(3, device=dev).expand(b, 3))
            x = torch.gather(x, 2, perms.view(b, 1, 3, 1, 1).expand_as(x))
        if cfg.max_hue_delta > 0:
            theta = uniform(-cfg.max_hue_delta, cfg.max_hue_delta) * 2 * math.pi
            cos, sin = torch.cos(theta), torch.sin(theta)
            rot = torch.zeros(b, 3, 3, device=dev, dtype=dt)
            rot[:, 0, 0] = 1
            rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = cos, -sin, sin, cos
            mat = _RGB.to(dev, dt) @ rot @ _YIQ.to(dev, dt)  # rotate the chroma plane in YIQ space
            x = torch.einsum("bij,btjhw->btihw", mat, x)
        if cfg.saturation_range != (1.0, 1.0):
            s = uniform(*cfg.saturation_range).view(b, 1, 1, 1, 1)
            grey = x.mean(2, keepdim=True)
            x = grey + s * (x - grey)
        if cfg.brightness_delta > 0:
            x = x + uniform(-cfg.brightness_delta, cfg.brightness_delta).view(b, 1, 1, 1, 1)
        if cfg.contrast_range != (1.0, 1.0):
            c = uniform(*cfg.contrast_range).view(b, 1, 1, 1, 1)
            mean = x.mean((2, 3, 4), keepdim=True)
            x = mean + c * (x - mean)
        if cfg.max_noise_std > 0:
            std = uniform(0, cfg.max_noise_std).view(b, 1, 1, 1, 1)
            x = x + std * torch.randn(x.shape, generator=generator).to(dev, dt)
        x = x.clamp(0.0, 1.0)
        return x[:, 0], x[:, 1]


@dataclass(frozen=True)
class GeometricConfig:
    """Geometric augmentation of a training sample, applied in UFlow's order (``uflow_data.py``,
    ``uflow_augmentation.geometric_augmentation``): resize to ``resize_to``, flips, random scale, random crop.

    Attributes:
        resize_to: (H, W) every pair is first resized to (UFlow's training size: Chairs 384x512, Sintel
            448x1024, KITTI 640x640), the flow scaled with it; None keeps the frames' own size.
        crop_size: (H, W) of the final random crop; None crops to ``resize_to`` (UFlow crops to the training
            size, which only cuts something after an up-scaling) or keeps the frame.
        prob_flip_lr, prob_flip_ud: probabilities of a left-right / up-down flip.
        scale_range: log-uniform random scale factor (never below what the crop needs).
    """

    resize_to: tuple[int, int] | None = None
    crop_size: tuple[int, int] | None = None
    prob_flip_lr: float = 0.5
    prob_flip_ud: float = 0.0
    scale_range: tuple[float, float] = (1.0, 1.0)

    def to_dict(self) -> dict:
        return asdict(self)

    def crop(self) -> tuple[int, int] | None:
        """The (H, W) of the final crop: ``crop_size``, else ``resize_to``, else None (no crop)."""
        return tuple(self.crop_size or self.resize_to or ()) or None

    def crop_problem(self, image_size: tuple[int, int]) -> str | None:
        """Why a sample of ``image_size`` = (H, W) cannot give the crop (None when it can): the crop must fit
        in the frame after ``resize_to`` (the random scale never goes below what the crop needs)."""
        crop = self.crop()
        if crop is None:
            return None
        h, w = tuple(self.resize_to) if self.resize_to else tuple(image_size)
        if self.scale_range != (1.0, 1.0):
            return None
        if crop[0] > h or crop[1] > w:
            after = f" (after resizing to {h}x{w})" if self.resize_to else ""
            return f"crop {crop[0]}x{crop[1]} is larger than the {image_size[0]}x{image_size[1]} frames{after}"
        return None


def _resize_sample(images, flow, valid, occ, size: tuple[int, int]):
    """Resize frames (bilinear), flow (nearest, values scaled: sparse ground truth stays exact where valid),
    validity and occlusion (nearest) to ``size`` = (H, W)."""
    h, w = images.shape[-2:]
    nh, nw = size
    if (nh, nw) == (h, w):
        return images, flow, valid, occ
    images = F.interpolate(images, size=(nh, nw), mode="bilinear", align_corners=False)
    if flow is not None:
        flow = F.interpolate(flow[None], size=(nh, nw), mode="nearest")[0]
        flow = flow * torch.tensor([nw / w, nh / h]).view(2, 1, 1)
    if valid is not None:
        valid = F.interpolate(valid[None, None].float(), size=(nh, nw), mode="nearest")[0, 0] > 0.5
    if occ is not None:
        occ = F.interpolate(occ[None, None].float(), size=(nh, nw), mode="nearest")[0, 0] > 0.5
    return images, flow, valid, occ


def _flip(images, flow, valid, occ, dim: int):
    images = images.flip(dim)
    if flow is not None:
        sign = [-1.0, 1.0] if dim == -1 else [1.0, -1.0]
        flow = flow.flip(dim) * torch.tensor(sign).view(2, 1, 1)
    valid = valid.flip(dim) if valid is not None else None
    occ = occ.flip(dim) if occ is not None else None
    return images, flow, valid, occ


def random_geometric(sample: dict, config: GeometricConfig, rng: np.random.Generator) -> dict:
    """Apply resizing, flips, scaling and cropping to a dataset sample, in that order.

    Args:
        sample: dict with ``images`` (2, 3, H, W) float tensor and optionally ``flow`` (2, H, W), ``valid``
            and ``occ`` (H, W) tensors (as yielded by :mod:`nccflow.data`).
        config: the augmentation ranges.
        rng: numpy generator (per sample) for reproducibility.

    Returns:
        A new dict with the transformed entries (others copied as they are); the flow stays in pixels of the
        transformed frames (scaled by the resize and the scale, negated by the flips).
    """
    out = dict(sample)
    parts = (sample["images"], sample.get("flow"), sample.get("valid"), sample.get("occ"))
    if config.resize_to is not None:
        parts = _resize_sample(*parts, tuple(config.resize_to))
    if rng.random() < config.prob_flip_lr:
        parts = _flip(*parts, dim=-1)
    if rng.random() < config.prob_flip_ud:
        parts = _flip(*parts, dim=-2)
    crop = config.crop()
    lo, hi = config.scale_range
    h, w = parts[0].shape[-2:]
    if (lo, hi) != (1.0, 1.0):
        s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        if crop is not None:  # never scale below the crop
            s = max(s, crop[0] / h, crop[1] / w)
        parts = _resize_sample(*parts, (max(1, round(h * s)), max(1, round(w * s))))
        h, w = parts[0].shape[-2:]
    images, flow, valid, occ = parts
    if crop is not None:
        ch, cw = crop
        if ch > h or cw > w:
            raise ValueError(f"crop {ch}x{cw} is larger than the {h}x{w} sample "
                             f"({sample.get('meta', {}).get('name', 'unnamed')})")
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        images = images[..., y0:y0 + ch, x0:x0 + cw]
        flow = flow[..., y0:y0 + ch, x0:x0 + cw] if flow is not None else None
        valid = valid[y0:y0 + ch, x0:x0 + cw] if valid is not None else None
        occ = occ[y0:y0 + ch, x0:x0 + cw] if occ is not None else None
    out["images"] = images.contiguous()
    for key, value in (("flow", flow), ("valid", valid), ("occ", occ)):
        if value is not None:
            out[key] = value.contiguous()
    return out
