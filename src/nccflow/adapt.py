"""Adaptation to a user's clip: a few steps of the unsupervised objective on its own frames, no ground truth.

:func:`adapt` fine-tunes a *copy* of an estimator's network on pairs of the clip with the objective of eq. (3)
(census, edge-aware smoothness, non-intersection and non-blocking; self-supervision off by default, as it
doubles the cost of a step) at the resolution the estimator runs the network at, so that what is adapted is
what inference will see. The estimator it came from is never modified. A ``precision="bfloat16"`` estimator
adapts under bfloat16 autocast (float32 master weights), as ``train.amp`` trains.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .losses.objective import LossConfig, UnsupervisedObjective
from .precision import channels_last, network_input

__all__ = ["AdaptConfig", "adapt", "pairs_from_frames"]


@dataclasses.dataclass
class AdaptConfig:
    """Settings of :func:`adapt`.

    Attributes:
        steps: optimisation steps (the default keeps a 1024x436 pair under 60 s on a 2-core CPU with the
            shipped ``footage-cpu`` model; see ``benchmarks/adapt.txt``).
        lr: Adam learning rate.
        batch_size: pairs per step (drawn at random from the clip's pairs, each flipped left-right at random).
        max_pairs: at most this many pairs, spread evenly over the clip, are used (and held in memory).
        loss: the objective (NccFlow weights, the authors' normalisation of the geometric losses, no
            self-supervision).
        seed: seed of the pair draws and flips.
    """

    steps: int = 24
    lr: float = 1e-4
    batch_size: int = 1
    max_pairs: int = 64
    loss: LossConfig = dataclasses.field(default_factory=lambda: LossConfig(penalty="released", selfsup=0.0))
    seed: int = 0


def _spread(count: int, most: int) -> list[int]:
    return sorted({int(i) for i in np.linspace(0, count - 1, min(count, most))})


def pairs_from_frames(frames, max_pairs: int = 64) -> list[torch.Tensor]:
    """Up to ``max_pairs`` (2, 3, H, W) float pairs in [0, 1] of consecutive frames, spread evenly over the
    clip: ``frames`` is a sequence of uint8 / float (H, W, 3) arrays (two or more, one size), or a dataset
    of :mod:`nccflow.data` (samples with ``images``)."""
    if hasattr(frames, "stream") and getattr(frames, "keep", None) is None and getattr(frames, "frame_count", None):
        # an uncleaned video: decoded once, front to back, holding only the pairs it keeps (not the whole clip)
        picks = set(_spread(max(frames.frame_count - frames.stride, 1), max_pairs))
        pairs = [s["images"] for i, s in enumerate(frames.stream()) if i in picks]
        if pairs:
            return pairs
    if len(frames) == 0:
        raise ValueError("adapt needs at least two frames, got none")
    if isinstance(frames[0], dict):
        return [frames[i]["images"] for i in _spread(len(frames), max_pairs)]
    from .estimator import _to_tensor

    if len(frames) < 2:
        raise ValueError(f"adapt needs at least two frames, got {len(frames)}")
    picks = _spread(len(frames) - 1, max_pairs)
    pairs = [torch.stack([_to_tensor(frames[t], f"frame {t}")[0], _to_tensor(frames[t + 1], f"frame {t + 1}")[0]])
             for t in picks]
    if any(p.shape != pairs[0].shape for p in pairs):
        raise ValueError("adapt: the frames differ in size; give frames of one clip")
    return pairs


def _network_size(estimator, h: int, w: int) -> tuple[int, int]:
    """The size the estimator runs its network at for an (h, w) input, rounded to the network's multiple."""
    th, tw = estimator.working_size(h, w)
    m = estimator.multiple
    return max(m, round(th / m) * m), max(m, round(tw / m) * m)


def _optimise(model, objective, optimiser, pairs, size, config, rng, losses, progress, amp: bool) -> None:
    """The adaptation steps: random pairs of the clip at the working ``size``, flipped at random; ``amp``:
    bfloat16 autocast in channels-last, as the trainer's ``amp`` (float32 master weights)."""
    device = next(model.parameters()).device
    bar = tqdm(range(config.steps), desc="adapt", disable=not progress)
    for step in bar:
        picks = rng.integers(0, len(pairs), config.batch_size)
        batch = torch.stack([pairs[i] for i in picks]).to(device)
        batch = F.interpolate(batch.flatten(0, 1), size=size, mode="bilinear", align_corners=False)
        batch = batch.view(config.batch_size, 2, 3, *size)
        if rng.random() < 0.5:
            batch = batch.flip(-1)
        x1, x2 = network_input(batch[:, 0], model), network_input(batch[:, 1], model)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            total, _ = objective(model, x1, x2, step)
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        optimiser.step()
        losses.append(float(total.detach()))
        bar.set_postfix(objective=f"{losses[-1]:.3f}")


def adapt(estimator, frames, config: AdaptConfig | None = None, progress: bool = True):
    """A copy of ``estimator`` whose network was fine-tuned without ground truth on ``frames``.

    Args:
        estimator: an :class:`~nccflow.Estimator`; left unchanged.
        frames: consecutive frames (see :func:`pairs_from_frames`).
        config: :class:`AdaptConfig` (steps, learning rate, objective).
        progress: show a progress bar with the objective.

    Returns:
        A new :class:`~nccflow.Estimator` with the same options; ``adapted`` records the steps and the
        objective on the clip's first batch before and after (the mean of the first and the last five steps).
    """
    from .estimator import Estimator

    config = config or AdaptConfig()
    pairs = pairs_from_frames(frames, config.max_pairs)
    model = copy.deepcopy(estimator.model).to(estimator.device).train()
    amp = estimator.precision == "bfloat16"  # a bfloat16 estimator also adapts in mixed precision
    if amp:
        channels_last(model)
    objective = UnsupervisedObjective(config.loss)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    size = _network_size(estimator, *pairs[0].shape[-2:])
    losses = []
    with torch.random.fork_rng(devices=[]):  # reproducible (level dropout draws from it), caller's RNG untouched
        torch.manual_seed(config.seed)
        _optimise(model, objective, optimiser, pairs, size, config, rng, losses, progress, amp)
    adapted = Estimator(model.eval(), device=estimator.device, mode=estimator.mode, max_side=estimator.max_side,
                        size=estimator.size, precision=estimator.precision)
    adapted.recommended = dict(estimator.recommended)
    adapted.checkpoint = dict(estimator.checkpoint)
    adapted.adapted = {"steps": config.steps, "pairs": len(pairs), "network_size": list(size),
                       "objective_first": float(np.mean(losses[:5])) if losses else None,
                       "objective_last": float(np.mean(losses[-5:])) if losses else None}
    return adapted
