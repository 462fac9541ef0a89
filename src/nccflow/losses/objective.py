"""The complete unsupervised objective of the paper, eq. (3):

    L = a1 L_census + a2 L_smooth(k) + a3 L_non-inter + a4 L_non-block + a5 L_dist,

computed for the forward and the backward flow and averaged over the two directions, as in UFlow. Paper
defaults: a1 = 1, a2 = 4 (first order), a3 = a4 = 0.01, a5 = 0 for the first half of training and then a
constant (UFlow: 0.6 after a linear ramp). A weight of 0 skips the computation of its term.
"""

from __future__ import annotations

import inspect
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from ..core.warping import backward_warp, in_frame_mask, resize_flow
from .geometric import PENALTIES, non_blocking_loss, non_intersection_loss
from .occlusion import OCCLUSION_METHODS, visibility
from .photometric import census_loss
from .selfsup import crop_and_resize, selfsup_loss
from .smoothness import smoothness_loss

__all__ = ["LossConfig", "UnsupervisedObjective", "TERMS", "upsample_to"]

TERMS = ("census", "smooth", "non_intersection", "non_blocking", "selfsup")


@dataclass
class LossConfig:
    """Weights and variants of the objective (one source of truth; presets live in nccflow.training.config).

    Attributes:
        census, smooth, non_intersection, non_blocking, selfsup: the weights a1..a5 of eq. (3).
        smooth_order: 1 or 2 (order k of eq. (2)); edge_constant: mu of eq. (2).
        occlusion: 'wang', 'brox' or 'none'; occlusion_after_steps: masking starts at this step (before,
            every in-frame pixel counts), guarding against the all-occluded degenerate solution (the paper
            presets: 1000, UFlow's first epoch of each stage).
        penalty: form of both geometric losses: 'paper' (eqs. (4)-(11), normalised by the number of units)
            or 'released' (the authors' code: each direction / position normalised by its number of hits,
            and the non-blocking distance to the edges' lines, on the paper's blocked test); see
            :func:`non_intersection_loss`, :func:`non_blocking_loss`.
        selfsup_start_step / selfsup_ramp_steps: a5 is 0 before the start step, then ramps linearly to its
            value over the ramp (the trainer sets the start to half of training by default).
        selfsup_crop: pixels cropped on each side for the student; sigma_teacher / sigma_student: UFlow's
            Gaussian consistency constants.
    """

    census: float = 1.0
    smooth: float = 4.0
    smooth_order: int = 1
    edge_constant: float = 150.0
    non_intersection: float = 0.01
    non_blocking: float = 0.01
    penalty: str = "paper"
    selfsup: float = 0.6
    selfsup_start_step: int = 0
    selfsup_ramp_steps: int = 0
    selfsup_crop: int = 64
    sigma_teacher: float = 0.003
    sigma_student: float = 0.03
    occlusion: str = "wang"
    occlusion_after_steps: int = 0

    def __post_init__(self) -> None:
        if self.occlusion not in OCCLUSION_METHODS:
            raise ValueError(f"occlusion must be one of {OCCLUSION_METHODS}, got {self.occlusion!r}")
        if self.penalty not in PENALTIES:
            raise ValueError(f"penalty must be one of {PENALTIES}, got {self.penalty!r}")
        if self.smooth_order not in (1, 2):
            raise ValueError(f"smooth_order must be 1 or 2, got {self.smooth_order}")
        for name in TERMS:
            if getattr(self, name) < 0:
                raise ValueError(f"loss weight {name} must be >= 0, got {getattr(self, name)}")

    def selfsup_weight(self, step: int) -> float:
        """a5 at ``step``: 0 before the start, then a linear ramp to :attr:`selfsup`."""
        if self.selfsup == 0 or step < self.selfsup_start_step:
            return 0.0
        if self.selfsup_ramp_steps <= 0:
            return self.selfsup
        return self.selfsup * min(1.0, (step - self.selfsup_start_step + 1) / self.selfsup_ramp_steps)

    def to_dict(self) -> dict:
        return asdict(self)


def _takes_groups(model: nn.Module) -> bool:
    """Whether the network's ``forward`` takes ``groups`` (:class:`~nccflow.models.PWCFlow` does); looks through
    DistributedDataParallel to the module it wraps."""
    net = getattr(model, "module", model)
    return "groups" in inspect.signature(net.forward).parameters


def _flows_both_ways(model: nn.Module, image1: Tensor, image2: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """Forward and backward flows of a pair in one batched pass: (fw levels, bw levels). A network that takes
    ``groups`` gets ``groups=2``, so that its random choices (level dropout) are drawn for each direction on its
    own, as in UFlow's two calls; the registry's contract (two images in) stays enough for any other network."""
    b = image1.shape[0]
    pair = torch.cat([image1, image2]), torch.cat([image2, image1])
    flows = model(*pair, groups=2) if _takes_groups(model) else model(*pair)
    return [f[:b] for f in flows], [f[b:] for f in flows]


def upsample_to(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """The (B, 2, h, w) flow at the image size ``size`` = (H, W), in pixels of that size: by doublings of
    bilinear resizing (half-pixel centres) while the size is a power-of-two multiple, as UFlow's loss brings the
    1/4 flow up with ``upsample`` twice; by one resize otherwise. The single x4 resize differs by 0.023 px on
    average and up to 0.39 px at motion boundaries (``experiments/protocol_gaps.txt``)."""
    h, w = flow.shape[-2:]
    factor, rest = divmod(size[0], h)
    if rest == 0 and factor >= 2 and factor & (factor - 1) == 0 and size[1] == factor * w:
        while h < size[0]:
            h, w = 2 * h, 2 * w
            flow = resize_flow(flow, (h, w))
    return resize_flow(flow, size)


class UnsupervisedObjective:
    """Callable computing eq. (3) for a batch of image pairs.

    ``objective(model, image1, image2, step, net_image1=None, net_image2=None)`` runs the network (both
    directions in one batched pass), and returns ``(total, terms)``: ``total`` the scalar to minimise and
    ``terms`` a dict of detached scalars: every weighted-in term (unweighted value), the self-supervision
    weight in force, and ``visible_fraction``, the mean of the forward visibility mask, which the trainer
    watches for the degenerate all-occluded solution. ``net_image*`` are the (photometrically augmented)
    images the network sees; the losses always use the un-augmented ``image*``.
    """

    def __init__(self, config: LossConfig | None = None) -> None:
        self.config = config or LossConfig()

    def __call__(self, model: nn.Module, image1: Tensor, image2: Tensor, step: int = 0,
                 net_image1: Tensor | None = None, net_image2: Tensor | None = None):
        cfg = self.config
        n1 = image1 if net_image1 is None else net_image1
        n2 = image2 if net_image2 is None else net_image2
        fw_levels, bw_levels = _flows_both_ways(model, n1, n2)
        h, w = image1.shape[-2:]
        fw, bw = fw_levels[0].float(), bw_levels[0].float()  # finest level (1/4); losses in float32
        fw_full, bw_full = upsample_to(fw, (h, w)), upsample_to(bw, (h, w))
        terms: dict[str, Tensor] = {}
        total = fw.new_zeros(())
        masks = {}
        for name, flow, other in (("fw", fw_full, bw_full), ("bw", bw_full, fw_full)):
            method = cfg.occlusion if step >= cfg.occlusion_after_steps else "none"
            masks[name] = visibility(flow, other, method) * in_frame_mask(flow)
        terms["visible_fraction"] = masks["fw"].mean().detach()

        def add(term: str, weight: float, fn) -> None:
            nonlocal total
            if weight == 0:
                return
            value = 0.5 * (fn(fw_full, fw, image1, image2, masks["fw"]) + fn(bw_full, bw, image2, image1, masks["bw"]))
            terms[term] = value.detach()
            total = total + weight * value

        add("census", cfg.census, lambda full, low, a, b, m: census_loss(a, backward_warp(b, full), m))
        add("smooth", cfg.smooth,
            lambda full, low, a, b, m: smoothness_loss(low, a, cfg.smooth_order, cfg.edge_constant))
        add("non_intersection", cfg.non_intersection,
            lambda full, low, a, b, m: non_intersection_loss(full, a, m, penalty=cfg.penalty))
        add("non_blocking", cfg.non_blocking,
            lambda full, low, a, b, m: non_blocking_loss(full, m, penalty=cfg.penalty))

        weight = cfg.selfsup_weight(step)
        terms["selfsup_weight"] = fw.new_full((), weight)  # made on the device: no host-to-device copy
        if weight > 0:
            value = self._selfsup(model, image1, image2, fw, bw, n1, n2)
            terms["selfsup"] = value.detach()
            total = total + weight * value
        terms["total"] = total.detach()
        return total, terms

    def _selfsup(self, model, image1, image2, teacher_fw, teacher_bw, n1, n2) -> Tensor:
        cfg = self.config
        h, w = image1.shape[-2:]
        crop = cfg.selfsup_crop
        if 2 * crop >= min(h, w):
            raise ValueError(f"selfsup_crop={crop} leaves nothing of a {h}x{w} image")
        # The teacher: the network on the un-augmented images, without dropout and without gradient.
        was_training = model.training
        model.eval()
        with torch.no_grad():
            t_fw, t_bw = _flows_both_ways(model, image1, image2)
        model.train(was_training)
        s_fw, s_bw = _flows_both_ways(model, crop_and_resize(n1, crop), crop_and_resize(n2, crop))
        forward = selfsup_loss(t_fw[0], t_bw[0], s_fw[0], s_bw[0], (crop / h, crop / w),
                               cfg.sigma_teacher, cfg.sigma_student)
        backward = selfsup_loss(t_bw[0], t_fw[0], s_bw[0], s_fw[0], (crop / h, crop / w),
                                cfg.sigma_teacher, cfg.sigma_student)
        return 0.5 * (forward + backward)
