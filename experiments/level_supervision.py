"""Does supervising every decoded level teach the coarse levels to read large motion? A short, controlled probe.

    python experiments/level_supervision.py --steps 300                                 # both modes, warps as drawn
    python experiments/level_supervision.py --modes levels --max-motion 24 --lr 1e-4   # a small-motion stage

``experiments/level_supervision.txt`` holds the output of both.

Why: ``experiments/network_response.txt`` shows ``footage-cpu`` reading real translations up to 10 px and
answering about 0 for 20-40 px, although its cost volumes at 1/4 and 1/8 peak at the right cells. 10 px is 2.5
cells at 1/4, inside the finest cost volume's radius of 4; 20 px is not. So only the finest levels read motion and
the coarse levels (1/32, 1/16, 1/8), which alone can hold 20-200 px, pass nothing on. Supervising the output only
lets the fine levels carry the small motion that dominates every batch; PWC-Net's supervised recipe supervises
every level (Sun et al. 2018, multi-scale loss).

What it runs: from ``footage-cpu``'s weights, ``--steps`` steps of Adam (``--lr``, batch 4, random 192x384 crops) of
the ``distill`` term alone on real frames of the five training clips moved by known random homographies
(:class:`nccflow.data.WarpedFrames`; by default its motions: up to 120 px at 512 px, a moving object in 60 % of the
pairs; ``--max-motion`` caps the translation), once with the term on the output flow only (``output``) and once on
every decoded level, each brought to the image size (``levels``: :func:`nccflow.losses.objective.distill_loss`
averaged over the levels, what ``loss.distill_levels=all`` trains). Same seed, same batches. Then, for each and
for the start: the mean EPE on 12 warped 192x384 windows of the two held-out clips (:class:`WarpedFrames`' default
motions, other seeds; split in halves by motion) and the median x flow on held-out frames moved by known
translations (``network_response.response``'s pairs).
"""

from __future__ import annotations

import argparse
import copy
import io
import time
from pathlib import Path

import numpy as np
import torch
from large_motion import HELD_OUT_CLIPS, _spec
from network_response import CLIPS, SHIFTS, frames, median_x, moved, network_alone
from real_motion import machine
from torch.utils.data import ConcatDataset
from train_distilled_model import clip_specs

from nccflow.core.outputs import write_atomic
from nccflow.data import WarpConfig, WarpedFrames, from_spec
from nccflow.losses.objective import distill_loss, flows_both_ways, upsample_to

CROP = (192, 384)
BATCH = 4


def crop(sample: dict, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A random CROP of a warped sample: images (2, 3, h, w), flow (2, h, w), valid (1, h, w) float."""
    h, w = sample["images"].shape[-2:]
    top, left = int(rng.integers(0, h - CROP[0] + 1)), int(rng.integers(0, w - CROP[1] + 1))
    win = (slice(top, top + CROP[0]), slice(left, left + CROP[1]))
    return (sample["images"][:, :, win[0], win[1]], sample["flow"][:, win[0], win[1]],
            sample["valid"][None, win[0], win[1]].float())


def batches(dataset, steps: int, seed: int):
    """``steps`` batches of BATCH random crops of random pairs of ``dataset``: images (B, 2, 3, h, w) in [0, 1],
    flow (B, 2, h, w) px, valid (B, 1, h, w); the same ``seed`` gives the same batches."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        items = [crop(dataset[int(i)], rng) for i in rng.integers(0, len(dataset), BATCH)]
        yield tuple(torch.stack(parts) for parts in zip(*items))


def level_loss(levels: list[torch.Tensor], target: torch.Tensor, valid: torch.Tensor, every: bool) -> torch.Tensor:
    """The distill term (px) of the network's ``levels`` (finest first, each (B, 2, h, w) px of its level) against
    ``target`` (B, 2, H, W) px where ``valid`` (B, 1, H, W): on the finest level only, or averaged over every level
    (each brought to (H, W) in image pixels), as the objective's ``distill_levels`` "output" / "all"."""
    size = tuple(target.shape[-2:])
    used = levels if every else levels[:1]
    return sum(distill_loss(upsample_to(f.float(), size), target, valid) for f in used) / len(used)


def train(network, data, every: bool, lr: float) -> None:
    """Adam at ``lr`` on :func:`level_loss` over the batches ``data``, in place; the network is left in eval mode."""
    torch.manual_seed(0)
    network.train()
    optimiser = torch.optim.Adam(network.parameters(), lr=lr)
    t0 = time.perf_counter()
    for step, (images, target, valid) in enumerate(data, 1):
        forward, _ = flows_both_ways(network, images[:, 0], images[:, 1])
        loss = level_loss(forward, target, valid, every)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % 50 == 0:
            print(f"  {'levels' if every else 'output'} step {step}: loss {loss.item():.2f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    network.eval()


def held_out_warped(count_per_clip: int = 6):
    """Warped pairs of the two held-out permissive clips (the training draws, other seeds)."""
    parts = [WarpedFrames(from_spec(_spec(HELD_OUT_CLIPS[name])), count_per_clip, seed=500 + k)
             for k, name in enumerate(CLIPS)]
    rng = np.random.default_rng(9)
    return [crop(parts[i // count_per_clip][i % count_per_clip], rng) for i in range(len(parts) * count_per_clip)]


def report(label: str, network, pairs, images) -> None:
    with torch.no_grad():
        epes, mags = [], []
        for im, target, valid in pairs:
            flow = upsample_to(network(im[None, 0], im[None, 1])[0], CROP)
            epes.append(distill_loss(flow, target[None], valid[None]).item())
            mags.append(target.norm(dim=0)[valid[0] > 0].mean().item())
        order = np.argsort(mags)
        small, large = order[: len(order) // 2], order[len(order) // 2:]
        cells = []
        for frame in images:
            for d in SHIFTS:
                a, b = moved(frame, d)
                cells.append(median_x(upsample_to(network(a, b)[0], CROP)))
    print(f"{label:<22} warped EPE all {np.mean(epes):6.1f}  smaller half {np.mean(np.array(epes)[small]):6.1f} "
          f"(|t| {np.mean(np.array(mags)[small]):5.1f})  larger half {np.mean(np.array(epes)[large]):6.1f} "
          f"(|t| {np.mean(np.array(mags)[large]):5.1f})", flush=True)
    for k, clip in enumerate(CLIPS):
        row = cells[k * len(SHIFTS):(k + 1) * len(SHIFTS)]
        print(f"{'':<22} {clip:<13} " + " ".join(f"{v:6.1f}" for v in row), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--start", default="footage-cpu", help="registry name or checkpoint of the start")
    parser.add_argument("--save", default=None, help="folder to save each trained network's state dict in")
    parser.add_argument("--modes", nargs="+", choices=("output", "levels"), default=["output", "levels"])
    parser.add_argument("--lr", type=float, default=2e-4, help="Adam's learning rate")
    parser.add_argument("--max-motion", type=float, default=None,
                        help="the warps' largest translation (px at 512; the object's: two thirds of it); default "
                             "WarpConfig's (120, 80)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    warp = WarpConfig() if args.max_motion is None else WarpConfig(
        translation=(0.0, args.max_motion), object_translation=(0.0, 2 * args.max_motion / 3))
    data = ConcatDataset([WarpedFrames(from_spec(spec), 240, seed=k, config=warp)
                          for k, spec in enumerate(clip_specs())])
    pairs, images = held_out_warped(), frames()
    print(f"{args.steps} steps from {args.start}, distill alone on warped training frames (translation up to "
          f"{warp.translation[1]:g} px, object {warp.object_translation[1]:g} px), Adam lr {args.lr:g}, batch {BATCH}, "
          f"{CROP[0]}x{CROP[1]} crops")
    print(f"held-out: {len(pairs)} warped {CROP[0]}x{CROP[1]} windows of {', '.join(CLIPS)}; then the median x flow "
          f"at d = {SHIFTS} px (network_response's pairs)")
    start = network_alone(args.start).network.eval()
    report("start", start, pairs, images)
    for every in (mode == "levels" for mode in args.modes):
        network = copy.deepcopy(start)
        train(network, batches(data, args.steps, seed=1), every, args.lr)
        report("levels" if every else "output", network, pairs, images)
        if args.save:
            buffer = io.BytesIO()
            torch.save(network.state_dict(), buffer)  # then one atomic write: no torn file after a kill
            write_atomic(Path(args.save) / f"{'levels' if every else 'output'}.pt", buffer.getvalue())
    print(f"({machine()}, {torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main()
