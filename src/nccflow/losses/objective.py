"""The complete unsupervised objective of the paper, eq. (3):

    L = a1 L_census + a2 L_smooth(k) + a3 L_non-inter + a4 L_non-block + a5 L_dist,

computed for the forward and the backward flow and averaged over the two directions, as in UFlow. Paper
defaults: a1 = 1, a2 = 4 (first order), a3 = a4 = 0.01, a5 = 0 for the first half of training and then a
constant (UFlow: 0.6 after a linear ramp). A weight of 0 skips the computation of its term.

Beside eq. (3), the ``distill`` term (weight 0 in every paper preset, so it is not computed there) pulls the
forward flow towards a target flow where the batch has one: a classical teacher's flow on real pairs
(:mod:`nccflow.inference.teacher`) or the known flow of pairs made from real frames by a known motion
(:mod:`nccflow.data.warped`). The paper's self-supervision (a5) is already distillation, from the network itself;
this one starts from a teacher that is stronger than the student.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace

import torch
from torch import Tensor, nn

from ..core.warping import backward_warp, in_frame_mask, resize_flow
from .geometric import PENALTIES, non_blocking_loss, non_intersection_loss
from .occlusion import OCCLUSION_METHODS, visibility
from .photometric import census_loss
from .selfsup import crop_and_resize, selfsup_loss
from .smoothness import smoothness_loss

__all__ = ["LossConfig", "UnsupervisedObjective", "LossContext", "Term", "TERMS", "register_term", "flows_both_ways",
           "upsample_to", "WEIGHTS", "distill_loss", "DISTILL_LEVELS"]

# The weights a1..a5 of eq. (3), fields of LossConfig.
WEIGHTS = ("census", "smooth", "non_intersection", "non_blocking", "selfsup")
DISTILL_LEVELS = ("output", "all")  # where the distill term reads the network (LossConfig.distill_levels)


@dataclass(frozen=True)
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
            value over the ramp (a training configuration's ``selfsup_start_fraction`` sets the start at parse).
        selfsup_crop: pixels cropped on each side for the student; sigma_teacher / sigma_student: UFlow's
            Gaussian consistency constants.
        distill: the weight of the ``distill`` term (not in the paper; module docstring, :func:`distill_loss`).
        distill_levels: where the ``distill`` term reads the network: ``"output"`` (its finest flow, brought to
            the image size) or ``"all"`` (every decoded level, each brought to the image size, averaged: PWC-Net's
            multi-scale supervision, so that the coarse levels, which alone hold large motion, learn to read
            their cost volumes; ``experiments/level_supervision.txt``). The mean keeps the term's scale (px), so
            the output itself weighs 1/L of ``distill`` (L levels: 4 for the CPU models); PWC-Net's weights
            (0.32 ... 0.005 on sums over each level's own pixels) weigh the finest level most, about 4:2:1:1:1 per
            image pixel from the finest.
        distill_power: the exponent q of the ``distill`` term's per-pixel penalty d^q (d: end-point distance, px;
            :func:`distill_loss`). 1 (the default) is the mean end-point distance; q < 1 is PWC-Net's robust
            fine-tuning loss (q = 0.4 there, on the L1 distance), which weighs a pixel's error less the larger it
            is, so that a few pixels far off (large motion, a teacher's outliers) do not drown the sub-pixel error
            of small motion. Its gradient at d is q d^(q-1): at q = 0.4 a weight of 1/q keeps the pull of a 1 px
            error.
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
    distill: float = 0.0
    distill_levels: str = "output"
    distill_power: float = 1.0

    def __post_init__(self) -> None:
        if self.occlusion not in OCCLUSION_METHODS:
            raise ValueError(f"occlusion must be one of {OCCLUSION_METHODS}, got {self.occlusion!r}")
        if self.penalty not in PENALTIES:
            raise ValueError(f"penalty must be one of {PENALTIES}, got {self.penalty!r}")
        if self.distill_levels not in DISTILL_LEVELS:
            raise ValueError(f"distill_levels must be one of {DISTILL_LEVELS}, got {self.distill_levels!r}")
        if not 0 < self.distill_power <= 1:
            raise ValueError(f"distill_power must be in (0, 1], got {self.distill_power}")
        if self.smooth_order not in (1, 2):
            raise ValueError(f"smooth_order must be 1 or 2, got {self.smooth_order}")
        for name in (*WEIGHTS, "distill"):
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


def _declares(model: nn.Module, ability: str) -> bool:
    """Whether the network declares ``ability`` (an attribute of :class:`nccflow.models.FlowNetwork`:
    ``takes_both_ways``, ``takes_groups``), looking through DistributedDataParallel to the module it wraps; a
    module that declares nothing has none of them."""
    net = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
    return bool(getattr(net, ability, False))


def flows_both_ways(model: nn.Module, image1: Tensor, image2: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """Forward and backward flows of a (B, 3, H, W) pair in one call of the network (through its wrapper, so that
    DistributedDataParallel sees it): (fw levels, bw levels), each a list finest first of (B, 2, h, w).

    A network that declares ``takes_both_ways`` (:class:`~nccflow.models.PWCFlow`) computes each image's
    features once for both directions; one that declares ``takes_groups`` gets the stacked pair with
    ``groups=2``, so that its random choices (level dropout) are drawn for each direction on its own, as in UFlow's
    two calls; any other network (the registry's contract: two images in) gets the stacked pair."""
    b = image1.shape[0]
    if _declares(model, "takes_both_ways"):
        flows = model(image1, image2, both_ways=True)
    else:
        pair = torch.cat([image1, image2]), torch.cat([image2, image1])
        flows = model(*pair, groups=2) if _declares(model, "takes_groups") else model(*pair)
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


@dataclass(frozen=True)
class LossContext:
    """What every term of the objective sees for one batch (shared, computed once).

    Attributes:
        config: the :class:`LossConfig`.
        step: the training step.
        model: the network (a term may run it again, as self-supervision does).
        image1, image2: the un-augmented (B, 3, H, W) images in [0, 1], on which the losses are computed.
        net_image1, net_image2: the images the network saw (photometrically augmented).
        flows: ``"fw"`` / ``"bw"`` -> (B, 2, H, W) flow in pixels at the image size.
        flows_low: ``"fw"`` / ``"bw"`` -> the network's finest (1/4) flow (B, 2, H/4, W/4), float32.
        levels: ``"fw"`` / ``"bw"`` -> every level the network returned, finest first, each (B, 2, h, w) in pixels
            of its own resolution (``flows_low`` is the first); None where the context was built without them.
        masks: ``"fw"`` / ``"bw"`` -> (B, 1, H, W) visibility (1 = visible and inside the frame) of each direction.
        direction: ``"fw"`` or ``"bw"`` for a per-direction term (see :class:`Term`), None otherwise.
        targets: None, or ``{"flow": (B, 2, H, W) px, "valid": (B, 1, H, W) in [0, 1]}``: a target for the
            forward flow where ``valid`` (a teacher's or a known one), for the ``distill`` term.
    """

    config: LossConfig
    step: int
    model: nn.Module
    image1: Tensor
    image2: Tensor
    net_image1: Tensor
    net_image2: Tensor
    flows: dict
    flows_low: dict
    masks: dict
    direction: str | None = None
    targets: dict | None = None
    levels: dict | None = None

    def along(self, direction: str) -> LossContext:
        """The context of one direction: ``"fw"`` (image1 -> image2) or ``"bw"`` (image2 -> image1)."""
        return replace(self, direction=direction)

    def _pick(self, fw, bw):
        if self.direction is None:
            raise ValueError("this is not a per-direction context: use along('fw') or along('bw')")
        return fw if self.direction == "fw" else bw

    @property
    def flow(self) -> Tensor:
        """This direction's flow at the image size, (B, 2, H, W) px."""
        return self.flows[self._pick("fw", "bw")]

    @property
    def flow_low(self) -> Tensor:
        """This direction's finest network flow, (B, 2, H/4, W/4) px of that resolution."""
        return self.flows_low[self._pick("fw", "bw")]

    @property
    def mask(self) -> Tensor:
        """This direction's visibility, (B, 1, H, W)."""
        return self.masks[self._pick("fw", "bw")]

    @property
    def source(self) -> Tensor:
        """The image the flow starts from (image1 forward, image2 backward)."""
        return self._pick(self.image1, self.image2)

    @property
    def target(self) -> Tensor:
        """The image the flow points into (image2 forward, image1 backward)."""
        return self._pick(self.image2, self.image1)


@dataclass(frozen=True)
class Term:
    """One term of the objective: ``total += weight(config, step) * value``.

    Attributes:
        name: the term's name (its entry in the terms dict the objective returns, and in ``metrics.jsonl``).
        fn: ``fn(ctx) -> Tensor`` a scalar. With ``per_direction`` (the default) it is called on
            ``ctx.along("fw")`` and ``ctx.along("bw")`` and the two values are averaged, as UFlow averages every
            loss over the two directions; otherwise it is called once on the shared context.
        weight: a number, or ``weight(config, step) -> float``. A weight of 0 skips the term (it is not computed).
        per_direction: see ``fn``.
        log_weight: also record the weight in force as ``NAME_weight`` (for scheduled weights).
    """

    name: str
    fn: Callable[[LossContext], Tensor]
    weight: float | Callable[[LossConfig, int], float]
    per_direction: bool = True
    log_weight: bool = False

    def weight_at(self, config: LossConfig, step: int) -> float:
        """The weight of this term at ``step``."""
        return float(self.weight(config, step) if callable(self.weight) else self.weight)


def census_term(ctx: LossContext) -> Tensor:
    """a1's term: the census loss of eq. (1) between the source and the target warped back by the flow, over the
    visible pixels."""
    return census_loss(ctx.source, backward_warp(ctx.target, ctx.flow), ctx.mask)


def smooth_term(ctx: LossContext) -> Tensor:
    """a2's term: the edge-aware smoothness of eq. (2) of order k on the network's 1/4 flow."""
    return smoothness_loss(ctx.flow_low, ctx.source, ctx.config.smooth_order, ctx.config.edge_constant)


def non_intersection_term(ctx: LossContext) -> Tensor:
    """a3's term: the non-intersection loss, eqs. (4)-(7), on the visible pixels."""
    return non_intersection_loss(ctx.flow, ctx.source, ctx.mask, penalty=ctx.config.penalty)


def non_blocking_term(ctx: LossContext) -> Tensor:
    """a4's term: the non-blocking loss, eqs. (8)-(11), on the visible pixels."""
    return non_blocking_loss(ctx.flow, ctx.mask, penalty=ctx.config.penalty)


def selfsup_term(ctx: LossContext) -> Tensor:
    """a5's term: UFlow's self-supervision. The teacher is the network on the un-augmented full images (eval
    mode, no gradient); the student is the network on the augmented images cropped by ``selfsup_crop`` on every
    side and resized back. Both directions are computed together and averaged."""
    cfg, model = ctx.config, ctx.model
    h, w = ctx.image1.shape[-2:]
    crop = cfg.selfsup_crop
    if 2 * crop >= min(h, w):
        raise ValueError(f"selfsup_crop={crop} leaves nothing of a {h}x{w} image")
    was_training = model.training
    model.eval()
    with torch.no_grad():
        t_fw, t_bw = flows_both_ways(model, ctx.image1, ctx.image2)
    model.train(was_training)
    s_fw, s_bw = flows_both_ways(model, crop_and_resize(ctx.net_image1, crop), crop_and_resize(ctx.net_image2, crop))
    border = (crop / h, crop / w)
    forward = selfsup_loss(t_fw[0], t_bw[0], s_fw[0], s_bw[0], border, cfg.sigma_teacher, cfg.sigma_student)
    backward = selfsup_loss(t_bw[0], t_fw[0], s_bw[0], s_fw[0], border, cfg.sigma_teacher, cfg.sigma_student)
    return 0.5 * (forward + backward)


def distill_loss(flow: Tensor, target: Tensor, valid: Tensor, eps: float = 1e-3, power: float = 1.0) -> Tensor:
    """Mean end-point distance between ``flow`` and ``target`` over the ``valid`` pixels, each raised to ``power``:
    sum_p v(p) d(p)^q / sum_p v(p) with d(p) = sqrt(|f(p) - t(p)|^2 + eps^2) (px^q; 0 where nothing is valid). At
    q = 1 it is the mean end-point error; q < 1 is a robust penalty in the form of PWC-Net's fine-tuning loss
    (:attr:`LossConfig.distill_power`; not in the NccFlow paper). Pixels whose target is not finite count as not
    valid, whatever ``valid`` says there.

    Args:
        flow, target: (B, 2, H, W) px. valid: (B, 1, H, W) weights in [0, 1]. power: q in (0, 1].
    """
    # A target that is not finite (a homography's flow through the line at infinity, a teacher's overflow) is not
    # valid, and an invalid pixel must not reach the sum: inf x 0 is NaN.
    valid = torch.where(torch.isfinite(target).all(1, keepdim=True), valid, torch.zeros_like(valid))
    target = torch.where(valid > 0, target, flow.detach())
    dist = ((flow - target) ** 2).sum(1, keepdim=True).add(eps**2).sqrt()
    if power != 1.0:
        dist = dist.pow(power)
    return (dist * valid).sum() / valid.sum().clamp_min(1.0)


def distill_term(ctx: LossContext) -> Tensor:
    """The ``distill`` term: :func:`distill_loss` (at :attr:`LossConfig.distill_power`) of the forward flow at the
    image size against the batch's target flow (zero where the batch has no targets). With ``distill_levels="all"``,
    the mean of that loss over every decoded level, each level's flow brought to the image size (:func:`upsample_to`,
    px of the image)."""
    if ctx.targets is None:
        return ctx.flows["fw"].new_zeros(())
    target, valid = ctx.targets["flow"].float(), ctx.targets["valid"].float()
    if ctx.config.distill_levels == "output":
        return distill_loss(ctx.flows["fw"], target, valid, power=ctx.config.distill_power)
    if ctx.levels is None:
        raise ValueError("distill_levels='all' needs the context's levels (UnsupervisedObjective.context builds them)")
    size = tuple(target.shape[-2:])
    flows = [ctx.flows["fw"], *(upsample_to(f.float(), size) for f in ctx.levels["fw"][1:])]
    return torch.stack([distill_loss(f, target, valid, power=ctx.config.distill_power) for f in flows]).mean()


# The terms of eq. (3), in order; their weights are the LossConfig fields a1..a5.
TERMS: dict[str, Term] = {}


def register_term(term: Term) -> Term:
    """Add a term to :data:`TERMS`, the default list of every :class:`UnsupervisedObjective` made afterwards
    (one line per new loss; ``docs/objective.md``). A name that is already registered is refused."""
    if term.name in TERMS or term.name in ("total", "visible_fraction"):
        raise ValueError(f"an objective term named {term.name!r} is already registered")
    TERMS[term.name] = term
    return term


register_term(Term("census", census_term, lambda cfg, step: cfg.census))
register_term(Term("smooth", smooth_term, lambda cfg, step: cfg.smooth))
register_term(Term("non_intersection", non_intersection_term, lambda cfg, step: cfg.non_intersection))
register_term(Term("non_blocking", non_blocking_term, lambda cfg, step: cfg.non_blocking))
register_term(Term("selfsup", selfsup_term, lambda cfg, step: cfg.selfsup_weight(step), per_direction=False,
                   log_weight=True))
register_term(Term("distill", distill_term, lambda cfg, step: cfg.distill, per_direction=False))


class UnsupervisedObjective:
    """Callable computing eq. (3) for a batch of image pairs, as a list of :class:`Term`.

    ``objective(model, image1, image2, step, net_image1=None, net_image2=None, targets=None)`` runs the network once
    for both directions (:func:`flows_both_ways`), builds the shared :class:`LossContext` (flows at the image size,
    visibility masks), and sums the weighted terms. It returns ``(total, terms)``: ``total`` the scalar to
    minimise and ``terms`` a dict of detached scalars: every weighted-in term (unweighted value), the weight of
    terms that log it (``selfsup_weight``), ``visible_fraction`` (the mean of the forward visibility mask, which
    the trainer watches for the degenerate all-occluded solution) and ``total``. ``net_image*`` are the
    (photometrically augmented) images the network sees; the losses always use the un-augmented ``image*``.

    Args:
        config: the :class:`LossConfig` (weights and variants).
        terms: the terms, in order; default: :data:`TERMS` as registered when the objective is made.
    """

    def __init__(self, config: LossConfig | None = None, terms: Iterable[Term] | None = None) -> None:
        self.config = config or LossConfig()
        self.terms = tuple(TERMS.values() if terms is None else terms)
        names = [term.name for term in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"objective terms must have distinct names, got {names}")

    def context(self, model: nn.Module, image1: Tensor, image2: Tensor, step: int = 0,
                net_image1: Tensor | None = None, net_image2: Tensor | None = None,
                targets: dict | None = None) -> LossContext:
        """The shared context of one batch: the network's flows both ways, brought to the image size, and the
        visibility of each direction (occlusion masking starts at ``occlusion_after_steps``); ``targets`` as
        :attr:`LossContext.targets`."""
        cfg = self.config
        n1 = image1 if net_image1 is None else net_image1
        n2 = image2 if net_image2 is None else net_image2
        fw_levels, bw_levels = flows_both_ways(model, n1, n2)
        size = image1.shape[-2:]
        low = {"fw": fw_levels[0].float(), "bw": bw_levels[0].float()}  # finest level (1/4); losses in float32
        full = {k: upsample_to(v, size) for k, v in low.items()}
        method = cfg.occlusion if step >= cfg.occlusion_after_steps else "none"
        masks = {k: visibility(full[k], full[o], method) * in_frame_mask(full[k]) for k, o in (("fw", "bw"),
                                                                                                ("bw", "fw"))}
        return LossContext(cfg, step, model, image1, image2, n1, n2, full, low, masks, targets=targets,
                           levels={"fw": fw_levels, "bw": bw_levels})

    def __call__(self, model: nn.Module, image1: Tensor, image2: Tensor, step: int = 0,
                 net_image1: Tensor | None = None, net_image2: Tensor | None = None, targets: dict | None = None):
        ctx = self.context(model, image1, image2, step, net_image1, net_image2, targets)
        low = ctx.flows_low["fw"]
        terms: dict[str, Tensor] = {"visible_fraction": ctx.masks["fw"].mean().detach()}
        total = low.new_zeros(())
        for term in self.terms:
            weight = term.weight_at(self.config, step)
            if term.log_weight:
                terms[f"{term.name}_weight"] = low.new_full((), weight)  # made on the device: no host copy
            if weight == 0:
                continue
            if term.per_direction:
                value = 0.5 * (term.fn(ctx.along("fw")) + term.fn(ctx.along("bw")))
            else:
                value = term.fn(ctx)
            terms[term.name] = value.detach()
            total = total + weight * value
        terms["total"] = total.detach()
        return total, terms
