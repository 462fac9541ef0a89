"""Flow visualisation: the Middlebury colour wheel, end-point-error maps and result panels.

The colour coding is that of Baker et al., "A Database and Evaluation Methodology for Optical Flow"
(IJCV 2011): a 55-colour wheel (RY 15, YG 6, GC 4, CB 11, BM 13, MR 6), hue from the flow direction
(right = red, down = yellow, left = cyan, up = blue-violet) and saturation from the magnitude.
"""

from __future__ import annotations

import os

import numpy as np

from .io import write_image

__all__ = ["flow_to_rgb", "epe_to_rgb", "make_panel", "write_panel"]

_SEGMENTS = (("RY", 15), ("YG", 6), ("GC", 4), ("CB", 11), ("BM", 13), ("MR", 6))


def _colour_wheel() -> np.ndarray:
    """The (55, 3) float colour wheel of Baker et al. 2011, values in [0, 255]."""
    ramps = []
    for name, n in _SEGMENTS:
        up = np.floor(255 * np.arange(n) / n)
        seg = np.zeros((n, 3))
        # Each segment holds one channel at 255 and ramps another up or down.
        full, ramp, rising = {
            "RY": (0, 1, True), "YG": (1, 0, False), "GC": (1, 2, True),
            "CB": (2, 1, False), "BM": (2, 0, True), "MR": (0, 2, False),
        }[name]
        seg[:, full] = 255
        seg[:, ramp] = up if rising else 255 - up
        ramps.append(seg)
    return np.concatenate(ramps)


_WHEEL = _colour_wheel()


def flow_to_rgb(flow, valid=None, max_radius: float | None = None) -> np.ndarray:
    """Colour-code a flow field with the Baker et al. 2011 wheel.

    Args:
        flow: (H, W, 2) numpy array or (2, H, W) tensor, pixels, channel 0 = x, 1 = y.
        valid: optional bool (H, W); invalid (and non-finite) pixels are drawn black.
        max_radius: magnitude mapped to full saturation; by default the largest valid magnitude.

    Returns:
        uint8 (H, W, 3) RGB image.
    """
    flow = _as_hw2(flow)
    u, v = flow[..., 0].astype(np.float64), flow[..., 1].astype(np.float64)
    ok = np.isfinite(u) & np.isfinite(v)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    u, v = np.where(ok, u, 0.0), np.where(ok, v, 0.0)
    rad = np.sqrt(u**2 + v**2)
    if max_radius is None:
        max_radius = float(rad[ok].max()) if ok.any() else 0.0
    # The reference implementations divide by (max + 1e-5); keep that so colours agree to the grey level.
    scale = 1.0 / (max_radius + 1e-5)
    u, v, rad = u * scale, v * scale, rad * scale
    ncols = len(_WHEEL)
    angle = np.arctan2(-v, -u) / np.pi
    fk = (angle + 1) / 2 * (ncols - 1)
    k0 = np.floor(fk).astype(int)
    k1 = k0 + 1
    k1[k1 == ncols] = 0
    f = (fk - k0)[..., None]
    col = (1 - f) * _WHEEL[k0] / 255.0 + f * _WHEEL[k1] / 255.0
    inside = (rad <= 1)[..., None]
    col = np.where(inside, 1 - rad[..., None] * (1 - col), col * 0.75)
    out = np.floor(255 * col).astype(np.uint8)
    out[~ok] = 0
    return out


def epe_to_rgb(pred, gt, valid=None, max_error: float = 10.0) -> np.ndarray:
    """End-point-error map ||pred - gt|| as a uint8 (H, W, 3) heat image (black = 0, white >= max_error px).

    Uses a black-red-yellow-white ramp; invalid pixels are drawn dark blue so they differ from zero error.
    """
    pred, gt = _as_hw2(pred), _as_hw2(gt)
    err = np.sqrt(((pred - gt) ** 2).sum(-1))
    t = np.clip(err / max_error, 0, 1)
    rgb = np.stack([np.clip(3 * t, 0, 1), np.clip(3 * t - 1, 0, 1), np.clip(3 * t - 2, 0, 1)], -1)
    out = (255 * rgb).astype(np.uint8)
    if valid is not None:
        out[~np.asarray(valid, bool)] = (0, 0, 96)
    return out


def make_panel(image, flow, gt=None, valid=None, max_radius: float | None = None) -> np.ndarray:
    """Side-by-side panel ``image | flow | ground truth | error`` as uint8 (H, 4W, 3) (2W without gt).

    Args:
        image: uint8 (H, W, 3) or float [0, 1] first frame.
        flow: estimated flow (H, W, 2).
        gt: optional ground-truth flow (H, W, 2); both flows share the colour scale of the ground truth.
        valid: optional bool (H, W) validity of the ground truth.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    flow = _as_hw2(flow)
    tiles = [image]
    if gt is not None:
        gt = _as_hw2(gt)
        if max_radius is None:
            mag = np.sqrt((gt**2).sum(-1))
            ok = np.isfinite(mag) if valid is None else np.asarray(valid, bool) & np.isfinite(mag)
            max_radius = float(mag[ok].max()) if ok.any() else None
        tiles += [flow_to_rgb(flow, max_radius=max_radius), flow_to_rgb(gt, valid, max_radius),
                  epe_to_rgb(flow, gt, valid)]
    else:
        tiles.append(flow_to_rgb(flow, max_radius=max_radius))
    return np.concatenate(tiles, axis=1)


def write_panel(path: str | os.PathLike, image, flow, gt=None, valid=None) -> None:
    """Write :func:`make_panel` to a PNG file."""
    write_image(path, make_panel(image, flow, gt, valid))


def _as_hw2(flow) -> np.ndarray:
    if hasattr(flow, "detach"):
        flow = flow.detach().cpu().numpy()
        if flow.ndim == 4 and flow.shape[0] == 1:
            flow = flow[0]
        if flow.ndim == 3 and flow.shape[0] == 2:
            flow = flow.transpose(1, 2, 0)
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2) (or a (2, H, W) tensor), got shape {flow.shape}")
    return flow
