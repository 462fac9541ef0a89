"""Flow networks with known answers, shared by the inference tests: a constant flow, and networks whose search
range is too short for large motion at full size."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from nccflow.models import FlowNetwork


class ConstantFlow(FlowNetwork):
    """Returns the flow (u, v) px at 1/4 of its input, everywhere: the flow it reports is known exactly."""

    def __init__(self, u: float = 1.0, v: float = -0.5) -> None:
        super().__init__(multiple=32)
        self.register_buffer("uv", torch.tensor([u, v]).view(1, 2, 1, 1))
        self.seen: list[tuple[int, int]] = []

    def forward(self, image1, image2):
        self.check_input(image1, image2)
        self.seen.append(tuple(image1.shape[-2:]))
        b, _, h, w = image1.shape
        return [self.uv.expand(b, 2, h // 4, w // 4).clone()]


class ShortSightedShift(FlowNetwork):
    """Finds a global horizontal shift by brute force, but only within +-4 px at 1/4 of its input (+-16 px at its
    input): a network whose search range is too short for large motion at full size."""

    def __init__(self) -> None:
        super().__init__(multiple=32)
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, image1, image2):
        self.check_input(image1, image2)
        a, b = F.avg_pool2d(image1.mean(1, keepdim=True), 4), F.avg_pool2d(image2.mean(1, keepdim=True), 4)
        flow = torch.zeros(a.shape[0], 2, *a.shape[-2:])
        flow[:, 0] = self.shifts(a, b)
        return [flow + 0 * self.dummy]

    def shifts(self, a, b):
        """The horizontal shift(s) in [-4, 4] of the 1/4-scale grey images: one for the whole pair."""
        w = a.shape[-1]
        errors = [(a[..., 8:w - 8] - torch.roll(b, -d, -1)[..., 8:w - 8]).abs().mean() for d in range(-4, 5)]
        return float(torch.stack(errors).argmin()) - 4


class ShortSightedLocal(ShortSightedShift):
    """The same search range, but each pixel's own shift by block matching (9x9 boxes at 1/4 of the input): a
    local network too short-sighted for large motion at full size."""

    def shifts(self, a, b):
        errors = torch.cat([F.avg_pool2d((a - torch.roll(b, -d, -1)).abs(), 9, 1, 4, count_include_pad=False)
                            for d in range(-4, 5)], 1)
        return errors.argmin(1).float() - 4


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    small = torch.from_numpy(rng.random((1, 3, h // 8, w // 8))).float()
    return F.interpolate(small, size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)
