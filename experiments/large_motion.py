"""The large-motion validation split: pairs that move 20-200 px, with known answers where they can be known.

    python experiments/large_motion.py > experiments/large_motion.txt   # the motion each part holds

Four parts, each deterministic (seeded) and built from what this repository and ``../shared`` hold; nothing is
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
- ``synthetic-driving``: a camera driving down a street of planes at the KITTI size and calibration (1242x375,
  focal 721 px, 1.65 m above the road), textured with frames of the held-out clips: road, building fronts in
  segments at their own setbacks, a far backdrop, and 2-5 cars (back and side faces) with their own forward
  motion, oncoming or ahead. The camera moves 0.8-2.8 m forward per frame (30-100 km/h at KITTI's 10 Hz) and
  turns up to 1.5 degrees, so the flow expands from the horizon with parallax, fastest at the frame's sides and
  lower corners, as KITTI's does (median 27 px, 99th percentile 166 px, at most 333 px: ``large_motion.txt``). Exact flow by ray casting both frames; pixels that leave the frame are invalid,
  occluded ones keep their flow (as in KITTI's ``flow_occ``). Textures are mip-mapped (no minification aliasing).
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from paths import FOOTAGE
from torch.utils.data import Dataset, Subset

from nccflow.data import SyntheticFlow, from_spec, random_homography, warp_pair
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
        sample = warp_pair(frame, random_homography(rng, *frame.shape[-2:]))  # 20-200 px, 3 degrees, 5 % zoom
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


DRIVING_SIZE = (375, 1242)
DRIVING_FOCAL = 721.0  # px, KITTI's left colour camera
CAMERA_HEIGHT = 1.65  # m above the road
TEXELS_PER_METRE = 96.0  # texture scale on the road, the buildings and the cars
DRIVING_SEED = 7300


@lru_cache(maxsize=1)
def _driving_textures() -> tuple[np.ndarray, ...]:
    """(H, W, 3) float32 textures: three frames spread over each held-out clip."""
    out = []
    for template in HELD_OUT_CLIPS.values():
        clip = from_spec(_spec(template))
        for index in np.linspace(0, len(clip) - 1, 3).round().astype(int):
            out.append(np.ascontiguousarray(clip[int(index)]["images"][0].permute(1, 2, 0).numpy()))
    return tuple(out)


def _mip(texture: np.ndarray) -> list[np.ndarray]:
    levels = [texture]
    while min(levels[-1].shape[:2]) > 16:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _textured(levels: list[np.ndarray], u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Wrapped lookup at texture coordinates (u, v) (level-0 texels), trilinear between the two mip levels that
    bracket ``footprint`` (level-0 texels per output pixel)."""
    lod = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0, len(levels) - 1 - 1e-6)
    lo = np.floor(lod).astype(int)
    frac = (lod - lo).astype(np.float32)
    out = np.zeros((*u.shape, 3), np.float32)
    for k in range(lo.min(), min(lo.max() + 2, len(levels))):
        weight = np.where(lo == k, 1 - frac, 0) + np.where(lo + 1 == k, frac, 0)
        s = 2.0 ** -k
        out += weight[..., None] * cv2.remap(levels[k], (u * s).astype(np.float32), (v * s).astype(np.float32),
                                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out


def _plane(normal, offset, axes, bounds, texture, velocity=(0.0, 0.0, 0.0), scale=TEXELS_PER_METRE) -> dict:
    """A rectangle {x : normal . x = offset}, its extent ``bounds`` (a0, a1, b0, b1) in metres along its two
    ``axes``, moving by ``velocity`` (m per frame, world axes: x right, y down, z forward)."""
    return {"normal": np.array(normal, float), "offset": float(offset), "axes": np.array(axes, float),
            "bounds": bounds, "levels": _mip(texture), "velocity": np.array(velocity, float), "scale": scale}


def _cast(planes: list[dict], centre: np.ndarray, rotation: np.ndarray, t: int, h: int, w: int):
    """Ray casting: the (H, W, 3) image seen at time ``t`` by the camera at ``centre`` with ``rotation`` (camera
    to world), the world point each pixel sees (H, W, 3) and the index of its plane (-1: none)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(xs + 0.5 - w / 2) / DRIVING_FOCAL, (ys + 0.5 - h / 2) / DRIVING_FOCAL, np.ones_like(xs)], -1)
    rays = rays @ rotation.T
    nearest, hit, local = np.full((h, w), np.inf), np.full((h, w), -1), []
    for k, p in enumerate(planes):
        origin = centre - t * p["velocity"]  # the camera in the plane's own (moving) frame
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = (p["offset"] - origin @ p["normal"]) / (rays @ p["normal"])
        x = origin + np.nan_to_num(dist, nan=0.0, posinf=1e6, neginf=-1e6)[..., None] * rays
        a, b = x @ p["axes"][0], x @ p["axes"][1]
        a0, a1, b0, b1 = p["bounds"]
        inside = (dist > 0.1) & (dist < nearest) & (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1)
        nearest[inside], hit[inside] = dist[inside], k
        local.append((a, b, x))
    image, points = np.zeros((h, w, 3), np.float32), np.zeros((h, w, 3))
    for k, p in enumerate(planes):
        sel = hit == k
        if sel.any():
            a, b, x = local[k]
            points[sel] = x[sel] + t * p["velocity"]
            u, v = a * p["scale"], b * p["scale"]
            footprint = np.nan_to_num(np.maximum(np.hypot(*np.gradient(u)), np.hypot(*np.gradient(v))), nan=1.0)
            u, v = (np.where(sel, c, 0.0) % 1e5 for c in (u, v))
            image[sel] = _textured(p["levels"], u, v, np.where(sel, footprint, 1.0))[sel]
    return image, points, hit


def _street(rng: np.random.Generator, textures) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """A random street (module docstring): its planes, and the second camera's centre and rotation."""
    def pick():
        return textures[rng.integers(len(textures))]

    road = CAMERA_HEIGHT
    planes = [_plane((0, 1, 0), road, ((1, 0, 0), (0, 0, 1)), (-60, 60, -5, 300), pick()),
              _plane((0, 0, 1), 150, ((1, 0, 0), (0, 1, 0)), (-400, 400, -300, road), pick(),
                     scale=DRIVING_FOCAL / 150)]  # the backdrop at about a texel per pixel
    for side in (-1, 1):
        z = rng.uniform(-2, 6)
        while z < 120:
            length, setback, height = rng.uniform(8, 30), rng.uniform(4.5, 12), rng.uniform(4, 20)
            planes.append(_plane((1, 0, 0), side * setback, ((0, 0, 1), (0, 1, 0)), (z, z + length, road - height, road),
                                 pick()))
            z += length + rng.uniform(0, 6)
    for _ in range(rng.integers(2, 6)):
        x, z = rng.uniform(-5, 5), rng.uniform(6, 45)
        speed = rng.uniform(-2.5, -0.8) if rng.random() < 0.5 else rng.uniform(0.0, 1.5)
        width, height, length = rng.uniform(1.6, 2.0), rng.uniform(1.3, 2.0), rng.uniform(3.8, 4.8)
        texture = pick()
        planes.append(_plane((0, 0, 1), z, ((1, 0, 0), (0, 1, 0)), (x - width / 2, x + width / 2, road - height, road),
                             texture, (0, 0, speed)))
        side = x - width / 2 if x > 0 else x + width / 2  # the side that faces the camera
        planes.append(_plane((1, 0, 0), side, ((0, 0, 1), (0, 1, 0)), (z, z + length, road - height, road), texture,
                             (0, 0, speed)))
    yaw, pitch = math.radians(rng.uniform(-1.5, 1.5)), math.radians(rng.uniform(-0.3, 0.3))
    turn = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    tilt = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
    return planes, np.array([rng.uniform(-0.1, 0.1), 0.0, rng.uniform(0.8, 2.8)]), turn @ tilt


def driving_pair(seed: int, textures=None, size: tuple[int, int] = DRIVING_SIZE) -> dict:
    """One ``synthetic-driving`` pair (module docstring) from ``seed``: a sample dict of :mod:`nccflow.data`
    (images (2, 3, H, W) in [0, 1]; flow (2, H, W) px from frame 1 to frame 2; valid (H, W) bool)."""
    h, w = size
    planes, centre, rotation = _street(np.random.default_rng(seed), textures or _driving_textures())
    first, points, hit = _cast(planes, np.zeros(3), np.eye(3), 0, h, w)
    second, _, _ = _cast(planes, centre, rotation, 1, h, w)
    velocity = np.stack([p["velocity"] for p in planes] + [np.zeros(3)])  # index -1: no plane
    seen = (points + velocity[hit] - centre) @ rotation  # in camera 2: R^T (x - c)
    with np.errstate(divide="ignore", invalid="ignore"):
        x2 = DRIVING_FOCAL * seen[..., 0] / seen[..., 2] + w / 2 - 0.5
        y2 = DRIVING_FOCAL * seen[..., 1] / seen[..., 2] + h / 2 - 0.5
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    valid = (hit >= 0) & (seen[..., 2] > 0.1) & (x2 >= 0) & (x2 <= w - 1) & (y2 >= 0) & (y2 <= h - 1)
    flow = np.where(valid, np.nan_to_num(np.stack([x2 - xs, y2 - ys])), 0.0)
    return {"images": torch.from_numpy(np.stack([first, second])).permute(0, 3, 1, 2).clamp(0, 1).float(),
            "flow": torch.from_numpy(flow).float(), "valid": torch.from_numpy(valid)}


class SyntheticDriving(Dataset):
    """``synthetic-driving`` (module docstring): ``count`` streets from ``seed`` on, rendered once and kept."""

    def __init__(self, count: int = 8, seed: int = DRIVING_SEED) -> None:
        self.count, self.seed, self._pairs = count, seed, {}

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self.count:
            raise IndexError(i)
        if i not in self._pairs:
            self._pairs[i] = driving_pair(self.seed + i)
        sample = dict(self._pairs[i])
        sample["meta"] = {"dataset": "synthetic-driving", "name": f"street-{self.seed + i}", "index": i}
        return sample


def motion_ranges() -> None:
    """Print the motion each ground-truth part holds: percentiles of |flow| (px) over the valid pixels of all its
    pairs, and each part's largest pair-wise 99th percentile."""
    parts = {"synthetic-large (8 pairs)": synthetic_large(8), "footage-warped (12 pairs)": WarpedFootage(per_clip=2),
             "synthetic-driving (8 pairs)": SyntheticDriving(8)}
    print("part: |flow| px over valid pixels, percentiles 10 / 50 / 90 / 99, max; share above 40 px; "
          "largest per-pair 99th percentile")
    for name, ds in parts.items():
        per_pair = [ds[i]["flow"].norm(dim=0)[ds[i]["valid"]].numpy() for i in range(len(ds))]
        every = np.concatenate(per_pair)
        q = np.percentile(every, [10, 50, 90, 99])
        print(f"{name}: {' / '.join(f'{v:.1f}' for v in q)}, max {every.max():.1f}; {np.mean(every > 40):.2f} above "
              f"40 px; {max(np.percentile(p, 99) for p in per_pair):.1f}", flush=True)


if __name__ == "__main__":  # python experiments/large_motion.py > experiments/large_motion.txt
    motion_ranges()
