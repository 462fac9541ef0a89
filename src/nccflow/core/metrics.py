"""Benchmark metrics for optical flow, named as in ptlflow and the benchmark servers.

* ``epe``: mean end-point error ||pred - gt||_2 in pixels.
* ``flall``: KITTI outlier rate in percent, a pixel being an outlier when EPE > 3 px and EPE > 5 % of |gt|.
* ``px1``, ``px3``, ``px5``: percentage (0..100) of pixels with EPE below 1, 3, 5 px; in percent like ``flall``,
  so that every rate of a results file has one unit (nccflow 0.7.1 and earlier stored them as fractions 0..1).
* suffixes ``_noc`` / ``_occ``: the same over non-occluded / occluded pixels when a visibility mask is given.
* ``epe_valid``: EPE over the pixels an ``invalid`` mask does not mark, when one is given (Sintel's
  ``training/invalid/``). Sintel's official EPE (``epe``) averages over *all* pixels, the invalid ones
  included; ``epe_valid`` is the figure that leaves them out, reported beside it.
* ``s0-10``, ``s10-40``, ``s40+``: Sintel speed bands, EPE over pixels whose |gt| lies in [0, 10), [10, 40)
  and [40, inf) px.

Two aggregation conventions exist and they differ: *per-image* (average the per-image figures; KITTI's
official Fl-all and the paper's KITTI numbers) and *pixel-pooled* (divide summed errors by the summed pixel
count over the dataset; Sintel's server). :class:`MetricAggregator` reports both; every table states which.
A subset with no pixels gives NaN, never a silent 0.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["flow_metrics", "MetricAggregator", "AGGREGATIONS", "METRIC_NAMES"]

AGGREGATIONS = ("image", "pixel")
_SPEED_BANDS = (("s0-10", 0.0, 10.0), ("s10-40", 10.0, 40.0), ("s40+", 40.0, math.inf))
# The per-pixel error figures every evaluation reports (ptlflow names them alike), each also as _noc / _occ.
METRIC_NAMES = ("epe", "flall", "px1", "px3", "px5")


def _to_numpy_batch(x, name: str, channels: int | None) -> np.ndarray:
    """Any of numpy (H, W, C) / (B, H, W, C) or torch (C, H, W) / (B, C, H, W) -> numpy (B, H, W[, C])."""
    is_torch = hasattr(x, "detach")
    if is_torch:
        x = x.detach().cpu().double().numpy()
    x = np.asarray(x)
    if channels is None:  # masks: (H, W), (B, H, W) or (B, 1, H, W)
        if x.ndim == 4 and x.shape[1] == 1:
            x = x[:, 0]
        if x.ndim == 2:
            x = x[None]
        if x.ndim != 3:
            raise ValueError(f"{name} must be (H, W), (B, H, W) or (B, 1, H, W); got shape {x.shape}")
        return x.astype(bool) if x.dtype == bool else x > 0.5
    if is_torch:
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[1] != channels:
            raise ValueError(
                f"{name} tensor must be (B, {channels}, H, W) or ({channels}, H, W); got {x.shape}"
            )
        return x.transpose(0, 2, 3, 1)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != channels:
        raise ValueError(f"{name} array must be (H, W, {channels}) or (B, H, W, {channels}); got {x.shape}")
    return x.astype(np.float64)


def _pixel_sums(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, noc: np.ndarray | None,
                invalid: np.ndarray | None = None) -> dict:
    """Sums and counts of one image (H, W, 2) over each subset, the common ground of both aggregations."""
    err = np.sqrt(((pred - gt) ** 2).sum(-1))
    mag = np.sqrt((gt**2).sum(-1))
    finite = np.isfinite(gt).all(-1)
    valid = valid & finite
    err = np.where(valid, err, 0.0)
    outlier = (err > 3.0) & (err > 0.05 * mag)
    subsets = {"": valid}
    if noc is not None:
        subsets["_noc"] = valid & noc
        subsets["_occ"] = valid & ~noc
    sums = {}
    for suffix, sel in subsets.items():
        sums["n" + suffix] = float(sel.sum())
        sums["epe" + suffix] = float(err[sel].sum())
        sums["flall" + suffix] = 100.0 * float(outlier[sel].sum())
        for t in (1, 3, 5):
            sums[f"px{t}{suffix}"] = 100.0 * float((err[sel] < t).sum())
    if invalid is not None:
        sel = valid & ~invalid
        sums["n_valid"] = float(sel.sum())
        sums["epe_valid"] = float(err[sel].sum())
    for band, lo, hi in _SPEED_BANDS:
        sel = valid & (mag >= lo) & (mag < hi)
        sums["n" + band] = float(sel.sum())
        sums[band] = float(err[sel].sum())
    return sums


def _ratios(sums: dict) -> dict:
    out = {}
    for key, value in sums.items():
        if key.startswith("n"):
            continue
        count_key = "n" + next((s for s in ("_noc", "_occ", "_valid") if key.endswith(s)), "")
        if key.startswith("s"):
            count_key = "n" + key
        n = sums[count_key]
        out[key] = value / n if n > 0 else math.nan
    return out


def flow_metrics(pred, gt, valid=None, noc=None, invalid=None) -> dict:
    """Flow metrics pooled over all valid pixels of the input (over the whole batch for B > 1).

    Args:
        pred, gt: numpy (H, W, 2) / (B, H, W, 2) or torch (2, H, W) / (B, 2, H, W), pixels.
        valid: optional bool (H, W) / (B, H, W) / (B, 1, H, W); all pixels with finite gt when None.
        noc: optional bool mask of the same shapes, True where the pixel is visible in both frames;
            adds the ``_noc`` and ``_occ`` figures.
        invalid: optional bool mask of the same shapes, True where a benchmark marks the pixel as not to be
            trusted (Sintel's ``invalid/``); adds ``epe_valid``, the EPE over the other valid pixels. It never
            changes ``epe``, which stays over every ``valid`` pixel (Sintel's official figure).

    Returns:
        dict of floats: epe (px), flall (%), px1/px3/px5 (%), s0-10/s10-40/s40+ (px), and the
        masked variants. Use :class:`MetricAggregator` for per-image averages over a dataset.
    """
    agg = MetricAggregator()
    agg.update(pred, gt, valid, noc, invalid)
    return agg.compute("pixel")


class MetricAggregator:
    """Accumulates metrics image by image and reports per-image averages or pixel-pooled figures.

    ``update`` takes the same arguments as :func:`flow_metrics`, each batch element being one image.
    ``compute("image")`` averages each metric over the images where it is defined (NaN-skipping, as a
    subset such as ``_occ`` may be empty for an image); ``compute("pixel")`` pools all pixels.
    """

    def __init__(self) -> None:
        self._images: list[dict] = []
        self._total: dict[str, float] = {}

    def __len__(self) -> int:
        return len(self._images)

    def update(self, pred, gt, valid=None, noc=None, invalid=None) -> list[dict]:
        """Add a batch of images; returns the per-image metrics of this batch."""
        p = _to_numpy_batch(pred, "pred", 2)
        g = _to_numpy_batch(gt, "gt", 2)
        if p.shape != g.shape:
            raise ValueError(f"pred and gt must have the same shape, got {p.shape} and {g.shape}")
        v = np.ones(g.shape[:3], bool) if valid is None else _to_numpy_batch(valid, "valid", None)
        o = None if noc is None else _to_numpy_batch(noc, "noc", None)
        inv = None if invalid is None else _to_numpy_batch(invalid, "invalid", None)
        for name, m in (("valid", v), ("noc", o), ("invalid", inv)):
            if m is not None and m.shape != g.shape[:3]:
                raise ValueError(f"{name} must have shape {g.shape[:3]} to match the flow, got {m.shape}")
        new = []
        for b in range(g.shape[0]):
            sums = _pixel_sums(p[b], g[b], v[b], None if o is None else o[b], None if inv is None else inv[b])
            for k, val in sums.items():
                self._total[k] = self._total.get(k, 0.0) + val
            metrics = _ratios(sums)
            self._images.append(metrics)
            new.append(metrics)
        return new

    @classmethod
    def merged(cls, parts: list[MetricAggregator]) -> MetricAggregator:
        """One aggregator holding the images of all ``parts`` (e.g. the shards of several processes)."""
        out = cls()
        for part in parts:
            out._images.extend(part._images)
            for k, v in part._total.items():
                out._total[k] = out._total.get(k, 0.0) + v
        return out

    def compute(self, aggregation: str = "image") -> dict:
        """Metrics over everything added so far: ``"image"`` (per-image mean) or ``"pixel"`` (pooled)."""
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        if not self._images:
            raise ValueError("MetricAggregator.compute: no image was added")
        if aggregation == "pixel":
            return _ratios(self._total)
        out = {}
        for key in self._images[0]:
            values = [m[key] for m in self._images if not math.isnan(m[key])]
            out[key] = float(np.mean(values)) if values else math.nan
        return out
