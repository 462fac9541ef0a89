"""The contract every flow network of nccflow follows, checked where networks are built.

A network is a :class:`FlowNetwork`: ``forward(image1, image2)`` takes two (B, 3, H, W) RGB images in [0, 1]
whose sides are divisible by its :attr:`~FlowNetwork.multiple` and returns a list of flows from ``image1`` to
``image2``, finest first, each (B, 2, h, w) float32 in pixels of its own resolution. ``multiple`` is required:
a subclass that does not set a positive integer fails at construction, not at its first odd-sized input.
:meth:`FlowNetwork.flow` is the one way to run a network on inputs of any size (it fits them with
:func:`nccflow.models.fitting.fit_to_network` and returns the finest flow at the input resolution); the
objective (:mod:`nccflow.losses.objective`) relies on ``forward``'s list only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import Tensor, nn

from .fitting import Fit, fit_to_network

__all__ = ["FlowNetwork", "FlowPrediction"]


@dataclass(frozen=True)
class FlowPrediction:
    """What an :class:`Estimator` returns: the flow and, when asked for, the forward-backward visibility.

    From :meth:`Estimator.predict_batch`: ``flow`` a float32 (B, 2, H, W) tensor in pixels (channel 0 = x right,
    1 = y down) and ``visible`` a (B, 1, H, W) float tensor in [0, 1] (1 = visible in the second image) or None.
    From :meth:`Estimator.predict`: ``flow`` a float32 (H, W, 2) numpy array in pixels and ``visible`` a bool
    (H, W) numpy array (True = visible) or None.
    """

    flow: Tensor | np.ndarray
    visible: Tensor | np.ndarray | None = None


class FlowNetwork(nn.Module):
    """Base class of the networks of :mod:`nccflow.models` (see the module docstring). A subclass defines
    ``forward(image1, image2) -> list[Tensor]`` (nn.Module refuses a call without one).

    A subclass declares what else its ``forward`` can do by these attributes (class or instance), which the
    objective and the estimator read instead of guessing from the signature:

    Attributes:
        takes_both_ways: ``forward(image1, image2, both_ways=True)`` returns the forward and the backward flows
            stacked along the batch, (2B, 2, h, w) per level, the forward ones first, from one feature pass per
            image (:func:`nccflow.losses.objective.flows_both_ways` uses it).
        takes_groups: ``forward(..., groups=G)`` is told that the batch stacks G independent calls, so that its
            random choices (level dropout) are drawn once per call.
        pools_batch: the flow of one pair depends on the other pairs of its batch (a normalisation pooled over
            the batch), so calls that must stay independent are not batched together (the estimator's chains).

    Args:
        multiple: the output stride: input sides must be divisible by it (``2 ** num_levels`` for a pyramid).
    """

    takes_both_ways: bool = False
    takes_groups: bool = False
    pools_batch: bool = False

    def __init__(self, multiple: int) -> None:
        super().__init__()
        if isinstance(multiple, bool) or not isinstance(multiple, int) or multiple < 1:
            raise TypeError(f"{type(self).__name__}: multiple must be a positive int, got {multiple!r}")
        self.multiple = multiple

    def check_input(self, image1: Tensor, image2: Tensor) -> None:
        """ValueError unless both images are (B, 3, H, W) of one size with H, W divisible by ``multiple``."""
        if image1.shape != image2.shape or image1.ndim != 4 or image1.shape[1] != 3:
            raise ValueError(f"{type(self).__name__}: images must both be (B, 3, H, W) of one size, got "
                             f"{tuple(image1.shape)} and {tuple(image2.shape)}")
        h, w = image1.shape[-2:]
        if h % self.multiple or w % self.multiple:
            raise ValueError(f"{type(self).__name__} input of {h}x{w} must be divisible by {self.multiple}; "
                             "use FlowNetwork.flow or nccflow.Estimator, which fit any size")

    def fit(self, h: int, w: int, **options) -> Fit:
        """:func:`~nccflow.models.fitting.fit_to_network` for this network (``size``, ``max_side``, ``mode``)."""
        return fit_to_network(h, w, self.multiple, **options)

    def flow(self, image1: Tensor, image2: Tensor, fit: Fit | None = None) -> Tensor:
        """The finest flow, (B, 2, H, W) px at the input resolution, for (B, 3, H, W) images of any size;
        ``fit`` (default: pad to the multiple) says how they reach the network."""
        fit = fit or self.fit(*image1.shape[-2:])
        return fit.flow(self(fit.images(image1), fit.images(image2))[0].float())
