"""UFlow's PWC-Net variant (Jonschkowski et al., ECCV 2020), the network of Section IV-A of the paper.

Reads top to bottom as the architecture: a feature pyramid, a coarse-to-fine flow decoder with warping,
feature normalisation and a local cost volume at each level, and a dilated refinement network at 1/4.
The defaults are UFlow's (``uflow_model.py``): the flow head reads the 32-channel context, weights are
Glorot-uniform with zero biases, and level dropout zeroes a level's *residual* flow and context so that the
coarse estimate passes through. The options that differ from UFlow are documented per argument and in the
fidelity table of ``docs/recipes.md``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.warping import backward_warp
from .base import FlowNetwork
from .cost_volume import cost_volume

__all__ = ["FeaturePyramid", "FlowDecoder", "RefinementNetwork", "PWCFlow", "normalize_features", "level_keep"]

FLOW_HEADS = ("context", "dense")
INITS = ("glorot", "torch")
FEATURE_NORMS = ("sample", "batch")


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1, act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation)]
    if act:
        layers.append(nn.LeakyReLU(0.1, inplace=True))  # in place: one allocation less per layer
    return nn.Sequential(*layers)


class FeaturePyramid(nn.Module):
    """``num_levels`` levels of 3 convs 3x3 (the first with stride 2), LeakyReLU 0.1.

    Returns the features of levels 1..num_levels, at 1/2, 1/4, ... of the input resolution.
    """

    def __init__(self, num_levels: int = 5, channels: int = 32) -> None:
        super().__init__()
        layers = []
        cin = 3
        for _ in range(num_levels):
            layers.append(nn.Sequential(_conv(cin, channels, 2), _conv(channels, channels), _conv(channels, channels)))
            cin = channels
        self.levels = nn.ModuleList(layers)

    def forward(self, image: Tensor) -> list[Tensor]:
        features = []
        x = image
        for level in self.levels:
            x = level(x)
            features.append(x)
        return features


def normalize_features(f1: Tensor, f2: Tensor, pool_batch: bool = False) -> tuple[Tensor, Tensor]:
    """Centre and scale both feature maps by moments over channels, space and both images (UFlow's
    ``normalize_features`` with ``moments_across_channels`` and ``moments_across_images``).

    The mean is the mean of the two images' means, as UFlow's. The variance is taken about that joint mean,
    where UFlow averages each image's variance about its own mean: larger by ((m1 - m2) / 2)^2, at most 1.3e-5
    of the scale on the shipped models' features (``experiments/protocol_gaps.txt``); the shipped weights were
    trained with this form, so it is kept.

    Args:
        f1, f2: (B, C, H, W) features of the two images.
        pool_batch: also pool the moments over the batch (UFlow); False keeps them per sample, which is the
            same at batch 1 and makes inference independent of what else is in the batch.
    """
    dims = (0, 1, 2, 3) if pool_batch else (1, 2, 3)
    mean = 0.5 * (f1.mean(dims, keepdim=True) + f2.mean(dims, keepdim=True))
    var = 0.5 * (((f1 - mean) ** 2).mean(dims, keepdim=True) + ((f2 - mean) ** 2).mean(dims, keepdim=True))
    std = torch.sqrt(var + 1e-16)
    return (f1 - mean) / std, (f2 - mean) / std


def level_keep(p: float, training: bool, like: Tensor, groups: int = 1) -> Tensor | None:
    """UFlow's level dropout: 0/1 factors (0 with probability ``p``) during training, else None.

    Args:
        p: dropout probability; training: whether the network is in training mode.
        like: (B, ...) the tensor the factors multiply (device, dtype, batch size).
        groups: how many independent calls are stacked along the batch (B divisible by it); one factor is
            drawn per group, as UFlow draws one per call for its whole batch.

    Returns:
        (B, 1, 1, 1) factors, equal within each of the ``groups`` consecutive slices of the batch, or None.
    """
    if not training or p <= 0:
        return None
    b = like.shape[0]
    if b % groups:
        raise ValueError(f"level dropout: a batch of {b} does not split into {groups} groups")
    keep = (torch.rand(groups, device=like.device) > p).to(like.dtype)
    return keep.repeat_interleave(b // groups).view(b, 1, 1, 1)


class FlowDecoder(nn.Module):
    """Dense decoder of one level: densely connected 3x3 convs on [context, flow, cost volume, features],
    ending in a residual flow (2 channels) and a context (the last layer's features).

    ``head="context"`` (UFlow) computes the flow from the last layer's output; ``"dense"`` from the whole
    dense concatenation (the head of the small CPU models, ``SMALL_PWC`` in :mod:`nccflow.training.config`)."""

    def __init__(self, cin: int, widths=(128, 128, 96, 64, 32), head: str = "context") -> None:
        super().__init__()
        self.layers = nn.ModuleList()
        for width in widths:
            self.layers.append(_conv(cin, width))
            cin += width
        self.dense_head = head == "dense"
        self.to_flow = _conv(cin if self.dense_head else widths[-1], 2, act=False)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        for layer in self.layers:
            y = layer(x)
            x = torch.cat([y, x], 1)
        return self.to_flow(x if self.dense_head else y), y


class RefinementNetwork(nn.Module):
    """Dilated context network at the finest level: dilations 1, 2, 4, 8, 16, 1 and a residual flow."""

    def __init__(self, cin: int, widths=(128, 128, 128, 96, 64, 32), dilations=(1, 2, 4, 8, 16, 1)) -> None:
        super().__init__()
        layers = []
        for width, dilation in zip(widths, dilations):
            layers.append(_conv(cin, width, dilation=dilation))
            cin = width
        self.body = nn.Sequential(*layers, _conv(cin, 2, act=False))  # the last conv is the flow head

    def forward(self, context: Tensor, flow: Tensor) -> Tensor:
        """The residual flow (float32) to add to ``flow``."""
        return self.body(torch.cat([context, flow.to(context.dtype)], 1)).float()


class PWCFlow(FlowNetwork):
    """UFlow's PWC-Net: estimates the flow from ``image1`` to ``image2``.

    Args:
        num_levels: pyramid levels (5: features down to 1/32).
        output_level: finest decoded level (2: 1/4 resolution).
        channels: feature channels per pyramid level (32 in UFlow).
        decoder_widths: dense decoder widths ([128, 128, 96, 64, 32] in UFlow); scale them down for CPU.
        max_displacement: cost-volume radius (4: 81 channels).
        level_dropout: probability, per level, training step and call (``groups``), of zeroing that level's
            residual flow and context (UFlow: 0.1, every decoded level and the refinement); the coarser
            estimate passes through.
        refine: whether to apply the dilated refinement network at the output level.
        flow_head: ``"context"`` (UFlow) or ``"dense"`` (see :class:`FlowDecoder`).
        init: ``"glorot"`` (UFlow, Keras' default: Glorot-uniform weights, zero biases) or ``"torch"``
            (PyTorch's default initialisation).
        zero_heads: start every flow head at zero weights and bias, so the untrained network predicts zero
            flow (not UFlow; the CPU presets use it, see ``docs/recipes.md``).
        feature_norm: ``"sample"`` (moments per sample) or ``"batch"`` (pooled over the batch, UFlow); the
            same at batch 1 (see :func:`normalize_features` for the variance). Note that the objective runs
            both directions as one batch, so ``"batch"`` pools the forward and backward pairs together, where
            UFlow pools each direction's batch on its own.

    ``forward(image1, image2, groups=1, both_ways=False)`` takes (B, 3, H, W) RGB in [0, 1] with H, W divisible
    by 2**num_levels (:attr:`multiple`) and returns the list of flows, finest (1/4) first, each (B, 2, H/s, W/s)
    in pixels of its own level, float32. ``groups`` says how many independent calls the batch stacks: level
    dropout draws once per group and level. With ``both_ways`` it returns the forward and the backward flows
    stacked, (2B, 2, H/s, W/s) with the forward ones first, from one pyramid per image, and the two directions
    draw their level dropout independently, as UFlow's two calls do (what the objective uses).
    """

    takes_both_ways = True
    takes_groups = True

    def __init__(self, num_levels: int = 5, output_level: int = 2, channels: int = 32,
                 decoder_widths=(128, 128, 96, 64, 32), max_displacement: int = 4, level_dropout: float = 0.1,
                 refine: bool = True, refine_widths=(128, 128, 128, 96, 64, 32), flow_head: str = "context",
                 init: str = "glorot", zero_heads: bool = False, feature_norm: str = "sample") -> None:
        super().__init__(multiple=2**num_levels)
        if not 1 <= output_level <= num_levels:
            raise ValueError(f"output_level must be in [1, {num_levels}], got {output_level}")
        for name, value, allowed in (("flow_head", flow_head, FLOW_HEADS), ("init", init, INITS),
                                     ("feature_norm", feature_norm, FEATURE_NORMS)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if not 0 <= level_dropout < 1:
            raise ValueError(f"level_dropout must be in [0, 1), got {level_dropout}")
        self.num_levels, self.output_level = num_levels, output_level
        self.max_displacement, self.level_dropout = max_displacement, level_dropout
        self.pools_batch = feature_norm == "batch"
        self.pyramid = FeaturePyramid(num_levels, channels)
        ctx = decoder_widths[-1]
        cv = (2 * max_displacement + 1) ** 2
        self.decoders = nn.ModuleDict()
        self.context_up = nn.ModuleDict()
        for level in range(num_levels, output_level - 1, -1):
            coarsest = level == num_levels
            cin = cv + channels + (0 if coarsest else ctx + 2)
            self.decoders[str(level)] = FlowDecoder(cin, decoder_widths, flow_head)
            if not coarsest:
                self.context_up[str(level)] = nn.ConvTranspose2d(ctx, ctx, 4, stride=2, padding=1)
        self.refinement = RefinementNetwork(ctx + 2, refine_widths) if refine else None
        self._initialise(init, zero_heads)

    def _initialise(self, init: str, zero_heads: bool) -> None:
        if init == "glorot":
            for m in self.modules():
                if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                    nn.init.xavier_uniform_(m.weight)
                    nn.init.zeros_(m.bias)
        if zero_heads:
            # The untrained network then predicts zero flow instead of tens of pixels (each coarse-level
            # pixel is 32 input pixels), which otherwise can drive early training out of the frame.
            heads = [d.to_flow[0] for d in self.decoders.values()]
            if self.refinement is not None:
                heads.append(self.refinement.body[-1][0])
            for head in heads:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)

    def forward(self, image1: Tensor, image2: Tensor, groups: int = 1, both_ways: bool = False) -> list[Tensor]:
        self.check_input(image1, image2)
        if both_ways:
            # The forward and the backward flow of each pair: the pyramid of each image is computed once and
            # used by both directions (as UFlow computes features once per image), the two directions decoded
            # as one stacked batch [image1 -> image2; image2 -> image1] of two groups.
            b = image1.shape[0]
            feats = self.pyramid(torch.cat([image1, image2]) * 2 - 1)
            swapped = [torch.cat([f[b:], f[:b]]) for f in feats]
            return self._decode(feats, swapped, 2 * groups)
        return self._decode(self.pyramid(image1 * 2 - 1), self.pyramid(image2 * 2 - 1), groups)

    def _decode(self, feats1: list[Tensor], feats2: list[Tensor], groups: int) -> list[Tensor]:
        """PWC-Net's coarse-to-fine decoding (warp, cost volume, decoder per level; refinement): the flows from the
        two pyramids' levels, finest first."""
        flows: list[Tensor] = []
        flow = context = None
        for level in range(self.num_levels, self.output_level - 1, -1):
            f1, f2 = feats1[level - 1], feats2[level - 1]
            if flow is None:
                warped, inputs = f2, []
            else:
                flow_up = 2.0 * F.interpolate(flow, scale_factor=2, mode="bilinear", align_corners=False)
                context_up = self.context_up[str(level)](context)
                warped, inputs = backward_warp(f2, flow_up), [context_up, flow_up.to(f1.dtype)]
            n1, n2 = normalize_features(f1, warped, self.pools_batch)
            cost = F.leaky_relu(cost_volume(n1, n2, self.max_displacement), 0.1)
            delta, context = self.decoders[str(level)](torch.cat([*inputs, cost, f1], 1))
            delta = delta.float()  # accumulate the flow in float32 under mixed precision (bf16 has 8 mantissa bits)
            keep = level_keep(self.level_dropout, self.training, delta, groups)
            if keep is not None:  # level dropout: this level's residual and context only
                delta, context = delta * keep, context * keep.to(context.dtype)
            flow = delta if flow is None else flow_up + delta
            flows.append(flow)
        if self.refinement is not None:
            residual = self.refinement(context, flow)
            keep = level_keep(self.level_dropout, self.training, residual, groups)
            flows[-1] = flow + (residual if keep is None else residual * keep)
        return flows[::-1]
