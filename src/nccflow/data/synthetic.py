"""A built-in FlyingChairs-like dataset with exact ground truth, generated on the fly (no download).

Each pair is a stack of layers: a background and several foreground objects (star-shaped polygons with
straight edges, or smooth blobs drawn as many-sided polygons), textured from the photographs that
scikit-image ships and from procedural textures. Every layer moves by its own random affine motion
(translation, rotation, scale, shear) about its centre; frame 2 gets a mild global photometric change.
Because every layer's shape and motion are known analytically, the forward and backward flows, the
occlusion masks (pixels whose surface is hidden, or leaves the frame, in the other frame) and the validity
are exact, not estimated.

Rendering is vectorised in PyTorch (one ``affine_grid`` + ``grid_sample`` per frame for all layers;
``benchmarks/data.txt`` times it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

__all__ = ["SyntheticConfig", "SyntheticFlow", "render_pair"]

_TEXTURE_SIZE = 384


@dataclass
class SyntheticConfig:
    """Size and difficulty of the synthetic scenes.

    Attributes:
        size: (H, W) of the frames.
        num_objects: inclusive range of the number of foreground objects.
        max_motion: largest object translation, as a fraction of the image width (1/8 by default).
        background_motion: largest background (camera) translation, as a fraction of the width.
        max_rotation: degrees; max_scale: largest |log scale| change; max_shear: largest shear.
        object_size: range of object radii as fractions of min(H, W).
        photometric: largest global gain / bias change of frame 2.
        procedural_fraction: probability that a layer gets a procedural instead of a photographic texture.
    """

    size: tuple[int, int] = (384, 512)
    num_objects: tuple[int, int] = (3, 7)
    max_motion: float = 1 / 8
    background_motion: float = 1 / 40
    max_rotation: float = 10.0
    max_scale: float = 0.08
    max_shear: float = 0.05
    object_size: tuple[float, float] = (0.08, 0.3)
    photometric: float = 0.03
    procedural_fraction: float = 0.4

    def to_dict(self) -> dict:
        return asdict(self)


@lru_cache(maxsize=1)
def _photographs() -> torch.Tensor:
    """(K, 3, S, S) float textures from scikit-image's bundled colour photographs."""
    from skimage import data
    from skimage.transform import resize

    images = []
    for name in ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
                 "retina", "colorwheel", "camera", "coins", "moon", "page", "text", "brick", "grass", "gravel"):
        loader = getattr(data, name, None)
        if loader is None:
            continue
        try:
            img = np.asarray(loader(), dtype=np.float32)
        except Exception:  # a data file missing from a trimmed scikit-image install
            continue
        if img.max() > 1.5:
            img = img / 255.0
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        img = img[..., :3]
        side = min(img.shape[:2])
        img = img[:side, :side]
        img = resize(img, (_TEXTURE_SIZE, _TEXTURE_SIZE), anti_aliasing=True).astype(np.float32)
        images.append(torch.from_numpy(img).permute(2, 0, 1))
    if not images:
        raise RuntimeError("scikit-image ships no usable photographs here; reinstall scikit-image")
    return torch.stack(images)


@lru_cache(maxsize=1)
def _procedural_bank() -> torch.Tensor:
    """A fixed bank of procedural textures, made once per process (a random similarity per layer makes each
    use of a texture look different)."""
    return _procedural(np.random.default_rng(20240), 24)


def _procedural(rng: np.random.Generator, count: int) -> torch.Tensor:
    """(count, 3, S, S) procedural textures: multi-octave colour noise, stripes and checkers."""
    s = _TEXTURE_SIZE
    out = []
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    for _ in range(count):
        kind = rng.integers(3)
        if kind == 0:
            tex = np.zeros((3, s, s), np.float32)
            for octave in (4, 8, 16, 32, 64):
                noise = torch.from_numpy(rng.random((1, 3, octave, octave)).astype(np.float32))
                tex += F.interpolate(noise, size=(s, s), mode="bicubic", align_corners=False)[0].numpy() / 5
        elif kind == 1:
            angle, freq = rng.uniform(0, np.pi), rng.uniform(8, 40)
            phase = np.sin(2 * np.pi * freq * (np.cos(angle) * xx + np.sin(angle) * yy))
            colours = rng.random((2, 3, 1, 1)).astype(np.float32)
            tex = colours[0] + (colours[1] - colours[0]) * (0.5 + 0.5 * phase)
        else:
            cells = rng.uniform(6, 24)
            board = ((np.floor(xx * cells) + np.floor(yy * cells)) % 2).astype(np.float32)
            colours = rng.random((2, 3, 1, 1)).astype(np.float32)
            tex = colours[0] + (colours[1] - colours[0]) * board
            tex = tex + 0.15 * (rng.random((3, s, s)).astype(np.float32) - 0.5)
        tex = (tex - tex.min()) / max(tex.max() - tex.min(), 1e-6)
        out.append(torch.from_numpy(np.ascontiguousarray(tex, dtype=np.float32)))
    return torch.stack(out)


def _star_polygon(rng: np.random.Generator, radius: float, blob: bool) -> np.ndarray:
    """(K, 2) vertices (x, y) about the origin, sorted by angle; star-shaped around the origin."""
    if blob:
        k = 48
        theta = np.linspace(-np.pi, np.pi, k, endpoint=False)
        r = np.ones(k)
        for harmonic in range(2, 5):
            r += rng.uniform(0, 0.25) * np.cos(harmonic * theta + rng.uniform(0, 2 * np.pi))
    else:
        k = int(rng.integers(3, 9))
        rng.uniform(-np.pi, np.pi, k)  # an unused draw, kept so that seeds reproduce the documented datasets
        # Jittered even angles keep every gap below pi, so the origin stays inside the polygon.
        theta = np.linspace(-np.pi, np.pi, k, endpoint=False) + rng.uniform(-0.4, 0.4, k) * (np.pi / k)
        r = rng.uniform(0.55, 1.0, k)
    r = radius * np.clip(r, 0.3, None)
    return np.stack([r * np.cos(theta), r * np.sin(theta)], 1).astype(np.float64)


def _inside(rel: torch.Tensor, verts: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Inside test of (n, 2) points relative to a star polygon's centre -> (n,) bool.

    ``verts`` (K, 2) are the vertices about the centre sorted by their ``angles``. A point at angle theta
    lies inside iff it is on the centre's side of the edge whose angular sector contains theta.
    """
    theta = torch.atan2(rel[:, 1], rel[:, 0])
    i = torch.searchsorted(angles, theta.contiguous()) - 1
    i = torch.where(i < 0, torch.full_like(i, len(angles) - 1), i)
    a, b = verts[i], verts[(i + 1) % len(angles)]
    edge, to_p = b - a, rel - a
    # The centre (origin) gives cross(edge, -a) > 0 for counter-clockwise (angle-sorted) vertices.
    return edge[:, 0] * to_p[:, 1] - edge[:, 1] * to_p[:, 0] >= 0


def _affine(rng: np.random.Generator, centre: np.ndarray, max_translation: float, cfg: SyntheticConfig) -> np.ndarray:
    """3x3 matrix of a random affine motion about ``centre`` (pixels), translation up to ``max_translation``."""
    angle = np.deg2rad(rng.uniform(-cfg.max_rotation, cfg.max_rotation))
    scale = np.exp(rng.uniform(-cfg.max_scale, cfg.max_scale, 2))
    shear = rng.uniform(-cfg.max_shear, cfg.max_shear)
    direction = rng.uniform(0, 2 * np.pi)
    magnitude = max_translation * rng.random() ** 1.5  # more small motions than large ones
    t = magnitude * np.array([np.cos(direction), np.sin(direction)])
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    lin = rot @ np.array([[1.0, shear], [0.0, 1.0]]) @ np.diag(scale)
    m = np.eye(3)
    m[:2, :2] = lin
    m[:2, 2] = centre + t - lin @ centre
    return m


def render_pair(seed: int, config: SyntheticConfig | None = None, ground_truth: str = "both") -> dict:
    """Render one synthetic pair, deterministically from ``seed``.

    ``ground_truth`` is ``"both"`` (forward and backward flow and occlusion), ``"forward"`` or ``"none"``
    (the frames only, which is all unsupervised training consumes); the frames do not depend on it.

    Returns:
        dict of tensors: ``images`` (2, 3, H, W) in [0, 1]; ``flow`` and ``flow_bw`` (2, H, W) exact forward
        and backward flows; ``occ`` and ``occ_bw`` (H, W) bool, True where the pixel's surface is hidden in
        (or leaves) the other frame; ``valid`` (H, W) bool (all True: the flow is defined everywhere).
    """
    cfg = config or SyntheticConfig()
    rng = np.random.default_rng(seed)
    h, w = cfg.size
    n_obj = int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))
    n_layers = n_obj + 1
    photos = _photographs()
    bank = _procedural_bank()
    picks = []
    for _ in range(n_layers):
        source = bank if rng.random() < cfg.procedural_fraction else photos
        picks.append(source[int(rng.integers(len(source)))])
    textures = torch.stack(picks)

    # Layer 0 is the background (covers everything); objects are drawn in order on top.
    motions, centres, polygons = [], [], []
    for layer in range(n_layers):
        if layer == 0:
            centre = np.array([w / 2, h / 2])
            motions.append(_affine(rng, centre, cfg.background_motion * w, cfg))
            centres.append(centre)
            continue
        centre = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        radius = rng.uniform(*cfg.object_size) * min(h, w)
        polygons.append(_star_polygon(rng, radius, blob=rng.random() < 0.4))
        centres.append(centre)
        motions.append(_affine(rng, centre, cfg.max_motion * w, cfg))
    # Geometry in float32: at these image sizes its rounding (< 1e-4 px) is far below any flow precision.
    motions_np = np.stack(motions)  # (L, 3, 3): frame-1 point -> frame-2 point, per layer
    fwd = torch.tensor(motions_np, dtype=torch.float32)
    inv = torch.tensor(np.linalg.inv(motions_np), dtype=torch.float32)
    centres_t = torch.tensor(np.stack(centres), dtype=torch.float32)
    verts, angles, outlines = [None], [None], [None]
    for poly in polygons:  # the foreground layers' outlines (the background has none)
        v = torch.tensor(poly, dtype=torch.float32)
        ang = torch.atan2(v[:, 1], v[:, 0])
        order = torch.argsort(ang)
        verts.append(v[order])
        angles.append(ang[order].contiguous())
    for l in range(1, n_layers):
        outline = verts[l] + centres_t[l]  # frame-1 coordinates of the outline
        outlines.append((outline, None))

    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], 1)  # (N, 2) frame pixel coordinates

    def apply(m: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:  # (3, 3), (n, 2) -> (n, 2)
        return pts @ m[:2, :2].T + m[:2, 2]

    def top_layer(points: torch.Tensor | None, frame: int) -> torch.Tensor:
        """(n,) index of the top layer covering each (n, 2) point of frame 1 or 2 (None: the pixel grid)."""
        label = torch.zeros(h * w if points is None else points.shape[0], dtype=torch.long)
        for l in range(1, n_layers):
            poly = outlines[l][0] if frame == 1 else apply(fwd[l], outlines[l][0])
            lo, hi = poly.min(0).values, poly.max(0).values
            if points is None:  # the pixels of the outline's bounding box, by slicing the grid
                x0, x1 = max(0, math.ceil(lo[0])), min(w - 1, math.floor(hi[0]))
                y0, y1 = max(0, math.ceil(lo[1])), min(h - 1, math.floor(hi[1]))
                if x0 > x1 or y0 > y1:
                    continue
                near = (torch.arange(y0, y1 + 1).view(-1, 1) * w + torch.arange(x0, x1 + 1)).reshape(-1)
                points_near = pix[near]
            else:
                near = ((points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0])
                        & (points[:, 1] >= lo[1]) & (points[:, 1] <= hi[1])).nonzero().squeeze(1)
                points_near = points[near]
            local = points_near if frame == 1 else apply(inv[l], points_near)
            inside = _inside(local - centres_t[l], verts[l], angles[l])
            label[near[inside]] = l  # later layers are drawn on top
        return label

    label1, label2 = top_layer(None, 1), top_layer(None, 2)

    # Texture mapping: layer coordinates -> texture pixels by a random similarity per layer.
    tex_maps = []
    for _ in range(n_layers):
        # At most ~1 texture pixel per image pixel: minified textures would alias into noise.
        s = rng.uniform(0.5, 1.1)
        a = rng.uniform(0, 2 * np.pi)
        m = np.eye(3)
        m[:2, :2] = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        m[:2, 2] = rng.uniform(0, _TEXTURE_SIZE, 2)
        tex_maps.append(torch.tensor(m, dtype=torch.float32))

    def by_layer(label: torch.Tensor):
        for l in range(n_layers):
            idx = (label == l).nonzero().squeeze(1)
            if idx.numel():
                yield l, idx

    def render(label: torch.Tensor, frame: int) -> torch.Tensor:
        out = torch.empty(3, h * w)
        for l, idx in by_layer(label):
            local = pix[idx] if frame == 1 else apply(inv[l], pix[idx])
            tex = apply(tex_maps[l], local)
            grid = (tex / (_TEXTURE_SIZE - 1) * 2 - 1).view(1, 1, -1, 2)
            out[:, idx] = F.grid_sample(textures[l:l + 1], grid, mode="bilinear", padding_mode="reflection",
                                        align_corners=True)[0, :, 0]
        return out.view(3, h, w)

    frame1, frame2 = render(label1, 1), render(label2, 2)
    gain = 1 + rng.uniform(-cfg.photometric, cfg.photometric)
    bias = rng.uniform(-cfg.photometric, cfg.photometric) / 2
    frame2 = (frame2 * gain + bias).clamp(0, 1)

    def flow_and_occlusion(label: torch.Tensor, maps: torch.Tensor, other_frame: int):
        target = torch.empty_like(pix)
        for l, idx in by_layer(label):
            target[idx] = apply(maps[l], pix[idx])
        flow = (target - pix).T.reshape(2, h, w)
        out_of_frame = (target[:, 0] < 0) | (target[:, 0] > w - 1) | (target[:, 1] < 0) | (target[:, 1] > h - 1)
        hidden = top_layer(target, other_frame) != label
        return flow, (out_of_frame | hidden).view(h, w)

    sample = {"images": torch.stack([frame1, frame2]).float()}
    if ground_truth in ("forward", "both"):
        sample["flow"], sample["occ"] = flow_and_occlusion(label1, fwd, 2)
        sample["valid"] = torch.ones(h, w, dtype=torch.bool)
    if ground_truth == "both":
        # A frame-2 pixel of layer l came from inverse_l(q); it is visible in frame 1 iff l is on top there.
        sample["flow_bw"], sample["occ_bw"] = flow_and_occlusion(label2, inv, 1)
    elif ground_truth not in ("forward", "none"):
        raise ValueError(f"ground_truth must be 'both', 'forward' or 'none', got {ground_truth!r}")
    return sample


class SyntheticFlow(Dataset):
    """The built-in synthetic dataset: ``length`` pairs, pair ``i`` rendered from seed ``(seed, i)``.

    Yields the standard sample dict of :mod:`nccflow.data` (``images``, ``flow``, ``valid``, ``occ``,
    ``meta``) plus ``flow_bw`` and ``occ_bw``; ``ground_truth="none"`` yields the frames only (faster, for
    unsupervised training), ``"forward"`` omits the backward flow. Two instances with different seeds share
    no pair, so a held-out test split is ``SyntheticFlow(..., seed=other)``.
    """

    def __init__(self, length: int = 1000, seed: int = 0, config: SyntheticConfig | None = None,
                 ground_truth: str = "both", **overrides) -> None:
        if length <= 0:
            raise ValueError(f"SyntheticFlow length must be positive, got {length}")
        base = config or SyntheticConfig()
        self.config = SyntheticConfig(**{**base.to_dict(), **overrides}) if overrides else base
        self.length, self.seed = int(length), int(seed)
        self.ground_truth = ground_truth

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.length:
            raise IndexError(f"SyntheticFlow index {index} out of range [0, {self.length})")
        seed = int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])
        sample = render_pair(seed, self.config, self.ground_truth)
        sample["meta"] = {"dataset": "synthetic", "name": f"synthetic-{self.seed}-{index:06d}", "index": index}
        return sample
