"""Making real footage ready to learn from: scene cuts, letterbox bars, static and duplicate pairs.

A clip is summarised once by small per-frame statistics (:func:`frame_summary`: a 1/8-scale colour thumbnail
and a 512-bin colour histogram of it), and three pure decisions are taken from them
(the readers find the letterbox bars first and summarise the picture inside them):

- **scene cuts** (:func:`scene_cuts`): a pair of consecutive frames is a cut when the colour histograms of
  their thumbnails differ by more than ``cut_histogram`` in total-variation distance (half the L1 distance,
  0 = same colours, 1 = disjoint) *and* the thumbnails differ by more than ``cut_difference`` in mean
  absolute value (0-1 scale). Fast motion changes the thumbnails but hardly their colour histogram; a
  cut changes both. On the Sintel trailer in ``../shared/data/footage`` the six cuts lie above 0.35 and
  every other pair below 0.2 (checked by ``tests/test_cleaning.py``, which also finds no cut in six other clips).
  A pair (t, t + stride) is dropped when any step between its frames is a cut. Not detected: gradual fades
  and dissolves, and a cut between two shots of the same colours (the thumbnail difference alone cannot tell
  such a cut from fast motion), and any cut in a picture smaller than 64 px on a side (too few thumbnail cells).
- **letterbox bars** (:func:`letterbox_box`): a border row (column) belongs to a bar when the 99th
  percentile of its grey level, over its pixels in up to 24 frames spread over the clip, is at most ``letterbox_level``
  (0-255); the picture is the box inside the bars, and every frame of the clip is cropped to it.
- **static or duplicate pairs** (:func:`static_pairs`, optional): the mean absolute difference of the two
  thumbnails is below ``static_difference`` (0-1 scale; 0.002 is half a grey level), so a repeated frame
  or a camera and scene at rest, where photometric learning has nothing to learn.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["CleaningConfig", "FrameSummary", "frame_summary", "scene_cuts", "letterbox_box", "static_pairs",
           "clean_pairs", "letterbox_samples"]

THUMB = 8  # thumbnail = mean over THUMB x THUMB blocks
BINS = 8  # per colour channel: 8 x 8 x 8 = 512 histogram bins
MIN_THUMB = 8  # cuts are detected only in pictures of at least 8 x 8 thumbnail cells (64 x 64 px)


@dataclass(frozen=True)
class CleaningConfig:
    """How ``video:`` and ``frames:`` datasets clean a clip (see the module docstring for each decision).

    Attributes:
        skip_cuts: drop pairs across a scene cut.
        cut_histogram, cut_difference: both must be exceeded for a cut.
        crop_letterbox: crop black bars at the borders.
        letterbox_level: grey level (0-255) at or below which a border row or column is a bar.
        skip_static: drop pairs whose frames (nearly) do not differ.
        static_difference: mean absolute thumbnail difference (0-1) below which a pair is static.
    """

    skip_cuts: bool = True
    cut_histogram: float = 0.3
    cut_difference: float = 0.1
    crop_letterbox: bool = True
    letterbox_level: float = 16.0
    skip_static: bool = False
    static_difference: float = 0.002

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FrameSummary:
    """Per-frame statistics of one frame: ``thumb`` (H/8, W/8, 3) float in [0, 1], ``hist`` (512,) summing to 1."""

    thumb: np.ndarray
    hist: np.ndarray


def frame_summary(frame: np.ndarray) -> FrameSummary:
    """Statistics of one uint8 (H, W, 3) frame for the decisions of this module."""
    h, w = frame.shape[0] // THUMB * THUMB, frame.shape[1] // THUMB * THUMB
    block = frame[:h, :w].reshape(h // THUMB, THUMB, w // THUMB, THUMB, 3)
    thumb = block.sum(axis=(1, 3), dtype=np.uint32).astype(np.float32) / (255.0 * THUMB * THUMB)
    q = np.minimum((thumb * BINS).astype(np.int64), BINS - 1)
    bins = ((q[..., 0] * BINS + q[..., 1]) * BINS + q[..., 2]).ravel()
    hist = np.bincount(bins, minlength=BINS**3).astype(np.float64)
    return FrameSummary(thumb, hist / hist.sum())


def _thumb_difference(a: FrameSummary, b: FrameSummary) -> float:
    return float(np.abs(a.thumb - b.thumb).mean())


def scene_cuts(summaries: list[FrameSummary], config: CleaningConfig) -> np.ndarray:
    """(T - 1,) bool: True where frames t and t + 1 lie on the two sides of a scene cut."""
    cuts = [0.5 * np.abs(a.hist - b.hist).sum() > config.cut_histogram
            and _thumb_difference(a, b) > config.cut_difference for a, b in zip(summaries, summaries[1:])]
    return np.array(cuts, dtype=bool)


def static_pairs(summaries: list[FrameSummary], stride: int, config: CleaningConfig) -> np.ndarray:
    """(T - stride,) bool: True where frames t and t + stride (nearly) do not differ."""
    return np.array([_thumb_difference(a, b) < config.static_difference
                     for a, b in zip(summaries, summaries[stride:])], dtype=bool)


def _inside(levels: np.ndarray, threshold: float) -> tuple[int, int]:
    picture = np.flatnonzero(levels > threshold)
    if picture.size == 0:  # a black clip: nothing to crop to, keep it whole
        return 0, levels.size
    return int(picture[0]), int(picture[-1]) + 1


def letterbox_samples(count: int, samples: int = 24) -> list[int]:
    """Indices of up to ``samples`` frames spread evenly over a clip of ``count`` frames."""
    return sorted({int(i) for i in np.linspace(0, count - 1, min(samples, count))})


def letterbox_box(frames: list[np.ndarray], config: CleaningConfig) -> tuple[int, int, int, int]:
    """(top, bottom, left, right), bottom and right exclusive, of the picture inside black bars common to the
    uint8 (H, W, 3) ``frames`` (a clip's :func:`letterbox_samples`); the whole frame when there are none."""
    grey = np.stack([f.astype(np.float32).mean(axis=2) for f in frames])
    top, bottom = _inside(np.percentile(grey, 99, axis=(0, 2)), config.letterbox_level)
    left, right = _inside(np.percentile(grey, 99, axis=(0, 1)), config.letterbox_level)
    return top, bottom, left, right


def clean_pairs(summaries: list[FrameSummary], stride: int, config: CleaningConfig) -> tuple[list[int], dict]:
    """The first-frame indices t of the pairs (t, t + stride) to keep, and a report (counts of pairs dropped
    for a cut and as static, the picture box)."""
    count = len(summaries) - stride
    keep = np.ones(count, dtype=bool)
    report = {"pairs": count, "cuts": 0, "across_cut": 0, "static": 0,
              "box": [0, 0, 0, 0]}
    # a picture under 64 px on a side gives a thumbnail too coarse to tell a cut from motion: no cut detection
    big_enough = count > 0 and min(summaries[0].thumb.shape[:2]) >= MIN_THUMB
    if config.skip_cuts and big_enough:
        cuts = scene_cuts(summaries, config)
        report["cuts"] = int(cuts.sum())
        # pair (t, t + stride) crosses a cut when any of the steps t .. t + stride - 1 is one
        across = np.convolve(cuts.astype(int), np.ones(stride, dtype=int), mode="valid")[:count] > 0
        report["across_cut"] = int(across.sum())
        keep &= ~across
    if config.skip_static and count > 0:
        static = static_pairs(summaries, stride, config) & keep
        report["static"] = int(static.sum())
        keep &= ~static
    return [int(t) for t in np.flatnonzero(keep)], report
