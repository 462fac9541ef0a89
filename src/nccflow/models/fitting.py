"""The one way an image pair of any size is fitted to a flow network, and its flow brought back.

A network of :mod:`nccflow.models` takes sides divisible by its ``multiple`` (its output stride, 32 for a
5-level PWC-Net) and returns flows at 1/4 of its input. :func:`fit_to_network` decides, once, how an (H, W)
input reaches such a size, and the :class:`Fit` it returns applies that decision to images and undoes it on
flows. Inference (:class:`nccflow.Estimator`), adaptation, export and the command line all use it, so what is
adapted is what inference runs, and no caller rounds sizes by itself (ptlflow's ``BaseModel`` does the same for
its ``output_stride``).

Two steps, in this order:

1. **Working size** (H', W'): ``size`` when given (UFlow's evaluation at the training size); else the input
   scaled down so that its longer side is at most ``max_side``; else the input size.
2. **Network size**: ``mode="pad"`` pads the working frame at the bottom and right (edge pixels repeated) up to
   the next multiples; ``mode="resize"`` resizes it to the nearest multiples instead (at least one multiple).

Flows coming back are cropped to the working frame (padding) and resized to (H, W) with their components scaled
by the size ratios (:func:`nccflow.core.warping.resize_flow`), so they are in pixels of the input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.warping import resize_flow

__all__ = ["FIT_MODES", "IMAGE_TOLERANCE", "Fit", "fit_to_network", "scaled_size", "image_tensor", "check_images",
           "check_side", "check_size"]

FIT_MODES = ("pad", "resize")
# How far outside [0, 1] a float image may stray (rounding of a conversion) before it is refused as not in [0, 1].
IMAGE_TOLERANCE = 1e-3
# Input sides are not type-checked beyond this (the exporters trace them as tensors), but these are never sides.
_NOT_SIDES = (float, bool, np.floating, np.bool_)


def check_side(value, name: str) -> int:
    """``value`` as a side length in pixels: a positive integer (a Python or NumPy int, not a bool or a float).

    Raises:
        ValueError: anything else, naming ``name``.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        hint = " (None for no limit)" if name == "max_side" else ""
        raise ValueError(f"{name} must be a positive integer number of pixels{hint}, got {value!r}")
    return int(value)


def check_size(size, name: str = "size") -> tuple[int, int]:
    """``size`` as an (H, W) pair of :func:`check_side` sides.

    Raises:
        ValueError: anything but two positive integers, naming ``name``.
    """
    if not isinstance(size, (tuple, list, np.ndarray, torch.Size)) or len(size) != 2:
        raise ValueError(f"{name} must be two positive integers (H, W), got {size!r}")
    return check_side(size[0], f"{name}[0] (H)"), check_side(size[1], f"{name}[1] (W)")


def check_images(image1: Tensor, image2: Tensor, name: str) -> None:
    """Check a batch of image pairs as the network's input: two floating (B, 3, H, W) tensors of one shape with
    finite values in [0, 1] (within :data:`IMAGE_TOLERANCE`); ``name`` is the caller a ValueError names.

    Raises:
        ValueError: the first thing that is wrong, in one line.
    """
    for arg, image in (("image1", image1), ("image2", image2)):
        if not isinstance(image, Tensor):
            raise ValueError(f"{name}: {arg} must be a torch tensor (B, 3, H, W), got {type(image).__name__}")
    if image1.shape != image2.shape or image1.ndim != 4 or image1.shape[1] != 3:
        raise ValueError(f"{name}: image pairs must both be (B, 3, H, W) of the same size, got "
                         f"{tuple(image1.shape)} and {tuple(image2.shape)}")
    for arg, image in (("image1", image1), ("image2", image2)):
        if not image.is_floating_point():
            hint = " (divide uint8 images by 255)" if image.dtype == torch.uint8 else ""
            raise ValueError(f"{name}: {arg} must be a float tensor in [0, 1], got {image.dtype}{hint}")
        if image.numel() == 0:
            continue
        low, high = (float(v) for v in torch.aminmax(image.detach()))
        if not (np.isfinite(low) and np.isfinite(high)) or low < -IMAGE_TOLERANCE or high > 1 + IMAGE_TOLERANCE:
            raise ValueError(f"{name}: {arg} must be RGB in [0, 1], got values in [{low:g}, {high:g}]")


def scaled_size(h: int, w: int, max_side: int | None) -> tuple[int, int]:
    """(h, w) scaled down (aspect kept, rounded) so that the longer side is at most ``max_side`` (a positive int,
    :func:`check_side`); unchanged when it already is or ``max_side`` is None."""
    if isinstance(h, _NOT_SIDES) or isinstance(w, _NOT_SIDES) or min(h, w) < 1:  # traced sizes pass
        raise ValueError(f"scaled_size needs two positive integer sides, got {h!r}x{w!r}")
    if max_side is None or max(h, w) <= check_side(max_side, "max_side"):
        return h, w
    s = max_side / max(h, w)
    return max(1, round(h * s)), max(1, round(w * s))


@dataclass(frozen=True)
class Fit:
    """An input of ``input_size`` fitted to a network: resized to ``working_size``, then padded (bottom, right;
    edges repeated) to ``network_size``, whose sides are multiples of the network's ``multiple``. All sizes
    are (H, W)."""

    input_size: tuple[int, int]
    working_size: tuple[int, int]
    network_size: tuple[int, int]

    def images(self, images: Tensor) -> Tensor:
        """(B, C, H, W) images of ``input_size`` -> (B, C, *network_size) network input."""
        if tuple(images.shape[-2:]) != self.input_size:
            raise ValueError(f"Fit for {self.input_size} inputs given images of {tuple(images.shape[-2:])}")
        x = images
        if self.working_size != self.input_size:
            x = F.interpolate(x, size=self.working_size, mode="bilinear", align_corners=False)
        ph, pw = self.network_size[0] - self.working_size[0], self.network_size[1] - self.working_size[1]
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        return x

    def flow(self, flow: Tensor) -> Tensor:
        """A (B, 2, h, w) flow over the network input (any resolution of it, e.g. the network's 1/4 output, in
        pixels of that resolution) -> (B, 2, *input_size) in pixels of the input."""
        full = resize_flow(flow, self.network_size)
        full = full[..., : self.working_size[0], : self.working_size[1]]
        return resize_flow(full, self.input_size)


def fit_to_network(h: int, w: int, multiple: int, size: tuple[int, int] | None = None,
                   max_side: int | None = None, mode: str = "pad") -> Fit:
    """How an (h, w) input is fitted to a network whose sides must be divisible by ``multiple`` (see the module
    docstring for the two steps).

    Args:
        h, w: input size in pixels.
        multiple: the network's ``multiple`` (output stride), >= 1.
        size: (H, W) working size to resize every input to; None to keep the input's (downsized by ``max_side``).
        max_side: longest working side, a positive int or None; larger inputs are scaled down to it (ignored
            with ``size``).
        mode: ``"pad"`` (replicate-pad up to the next multiples) or ``"resize"`` (resize to the nearest ones).

    Returns:
        The :class:`Fit`.

    Raises:
        ValueError: a mode, multiple, input size, ``size`` or ``max_side`` out of its domain (:func:`check_side`).
    """
    if mode not in FIT_MODES:
        raise ValueError(f"mode must be one of {FIT_MODES}, got {mode!r}")
    m = check_side(multiple, "multiple")
    # h and w are not type-checked: while a network is exported they are traced sizes (tensors, SymInts)
    if isinstance(h, _NOT_SIDES) or isinstance(w, _NOT_SIDES) or min(h, w) < 1:
        raise ValueError(f"input size must be two positive integers, got {h!r}x{w!r}")
    if max_side is not None:
        check_side(max_side, "max_side")
    if size is not None:
        working = check_size(size)
    else:
        working = scaled_size(h, w, max_side)
    if mode == "resize":
        working = (max(m, round(working[0] / m) * m), max(m, round(working[1] / m) * m))
    network = (-(-working[0] // m) * m, -(-working[1] // m) * m)
    return Fit((h, w), working, network)


def image_tensor(image, name: str) -> Tensor:
    """An image array as the network's input: a uint8 / float (H, W), (H, W, 1) or (H, W, 3) array -> float
    (1, 3, H, W) in [0, 1]; ``name`` is what a ValueError calls it."""
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{name} must be an (H, W, 3) RGB or (H, W) grey image, got shape {arr.shape}")
    if arr.dtype == np.uint8:
        arr = arr.astype(np.float32) / 255.0
    elif np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float32)
        if arr.size and not np.isfinite(arr).all():
            raise ValueError(f"{name}: float image has non-finite values (NaN or inf)")
        if arr.size and (arr.min() < -IMAGE_TOLERANCE or arr.max() > 1 + IMAGE_TOLERANCE):
            hint = " (divide 0-255 values by 255, or pass uint8)" if arr.max() <= 255 + IMAGE_TOLERANCE else ""
            raise ValueError(f"{name}: float images must lie in [0, 1], got [{arr.min():.3g}, {arr.max():.3g}]"
                             f"{hint}")
    else:
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got {arr.dtype}")
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1).unsqueeze(0)
