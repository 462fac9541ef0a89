"""Adaptation to a user's clip: a few steps of the unsupervised objective on its own frames, no ground truth.

:func:`adapt` fine-tunes a *copy* of an estimator's network on pairs of the clip with the objective of eq. (3)
(census, edge-aware smoothness, non-intersection and non-blocking; self-supervision off by default, as it
doubles the cost of a step), on the pairs fitted to the network exactly as the estimator's final inference pass
fits them (:meth:`nccflow.Estimator.fit`: the same working size, padding and rounding), so that what is adapted
is what inference runs. The estimator it came from is never modified. A ``precision="bfloat16"`` estimator
adapts under bfloat16 autocast (float32 master weights), as ``train.amp`` trains.

Adaptation is **guarded**: every fourth pair of the clip is held out (a clip of fewer than four pairs is judged on
its own pairs), and the adapted copy is kept only when, on the held-out pairs and through the estimator's whole
inference path, it lowers the census error of eq. (1) measured over the pixels both networks find visible
(:func:`nccflow.evaluation.labelfree.compare_label_free`, so neither can win by declaring pixels occluded) and does
not find
more than 10 % more of the frame occluded. Otherwise the unadapted network is returned; ``adapted["kept"]`` says
which, and ``adapted["before"]`` / ``["after"]`` give the held-out figures.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from tqdm import tqdm

from ..core.precision import channels_last, network_input
from ..data.cleaning import letterbox_samples
from ..evaluation.labelfree import compare_label_free
from ..losses.objective import LossConfig, UnsupervisedObjective
from ..models.fitting import image_tensor

__all__ = ["AdaptConfig", "adapt", "pairs_from_frames", "held_out_split"]

HOLD_OUT_EVERY = 4  # every 4th pair of the clip judges the adaptation instead of training it
# A copy that explains the held-out pairs by declaring many more pixels occluded is refused whatever its census.
MAX_MORE_OCCLUDED = 0.1


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Settings of :func:`adapt`.

    Attributes:
        steps: optimisation steps, >= 1 (``benchmarks/adapt.txt`` times the default).
        lr: Adam learning rate, > 0.
        batch_size: pairs per step (drawn at random from the clip's training pairs, each flipped left-right at
            random), >= 1.
        max_pairs: at most this many pairs, spread evenly over the clip, are used (and held in memory), >= 1.
        loss: the objective (NccFlow weights, the authors' normalisation of the geometric losses, no
            self-supervision).
        seed: seed of the pair draws and flips.
        guard: keep the adapted copy only when it explains the held-out pairs better (module docstring); False
            always keeps it.
    """

    steps: int = 24
    lr: float = 1e-4
    batch_size: int = 1
    max_pairs: int = 64
    loss: LossConfig = dataclasses.field(default_factory=lambda: LossConfig(penalty="released", selfsup=0.0))
    seed: int = 0
    guard: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "max_pairs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"adapt: {name} must be a positive integer, got {value!r}")
        if not (isinstance(self.lr, (int, float)) and np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"adapt: lr must be a positive number, got {self.lr!r}")


def _frame_tensor(frame, index: int) -> torch.Tensor:
    t = image_tensor(frame, f"frame {index}")[0]
    if not torch.isfinite(t).all():
        raise ValueError(f"adapt: frame {index} has non-finite values (NaN or inf)")
    return t


def pairs_from_frames(frames, max_pairs: int = 64) -> list[torch.Tensor]:
    """Up to ``max_pairs`` (2, 3, H, W) float pairs in [0, 1] of consecutive frames, spread evenly over the
    clip: ``frames`` is a sequence of uint8 / float (H, W, 3) arrays (two or more, one size), or a dataset
    of :mod:`nccflow.data` (samples with ``images``). Raises ValueError naming the frame or pair for frames of
    another size or with non-finite values."""
    pairs = _pairs(frames, max_pairs)
    for i, pair in enumerate(pairs):
        if pair.shape != pairs[0].shape:
            raise ValueError(f"adapt: pair {i} is {tuple(pair.shape[-2:])} but pair 0 is {tuple(pairs[0].shape[-2:])};"
                             " give frames of one clip (one size)")
        if not torch.isfinite(pair).all():
            raise ValueError(f"adapt: pair {i} has non-finite values (NaN or inf)")
    return pairs


def _pairs(frames, max_pairs: int) -> list[torch.Tensor]:
    if hasattr(frames, "stream") and getattr(frames, "keep", None) is None and getattr(frames, "frame_count", None):
        # an uncleaned video: decoded once, front to back, holding only the pairs it keeps (not the whole clip)
        picks = set(letterbox_samples(max(frames.frame_count - frames.stride, 1), max_pairs))
        pairs = [s["images"] for i, s in enumerate(frames.stream()) if i in picks]
        if pairs:
            return pairs
    if len(frames) == 0:
        raise ValueError("adapt needs at least two frames, got none")
    if isinstance(frames[0], dict):
        return [frames[i]["images"] for i in letterbox_samples(len(frames), max_pairs)]
    if len(frames) < 2:
        raise ValueError(f"adapt needs at least two frames, got {len(frames)}")
    picks = letterbox_samples(len(frames) - 1, max_pairs)
    needed = sorted({t for i in picks for t in (i, i + 1)})
    tensors = {t: _frame_tensor(frames[t], t) for t in needed}
    first = tensors[needed[0]].shape
    for t in needed:
        if tensors[t].shape != first:
            raise ValueError(f"adapt: frame {t} is {tuple(tensors[t].shape[-2:])} but frame {needed[0]} is "
                             f"{tuple(first[-2:])}; give frames of one clip (one size)")
    return [torch.stack([tensors[t], tensors[t + 1]]) for t in picks]


def held_out_split(count: int) -> tuple[list[int], list[int]]:
    """(training, held-out) indices of a clip's ``count`` pairs: every :data:`HOLD_OUT_EVERY`-th pair is held
    out; below that many pairs every pair trains and also judges."""
    if count < HOLD_OUT_EVERY:
        return list(range(count)), list(range(count))
    held = list(range(HOLD_OUT_EVERY - 1, count, HOLD_OUT_EVERY))
    return [i for i in range(count) if i not in held], held


def _optimise(model, objective, optimiser, pairs, fit, config, rng, losses, progress, amp: bool) -> None:
    """The adaptation steps: random pairs of the clip fitted to the network by ``fit`` (the estimator's final
    pass), flipped at random; ``amp``: bfloat16 autocast in channels-last, as the trainer's ``amp``."""
    device = next(model.parameters()).device
    bar = tqdm(range(config.steps), desc="adapt", disable=not progress)
    for step in bar:
        picks = rng.integers(0, len(pairs), config.batch_size)
        batch = torch.stack([pairs[i] for i in picks]).to(device)
        if rng.random() < 0.5:
            batch = batch.flip(-1)
        x1, x2 = fit.images(batch[:, 0]), fit.images(batch[:, 1])
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            total, _ = objective(model, network_input(x1, model), network_input(x2, model), step)
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        optimiser.step()
        losses.append(float(total.detach()))
        bar.set_postfix(objective=f"{losses[-1]:.3f}")


def _bidirectional(estimator, pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x1, x2 = pair[0:1], pair[1:2]
    flows = estimator.predict_batch(torch.cat([x1, x2]), torch.cat([x2, x1])).flow
    return flows[:1].cpu(), flows[1:].cpu()


def _judge(before, after, pairs: list[torch.Tensor]) -> dict:
    """Mean label-free figures of both estimators on ``pairs``, over the pixels both find visible."""
    rows = []
    for pair in pairs:
        rows.append(compare_label_free(pair[0:1], pair[1:2], _bidirectional(before, pair), _bidirectional(after, pair)))
    keys = rows[0][0].keys()
    return {side: {k: float(np.mean([r[i][k] for r in rows])) for k in keys} for i, side in enumerate(("before",
                                                                                                        "after"))}


def adapt(estimator, frames, config: AdaptConfig | None = None, progress: bool = True):
    """A copy of ``estimator`` whose network was fine-tuned without ground truth on ``frames``, kept only
    where it explains held-out pairs of the clip better (module docstring).

    Args:
        estimator: an :class:`~nccflow.Estimator`; left unchanged.
        frames: consecutive frames (see :func:`pairs_from_frames`).
        config: :class:`AdaptConfig` (steps, learning rate, objective, guard).
        progress: show a progress bar with the objective.

    Returns:
        A new :class:`~nccflow.Estimator` with the same settings, whose ``adapted`` dict records ``kept`` (whether
        it holds the adapted network or, the guard having refused it, the original one), the steps, the pairs
        trained on and held out, the network size, the objective over the first and the last five steps, and
        the held-out figures ``before`` and ``after`` (census, photo, fb, occluded; see
        :func:`nccflow.evaluation.labelfree.compare_label_free`).
    """
    config = config or AdaptConfig()
    pairs = pairs_from_frames(frames, config.max_pairs)
    train_ids, held_ids = held_out_split(len(pairs))
    fit = estimator.fit(*pairs[0].shape[-2:])
    model = copy.deepcopy(estimator.model).to(estimator.device).train()
    amp = estimator.precision == "bfloat16"  # a bfloat16 estimator also adapts in mixed precision
    if amp:
        channels_last(model)
    objective = UnsupervisedObjective(config.loss)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    rng = np.random.default_rng(config.seed)
    losses: list[float] = []
    with torch.random.fork_rng(devices=[]):  # reproducible (level dropout draws from it), caller's RNG untouched
        torch.manual_seed(config.seed)
        _optimise(model, objective, optimiser, [pairs[i] for i in train_ids], fit, config, rng, losses, progress,
                  amp)
    candidate = estimator.with_model(model.eval())
    figures = _judge(estimator, candidate, [pairs[i] for i in held_ids])
    better = (figures["after"]["census"] < figures["before"]["census"]
              and figures["after"]["occluded"] <= figures["before"]["occluded"] + MAX_MORE_OCCLUDED)
    kept = better or not config.guard
    record = {"kept": kept, "guard": config.guard, "steps": config.steps, "pairs": len(train_ids),
              "held_out": len(held_ids), "network_size": list(fit.network_size),
              "objective_first": float(np.mean(losses[:5])) if losses else None,
              "objective_last": float(np.mean(losses[-5:])) if losses else None, **figures}
    # Every inference setting of the original (fusion included) carries over, the adapted network or not.
    result = estimator.with_model(model if kept else estimator.model, adapted=record)
    return result
