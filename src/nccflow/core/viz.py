"""Flow visualisation: the Middlebury colour wheel, end-point-error maps and result panels.

The colour coding is that of Baker et al., "A Database and Evaluation Methodology for Optical Flow"
(IJCV 2011): a 55-colour wheel (RY 15, YG 6, GC 4, CB 11, BM 13, MR 6), hue from the flow direction
(right = red, down = yellow, left = cyan, up = blue-violet) and saturation from the magnitude.
"""

from __future__ import annotations

import os

import numpy as np

from .io import write_image

__all__ = ["flow_to_rgb", "epe_to_rgb", "make_panel", "write_panel", "labelled_panel", "colour_wheel_legend"]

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


def colour_wheel_legend(diameter: int = 112) -> np.ndarray:
    """The flow colour key as a uint8 (diameter, diameter, 3) image: at each point of the disc the colour
    :func:`flow_to_rgb` gives a flow pointing from the centre to it (right = red, down = yellow, left = cyan,
    up = blue-violet), the rim being the full-colour magnitude; white outside the disc."""
    r = (diameter - 1) / 2
    y, x = np.mgrid[0:diameter, 0:diameter].astype(np.float64)
    flow = np.stack([(x - r) / r, (y - r) / r], -1)
    out = flow_to_rgb(flow, max_radius=1.0)
    out[np.hypot(x - r, y - r) > r] = 255
    return out


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow < 10.1 or without FreeType: the small bitmap font
        return ImageFont.load_default()


def labelled_panel(image, flow, gt, valid=None, max_error: float = 10.0, scale: int | None = None,
                   title: str = "") -> np.ndarray:
    """A result panel a reader can read alone: ``image | estimated flow | ground truth | end-point error`` as
    titled tiles (enlarged ``scale`` times, by default to at least 192 px high), and below them the flow colour
    key (:func:`colour_wheel_legend`, with the magnitude of full colour in px) and the error scale (the
    black-red-yellow-white ramp of :func:`epe_to_rgb`, 0 to ``max_error`` px, dark blue = no ground truth).

    Args:
        image: uint8 (H, W, 3) or float [0, 1] first frame.
        flow, gt: estimated and ground-truth flow (H, W, 2) in px; both drawn on the ground truth's scale.
        valid: optional bool (H, W) validity of the ground truth.
        title: a line above the tiles (e.g. the pair and its EPE).

    Returns:
        uint8 (H', W', 3) RGB image.
    """
    from PIL import Image, ImageDraw

    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    flow, gt = _as_hw2(flow), _as_hw2(gt)
    mag = np.sqrt((gt**2).sum(-1))
    ok = np.isfinite(mag) if valid is None else np.asarray(valid, bool) & np.isfinite(mag)
    radius = float(mag[ok].max()) if ok.any() else 1.0
    tiles = [image, flow_to_rgb(flow, max_radius=radius), flow_to_rgb(gt, valid, radius),
             epe_to_rgb(flow, gt, valid, max_error)]
    h, w = image.shape[:2]
    scale = scale or max(1, -(-192 // h))
    names = ["frame 1", "estimated flow", "ground-truth flow", f"end-point error (0-{max_error:g} px)"]
    gap, head, top = 12, 30, (34 if title else 8)
    th, tw = h * scale, w * scale
    legend_h = 150
    width = max(4 * tw + 5 * gap, 720)
    canvas = Image.new("RGB", (width, top + head + th + gap + legend_h), "white")
    draw = ImageDraw.Draw(canvas)
    big, small = _font(18), _font(14)
    if title:
        draw.text((gap, 8), title, fill="black", font=big)
    for k, (tile, name) in enumerate(zip(tiles, names)):
        x = gap + k * (tw + gap)
        draw.text((x, top + 6), name, fill="black", font=big)
        canvas.paste(Image.fromarray(tile).resize((tw, th), Image.NEAREST), (x, top + head))
    y0 = top + head + th + gap
    # The flow colour key.
    d = 112
    wheel = colour_wheel_legend(d)
    wx = gap + 60
    canvas.paste(Image.fromarray(wheel), (wx, y0 + 18))
    cy, cx = y0 + 18 + d // 2, wx + d // 2
    draw.text((cx + d // 2 + 4, cy - 8), "right", fill="black", font=small)
    draw.text((cx - d // 2 - 40, cy - 8), "left", fill="black", font=small)
    draw.text((cx - 10, y0 + 1), "up", fill="black", font=small)
    draw.text((cx - 18, y0 + 18 + d + 1), "down", fill="black", font=small)
    draw.text((wx + d + 60, y0 + 24), "flow colour key:", fill="black", font=big)
    draw.text((wx + d + 60, y0 + 50), "hue = direction of motion,", fill="black", font=small)
    draw.text((wx + d + 60, y0 + 68), "saturation = speed; full colour", fill="black", font=small)
    draw.text((wx + d + 60, y0 + 86), f"at {radius:.1f} px (the ground truth's", fill="black", font=small)
    draw.text((wx + d + 60, y0 + 104), "largest motion); white = still", fill="black", font=small)
    # The error scale.
    bx, bw, bh = wx + d + 330, max(200, width - (wx + d + 330) - 3 * gap), 22
    ramp = epe_to_rgb(np.stack([np.linspace(0, max_error, bw), np.zeros(bw)], -1)[None], np.zeros((1, bw, 2)),
                      max_error=max_error)
    canvas.paste(Image.fromarray(np.repeat(ramp, bh, 0)), (bx, y0 + 50))
    draw.rectangle((bx - 1, y0 + 49, bx + bw, y0 + 50 + bh), outline="black")
    draw.text((bx, y0 + 24), "end-point error scale:", fill="black", font=big)
    for frac in (0, 0.25, 0.5, 0.75, 1):
        x = bx + int(frac * (bw - 1))
        draw.line((x, y0 + 50 + bh, x, y0 + 56 + bh), fill="black")
        label = f"{frac * max_error:g}" + (" px+" if frac == 1 else "")
        draw.text((min(x - 6, bx + bw - 40), y0 + 58 + bh), label, fill="black", font=small)
    draw.text((bx, y0 + 100), "black 0 px, red, yellow, white >= " f"{max_error:g} px", fill="black", font=small)
    draw.text((bx, y0 + 118), "dark blue: no ground truth", fill="black", font=small)
    return np.asarray(canvas)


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
