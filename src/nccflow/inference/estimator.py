"""Inference API: run any flow network on images of any size and get numpy flow back.

:class:`Estimator` runs a network through the named stages of an
:class:`~nccflow.inference.settings.InferenceSettings` (network chains, classical candidates, the per-pixel choice,
fusion, refinement); :func:`load_estimator` builds one from a checkpoint or a shipped model with the settings it
recommends.
"""

from __future__ import annotations

import copy
import logging
import os

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.precision import fast_bfloat16, inference_network, network_input, resolve_precision
from ..core.warping import backward_warp
from ..losses.occlusion import brox_visibility
from ..losses.photometric import grey255
from ..models.base import FlowNetwork, FlowPrediction
from ..models.checkpoint import resolve_checkpoint, training_size
from ..models.fitting import Fit, check_images, image_tensor, scaled_size
from .adapt import AdaptConfig, adapt
from .settings import OPTIONS, PIPELINES, STARTS, InferenceSettings, Offer, _flag
from .shipped import SHIPPED_MODELS

__all__ = ["Estimator", "load_estimator", "dominant_translation", "checked_options", "FlowPrediction",
           "SHIPPED_MODELS", "INFERENCE_KEYS", "STARTS"]

# The Estimator settings a checkpoint may recommend (its "estimator" entry); the caller's options win. The working
# size is not among them: load_estimator's resolution decides it.
INFERENCE_KEYS = tuple(k for k in OPTIONS if k != "size")
# The longer side at which the "global" start measures the dominant translation (phase correlation).
GLOBAL_START_SIDE = 256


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


def checked_options(multiple: int, **options) -> dict:
    """The inference options of :class:`Estimator` checked and normalised for a network of output stride
    ``multiple`` (:meth:`InferenceSettings.from_options <nccflow.inference.settings.InferenceSettings.from_options>`),
    as the plain data :meth:`Estimator.settings` records (precision aside). Raises as ``from_options`` does."""
    return InferenceSettings.from_options(multiple, **options).options()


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

    What runs is an :class:`~nccflow.inference.settings.InferenceSettings`, a frozen list of named stages, run in
    this order:

    1. **network** (:class:`~nccflow.inference.settings.NetworkPasses`): every pass fits the pair to the network
       with :func:`nccflow.models.fitting.fit_to_network` (``size``, else ``max_side``, then padding or resizing
       to the network's multiple) and brings the flow back to the input's pixels. With ``coarse_to_fine`` = (s1,
       s2, ...), the pair is first run with its longer side scaled to s1, then s2, ..., and last at the working
       size: each later pass sees the second image warped by the flow so far and adds the residual it finds
       (f = r + f_prev(p + r)), so motions far beyond the network's search range at full size are found at the
       coarse size and refined at the fine one. Sides not below the working size's longer side are skipped. One
       chain of passes runs from each of ``starts``: ``"zero"`` (no motion) and/or ``"global"`` (the pair's
       dominant translation, :func:`dominant_translation`, so that a pan larger than the network's reach at any
       size is found); with ``global_pass``, the global start's chain begins with one more pass at that longer
       side, which reaches motion the translation does not explain, such as the expansion of a camera driving
       forward. Chains with the same route run each pass as one batch, unless the network pools over the batch
       (:attr:`~nccflow.models.FlowNetwork.pools_batch`).
    2. **classical** (:class:`~nccflow.inference.settings.ClassicalCandidates`): flows that need no network
       (:mod:`nccflow.inference.classical`: ``"dis"``, OpenCV's DIS at the input size; ``"homography"``, the
       dominant homography of DIS's flow, a candidate on the pairs where it dominates), each offered to the choice
       where it applies.
    3. **choice** (:class:`~nccflow.inference.settings.Choice`): the chains and the candidates compete per pixel
       by local census error (:func:`nccflow.inference.choice.fuse_flows`) judged at the final pass's working
       size, plus ``colour_weight`` times the colour difference (census cannot judge flat surfaces, colour can).
       With ``homography_margins`` = (m_dis, m_chain), the homography is preferred on the pairs where it
       dominates: DIS replaces it at a pixel only where it costs less than (1 - m_dis) times the homography's
       cost, a chain only where it costs less than (1 - m_chain) times it
       (:func:`~nccflow.inference.choice.preferred_lowest`).
    4. **fuse** (:class:`~nccflow.inference.settings.Fusion`): with ``fuse``, a plain single pass at the working
       size is run as well and fused with that answer per pixel at the input resolution.
    5. **refinement** (:class:`~nccflow.inference.settings.Refinement`): with ``refine``, the flow is refined at
       the input resolution by :func:`nccflow.inference.refinement.refine_flow` (a variational energy minimised
       from the network's answer on a small pyramid: sub-pixel detail the network at its working size cannot
       give; OpenCV).

    ``docs/real-motion.md`` measures what each stage adds.

    Args:
        model: a :class:`~nccflow.models.FlowNetwork`. It is not changed: the estimator runs a copy of it (on
            the estimator's device, channels-last, in eval mode; :func:`~nccflow.core.precision.inference_network`).
        settings: the :class:`~nccflow.inference.settings.InferenceSettings` to run; None for the defaults (one
            pass at the input size).
        device: torch device; CUDA when available by default.
        precision: ``"auto"`` (bfloat16 where the device has it in hardware,
            :func:`~nccflow.core.precision.fast_bfloat16`, else float32), ``"float32"`` (the reference) or
            ``"bfloat16"``; either way the network runs as a channels-last copy made at construction (in bfloat16
            weights for ``"bfloat16"``; flows stay float32; see :mod:`nccflow.core.precision`).
        checkpoint: where the network came from (``path``, ``step``), as :func:`load_estimator` records it.
        recommended: the inference settings its checkpoint or shipped entry recommends.
        adapted: the record of :func:`nccflow.inference.adapt.adapt` when the network is an adapted copy.
        options: keyword options of the settings, applied over ``settings``
            (:meth:`~nccflow.inference.settings.InferenceSettings.from_options`: ``mode``, ``max_side``, ``size``,
            ``coarse_to_fine``, ``starts``, ``global_pass``, ``classical``, ``colour_weight``,
            ``homography_margins``, ``fuse``, ``refine``, ``refinement``).

    Raises:
        ValueError: an option outside its domain (sides by :func:`~nccflow.models.fitting.check_side`), in one
        line that names it. TypeError: an unknown option, ``fuse`` or ``refine`` not a bool (a string such as
        ``"false"`` would otherwise read as on), or a model that is not a flow network.

    ``checkpoint``, ``recommended`` and ``adapted`` are read-only records (copies are returned). The
    estimator runs a channels-last copy of the network (in bfloat16 for ``"bfloat16"``); when the network's weights
    change (an optimiser step, ``load_state_dict``, any in-place operation on a parameter), the copy is made again
    before the next prediction, so it never runs stale weights. Writes through ``parameter.data`` bypass PyTorch's
    version counters that this relies on: make a new estimator after them.
    """

    def __init__(self, model: nn.Module, settings: InferenceSettings | None = None, *, device=None,
                 precision: str = "auto", checkpoint: dict | None = None, recommended: dict | None = None,
                 adapted: dict | None = None, **options) -> None:
        from ..core.devices import device_from_name

        multiple = getattr(model, "multiple", None)
        if not isinstance(model, FlowNetwork) or not isinstance(multiple, int) or multiple < 1:
            raise TypeError(f"Estimator needs a flow network with a positive int `multiple` (nccflow.models."
                            f"FlowNetwork), got {type(model).__name__}")
        if settings is not None and not isinstance(settings, InferenceSettings):
            raise TypeError(f"settings must be an InferenceSettings or None, got {type(settings).__name__}")
        self.device = device_from_name(str(device or "auto"))
        self.precision = resolve_precision(precision, self.device)
        if self.precision == "bfloat16" and not fast_bfloat16(self.device):
            logging.getLogger("nccflow").warning("precision bfloat16: %s has no bfloat16 arithmetic in hardware; "
                                                 "expect it to be slower than float32", self.device)
        self.multiple = multiple
        # the options once into the settings, checked for this network (its multiple bounds the pass sizes)
        base = {} if settings is None else settings.options()
        self.inference = InferenceSettings.from_options(multiple, **{**base, **options})
        master = model if _device_of(model) in (None, self.device) else copy.deepcopy(model).to(self.device)
        self.network = inference_network(master, self.precision)
        self._records = {"checkpoint": dict(checkpoint or {}), "recommended": dict(recommended or {}),
                         "adapted": dict(adapted) if adapted is not None else None}
        self._master = master
        self._synced = _versions(master)

    # ---- the settings, stage by stage (read-only: make a new estimator, or with_settings, to change them)
    mode = property(lambda self: self.inference.network.mode, doc="How passes reach the network's multiple.")
    max_side = property(lambda self: self.inference.network.max_side, doc="The final pass's longest side, px.")
    size = property(lambda self: self.inference.network.size, doc="The final pass's (H, W), or None.")
    coarse_to_fine = property(lambda self: self.inference.network.coarse_to_fine, doc="The coarse passes' sides.")
    starts = property(lambda self: self.inference.network.starts, doc="Where the chains start (STARTS).")
    global_pass = property(lambda self: self.inference.network.global_pass, doc="The global chain's first side.")
    classical = property(lambda self: self.inference.classical.names, doc="The classical candidates' names.")
    colour_weight = property(lambda self: self.inference.choice.colour_weight, doc="The choice's colour weight.")
    homography_margins = property(lambda self: tuple(self.inference.choice.record()["homography_margins"]),
                                  doc="(m_dis, m_chain): the margins by which DIS and a chain beat the homography.")
    fuse = property(lambda self: self.inference.fusion.on, doc="Whether the fusion with a single pass runs.")
    refine = property(lambda self: self.inference.refinement.on, doc="Whether the refinement runs.")
    refinement = property(lambda self: self.inference.refinement.config, doc="The refinement's VariationalConfig.")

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
        return type(self)(model, self.inference, device=self.device, precision=self.precision,
                          checkpoint=self.checkpoint, recommended=self.recommended, adapted=adapted)

    def with_settings(self, **options) -> Estimator:
        """An estimator of the same network, device and records whose settings have ``options`` changed."""
        return type(self)(self._master, self.inference, device=self.device, precision=self.precision,
                          checkpoint=self.checkpoint, recommended=self.recommended, adapted=self.adapted, **options)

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
        """The inference settings as plain data, as recorded with results: the stages' keyword options
        (:meth:`~nccflow.inference.settings.InferenceSettings.options`: mode, max_side, size, coarse_to_fine,
        starts, global_pass, classical, colour_weight, homography_margins, fuse, refine, and refinement, the
        fields of its :class:`~nccflow.inference.refinement.VariationalConfig`) and the precision.
        ``Estimator(model, **settings)`` runs the same."""
        return {"precision": self.precision, **self.inference.options()}

    def fit(self, h: int, w: int) -> Fit:
        """How the final pass fits an (h, w) input to the network (:func:`~nccflow.models.fitting.fit_to_network`
        with this estimator's ``size``, ``max_side`` and ``mode``); adaptation trains at exactly this fit."""
        return self.inference.network.fit(h, w, self.multiple)

    def passes(self, h: int, w: int) -> list[Fit]:
        """The fits of every pass for an (h, w) input, coarsest first, the final :meth:`fit` last."""
        return self.inference.network.passes(h, w, self.multiple)

    def route(self, start: str, h: int, w: int) -> list[Fit]:
        """The fits of the chain of passes from ``start`` for an (h, w) input: :meth:`passes`, after the
        ``global_pass`` for the ``"global"`` start when it is coarser than their first."""
        return self.inference.network.route(start, h, w, self.multiple)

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

    # ---- the network stage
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
        the input size; ``experiments/real_motion.py`` ("chosen at the input size") compares the two."""
        return fit.working_size if fit.working_size[0] < h else None

    @property
    def batches_chains(self) -> bool:
        """Whether starts with one route run as one batch: not for a network whose feature normalisation pools
        over the batch (:attr:`~nccflow.models.FlowNetwork.pools_batch`), where a chain's answer would depend on
        the others'."""
        return not self.network.pools_batch

    def _chains(self, x1: Tensor, x2: Tensor) -> list[Tensor]:
        """The flow of each start (in ``starts``' order) carried through its :meth:`route` of passes in turn;
        starts whose routes are equal run each pass together, as one batch through the network (unless
        :attr:`batches_chains` is False). A batch of two rounds differently from a batch of one, by up to about
        2e-3 px (``experiments/batched_chains.txt``); ``benchmarks/default_inference.txt`` times both."""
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

    # ---- the stages together
    def _candidates(self, x1: Tensor, x2: Tensor) -> list[Offer]:
        """The candidates of the per-pixel choice, each an :class:`~nccflow.inference.settings.Offer` by name: the
        chain of passes from each start, then the classical candidates that apply to the pair."""
        chains = [Offer(start, flow, None, "chain") for start, flow in zip(self.starts, self._chains(x1, x2))]
        return chains + self.inference.classical.offers(x1, x2)

    def _flow(self, x1: Tensor, x2: Tensor) -> Tensor:
        """The flow of the class docstring: the stages in turn."""
        h, w = x1.shape[-2:]
        stages = self.inference
        passes = self.passes(h, w)
        offers = self._candidates(x1, x2)
        flow = stages.choice.choose(x1, x2, offers, self._choice_size(passes[-1], h))
        if stages.fusion.runs(stages.network, len(passes)):
            from .choice import fuse_flows

            # the single pass from zero; with no coarse pass it is the zero start's chain, already run
            single = offers[0].flow if len(passes) == 1 and self.starts[0] == "zero" else \
                self._pass(x1, x2, passes[-1], None)
            flow = fuse_flows(x1, x2, [single, flow], colour_weight=stages.choice.colour_weight)
        return stages.refinement.run(x1, x2, flow)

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


def load_estimator(checkpoint: str | os.PathLike, device=None, resolution: str = "train", pipeline: str = "model",
                   **options) -> Estimator:
    """Load an :class:`Estimator` from an nccflow checkpoint file, or a shipped model by name
    (``"footage-cpu"``, ``"synthetic-cpu"``). Raises :class:`nccflow.models.checkpoint.CheckpointError` for anything
    else.

    ``resolution="train"`` (default) runs the network at the checkpoint's training size when it has one (see
    :func:`~nccflow.models.checkpoint.training_size`; the images are resized to it and the flow rescaled back, as
    UFlow evaluates); ``"native"`` runs it at each input's own size (padded to the network's multiple).
    ``pipeline="model"`` (default) runs the settings the checkpoint recommends (a shipped model: its entry's);
    ``"network"`` the network's plain single pass from zero at that working size
    (:data:`~nccflow.inference.settings.PIPELINES`). ``options`` (:class:`Estimator`'s) win over all of these."""
    from ..models.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint

    if resolution not in ("train", "native"):
        raise ValueError(f"resolution must be 'train' or 'native', got {resolution!r}")
    if pipeline not in PIPELINES:
        raise ValueError(f"pipeline must be one of {list(PIPELINES)}, got {pipeline!r}")
    shipped = SHIPPED_MODELS.get(str(checkpoint))
    if shipped is not None and not shipped.file.is_file():
        raise CheckpointError(f"shipped model {checkpoint!r} is not installed ({shipped.file} missing)")
    path = resolve_checkpoint(checkpoint)
    data = load_checkpoint(path)
    # A shipped model runs with its entry's settings; another checkpoint with those it recommends (its
    # "estimator" entry); the caller's options win over both.
    entry = data.get("estimator", {})
    if not isinstance(entry, dict):
        raise CheckpointError(f"{path}: its 'estimator' entry (recommended inference settings) must be a mapping, "
                              f"got {type(entry).__name__}")
    recommended = dict(entry)
    if shipped is not None:
        recommended = {k: v for k, v in recommended.items() if k not in INFERENCE_KEYS}
        recommended.update(shipped.inference)
    if recommended.get("global_init") and "starts" not in recommended:  # a checkpoint's name for starts=["global"]
        recommended["starts"] = ["global"]
    kwargs = {k: v for k, v in recommended.items() if k in INFERENCE_KEYS}
    size = training_size(data.get("config"))
    if resolution == "train" and size is not None:
        kwargs["size"] = size
    model = model_from_checkpoint(data, path)
    from_file = {k: v for k, v in kwargs.items() if k not in options and k in recommended}
    try:  # the file's own recommendation, before the caller's options join it: a bad one is the file's fault
        InferenceSettings.from_options(model.multiple, **from_file)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its recommended inference setting is invalid: {e} (recommended: "
                              f"{sorted(from_file)}; pass that option to override it)") from e
    kwargs.update(PIPELINES[pipeline])
    kwargs.update(options)
    return Estimator(model, device=device, **kwargs, checkpoint={"path": str(path), "step": data.get("step")},
                     recommended=recommended)
