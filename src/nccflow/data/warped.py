"""Real frames moved by known motions: pairs with exact flow made from footage that has none.

A frame of real video, warped by a homography (the camera's motion over a plane, or its rotation), gives a pair
whose flow is known at every pixel: real texture, blur and compression artefacts, with any motion magnitude one
asks for. A second region cut from another real frame and moved by its own affine motion on top of it gives an
independently moving object, with the occlusions it causes. :class:`WarpedFrames` makes such pairs from any
dataset's first frames; it is how the distilled models learn large motion from footage without labels
(``experiments/train_distilled_model.py``), and :func:`warp_pair` is also the ``footage-warped`` evaluation split
(``experiments/large_motion.py``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

__all__ = ["WarpConfig", "random_homography", "warp_pair", "WarpedFrames"]


@dataclass(frozen=True)
class WarpConfig:
    """The motions :class:`WarpedFrames` draws.

    Attributes:
        max_side: frames are first scaled down so that their longer side is at most this (px); the motions below
            are in pixels of that size.
        translation: (lo, hi) px of the background's translation (direction uniform).
        rotation: degrees, at most; zoom: relative scale change, at most; perspective: the homography's last-row
            terms, at most (px^-1).
        object_probability: chance that a pair also holds a moving object (an ellipse cut from another frame).
        object_size: (lo, hi) of the object's semi-axes as fractions of the frame's shorter side.
        object_translation: (lo, hi) px of the object's own translation.
        noise: standard deviation of the independent noise added to each frame (images in [0, 1]).
        brightness: the second frame's brightness is scaled by up to 1 +- this (lighting between frames).
        still_probability: chance that a pair's background does not move at all (the identity instead of the
            drawn homography; noise, brightness and the object as usual), so that a network also sees still
            scenes: every drawn homography moves some pixels, by its rotation and zoom, whatever its translation.
            Drawn from a stream of its own, so that the other draws of a pair do not depend on it.
    """

    max_side: int = 512
    translation: tuple[float, float] = (0.0, 120.0)
    rotation: float = 4.0
    zoom: float = 0.08
    perspective: float = 4e-5
    object_probability: float = 0.6
    object_size: tuple[float, float] = (0.1, 0.3)
    object_translation: tuple[float, float] = (0.0, 80.0)
    noise: float = 0.01
    brightness: float = 0.05
    still_probability: float = 0.0

    def __post_init__(self) -> None:
        for name in ("translation", "object_translation", "object_size"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi, got {getattr(self, name)}")
        for name in ("object_probability", "still_probability"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.max_side < 8:
            raise ValueError(f"max_side must be at least 8 px, got {self.max_side}")
        for name in ("rotation", "zoom", "perspective", "noise", "brightness"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)


def random_homography(rng: np.random.Generator, h: int, w: int, translation: tuple[float, float] = (20, 200),
                      rotation: float = 3.0, zoom: float = 0.05, perspective: float = 2e-5) -> np.ndarray:
    """A random 3x3 homography (float64, pixels) about the frame's centre: frame-1 pixel x goes to m x.

    Draws, in this order: the rotation (uniform in +-``rotation`` degrees), the zoom (log-uniform in
    +-``zoom``), the translation's magnitude (uniform in ``translation``, px) and direction (uniform), and the
    two perspective terms (uniform in +-``perspective``)."""
    angle = math.radians(rng.uniform(-rotation, rotation))
    scale = math.exp(rng.uniform(-zoom, zoom))
    magnitude, direction = rng.uniform(*translation), rng.uniform(0, 2 * math.pi)
    c = np.array([w / 2, h / 2])
    lin = scale * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    m = np.eye(3)
    m[:2, :2] = lin
    m[:2, 2] = c + magnitude * np.array([math.cos(direction), math.sin(direction)]) - lin @ c
    m[2, :2] = rng.uniform(-perspective, perspective, 2)
    return m


def _mapped(m: np.ndarray, h: int, w: int) -> tuple[Tensor, Tensor]:
    """Where ``m`` sends every pixel (2, H, W) and where ``m``'s inverse does (2, H, W), float64 px."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    pts = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)
    fwd = torch.from_numpy(m) @ pts
    back = torch.from_numpy(np.linalg.inv(m)) @ pts
    return (fwd[:2] / fwd[2:]).reshape(2, h, w), (back[:2] / back[2:]).reshape(2, h, w)


def _sample(frame: Tensor, at: Tensor) -> Tensor:
    """(3, H, W) ``frame`` read at the (2, H, W) pixel positions ``at`` (bicubic, zeros outside), in [0, 1]."""
    h, w = frame.shape[-2:]
    grid = torch.stack([2 * at[0] / (w - 1) - 1, 2 * at[1] / (h - 1) - 1], -1)[None].float()
    return F.grid_sample(frame[None], grid, mode="bicubic", padding_mode="zeros", align_corners=True)[0].clamp(0, 1)


def warp_pair(frame: Tensor, m: np.ndarray) -> dict:
    """A pair with exact flow from one (3, H, W) frame in [0, 1] and a homography ``m`` (frame-1 pixel x maps to
    frame-2 pixel m x): frame 2 samples frame 1 at m^-1 y (bicubic).

    Returns:
        A sample dict of :mod:`nccflow.data`: ``images`` (2, 3, H, W), ``flow`` (2, H, W) float32 px (m x - x),
        ``valid`` (H, W) bool (True where m x lies inside frame 2)."""
    _, h, w = frame.shape
    fwd, back = _mapped(m, h, w)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    flow = (fwd - torch.stack([xs, ys])).float()
    valid = (fwd[0] >= 0) & (fwd[0] <= w - 1) & (fwd[1] >= 0) & (fwd[1] <= h - 1)
    return {"images": torch.stack([frame, _sample(frame, back)]), "flow": flow, "valid": valid}


def _scaled(frame: Tensor, max_side: int) -> Tensor:
    h, w = frame.shape[-2:]
    if max(h, w) <= max_side:
        return frame
    s = max_side / max(h, w)
    size = (max(1, round(h * s)), max(1, round(w * s)))
    return F.interpolate(frame[None], size=size, mode="bilinear", align_corners=False, antialias=True)[0]


def _add_object(sample: dict, texture: Tensor, rng: np.random.Generator, cfg: WarpConfig) -> dict:
    """Paste an ellipse of ``texture`` (3, H, W) on the pair, moving by its own affine motion: in frame 1 at its
    place, in frame 2 moved; the flow inside it is its motion, and background pixels it covers in frame 2 are no
    longer valid (occluded)."""
    images, flow, valid = sample["images"].clone(), sample["flow"].clone(), sample["valid"].clone()
    _, h, w = texture.shape
    short = min(h, w)
    ax, ay = (rng.uniform(*cfg.object_size, 2) * short).tolist()
    cx, cy = rng.uniform(0.15 * w, 0.85 * w), rng.uniform(0.15 * h, 0.85 * h)
    m = random_homography(rng, h, w, cfg.object_translation, 2 * cfg.rotation, 2 * cfg.zoom, 0.0)
    # m is about the frame's centre; move it to the object's centre so that it rotates about itself.
    shift = np.array([[1, 0, cx - w / 2], [0, 1, cy - h / 2], [0, 0, 1]])
    m = shift @ m @ np.linalg.inv(shift)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    inside1 = ((xs - cx) / ax) ** 2 + ((ys - cy) / ay) ** 2 <= 1
    fwd, back = _mapped(m, h, w)
    inside2 = ((back[0] - cx) / ax) ** 2 + ((back[1] - cy) / ay) ** 2 <= 1  # frame-2 pixels the object covers
    images[0] = torch.where(inside1, texture, images[0])
    images[1] = torch.where(inside2, _sample(texture, back), images[1])
    # background pixels whose destination the object covers are occluded in frame 2
    dest = sample["flow"].double() + torch.stack([xs, ys])
    dx, dy = dest[0].round().long().clamp(0, w - 1), dest[1].round().long().clamp(0, h - 1)
    valid &= ~inside2[dy, dx]
    obj_flow = (fwd - torch.stack([xs, ys])).float()
    inside_frame = (fwd[0] >= 0) & (fwd[0] <= w - 1) & (fwd[1] >= 0) & (fwd[1] <= h - 1)
    flow = torch.where(inside1, obj_flow, flow)
    valid = torch.where(inside1, inside_frame, valid)
    return {"images": images, "flow": flow, "valid": valid}


class WarpedFrames(Dataset):
    """Pairs with exact flow from the first frames of ``source``'s samples (real footage, say): each frame is
    scaled to ``config.max_side``, warped by a random homography and, with ``config.object_probability``, given
    an independently moving object cut from another of ``source``'s frames; then each frame gets its own noise and
    the second its own brightness, so that no pair is matched exactly.

    Sample ``i`` uses ``source[i % len(source)]`` and draws everything from ``(seed, i)``: the same index always
    gives the same pair.

    Args:
        source: a dataset of the standard sample dicts (only ``images[0]`` is read).
        length: number of pairs (may exceed ``len(source)``: frames are reused with other motions).
        seed: the random draws' seed.
        config: the motions (:class:`WarpConfig`).
    """

    name = "warped"

    def __init__(self, source: Dataset, length: int, seed: int = 0, config: WarpConfig | None = None) -> None:
        if len(source) == 0:
            raise ValueError("WarpedFrames: the source dataset is empty")
        if length < 1:
            raise ValueError(f"WarpedFrames: length must be >= 1, got {length}")
        self.source, self.length, self.seed, self.config = source, int(length), int(seed), config or WarpConfig()

    def __len__(self) -> int:
        return self.length

    def preload(self) -> None:
        """Decode a video source once, here (a training loader's forked workers then share its frames)."""
        if hasattr(self.source, "preload"):
            self.source.preload()

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.length:
            raise IndexError(f"WarpedFrames: index {index} out of range for {self.length} pairs")
        cfg = self.config
        rng = np.random.default_rng([self.seed, index])
        frame = _scaled(self.source[index % len(self.source)]["images"][0], cfg.max_side)
        h, w = frame.shape[-2:]
        m = random_homography(rng, h, w, cfg.translation, cfg.rotation, cfg.zoom, cfg.perspective)
        still = np.random.default_rng([self.seed, index, 1]).random() < cfg.still_probability  # a stream of its own
        sample = warp_pair(frame, np.eye(3) if still else m)
        if rng.random() < cfg.object_probability and len(self.source) > 1:
            other = int(rng.integers(0, len(self.source)))
            texture = _scaled(self.source[other]["images"][0], cfg.max_side)
            if texture.shape[-2:] != frame.shape[-2:]:
                texture = F.interpolate(texture[None], size=(h, w), mode="bilinear", align_corners=False)[0]
            sample = _add_object(sample, texture, rng, cfg)
        gen = torch.Generator().manual_seed(int(rng.integers(0, 2**31)))
        images = sample["images"]
        images = images * torch.tensor([1.0, 1.0 + rng.uniform(-cfg.brightness, cfg.brightness)]).view(2, 1, 1, 1)
        images = images + cfg.noise * torch.randn(images.shape, generator=gen)
        sample["images"] = images.clamp(0, 1)
        sample["meta"] = {"dataset": self.name, "name": f"warped-{self.seed}-{index:06d}", "index": index}
        return sample
