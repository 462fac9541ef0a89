"""UFlow's PWC-Net variant (Jonschkowski et al., ECCV 2020), the network of Section IV-A of the paper.

Reads top to bottom as the architecture: a feature pyramid, a coarse-to-fine flow decoder with warping,
feature normalisation and a local cost volume at each level, and a dilated refinement network at 1/4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..warping import backward_warp
from .cost_volume import cost_volume

__all__ = ["FeaturePyramid", "FlowDecoder", "RefinementNetwork", "PWCFlow"]


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1, act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation)]
    if act:
        layers.append(nn.LeakyReLU(0.1))
    return nn.Sequential(*layers)


def _zero_init(head: nn.Sequential) -> None:
    # A flow head starting at zero makes the untrained network predict zero flow instead of tens of pixels
    # (each coarse-level pixel is 32 input pixels), which otherwise drives early training out of the frame.
    nn.init.zeros_(head[0].weight)
    nn.init.zeros_(head[0].bias)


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


def normalize_features(f1: Tensor, f2: Tensor) -> tuple[Tensor, Tensor]:
    """Centre and scale both feature maps by moments over channels, space and both images (UFlow)."""
    mean = 0.5 * (f1.mean((1, 2, 3), keepdim=True) + f2.mean((1, 2, 3), keepdim=True))
    var = 0.5 * (((f1 - mean) ** 2).mean((1, 2, 3), keepdim=True) + ((f2 - mean) ** 2).mean((1, 2, 3), keepdim=True))
    std = torch.sqrt(var + 1e-16)
    return (f1 - mean) / std, (f2 - mean) / std


class FlowDecoder(nn.Module):
    """Dense decoder of one level: densely connected 3x3 convs on [context, flow, cost volume, features],
    ending in a residual flow (2 channels) and a context (the last layer's features)."""

    def __init__(self, cin: int, widths=(128, 128, 96, 64, 32)) -> None:
        super().__init__()
        self.layers = nn.ModuleList()
        for width in widths:
            self.layers.append(_conv(cin, width))
            cin += width
        self.to_flow = _conv(cin, 2, act=False)
        _zero_init(self.to_flow)
        self.context_channels = widths[-1]

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        for layer in self.layers:
            y = layer(x)
            x = torch.cat([y, x], 1)
        return self.to_flow(x), y


class RefinementNetwork(nn.Module):
    """Dilated context network at the finest level: dilations 1, 2, 4, 8, 16, 1 and a residual flow."""

    def __init__(self, cin: int, widths=(128, 128, 128, 96, 64, 32), dilations=(1, 2, 4, 8, 16, 1)) -> None:
        super().__init__()
        layers = []
        for width, dilation in zip(widths, dilations):
            layers.append(_conv(cin, width, dilation=dilation))
            cin = width
        head = _conv(cin, 2, act=False)
        _zero_init(head)
        self.body = nn.Sequential(*layers, head)

    def forward(self, context: Tensor, flow: Tensor) -> Tensor:
        # The flow itself stays float32 under mixed precision: only the residual is computed at low precision.
        return flow + self.body(torch.cat([context, flow.to(context.dtype)], 1)).float()


class PWCFlow(nn.Module):
    """UFlow's PWC-Net: estimates the flow from ``image1`` to ``image2``.

    Args:
        num_levels: pyramid levels (5: features down to 1/32).
        output_level: finest decoded level (2: 1/4 resolution).
        channels: feature channels per pyramid level (32 in UFlow).
        decoder_widths: dense decoder widths ([128, 128, 96, 64, 32] in UFlow); scale them down for CPU.
        max_displacement: cost-volume radius (4: 81 channels).
        level_dropout: probability, per level and training step, of zeroing the upsampled flow and context.
        refine: whether to apply the dilated refinement network at the output level.

    ``forward(image1, image2)`` takes (B, 3, H, W) RGB in [0, 1] with H, W divisible by 2**num_levels
    (:attr:`multiple`) and returns the list of flows, finest (1/4) first, each (B, 2, H/s, W/s) in pixels
    of its own level. :meth:`full_resolution` upsamples the finest one, scaling its values.
    """

    def __init__(self, num_levels: int = 5, output_level: int = 2, channels: int = 32,
                 decoder_widths=(128, 128, 96, 64, 32), max_displacement: int = 4, level_dropout: float = 0.1,
                 refine: bool = True, refine_widths=(128, 128, 128, 96, 64, 32)) -> None:
        super().__init__()
        if not 1 <= output_level <= num_levels:
            raise ValueError(f"output_level must be in [1, {num_levels}], got {output_level}")
        self.num_levels, self.output_level = num_levels, output_level
        self.max_displacement, self.level_dropout = max_displacement, level_dropout
        self.multiple = 2**num_levels
        self.output_stride = 2**output_level
        self.pyramid = FeaturePyramid(num_levels, channels)
        ctx = decoder_widths[-1]
        cv = (2 * max_displacement + 1) ** 2
        self.decoders = nn.ModuleDict()
        self.context_up = nn.ModuleDict()
        for level in range(num_levels, output_level - 1, -1):
            coarsest = level == num_levels
            cin = cv + channels + (0 if coarsest else ctx + 2)
            self.decoders[str(level)] = FlowDecoder(cin, decoder_widths)
            if not coarsest:
                self.context_up[str(level)] = nn.ConvTranspose2d(ctx, ctx, 4, stride=2, padding=1)
        self.refinement = RefinementNetwork(ctx + 2, refine_widths) if refine else None

    def forward(self, image1: Tensor, image2: Tensor) -> list[Tensor]:
        h, w = image1.shape[-2:]
        if h % self.multiple or w % self.multiple:
            raise ValueError(f"PWCFlow input of {h}x{w} must be divisible by {self.multiple}; "
                             "use nccflow.Estimator, which pads or resizes")
        feats1 = self.pyramid(image1 * 2 - 1)
        feats2 = self.pyramid(image2 * 2 - 1)
        flows: list[Tensor] = []
        flow = context = None
        for level in range(self.num_levels, self.output_level - 1, -1):
            f1, f2 = feats1[level - 1], feats2[level - 1]
            if flow is None:
                warped = f2
            else:
                flow_up = 2.0 * F.interpolate(flow, scale_factor=2, mode="bilinear", align_corners=False)
                context_up = self.context_up[str(level)](context)
                if self.training and self.level_dropout > 0:
                    keep = (torch.rand((), device=flow.device) > self.level_dropout).to(flow.dtype)
                    flow_up, context_up = flow_up * keep, context_up * keep
                warped = backward_warp(f2, flow_up)
            n1, n2 = normalize_features(f1, warped)
            cost = F.leaky_relu(cost_volume(n1, n2, self.max_displacement), 0.1)
            inputs = [cost, f1] if flow is None else [context_up, flow_up, cost, f1]
            delta, context = self.decoders[str(level)](torch.cat(inputs, 1))
            delta = delta.float()  # accumulate the flow in float32 under mixed precision (bf16 has 8 mantissa bits)
            flow = delta if flow is None else flow_up + delta
            flows.append(flow)
        if self.refinement is not None:
            flow = self.refinement(context, flow)
            flows[-1] = flow
        return flows[::-1]

    def full_resolution(self, flow: Tensor, size: tuple[int, int]) -> Tensor:
        """Upsample a flow of the output level to ``size`` = (H, W), scaling its values."""
        from ..warping import resize_flow

        return resize_flow(flow, size)
