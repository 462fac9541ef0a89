"""Inference API: run any flow network on images of any size and get numpy flow back."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .losses.occlusion import brox_visibility
from .precision import check_precision, fast_bfloat16, inference_network, network_input
from .warping import resize_flow

__all__ = ["Estimator", "load_estimator", "training_size", "resolve_checkpoint", "SHIPPED_MODELS"]

_WEIGHTS = Path(__file__).parent / "weights"
# footage-cpu: fine-tuned on real footage (the default of the command line); synthetic-cpu: its starting point,
# trained on the built-in synthetic data only. Model cards: docs/model_card_footage.md, docs/model_card.md.
SHIPPED_MODELS = {"footage-cpu": _WEIGHTS / "footage-cpu.pt", "synthetic-cpu": _WEIGHTS / "synthetic-cpu.pt"}


def resolve_checkpoint(checkpoint: str | os.PathLike) -> Path:
    """The file of a checkpoint given as a path or as a shipped model's name (:data:`SHIPPED_MODELS`)."""
    from .checkpoint import CheckpointError

    if str(checkpoint) in SHIPPED_MODELS:
        path = SHIPPED_MODELS[str(checkpoint)]
        if not path.is_file():
            raise CheckpointError(f"shipped model {checkpoint!r} is not installed ({path} missing)")
        return path
    return Path(checkpoint)


def _to_tensor(image, name: str) -> Tensor:
    """uint8 / float (H, W), (H, W, 1) or (H, W, 3) array -> float (1, 3, H, W) in [0, 1]."""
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
        if arr.size and (arr.min() < -1e-3 or arr.max() > 1 + 1e-3):
            raise ValueError(f"{name}: float images must lie in [0, 1], got [{arr.min():.3g}, {arr.max():.3g}]")
    else:
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got {arr.dtype}")
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1).unsqueeze(0)


class Estimator:
    """Wraps a flow network (trained or not) for inference on arbitrary image sizes.

    Images are padded (replicate) to the network's multiple, or, with ``mode="resize"``, resized to the
    nearest multiple (flow values scaled back). ``max_side`` optionally downsizes large inputs first. With
    ``size`` = (H, W), every pair is resized to exactly that size (UFlow's evaluation at the training size:
    ``uflow_model.infer`` resizes to the training height and width and rescales the flow back).

    Args:
        model: a network following the nccflow model contract (see :mod:`nccflow.models`).
        device: torch device; CUDA when available by default.
        mode: ``"pad"`` or ``"resize"``.
        max_side: downsize inputs whose longer side exceeds it (ignored with ``size``).
        size: (H, W), multiples of the network's multiple, to run the network at; None for the input size.
        precision: ``"float32"`` (the reference) or ``"bfloat16"`` (a bfloat16 channels-last copy of the
            network runs: on an AMX CPU 2.6x faster for the shipped size, 4.6x for UFlow's, ``benchmarks/speed.txt``;
            flows still float32; see :mod:`nccflow.precision`).
            ``model`` itself stays float32 (``adapt`` fine-tunes it).
    """

    def __init__(self, model: nn.Module, device=None, mode: str = "pad", max_side: int | None = None,
                 size: tuple[int, int] | None = None, precision: str = "float32") -> None:
        if mode not in ("pad", "resize"):
            raise ValueError(f"mode must be 'pad' or 'resize', got {mode!r}")
        from .distributed import device_from_name

        self.device = device_from_name(str(device or "auto"))
        self.model = model.to(self.device).eval()
        self.precision = check_precision(precision)
        if precision == "bfloat16" and not fast_bfloat16(self.device):
            logging.getLogger("nccflow").warning("precision bfloat16: %s has no bfloat16 arithmetic in hardware; "
                                                 "expect it to be slower than float32", self.device)
        self.network = inference_network(self.model, precision)
        self.mode, self.max_side = mode, max_side
        self.multiple = int(getattr(model, "multiple", 32))
        if size is not None:
            size = (int(size[0]), int(size[1]))
            if min(size) < 1 or size[0] % self.multiple or size[1] % self.multiple:
                raise ValueError(f"size must be two positive multiples of {self.multiple} (H, W), got {size}")
        self.size = size
        self.recommended: dict = {}
        self.checkpoint: dict = {}

    def working_size(self, h: int, w: int) -> tuple[int, int]:
        """The (H, W) an (h, w) input is resized to before padding: ``size``, else downsized to ``max_side``."""
        if self.size is not None:
            return self.size
        if self.max_side and max(h, w) > self.max_side:
            s = self.max_side / max(h, w)
            return max(1, round(h * s)), max(1, round(w * s))
        return h, w

    def adapt(self, frames, steps: int | None = None, progress: bool = True, **options) -> Estimator:
        """A copy fine-tuned without ground truth on ``frames`` (a sequence of consecutive (H, W, 3) frames, or
        a dataset of pairs); this estimator is not modified. ``steps`` and ``options`` (lr, batch_size, loss,
        seed) are the fields of :class:`nccflow.adapt.AdaptConfig`; see :func:`nccflow.adapt.adapt`."""
        from .adapt import AdaptConfig, adapt

        config = AdaptConfig(**options) if steps is None else AdaptConfig(steps=steps, **options)
        return adapt(self, frames, config, progress=progress)

    @torch.no_grad()
    def predict_batch(self, image1: Tensor, image2: Tensor, occlusion: bool = False):
        """Flow of (B, 3, H, W) float pairs in [0, 1]: (B, 2, H, W) tensor, plus (B, 1, H, W) visibility
        (forward-backward check, 1 = visible) when ``occlusion``."""
        if image1.shape != image2.shape or image1.ndim != 4 or image1.shape[1] != 3:
            raise ValueError(f"image pairs must both be (B, 3, H, W) of the same size, got "
                             f"{tuple(image1.shape)} and {tuple(image2.shape)}")
        h, w = image1.shape[-2:]
        x1, x2 = image1.to(self.device, torch.float32), image2.to(self.device, torch.float32)
        th, tw = self.working_size(h, w)
        m = self.multiple
        if self.mode == "resize" or (th, tw) != (h, w):
            if self.mode == "resize" and self.size is None:
                th, tw = max(m, round(th / m) * m), max(m, round(tw / m) * m)
            x1 = F.interpolate(x1, size=(th, tw), mode="bilinear", align_corners=False)
            x2 = F.interpolate(x2, size=(th, tw), mode="bilinear", align_corners=False)
        ph, pw = -th % m, -tw % m
        if ph or pw:
            x1 = F.pad(x1, (0, pw, 0, ph), mode="replicate")
            x2 = F.pad(x2, (0, pw, 0, ph), mode="replicate")
        if occlusion:
            b = x1.shape[0]
            x1, x2 = torch.cat([x1, x2]), torch.cat([x2, x1])
        flows = self.network(network_input(x1, self.network), network_input(x2, self.network))[0].float()
        full = resize_flow(flows, x1.shape[-2:])[..., :th, :tw]
        flow = resize_flow(full, (h, w))
        if not occlusion:
            return flow[: image1.shape[0]]
        fw, bw = flow[:b], flow[b:]
        return fw, brox_visibility(fw, bw)

    def predict(self, image1, image2, occlusion: bool = False):
        """Flow from ``image1`` to ``image2``.

        Args:
            image1, image2: uint8 or float [0, 1] arrays, (H, W, 3) RGB or (H, W) grey, same size.
            occlusion: also return the forward-backward visibility mask.

        Returns:
            float32 (H, W, 2) numpy flow in pixels (x right, y down); with ``occlusion``, also a bool
            (H, W) mask, True where the pixel is visible in the second frame.
        """
        t1, t2 = _to_tensor(image1, "image1"), _to_tensor(image2, "image2")
        if t1.shape != t2.shape:
            raise ValueError(f"image1 and image2 must have the same size, got {tuple(t1.shape[-2:])} and "
                             f"{tuple(t2.shape[-2:])}")
        out = self.predict_batch(t1, t2, occlusion)
        if occlusion:
            flow, visible = out
            return flow[0].permute(1, 2, 0).cpu().numpy(), visible[0, 0].cpu().numpy() > 0.5
        return out[0].permute(1, 2, 0).cpu().numpy()


def training_size(data: dict) -> tuple[int, int] | None:
    """The (H, W) a checkpoint was trained at when its pairs were resized to one size (``resize_to``), from the
    configuration stored in it; None when it trained at the frames' own scale (crops of native frames, as the
    ``footage`` preset does, are not a size to resize to)."""
    geometric = (data.get("config") or {}).get("augment", {}).get("geometric", {})
    size = geometric.get("resize_to")
    return (int(size[0]), int(size[1])) if size else None


def load_estimator(checkpoint: str | os.PathLike, device=None, resolution: str = "train", **options) -> Estimator:
    """Load an :class:`Estimator` from an nccflow checkpoint file, or a shipped model by name
    (``"footage-cpu"``, ``"synthetic-cpu"``). Raises :class:`nccflow.checkpoint.CheckpointError` for anything else.

    ``resolution="train"`` (default) runs the network at the checkpoint's training size when it has one (see
    :func:`training_size`; the images are resized to it and the flow rescaled back, as UFlow evaluates);
    ``"native"`` runs it at each input's own size (padded to the network's multiple). ``options`` go to
    :class:`Estimator` and win over both."""
    from .checkpoint import load_checkpoint, model_from_checkpoint

    if resolution not in ("train", "native"):
        raise ValueError(f"resolution must be 'train' or 'native', got {resolution!r}")
    path = resolve_checkpoint(checkpoint)
    data = load_checkpoint(path)
    # A checkpoint may recommend inference options (e.g. the shipped model's max_side); the caller's win.
    recommended = dict(data.get("estimator", {}))
    kwargs = {k: v for k, v in recommended.items() if k in ("mode", "max_side")}
    if resolution == "train" and training_size(data) is not None:
        kwargs["size"] = training_size(data)
    kwargs.update(options)
    est = Estimator(model_from_checkpoint(data, path), device=device, **kwargs)
    est.recommended = recommended
    est.checkpoint = {"path": str(path), "step": data.get("step")}
    return est
