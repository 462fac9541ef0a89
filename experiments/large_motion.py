"""The large-motion validation split: pairs that move 20-200 px, with known answers where they can be known.

Three parts, each deterministic (seeded) and built from what this repository and ``../shared`` hold; nothing is
downloaded and no data file is committed, only this definition:

- ``synthetic-large``: :class:`nccflow.data.SyntheticFlow` scenes at the Sintel size (436x1024) whose objects
  move up to 0.2 and whose camera moves up to 0.1 of the width (up to 205 / 102 px, plus rotation), exact
  ground truth and occlusions. Seed 7100, never used for training (the recipes use seeds 0 and 1000).
- ``footage-warped``: real frames of clips no shipped model trained on (the two held-out permissive clips and the
  noncommercial ones, reported but never trained on), each warped by a known random homography whose translation
  is 20-200 px (direction uniform), rotation up to 3 degrees and zoom up to 5 %: real texture, blur and
  compression with an exact answer (camera motion only, no parallax; the pixels that leave the frame are
  invalid). At most 960 px wide (frames are scaled down to it first).
- ``footage-strided``: the same held-out clips at frame strides 4 and 8 (real motion, real occlusions, no
  ground truth): judged by the label-free figures of :mod:`nccflow.evaluation.labelfree`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from paths import FOOTAGE
from torch.utils.data import Dataset, Subset

from nccflow.data import SyntheticFlow, from_spec
from nccflow.data.synthetic import SyntheticConfig

SYNTHETIC_LARGE = SyntheticConfig(size=(436, 1024), max_motion=0.2, background_motion=0.1, max_rotation=5.0)
SYNTHETIC_SEED = 7100
# Clips no shipped weights were trained on (train_footage_model.HELD_OUT and every noncommercial clip).
HELD_OUT_CLIPS = {"udacity-city": "video:{p}/udacity-city.mp4", "sam2-coffee": "video:{p}/sam2-coffee.mp4",
                  "kitti-odometry-1": "frames:{n}/kitti-odometry-1", "cotracker-bear": "video:{n}/cotracker-bear.mp4",
                  "cotracker-paragliding": "video:{n}/cotracker-paragliding.mp4",
                  "cotracker-teddy": "video:{n}/cotracker-teddy.mp4"}
STRIDES = (4, 8)
MAX_WIDTH = 960


def _spec(template: str) -> str:
    return template.format(p=FOOTAGE / "permissive", n=FOOTAGE / "noncommercial")


def synthetic_large(count: int = 12) -> Dataset:
    return SyntheticFlow(count, seed=SYNTHETIC_SEED, config=SYNTHETIC_LARGE, ground_truth="forward")


def _homography(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random 3x3 homography (pixels) about the centre: translation 20-200 px, rotation <= 3 deg, zoom <= 5 %."""
    angle = math.radians(rng.uniform(-3, 3))
    zoom = math.exp(rng.uniform(-0.05, 0.05))
    magnitude, direction = rng.uniform(20, 200), rng.uniform(0, 2 * math.pi)
    c = np.array([w / 2, h / 2])
    lin = zoom * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    m = np.eye(3)
    m[:2, :2] = lin
    m[:2, 2] = c + magnitude * np.array([math.cos(direction), math.sin(direction)]) - lin @ c
    m[2, :2] = rng.uniform(-2e-5, 2e-5, 2)  # a little perspective
    return m


def warp_pair(frame: torch.Tensor, m: np.ndarray) -> dict:
    """A pair with exact flow from one (3, H, W) frame in [0, 1] and a homography ``m`` (frame-1 pixel x maps to
    frame-2 pixel m x): frame 2 samples frame 1 at m^-1 y. Returns a sample dict of :mod:`nccflow.data`."""
    _, h, w = frame.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    pts = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)
    fwd = torch.from_numpy(m) @ pts
    fwd = (fwd[:2] / fwd[2:]).reshape(2, h, w)
    back = torch.from_numpy(np.linalg.inv(m)) @ pts
    back = (back[:2] / back[2:]).reshape(2, h, w)
    grid = torch.stack([2 * back[0] / (w - 1) - 1, 2 * back[1] / (h - 1) - 1], -1)[None].float()
    second = F.grid_sample(frame[None], grid, mode="bicubic", padding_mode="zeros", align_corners=True)[0].clamp(0, 1)
    flow = (fwd - torch.stack([xs, ys])).float()
    valid = (fwd[0] >= 0) & (fwd[0] <= w - 1) & (fwd[1] >= 0) & (fwd[1] <= h - 1)
    return {"images": torch.stack([frame, second]), "flow": flow, "valid": valid}


class WarpedFootage(Dataset):
    """``footage-warped`` (module docstring): ``per_clip`` frames spread over each held-out clip, each warped by
    its own homography drawn from ``seed``."""

    def __init__(self, per_clip: int = 2, seed: int = 7200) -> None:
        self.items = []
        for name, template in HELD_OUT_CLIPS.items():
            clip = from_spec(_spec(template))
            for k, index in enumerate(np.linspace(0, len(clip) - 1, per_clip).round().astype(int)):
                self.items.append((name, clip, int(index), seed + 100 * len(self.items) + k))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        name, clip, index, seed = self.items[i]
        frame = clip[index]["images"][0]
        if frame.shape[-1] > MAX_WIDTH:
            s = MAX_WIDTH / frame.shape[-1]
            size = (round(frame.shape[-2] * s), MAX_WIDTH)
            frame = F.interpolate(frame[None], size=size, mode="bilinear", align_corners=False, antialias=True)[0]
        rng = np.random.default_rng(seed)
        sample = warp_pair(frame, _homography(rng, *frame.shape[-2:]))
        sample["meta"] = {"dataset": "footage-warped", "name": f"{name}-{index:04d}", "index": i}
        return sample


def footage_strided(pairs_per_clip: int = 2) -> dict[str, Dataset]:
    """``footage-strided``: {"clip:stride": dataset of ``pairs_per_clip`` pairs spread over the clip}."""
    out = {}
    for name, template in HELD_OUT_CLIPS.items():
        for k in STRIDES:
            clip = from_spec(f"{_spec(template)}:{k}")
            picks = sorted({int(i) for i in np.linspace(0, len(clip) - 1, min(pairs_per_clip, len(clip)))})
            out[f"{name}:{k}"] = Subset(clip, picks)
    return out
