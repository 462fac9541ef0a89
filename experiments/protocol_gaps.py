"""Measurements behind the choices of docs/recipes.md's fidelity table that differ from UFlow (issue 23):

1. **Feature normalisation.** nccflow takes the variance of both images' features about their joint mean; UFlow
   (``uflow_model.normalize_features``) averages each image's variance about its own mean. The two differ by
   ((m1 - m2) / 2)^2. Measured on the pyramid features of the shipped models on the real sample pairs (every
   level, the second image's features unwarped): the relative difference of the resulting scale (std).
2. **Loss upsampling.** nccflow's objective brought the 1/4 flow to the image size in one x4 bilinear resize
   until issue 23; UFlow (and now nccflow) doubles it twice. Measured on the shipped models' 1/4 flows of the
   synthetic test split: how far apart the two full-resolution flows are.
3. **Sampling with replacement.** Every training step draws its pairs uniformly with replacement, as a pure
   function of (seed, step) (:func:`nccflow.training.batches.step_batch`); UFlow shuffles (buffer 1024) and repeats.
   Counted over the chairs preset's 1e6 steps on FlyingChairs' 22,232 training pairs: how often each pair is
   drawn, and how many pairs one epoch's worth of steps (22,232) leaves out.

    python experiments/protocol_gaps.py > experiments/protocol_gaps.txt
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nccflow import load_estimator
from nccflow.core.warping import resize_flow
from nccflow.data import SyntheticFlow, from_spec
from nccflow.losses.objective import upsample_to
from nccflow.training.batches import step_batch
from nccflow.training.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

CHAIRS_TRAIN_PAIRS = 22_232  # FlyingChairs_train_val.txt: 22,872 pairs, 640 of them validation


def feature_normalisation() -> None:
    print("## 1. feature normalisation: std about the joint mean (nccflow) / mean of per-image variances (UFlow)")
    for model in ("synthetic-cpu", "footage-cpu"):
        net = load_estimator(model, device="cpu").network.eval()
        worst, ratios = 0.0, []
        for spec in SAMPLE_GROUPS.values():
            ds = from_spec(spec.format(SAMPLES))
            for i in range(len(ds)):
                images = ds[i]["images"]
                h, w = (s // net.multiple * net.multiple for s in images.shape[-2:])
                x = F.interpolate(images, size=(h, w), mode="bilinear", align_corners=False)
                with torch.no_grad():
                    f1, f2 = (net.pyramid(x[k:k + 1] * 2 - 1) for k in (0, 1))
                for a, b in zip(f1, f2):
                    dims = (1, 2, 3)
                    m1, m2 = a.mean(dims), b.mean(dims)
                    joint = 0.5 * (m1 + m2)
                    ours = 0.5 * (((a - joint.view(-1, 1, 1, 1)) ** 2).mean(dims)
                                  + ((b - joint.view(-1, 1, 1, 1)) ** 2).mean(dims))
                    uflow = 0.5 * (a.var(dims, unbiased=False) + b.var(dims, unbiased=False))
                    ratio = float((ours / uflow).sqrt() - 1)
                    ratios.append(ratio)
                    worst = max(worst, ratio)
        print(f"{model}: relative std difference over {len(ratios)} (pair, level): median {np.median(ratios):.2e}, "
              f"max {worst:.2e}")


def loss_upsampling() -> None:
    print("\n## 2. loss upsampling: |one x4 resize - two doublings| of the full-resolution flow (px)")
    size = tuple(load_config("synthetic").data.synthetic["size"])
    test = SyntheticFlow(64, seed=2000, size=size)
    for model in ("synthetic-cpu", "footage-cpu"):
        net = load_estimator(model, device="cpu").network.eval()
        diffs, maxima, magnitudes = [], [], []
        for i in range(len(test)):
            images = test[i]["images"]
            with torch.no_grad():
                quarter = net(images[0:1], images[1:2])[0]
            once, twice = resize_flow(quarter, size), upsample_to(quarter, size)
            d = (once - twice).norm(dim=1)
            diffs.append(float(d.mean()))
            maxima.append(float(d.max()))
            magnitudes.append(float(twice.norm(dim=1).mean()))
        print(f"{model} on the 64 synthetic test pairs ({size[0]}x{size[1]}): mean difference "
              f"{np.mean(diffs):.4f} px (mean flow {np.mean(magnitudes):.2f} px), largest {max(maxima):.3f} px")


def sampling() -> None:
    print("\n## 3. sampling with replacement: draws per pair over the chairs preset's training")
    cfg = load_config("chairs")
    steps, batch, seed = cfg.optim.steps, cfg.optim.batch_size, cfg.seed
    counts = np.zeros(CHAIRS_TRAIN_PAIRS, np.int64)
    first_epoch = np.zeros(CHAIRS_TRAIN_PAIRS, bool)
    for step in range(steps):
        for index, _ in step_batch(CHAIRS_TRAIN_PAIRS, batch, seed, step):
            counts[index] += 1
            if step < CHAIRS_TRAIN_PAIRS:
                first_epoch[index] = True
    print(f"{steps} steps x batch {batch} over {CHAIRS_TRAIN_PAIRS} pairs: draws per pair mean {counts.mean():.2f}, "
          f"std {counts.std():.2f}, min {counts.min()}, max {counts.max()} (an epoch-wise shuffle: "
          f"{steps * batch // CHAIRS_TRAIN_PAIRS} or {steps * batch // CHAIRS_TRAIN_PAIRS + 1} each)")
    print(f"pairs not drawn in the first {CHAIRS_TRAIN_PAIRS} steps: {100 * (1 - first_epoch.mean()):.1f} % "
          f"(an epoch-wise shuffle: 0 %)")


def main() -> None:
    torch.set_num_threads(1)
    print(f"# machine: {os.cpu_count()}-core {platform.machine()} CPU, 1 thread, torch {torch.__version__}")
    feature_normalisation()
    loss_upsampling()
    sampling()


if __name__ == "__main__":
    main()
