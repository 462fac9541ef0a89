"""Classical teachers for distillation: a flow for real pairs that have none, and where it can be trusted.

:func:`teacher_flow` runs a classical method both ways on a pair and keeps the forward flow where the two agree
(the forward-backward test of :func:`nccflow.losses.occlusion.brox_visibility`, also used for occlusion in the
paper's objective): a pixel whose flow the teacher cannot confirm from the other frame, occluded or mismatched, is
left out. The method is a classical one by name (:data:`TEACHERS`) or any flow function, for instance a trained
network's whole default inference (``lambda a, b: estimator.predict_batch(a, b).flow`` of an
:class:`~nccflow.inference.estimator.Estimator`): the issue-36 campaign's ensemble teacher, in which the better
network joins the classical candidates that label the next round's data. :func:`write_teacher_pairs` stores such
pairs as a folder :class:`nccflow.data.TeacherPairs` reads, for the ``distill`` term of the objective
(:mod:`nccflow.losses.objective`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.outputs import atomic_write, write_atomic
from ..data.teacher import TEACHER_MANIFEST
from ..losses.occlusion import brox_visibility
from ..models.fitting import check_images
from .classical import RLOFCrashError, dis_flow, rlof_flow

__all__ = ["TEACHERS", "FlowMethod", "teacher_flow", "write_teacher_pairs"]

# A teacher given as a function: (image1, image2), each (1, 3, H, W) RGB in [0, 1] -> (1, 2, H, W) flow px
FlowMethod = Callable[[Tensor, Tensor], Tensor]

# The classical methods a teacher can be: OpenCV-contrib's DenseRLOF (the stronger of the two on the real samples,
# docs/real-motion.md; in a worker process, as it crashes on some frames) and OpenCV's DIS medium.
TEACHERS = {"rlof": partial(rlof_flow, isolated=True), "dis": dis_flow}


def teacher_flow(image1: Tensor, image2: Tensor, teacher: str | FlowMethod = "rlof") -> tuple[Tensor, Tensor]:
    """The teacher's forward flow and where it is confirmed by its backward flow.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].
        teacher: a name of :data:`TEACHERS`, or a :data:`FlowMethod` (called once each way).

    Returns:
        (flow, valid): (B, 2, H, W) float32 px from image1 to image2 (finite: 0 where the teacher gave none), and
        (B, 1, H, W) float 0/1, 1 where both flows are finite, |f + b(x + f)|^2 <= 0.01 (|f|^2 + |b(x + f)|^2) + 0.5
        and x + f lies inside the frame.

    Raises:
        ValueError: an unknown name, or a function whose flow is not (B, 2, H, W) like the images.
        RLOFCrashError: OpenCV's DenseRLOF crashed on the pair (:func:`~nccflow.inference.classical.rlof_flow`).
    """
    if isinstance(teacher, str) and teacher not in TEACHERS:
        raise ValueError(f"teacher must be one of {', '.join(TEACHERS)} or a flow function, got {teacher!r}")
    check_images(image1, image2, "teacher_flow")
    method = TEACHERS[teacher] if isinstance(teacher, str) else teacher
    forward, backward = method(image1, image2), method(image2, image1)
    expected = (image1.shape[0], 2, *image1.shape[-2:])
    for direction, flow in (("forward", forward), ("backward", backward)):
        if not isinstance(flow, Tensor) or tuple(flow.shape) != expected:
            got = tuple(flow.shape) if isinstance(flow, Tensor) else type(flow).__name__
            raise ValueError(f"teacher_flow: the teacher's {direction} flow must be a tensor of shape {expected} "
                             f"(B, 2, H, W) px, got {got}")
    # DenseRLOF returns NaN for a whole frame now and then (2 of the campaign's 800 pairs): such pixels are no label
    finite = torch.isfinite(forward).all(1, keepdim=True) & torch.isfinite(backward).all(1, keepdim=True)
    forward, backward = torch.where(finite, forward, 0.0), torch.where(finite, backward, 0.0)
    h, w = forward.shape[-2:]
    x = torch.arange(w, dtype=forward.dtype).view(1, w) + forward[:, 0]
    y = torch.arange(h, dtype=forward.dtype).view(h, 1) + forward[:, 1]
    inside = ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1))[:, None].to(forward.dtype)
    return forward, brox_visibility(forward, backward) * inside * finite.to(forward.dtype)


def _scaled(images: Tensor, max_side: int) -> Tensor:
    h, w = images.shape[-2:]
    if max(h, w) <= max_side:
        return images
    s = max_side / max(h, w)
    return F.interpolate(images, size=(round(h * s), round(w * s)), mode="bilinear", align_corners=False,
                         antialias=True)


def write_teacher_pairs(pairs: Iterable[dict], folder: str | Path, teacher: str | FlowMethod = "rlof",
                        max_side: int = 512, info: dict | None = None, name: str | None = None) -> int:
    """Label ``pairs`` (standard sample dicts; only ``images`` is read) with :func:`teacher_flow` and write them to
    ``folder`` as ``NNNNNN.npz`` files and a ``teacher.json`` (:mod:`nccflow.data.teacher`), each file atomically.
    ``teacher.json`` names the teacher: ``teacher`` itself when it is a name, else ``name``, which a function needs.
    Frames are first scaled so that their longer side is at most ``max_side`` px (the teacher runs at that size).
    A pair whose file already exists is skipped, so an interrupted run resumes; ``teacher.json`` is written last. A
    pair the teacher crashed on is stored with nothing valid (no label), and counted in ``teacher.json``'s
    ``crashed``.

    Returns:
        The number of pairs the folder holds.
    """
    if not isinstance(teacher, str) and not name:
        raise ValueError("write_teacher_pairs: a teacher given as a function needs a name for teacher.json")
    name = teacher if isinstance(teacher, str) else name
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    count, crashed = 0, 0
    for index, sample in enumerate(pairs):
        target = folder / f"{index:06d}.npz"
        count += 1
        if target.exists():
            continue
        images = _scaled(sample["images"].float(), max_side)
        try:
            flow, valid = teacher_flow(images[0:1], images[1:2], teacher)
        except RLOFCrashError:
            crashed += 1
            flow, valid = images.new_zeros(1, 2, *images.shape[-2:]), images.new_zeros(1, 1, *images.shape[-2:])
        arrays = {"images": (images.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy(),
                  "flow": flow[0].permute(1, 2, 0).numpy().astype(np.float16),
                  "valid": valid[0, 0].numpy() > 0.5}
        with atomic_write(target) as f:
            np.savez_compressed(f, **arrays)
    write_atomic(folder / TEACHER_MANIFEST, json.dumps({"teacher": name, "max_side": max_side, "pairs": count,
                                                        "crashed": crashed,
                                                        "confidence": "forward-backward (brox_visibility), in frame",
                                                        **(info or {})}, indent=1) + "\n")
    return count
