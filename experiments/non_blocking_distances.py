"""The two distances of the non-blocking loss measured against each other on real flows (issue 39).

Eq. (11) of the paper takes d_i, the distance from a blocked pixel's end point P_i' to the quadrilateral
A'B'C'D', as the distance to its *edges* (segments; ``penalty="paper"``); the authors' released code
(``not_flow_block_loss``) measures it to the *lines* through the edges (``penalty="released"``, the presets'
default). The line distance is never larger, and smaller only where the foot of the perpendicular on the nearest
line falls outside its edge (a concave or strongly sheared A'B'C'D'). This script counts how often that happens
on real flows and how much it changes the term:

* flows: the ground truth of the repository's real samples (FlyingChairs 00001-00003, Sintel alley_1, KITTI 2015
  000000 over its valid pixels), and the shipped ``footage-cpu`` network alone (one pass, float32) on the same
  pairs, with its forward-backward visibility as the mask (the role of the occlusion mask in training);
* for every blocked (unit, P_i) pair of eq. (10) whose five pixels are visible: both distances, whether they
  differ (by more than 1e-6 px), by how much, and the penalty exp(-1/d) of each;
* the term at the presets' weight (``loss.non_blocking`` = 0.01): 0.01 x the loss with the authors'
  normalisation and the line distance (``released``, what the presets train with), the same normalisation with
  the segment distance (only the distance changed), and the paper's form (``paper``: segments, per-unit
  normalisation).

    python experiments/non_blocking_distances.py > experiments/non_blocking_distances.txt

About 10-30 s on one thread of the 2-core development CPU.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

import nccflow.losses.geometric as geometric
from nccflow import load_estimator
from nccflow.data import from_spec
from nccflow.losses.geometric import non_blocking_loss
from nccflow.training.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

NETWORK_ALONE = dict(coarse_to_fine=(), starts=("zero",), classical=(), fuse=False, refine=False)
DIFFER = 1e-6  # px: below it the two distances count as equal (both are clamped at 1e-6)


def flows():
    """(name, flow (1, 2, H, W) float64, mask (1, 1, H, W) float64) for every measured flow."""
    estimator = load_estimator("footage-cpu", device="cpu", precision="float32", **NETWORK_ALONE)
    seen_gt = []
    for spec in SAMPLE_GROUPS.values():
        dataset = from_spec(spec.format(SAMPLES))
        for i in range(len(dataset)):
            sample = dataset[i]
            name = sample.get("meta", {}).get("name", str(i)).replace("/frame_", "/")
            kind = spec.split(":")[0]
            visible = sample["valid"].clone()
            if "occ" in sample:
                visible &= ~sample["occ"]
            gt = sample["flow"][None].double()
            if not any(g.shape == gt.shape and torch.equal(g, gt) for g in seen_gt):  # Sintel's passes share one
                seen_gt.append(gt)
                yield f"gt {kind.split('-')[0]} {name.split('/', 1)[-1] if kind.startswith('sintel') else name}", \
                    gt, visible[None, None].double()
            images = sample["images"]
            out = estimator.predict_batch(images[0:1], images[1:2], occlusion=True)
            yield f"net {kind} {name}", out.flow.double(), out.visible.double()


def distances(flow, mask):
    """The segment and line distances (N,) of the visible blocked pairs of one flow, and the pixel count."""
    _, _, h, w = flow.shape
    bi, pix, _ = geometric._blocked_pairs(flow)
    (m,) = geometric._gather(mask, bi, pix)
    keep = (m > 0.5).all(0)
    bi, pix = bi[keep], pix[:, keep]
    u, v = geometric._gather(flow, bi, pix)
    xs, ys = u + (pix % w).double(), v + torch.div(pix, w, rounding_mode="floor").double()
    (px, ax, bx, cx, dx), (py, ay, by, cy, dy) = xs, ys
    edges = ((ax, ay, bx, by), (bx, by, cx, cy), (cx, cy, dx, dy), (dx, dy, ax, ay))
    seg = torch.stack([geometric._segment_distance(px, py, *e) for e in edges]).amin(0)
    line = torch.stack([geometric._line_distance(px, py, *e) for e in edges]).amin(0)
    return seg, line, h * w


def released_with_segments(flow, mask):
    """The released loss (the authors' normalisation and penalty) with the paper's segment distance."""
    real = geometric._line_distance
    geometric._line_distance = geometric._segment_distance
    try:
        return float(non_blocking_loss(flow, mask, penalty="released"))
    finally:
        geometric._line_distance = real


def main() -> None:
    torch.set_num_threads(1)
    start = time.perf_counter()
    weight = load_config("chairs").loss.non_blocking
    assert all(load_config(p).loss.non_blocking == weight and load_config(p).loss.penalty == "released"
               for p in ("chairs", "sintel", "kitti"))
    print(f"# machine: {os.cpu_count()}-core {platform.machine()} CPU, 1 thread, torch {torch.__version__}")
    print(f"# presets chairs/sintel/kitti: loss.non_blocking = {weight}, loss.penalty = released (line distance)")
    print("# blocked = visible blocked (unit, P_i) pairs of eq. (10); differ = the line distance below the segment "
          f"distance by more than {DIFFER:g} px; gap = segment - line distance (px) over the differing pairs; "
          "dpen = exp(-1/d_seg) - exp(-1/d_line) over them; terms = weight x loss: released (lines), released "
          "with segments, paper (segments, per-unit normalisation)")
    print("# gt = ground-truth flow (mask: valid and not occluded where the set says); net = footage-cpu's network "
          "alone, float32 (mask: its forward-backward visibility)")
    print(f"{'flow':34s} {'blocked':>8s} {'per 1000 px':>11s} {'differ':>7s} {'share':>7s} {'gap median':>10s} "
          f"{'gap max':>8s} {'dpen max':>8s} {'term released':>13s} {'term rel+seg':>12s} {'rel. change':>11s} "
          f"{'term paper':>10s}")
    totals = {"blocked": 0, "differ": 0, "gaps": []}
    changes = []
    for name, flow, mask in flows():
        seg, line, pixels = distances(flow, mask)
        gap = seg - line
        differ = gap > DIFFER
        n, k = int(seg.numel()), int(differ.sum())
        totals["blocked"] += n
        totals["differ"] += k
        totals["gaps"].append(gap[differ].numpy())
        dpen = (torch.exp(-1 / seg) - torch.exp(-1 / line))[differ]
        released = weight * float(non_blocking_loss(flow, mask, penalty="released"))
        with_segments = weight * released_with_segments(flow, mask)
        paper = weight * float(non_blocking_loss(flow, mask, penalty="paper"))
        change = (with_segments - released) / released if released > 0 else float("nan")
        if released > 0:
            changes.append(change)
        med = f"{float(gap[differ].median()):.3g}" if k else "-"
        gmax = f"{float(gap[differ].max()):.3g}" if k else "-"
        pmax = f"{float(dpen.max()):.3g}" if k else "-"
        print(f"{name:34s} {n:8d} {1000 * n / pixels:11.3f} {k:7d} {100 * k / max(n, 1):6.1f}% {med:>10s} "
              f"{gmax:>8s} {pmax:>8s} {released:13.3e} {with_segments:12.3e} "
              f"{f'{100 * change:.2f}%' if released > 0 else '-':>11s} {paper:10.3e}")
    gaps = np.concatenate(totals["gaps"]) if totals["gaps"] else np.zeros(0)
    share = 100 * totals["differ"] / max(totals["blocked"], 1)
    print(f"\nall flows: {totals['blocked']} visible blocked pairs, the distances differ at {totals['differ']} "
          f"({share:.1f} %); gap median {np.median(gaps):.3g} px, 90th percentile {np.percentile(gaps, 90):.3g} px, "
          f"max {gaps.max():.3g} px" if gaps.size else f"\nall flows: {totals['blocked']} blocked pairs, no "
          "differing distance")
    if changes:
        print(f"the presets' term (released) with segment distances instead of lines: relative change median "
              f"{100 * np.median(changes):.2f} %, largest {100 * max(changes, key=abs):.2f} % over {len(changes)} "
              "flows with a non-zero term")
    print(f"# {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
