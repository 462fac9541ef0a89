"""Inference API: run any flow network on images of any size and get numpy flow back."""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.precision import fast_bfloat16, inference_network, network_input, resolve_precision
from ..core.warping import backward_warp
from ..evaluation.labelfree import check_colour_weight, check_margins, fuse_flows
from ..losses.occlusion import brox_visibility
from ..losses.photometric import grey255
from ..models.base import FlowPrediction
from ..models.fitting import (
    FIT_MODES,
    Fit,
    check_images,
    check_side,
    check_size,
    fit_to_network,
    image_tensor,
    scaled_size,
)
from .adapt import AdaptConfig, adapt
from .classical import CLASSICAL, classical_applies, classical_flows
from .refinement import VariationalConfig, as_variational_config, refine_flow
from .shipped import SHIPPED_MODELS

__all__ = ["Estimator", "load_estimator", "training_size", "resolve_checkpoint", "FlowPrediction", "SHIPPED_MODELS"]

# The Estimator settings a checkpoint may recommend (its "estimator" entry); the caller's options win.
INFERENCE_KEYS = ("mode", "max_side", "coarse_to_fine", "fuse", "starts", "global_pass", "classical",
                  "colour_weight", "homography_margins", "refine", "refinement")
# Where a coarse-to-fine chain may start: zero flow, or the pair's dominant translation (:func:`dominant_translation`).
STARTS = ("zero", "global")
# The longer side at which the "global" start measures the dominant translation (phase correlation).
GLOBAL_START_SIDE = 256


def resolve_checkpoint(checkpoint: str | os.PathLike) -> Path:
    """The file of a checkpoint given as a path or as a shipped model's name
    (:data:`nccflow.inference.shipped.SHIPPED_MODELS`)."""
    from ..models.checkpoint import CheckpointError

    if str(checkpoint) in SHIPPED_MODELS:
        path = SHIPPED_MODELS[str(checkpoint)].file
        if not path.is_file():
            raise CheckpointError(f"shipped model {checkpoint!r} is not installed ({path} missing)")
        return path
    return Path(checkpoint)


def dominant_translation(image1: Tensor, image2: Tensor, side: int = GLOBAL_START_SIDE) -> Tensor:
    """The translation that best explains each pair as a whole: (B, 2) float32 (x right, y down) in pixels of the
    input, the displacement of image1's content in image2.

    Phase correlation (:func:`skimage.registration.phase_cross_correlation`) of the Hann-windowed grey images
    scaled so that their longer side is ``side`` (area averaging), whole-pixel peak at that scale; a camera pan or
    a dominant moving surface gives its motion, a static or uncorrelated pair about zero. The correlation is
    circular, so a shift beyond half the frame is read as the opposite one; tested up to a sixth of the frame.
    """
    from skimage.filters import window
    from skimage.registration import phase_cross_correlation

    h, w = image1.shape[-2:]
    sh, sw = scaled_size(h, w, side)
    shrink = (lambda x: F.interpolate(grey255(x.float()), size=(sh, sw), mode="area")) if (sh, sw) != (h, w) else \
        (lambda x: grey255(x.float()))
    g1, g2 = shrink(image1).cpu().numpy()[:, 0], shrink(image2).cpu().numpy()[:, 0]
    hann = window("hann", (sh, sw))
    out = []
    for a, b in zip(g1, g2):
        shift, _, _ = phase_cross_correlation(a * hann, b * hann, normalization="phase")
        out.append((-shift[1] * w / sw, -shift[0] * h / sh))  # the shift that registers b onto a, negated
    return torch.tensor(out, dtype=torch.float32, device=image1.device)


def _flag(value, name: str) -> bool:
    """An on/off option as a bool; not ``bool(value)``, which would read ``"false"`` or ``"none"`` as on."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def checked_options(multiple: int, *, mode: str = "pad", max_side=None, size=None, coarse_to_fine=(), fuse=False,
                    starts=("zero",), global_pass=None, classical=(), colour_weight=0.0,
                    homography_margins=(0.0, 0.0), refine=False, refinement=None) -> dict:
    """The inference options of :class:`Estimator` checked and normalised for a network of output stride
    ``multiple``: what its constructor keeps, and how :func:`load_estimator` checks a checkpoint's recommendation
    before it is used. ``size`` becomes an (H, W) tuple of ints, ``coarse_to_fine``, ``starts``, ``classical`` and
    ``homography_margins`` tuples, ``refinement`` a :class:`~nccflow.inference.refinement.VariationalConfig`.

    Raises:
        ValueError: an option outside its domain, in one line that names it. TypeError: ``fuse`` or ``refine`` not
        a bool, ``refinement`` of another type.
    """
    if mode not in FIT_MODES:
        raise ValueError(f"mode must be one of {FIT_MODES}, got {mode!r}")
    if isinstance(coarse_to_fine, (str, bytes, dict)) or not hasattr(coarse_to_fine, "__iter__"):
        raise ValueError(f"coarse_to_fine must be a sequence of sides in px (() for one pass), got {coarse_to_fine!r}")
    sides = tuple(check_side(s, "each side of coarse_to_fine") for s in coarse_to_fine)
    if any(s < multiple for s in sides) or list(sides) != sorted(set(sides)):
        raise ValueError(f"coarse_to_fine must be increasing sides of at least {multiple} px, got {list(sides)}")
    given = starts
    starts = (starts,) if isinstance(starts, str) else \
        tuple(starts) if hasattr(starts, "__iter__") and not isinstance(starts, dict) else None
    if not starts or any(x not in STARTS for x in starts) or list(starts) != [x for x in STARTS if x in starts]:
        raise ValueError(f"starts must be a non-empty subset of {list(STARTS)} in that order, got {given!r}")
    if global_pass is not None and check_side(global_pass, "global_pass") < multiple:
        raise ValueError(f"global_pass must be a side of at least {multiple} px or None, got {global_pass!r}")
    given = classical
    classical = (classical,) if isinstance(classical, str) else \
        tuple(classical) if hasattr(classical, "__iter__") and not isinstance(classical, dict) else None
    if classical is None or any(x not in CLASSICAL for x in classical) or len(set(classical)) < len(classical):
        raise ValueError(f"classical must name distinct candidates of {list(CLASSICAL)} (() for none), got {given!r}")
    if "homography" in classical and "dis" not in classical:
        raise ValueError(f"classical: 'homography' is fitted to DIS's flow and stands in for it where no homography "
                         f"dominates, so it needs 'dis' too, got {given!r}")
    # in CLASSICAL's order whatever the order given (the choice does not depend on it), as str (NumPy strings too)
    # since settings are written to JSON and YAML and compared
    classical = tuple(str(x) for x in CLASSICAL if x in classical)
    return {"mode": mode, "max_side": None if max_side is None else check_side(max_side, "max_side"),
            "size": None if size is None else check_size(size), "coarse_to_fine": sides, "starts": starts,
            "global_pass": None if global_pass is None else int(global_pass), "classical": classical,
            "colour_weight": check_colour_weight(colour_weight),
            "homography_margins": check_margins(homography_margins, 3, "homography_margins",
                                                "(m_dis, m_chain), two numbers in [0, 1)"),
            "fuse": _flag(fuse, "fuse"), "refine": _flag(refine, "refine"),
            "refinement": as_variational_config(refinement)}


def _versions(module: nn.Module) -> tuple[int, ...]:
    """The in-place version counters of a module's tensors: they change whenever an optimiser step or
    ``load_state_dict`` writes into them."""
    return tuple(t._version for t in (*module.parameters(), *module.buffers()))


def _device_of(module: nn.Module) -> torch.device | None:
    tensor = next(module.parameters(), None)
    if tensor is None:
        tensor = next(module.buffers(), None)
    return None if tensor is None else tensor.device


class Estimator:
    """Runs a flow network on image pairs of any size and returns flow at the input resolution.

    Every pass fits the pair to the network with :func:`nccflow.models.fitting.fit_to_network` (the one
    definition of the sizes: ``size``, else ``max_side``, then padding or resizing to the network's multiple) and
    brings the flow back to the input's pixels. With ``coarse_to_fine`` = (s1, s2, ...), the pair is first run
    with its longer side scaled to s1, then s2, ..., and last at the working size: each later pass sees the
    second image warped by the flow so far and adds the residual it finds (f = r + f_prev(p + r)), so motions
    far beyond the network's search range at full size are found at the coarse size and refined at the fine
    one. Sides not below the working size's longer side are skipped.

    ``starts`` says where the chain of passes begins: ``"zero"`` (no motion) and/or ``"global"`` (the pair's
    dominant translation, :func:`dominant_translation`, so that a pan larger than the network's reach at any
    size is found). With both, one chain runs from each through every pass, and the two answers compete per
    pixel by local census error judged at the final pass's working size
    (:func:`nccflow.evaluation.labelfree.fuse_flows`): the pan's start wins on the background, the zero start on
    what moves against it. With ``global_pass``, the global start's chain begins with one more pass, at that
    longer side (coarser than the first of ``coarse_to_fine``), which reaches motion the translation does not
    explain, such as the expansion of a camera driving forward. ``classical`` adds flows that need no network
    (:mod:`nccflow.inference.classical`: ``"dis"``, OpenCV's DIS at the input size; ``"homography"``, the
    dominant homography of DIS's flow) as candidates of that choice; DIS wins where the scene expands or shears
    faster than the network at its working size follows, the homography on flat background and on background
    covered in the second frame.
    ``colour_weight`` adds a colour term to the census error of every such choice
    (:func:`~nccflow.evaluation.labelfree.local_census_error`): census cannot judge flat surfaces, colour can.
    With ``homography_margins`` = (m_dis, m_chain), the homography is the preferred candidate on the pairs where it
    dominates: DIS replaces it at a pixel only where it costs less than (1 - m_dis) times the homography's cost, a
    chain only where it costs less than (1 - m_chain) times it (:func:`~nccflow.evaluation.labelfree.preferred_lowest`);
    a model of the whole frame needs less evidence at a pixel than an answer found for that pixel alone, where
    every flow costs about the same (flat surfaces, background covered in the second frame).
    With ``fuse``, a plain single pass at the working size is run as well and fused with that answer per pixel
    at the input resolution (one more pass; with ``footage-cpu`` it helps Chairs and Sintel
    and loses KITTI and the warped frames, because the single pass wins some pixels whose large motion it misses:
    ``docs/real-motion.md``). With ``refine``, the flow is last
    refined at the input resolution by :func:`nccflow.inference.refinement.refine_flow` (a variational energy
    minimised from the network's answer on a small pyramid: sub-pixel detail the network at its working size
    cannot give; on the CPU, OpenCV).

    Args:
        model: a :class:`~nccflow.models.FlowNetwork`. It is not changed: the estimator runs a copy of it (on
            the estimator's device, channels-last, in eval mode; :func:`~nccflow.core.precision.inference_network`).
        device: torch device; CUDA when available by default.
        mode: ``"pad"`` or ``"resize"`` (see :mod:`nccflow.models.fitting`).
        max_side: downsize inputs whose longer side exceeds it, a positive int (ignored with ``size``); None for
            no limit.
        size: (H, W) positive ints to run the final pass at; None for the input size.
        precision: ``"auto"`` (bfloat16 where the device has it in hardware,
            :func:`~nccflow.core.precision.fast_bfloat16`, else float32), ``"float32"`` (the reference) or
            ``"bfloat16"``; either way the network runs as a channels-last copy made at construction (in bfloat16
            weights for ``"bfloat16"``; flows stay float32; see :mod:`nccflow.core.precision`).
        coarse_to_fine: longer sides of the coarse passes before the final one, coarsest first; () for one pass.
        fuse: also run a single pass from zero at the working size and fuse it with the final answer (no effect
            with one pass from zero only).
        refine: refine the flow at the input resolution (:func:`~nccflow.inference.refinement.refine_flow`).
        refinement: the refinement's parameters: a :class:`~nccflow.inference.refinement.VariationalConfig`, a
            dict of its fields (as ``settings`` records them), or None for
            :data:`~nccflow.inference.refinement.VARIATIONAL`.
        starts: where the chain of passes starts, a non-empty subset of :data:`STARTS` in that order (see above).
        global_pass: the longer side (px) of an extra first pass of the ``"global"`` start's chain, None for
            none; skipped where it is not below the first pass's longer side.
        classical: names of :data:`~nccflow.inference.classical.CLASSICAL` candidates chosen among per pixel with
            the chains (see above), kept in that order; () for none; ``"homography"`` only with ``"dis"``. A
            candidate is left out on frames it cannot run on (DIS: both sides at least 8 px and one at least 12 px,
            as the homography needs DIS's flow, :func:`~nccflow.inference.classical.classical_applies`).
        colour_weight: weight (0-1000) of the colour term in the per-pixel choices (see above); 0 for census alone.
        homography_margins: (m_dis, m_chain), each in [0, 1): the relative margins by which DIS and each chain must
            beat the homography's cost to replace it (see above); (0, 0) for the plain lowest cost.
        checkpoint: where the network came from (``path``, ``step``), as :func:`load_estimator` records it.
        recommended: the inference settings its checkpoint or shipped entry recommends.
        adapted: the record of :func:`nccflow.inference.adapt.adapt` when the network is an adapted copy.

    Raises:
        ValueError: an option outside its domain (sides by :func:`~nccflow.models.fitting.check_side`), in one
        line that names it. TypeError: ``fuse`` or ``refine`` not a bool (a string such as ``"false"`` would
        otherwise read as on), or a model without the flow-network contract.

    ``checkpoint``, ``recommended`` and ``adapted`` are read-only records (copies are returned). The
    estimator runs a channels-last copy of the network (in bfloat16 for ``"bfloat16"``); when the network's weights
    change (an optimiser step, ``load_state_dict``, any in-place operation on a parameter), the copy is made again
    before the next prediction, so it never runs stale weights. Writes through ``parameter.data`` bypass PyTorch's
    version counters that this relies on: make a new estimator after them.
    """

    def __init__(self, model: nn.Module, device=None, mode: str = "pad", max_side: int | None = None,
                 size: tuple[int, int] | None = None, precision: str = "auto",
                 coarse_to_fine: tuple[int, ...] | list[int] = (), fuse: bool = False,
                 starts: tuple[str, ...] | list[str] = ("zero",), global_pass: int | None = None,
                 classical: tuple[str, ...] | list[str] = (), colour_weight: float = 0.0, refine: bool = False,
                 refinement: VariationalConfig | dict | None = None,
                 homography_margins: tuple[float, float] | list[float] = (0.0, 0.0), *,
                 checkpoint: dict | None = None, recommended: dict | None = None,
                 adapted: dict | None = None) -> None:
        from ..core.devices import device_from_name

        multiple = getattr(model, "multiple", None)
        if not isinstance(model, nn.Module) or not isinstance(multiple, int) or multiple < 1:
            raise TypeError(f"Estimator needs a flow network with a positive int `multiple` (nccflow.models."
                            f"FlowNetwork), got {type(model).__name__}")
        self.device = device_from_name(str(device or "auto"))
        self.precision = resolve_precision(precision, self.device)
        if self.precision == "bfloat16" and not fast_bfloat16(self.device):
            logging.getLogger("nccflow").warning("precision bfloat16: %s has no bfloat16 arithmetic in hardware; "
                                                 "expect it to be slower than float32", self.device)
        master = model if _device_of(model) in (None, self.device) else copy.deepcopy(model).to(self.device)
        self.network = inference_network(master, self.precision)
        self.multiple = multiple
        options = checked_options(multiple, mode=mode, max_side=max_side, size=size, coarse_to_fine=coarse_to_fine,
                                  fuse=fuse, starts=starts, global_pass=global_pass, classical=classical,
                                  colour_weight=colour_weight, homography_margins=homography_margins,
                                  refine=refine, refinement=refinement)
        self.mode, self.max_side, self.size = options["mode"], options["max_side"], options["size"]
        self.coarse_to_fine, self.starts = options["coarse_to_fine"], options["starts"]
        self.global_pass, self.classical = options["global_pass"], options["classical"]
        self.colour_weight, self.homography_margins = options["colour_weight"], options["homography_margins"]
        self.fuse, self.refine, self.refinement = options["fuse"], options["refine"], options["refinement"]
        self._records = {"checkpoint": dict(checkpoint or {}), "recommended": dict(recommended or {}),
                         "adapted": dict(adapted) if adapted is not None else None}
        self._master = master
        self._synced = _versions(master)

    @property
    def checkpoint(self) -> dict:
        """Where the network came from: ``path`` and ``step`` of its checkpoint ({} for a network given
        directly)."""
        return dict(self._records["checkpoint"])

    @property
    def recommended(self) -> dict:
        """The settings the checkpoint (or shipped entry) recommends, as :func:`load_estimator` read them."""
        return dict(self._records["recommended"])

    @property
    def adapted(self) -> dict | None:
        """The adaptation record (:func:`nccflow.inference.adapt.adapt`), None for a network that was not adapted."""
        adapted = self._records["adapted"]
        return None if adapted is None else dict(adapted)

    def with_model(self, model: nn.Module, adapted: dict | None = None) -> Estimator:
        """An estimator with the same device, settings and records that runs ``model`` instead (what adaptation
        returns); ``adapted`` is its adaptation record."""
        return type(self)(model, device=self.device, **self.settings, checkpoint=self.checkpoint,
                          recommended=self.recommended, adapted=adapted)

    def _refresh(self) -> None:
        """Re-make the inference copy when the float32 network's weights changed since it was made."""
        if _versions(self._master) != self._synced:
            self.network = inference_network(self._master, self.precision)
            self._synced = _versions(self._master)

    @property
    def model(self) -> nn.Module:
        """The float32 network on the estimator's device (the caller's own module when it was there already):
        what :meth:`adapt` fine-tunes a copy of."""
        return self._master

    @property
    def settings(self) -> dict:
        """The inference settings, as recorded with results (the keyword arguments of the constructor but the
        device): mode, max_side, size, precision, coarse_to_fine, fuse, starts, global_pass, classical,
        colour_weight, homography_margins, refine, and refinement (the fields
        of its :class:`~nccflow.inference.refinement.VariationalConfig`, used when ``refine`` is on)."""
        return {"mode": self.mode, "max_side": self.max_side, "size": list(self.size) if self.size else None,
                "precision": self.precision, "coarse_to_fine": list(self.coarse_to_fine), "fuse": self.fuse,
                "starts": list(self.starts), "global_pass": self.global_pass, "classical": list(self.classical),
                "colour_weight": self.colour_weight, "homography_margins": list(self.homography_margins),
                "refine": self.refine,
                "refinement": dataclasses.asdict(self.refinement)}

    def fit(self, h: int, w: int) -> Fit:
        """How the final pass fits an (h, w) input to the network (:func:`~nccflow.models.fitting.fit_to_network`
        with this estimator's ``size``, ``max_side`` and ``mode``); adaptation trains at exactly this fit."""
        return fit_to_network(h, w, self.multiple, size=self.size, max_side=self.max_side, mode=self.mode)

    def passes(self, h: int, w: int) -> list[Fit]:
        """The fits of every pass for an (h, w) input, coarsest first, the final :meth:`fit` last."""
        final = self.fit(h, w)
        longest = max(final.working_size)
        coarse = [fit_to_network(h, w, self.multiple, max_side=s, mode=self.mode)
                  for s in self.coarse_to_fine if s < longest]
        return [*coarse, final]

    def working_size(self, h: int, w: int) -> tuple[int, int]:
        """The (H, W) the final pass resizes an (h, w) input to before padding."""
        return self.fit(h, w).working_size

    def adapt(self, frames, steps: int | None = None, progress: bool = True, **options) -> Estimator:
        """A copy fine-tuned without ground truth on ``frames`` (a sequence of consecutive (H, W, 3) frames, or
        a dataset of pairs), kept only when it explains held-out pairs of the clip better; this estimator is
        not modified. ``steps`` and ``options`` are the fields of :class:`nccflow.inference.adapt.AdaptConfig`; see
        :func:`nccflow.inference.adapt.adapt`."""
        config = AdaptConfig(**options) if steps is None else AdaptConfig(steps=steps, **options)
        return adapt(self, frames, config, progress=progress)

    def _pass(self, x1: Tensor, x2: Tensor, fit: Fit, flow: Tensor | None) -> Tensor:
        """One pass: the flow of (x1, x2) (x2 warped by ``flow`` when given, the residual composed onto it)."""
        return self._passes(x1, x2, fit, [flow])[0]

    def _passes(self, x1: Tensor, x2: Tensor, fit: Fit, flows: list[Tensor | None]) -> list[Tensor]:
        """One pass of several chains over the same pair, their network inputs in one batch: :meth:`_pass` for
        each of ``flows``."""
        n, k, net = x1.shape[0], len(flows), self.network
        targets = [x2 if flow is None else backward_warp(x2, flow) for flow in flows]
        first = fit.images(x1)
        first = network_input(first if k == 1 else first.repeat(k, 1, 1, 1), net)
        second = network_input(fit.images(targets[0] if k == 1 else torch.cat(targets)), net)
        out = net(first, second)[0].float()
        residuals = fit.flow(out).split(n)
        return [r if flow is None else r + backward_warp(flow, r) for r, flow in zip(residuals, flows)]

    def _choice_size(self, fit: Fit, h: int) -> tuple[int, int] | None:
        """The (H, W) at which the candidates (the starts' chains, the classical flows) are compared: the working
        size of the chains' final pass, None for the input size itself. Judging costs (h w) / (H W) of judging at
        the input size: 0.14 for a 384 px pass of a 1024x436 input. ``experiments/real_motion.py`` ("chosen at the
        input size") compares the two."""
        return fit.working_size if fit.working_size[0] < h else None

    @property
    def batches_chains(self) -> bool:
        """Whether starts with one route run as one batch: not for a network whose feature normalisation pools
        over the batch (``PWCFlow(feature_norm="batch")``), where a chain's answer would depend on the others'."""
        return not getattr(self.network, "pool_batch", False)

    def _chains(self, x1: Tensor, x2: Tensor) -> list[Tensor]:
        """The flow of each start (:data:`STARTS`, in ``starts``' order) carried through its :meth:`route` of
        passes in turn; starts whose routes are equal run each pass together, as one batch through the network
        (unless :attr:`batches_chains` is False). footage-cpu's two chains at 448x1024 take about 0.9 of their
        time run apart on a 2-core CPU (``benchmarks/default_inference.txt``); a batch of two rounds differently
        from a batch of one, by up to about 2e-3 px (``experiments/batched_chains.txt``)."""
        h, w = x1.shape[-2:]
        routes = {start: self.route(start, h, w) for start in self.starts}
        together = self.batches_chains
        done: dict[str, Tensor] = {}
        for start in self.starts:
            if start in done:
                continue
            group = [s for s in self.starts if s == start or (together and routes[s] == routes[start])]
            flows = [self._start(x1, x2, s) for s in group]
            for fit in routes[start]:
                flows = self._passes(x1, x2, fit, flows)
            done.update(zip(group, flows))
        return [done[start] for start in self.starts]

    def _chain(self, x1: Tensor, x2: Tensor, start: str, fits: list[Fit]) -> Tensor:
        """The flow of one start carried through the passes ``fits`` in turn (:meth:`_chains` for one)."""
        flow = self._start(x1, x2, start)
        for fit in fits:
            flow = self._pass(x1, x2, fit, flow)
        return flow

    @staticmethod
    def _start(x1: Tensor, x2: Tensor, start: str) -> Tensor | None:
        """Where a chain from ``start`` begins: None (no motion) for ``"zero"``; for ``"global"`` the pair's
        dominant translation at every pixel, (B, 2, H, W) px."""
        if start != "global":
            return None
        return dominant_translation(x1, x2)[:, :, None, None].expand(-1, -1, *x1.shape[-2:]).contiguous()

    def route(self, start: str, h: int, w: int) -> list[Fit]:
        """The fits of the chain of passes from ``start`` for an (h, w) input: :meth:`passes`, after the
        ``global_pass`` for the ``"global"`` start when it is coarser than their first."""
        passes = self.passes(h, w)
        if start == "global" and self.global_pass is not None and self.global_pass < max(passes[0].working_size):
            return [fit_to_network(h, w, self.multiple, max_side=self.global_pass, mode=self.mode), *passes]
        return passes

    def _candidates(self, x1: Tensor, x2: Tensor) -> tuple[list[Tensor], Tensor | None]:
        """The candidates of the per-pixel choice: the chain of passes from each start, then the classical flows
        that apply, each (B, 2, H, W) px; and, where the homography is among them (last, in CLASSICAL's order), a
        (B,) bool of the pairs where it dominates (elsewhere it is DIS's flow itself), else None."""
        h, w = x1.shape[-2:]
        chains = self._chains(x1, x2)
        names = [name for name in self.classical if classical_applies(name, h, w)]
        classical = classical_flows(names, x1, x2)
        offered = None
        if "homography" in names:
            offered = (classical[-1] != classical[0]).flatten(1).any(1)
            if not offered.any():
                # the candidate is DIS's flow itself, which changes no choice (ties keep the first), so it is not
                # judged again (a camera driving forward, KITTI)
                classical.pop()
                offered = None
        return chains + classical, offered

    def _flow(self, x1: Tensor, x2: Tensor) -> Tensor:
        """The flow of the class docstring: a chain of passes from each start and the classical candidates, their
        per-pixel choice (the homography preferred by ``homography_margins`` on the pairs it dominates), with
        ``fuse`` the fusion with a single pass, with ``refine`` the refinement at the input resolution."""
        h, w = x1.shape[-2:]
        passes = self.passes(h, w)
        flows, offered = self._candidates(x1, x2)
        margins = None
        if offered is not None and any(self.homography_margins):
            against_dis, against_chain = self.homography_margins
            margins = [against_chain] * (len(flows) - 2) + [against_dis]  # the chains, then DIS
        flow = flows[0] if len(flows) == 1 else fuse_flows(x1, x2, flows, size=self._choice_size(passes[-1], h),
                                                           colour_weight=self.colour_weight, margins=margins,
                                                           preferred=offered)
        if self.fuse and (len(passes) > 1 or self.starts != ("zero",)):
            # the single pass from zero; with no coarse pass it is the zero start's chain, already run
            single = flows[0] if len(passes) == 1 and self.starts[0] == "zero" else \
                self._pass(x1, x2, passes[-1], None)
            flow = fuse_flows(x1, x2, [single, flow], colour_weight=self.colour_weight)
        return refine_flow(x1, x2, flow, self.refinement) if self.refine else flow

    @torch.no_grad()
    def predict_batch(self, image1: Tensor, image2: Tensor, occlusion: bool = False) -> FlowPrediction:
        """Flow of (B, 3, H, W) float pairs in [0, 1], at their resolution.

        Returns:
            A :class:`FlowPrediction`: ``flow`` (B, 2, H, W) float32 in pixels; with ``occlusion``, ``visible``
            (B, 1, H, W), the forward-backward check of the two directions (1 = visible), else None. An empty
            batch (B = 0) gives empty tensors.

        Raises:
            ValueError: images that are not floating (B, 3, H, W) tensors of one shape with finite values in
            [0, 1] (:func:`~nccflow.models.fitting.check_images`: divide a uint8 batch by 255; :meth:`predict`
            takes uint8 arrays).
        """
        check_images(image1, image2, "predict_batch")
        occlusion = _flag(occlusion, "occlusion")
        x1, x2 = image1.to(self.device, torch.float32), image2.to(self.device, torch.float32)
        b = x1.shape[0]
        if b == 0:
            empty = x1.new_zeros(0, 2, *x1.shape[-2:])
            return FlowPrediction(empty, x1.new_zeros(0, 1, *x1.shape[-2:]) if occlusion else None)
        if occlusion:
            x1, x2 = torch.cat([x1, x2]), torch.cat([x2, x1])
        self._refresh()
        was_training = self.network.training
        self.network.eval()
        try:
            flow = self._flow(x1, x2)
        finally:
            self.network.train(was_training)
        if not occlusion:
            return FlowPrediction(flow)
        fw, bw = flow[:b], flow[b:]
        return FlowPrediction(fw, brox_visibility(fw, bw))

    def predict(self, image1, image2, occlusion: bool = False) -> FlowPrediction:
        """Flow from ``image1`` to ``image2``.

        Args:
            image1, image2: uint8 or float [0, 1] arrays, (H, W, 3) RGB or (H, W) grey, same size.
            occlusion: also compute the forward-backward visibility mask.

        Returns:
            A :class:`FlowPrediction` of numpy arrays: ``flow`` float32 (H, W, 2) in pixels (x right, y down);
            with ``occlusion``, ``visible`` a bool (H, W) mask, True where the pixel is visible in the second
            frame, else None.
        """
        t1, t2 = image_tensor(image1, "image1"), image_tensor(image2, "image2")
        if t1.shape != t2.shape:
            raise ValueError(f"image1 and image2 must have the same size, got {tuple(t1.shape[-2:])} and "
                             f"{tuple(t2.shape[-2:])}")
        out = self.predict_batch(t1, t2, occlusion)
        visible = None if out.visible is None else out.visible[0, 0].cpu().numpy() > 0.5
        return FlowPrediction(out.flow[0].permute(1, 2, 0).cpu().numpy(), visible)


def training_size(data: dict) -> tuple[int, int] | None:
    """The (H, W) a checkpoint was trained at when its pairs were resized to one size (``resize_to``), from the
    configuration stored in it; None when it trained at the frames' own scale (crops of native frames, as the
    ``footage`` preset does, are not a size to resize to)."""
    geometric = (data.get("config") or {}).get("augment", {}).get("geometric", {})
    size = geometric.get("resize_to")
    return (int(size[0]), int(size[1])) if size else None


def load_estimator(checkpoint: str | os.PathLike, device=None, resolution: str = "train", **options) -> Estimator:
    """Load an :class:`Estimator` from an nccflow checkpoint file, or a shipped model by name
    (``"footage-cpu"``, ``"synthetic-cpu"``). Raises :class:`nccflow.models.checkpoint.CheckpointError` for anything
    else.

    ``resolution="train"`` (default) runs the network at the checkpoint's training size when it has one (see
    :func:`training_size`; the images are resized to it and the flow rescaled back, as UFlow evaluates);
    ``"native"`` runs it at each input's own size (padded to the network's multiple). ``options`` go to
    :class:`Estimator` and win over both."""
    from ..models.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint

    if resolution not in ("train", "native"):
        raise ValueError(f"resolution must be 'train' or 'native', got {resolution!r}")
    path = resolve_checkpoint(checkpoint)
    data = load_checkpoint(path)
    # A shipped model runs with its entry's settings; another checkpoint with those it recommends (its
    # "estimator" entry); the caller's options win over both.
    entry = data.get("estimator", {})
    if not isinstance(entry, dict):
        raise CheckpointError(f"{path}: its 'estimator' entry (recommended inference settings) must be a mapping, "
                              f"got {type(entry).__name__}")
    recommended = dict(entry)
    if str(checkpoint) in SHIPPED_MODELS:
        recommended = {k: v for k, v in recommended.items() if k not in INFERENCE_KEYS}
        recommended.update(SHIPPED_MODELS[str(checkpoint)].inference)
    if recommended.get("global_init") and "starts" not in recommended:  # the key of nccflow before "starts"
        recommended["starts"] = ["global"]
    kwargs = {k: v for k, v in recommended.items() if k in INFERENCE_KEYS}
    if resolution == "train" and training_size(data) is not None:
        kwargs["size"] = training_size(data)
    model = model_from_checkpoint(data, path)
    from_file = {k: v for k, v in kwargs.items() if k not in options and k in recommended}
    try:  # the file's own recommendation, before the caller's options join it: a bad one is the file's fault
        checked_options(model.multiple, **from_file)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its recommended inference setting is invalid: {e} (recommended: "
                              f"{sorted(from_file)}; pass that option to override it)") from e
    kwargs.update(options)
    return Estimator(model, device=device, **kwargs, checkpoint={"path": str(path), "step": data.get("step")},
                     recommended=recommended)
