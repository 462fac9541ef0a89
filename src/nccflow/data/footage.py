"""A user's own footage: a folder of frames or a video file, as consecutive pairs (no ground truth).

Given a :class:`~nccflow.data.cleaning.CleaningConfig` (what ``video:`` and ``frames:`` dataset specs pass,
so what training and evaluation read), a reader summarises the clip once when it is built and then skips
pairs across scene cuts, crops letterbox bars and optionally skips static pairs; ``report`` says what it
dropped. Without one (what ``nccflow infer`` uses, to write a flow for every pair at the frames' size) every
pair is kept whole.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..core.io import FlowFormatError, max_pixels, pixels_text, read_image
from .base import DatasetLayoutError, PairDataset, describe, natural_key
from .cleaning import CleaningConfig, clean_pairs, frame_summary, letterbox_box, letterbox_samples

__all__ = ["FrameFolder", "Video", "IMAGE_SUFFIXES"]


def _clean(samples, frames, count: int, stride: int, cleaning: CleaningConfig, source) -> tuple[list[int], tuple | None,
                                                                                           dict]:
    """Kept first-frame indices, the crop box (None for the whole frame) and the report of a clip of ``count``
    frames. ``samples(indices)`` gives the listed frames and ``frames()`` iterates over all of them, as uint8
    (H, W, 3) arrays, so that a video is streamed: only the letterbox samples and one thumbnail per frame are
    held, memory flat in the clip's length. The bars are found first, and each frame is summarised once inside
    them (black bars in both frames would dilute the difference of a cut). A clip from which cleaning keeps
    no pair is a :class:`DatasetLayoutError` naming it and why."""
    picked = samples(letterbox_samples(count)) if cleaning.crop_letterbox else None
    first = picked[0] if picked else next(iter(frames()))
    h, w = first.shape[:2]
    box = letterbox_box(picked, cleaning) if picked else None
    if box == (0, h, 0, w):
        box = None
    top, bottom, left, right = box or (0, h, 0, w)
    summaries = []
    for frame in frames():
        summaries.append(frame_summary(frame[top:bottom, left:right]))
    if len(summaries) < stride + 1:
        raise DatasetLayoutError(f"{source}: {len(summaries)} frame(s) decoded, need at least {stride + 1}")
    keep, report = clean_pairs(summaries, stride, cleaning)
    report["box"] = list(box) if box else [0, h, 0, w]
    report["source"] = str(source)
    if not keep:
        raise DatasetLayoutError(
            f"{source}: cleaning kept none of its {report['pairs']} pair(s) ({report['across_cut']} across "
            f"{report['cuts']} scene cut(s), {report['static']} static): nothing to learn from or evaluate; use "
            "another clip, or change the cleaning settings (data.footage, e.g. skip_cuts / skip_static)")
    return keep, box, report


def _same_size(frames, paths) -> list[np.ndarray]:
    """``frames`` (read from ``paths``), checked to be of one size: a DatasetLayoutError names the odd one."""
    for frame, path in zip(frames, paths):
        if frame.shape != frames[0].shape:
            raise DatasetLayoutError(f"{path}: a frame of {frame.shape[1]}x{frame.shape[0]} among frames of "
                                     f"{frames[0].shape[1]}x{frames[0].shape[0]} ({paths[0]}); a clip's frames "
                                     "must all have one size")
    return frames


def _crop(sample: dict, box: tuple | None) -> dict:
    if box is not None:
        top, bottom, left, right = box
        sample["images"] = sample["images"][..., top:bottom, left:right].contiguous()
    return sample

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


class FrameFolder(PairDataset):
    """Consecutive pairs (frame t, frame t + stride) of the images in a folder, sorted naturally
    (frame_2 before frame_10)."""

    name = "frames"

    def __init__(self, root: str | Path, stride: int = 1, cleaning: CleaningConfig | None = None) -> None:
        super().__init__()
        root = Path(root)
        if stride < 1:
            raise ValueError(f"frame stride must be >= 1, got {stride}")
        if not root.is_dir():
            raise DatasetLayoutError(f"{root}: expected a folder of frames ({', '.join(IMAGE_SUFFIXES)}); "
                                     f"{describe(root)}")
        frames = sorted((p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural_key)
        if len(frames) < stride + 1:
            raise DatasetLayoutError(f"{root}: needs at least {stride + 1} frames "
                                     f"({', '.join(IMAGE_SUFFIXES)}) for one pair; {describe(root)}")
        for a, b in zip(frames[:-stride], frames[stride:]):
            self.items.append({"img1": a, "img2": b, "name": a.stem})
        self.root = root
        self.box, self.report = None, None
        if cleaning is not None:
            first = frames[0]

            def samples(indices):
                return _same_size([read_image(frames[t]) for t in indices], [frames[t] for t in indices])

            def every_frame():
                shape = None
                for path in frames:
                    frame = read_image(path)
                    shape = shape or frame.shape
                    if frame.shape != shape:
                        _same_size([read_image(first), frame], [first, path])
                    yield frame

            keep, self.box, self.report = _clean(samples, every_frame, len(frames), stride, cleaning, root)
            self.items = [self.items[t] for t in keep]

    def __getitem__(self, index: int) -> dict:
        return _crop(super().__getitem__(index), self.box)


def _require_av():
    try:
        import av
    except ImportError as e:
        from .base import MissingDependencyError

        raise MissingDependencyError("reading videos needs PyAV: pip install 'nccflow[video]'") from e
    return av


class Video(Dataset):
    """Consecutive pairs (frame t, frame t + stride) of a video file, decoded with PyAV (``pip install av``).

    Two ways to read it: :meth:`stream` decodes the video once, front to back, keeping only ``stride + 1``
    frames in memory (what inference uses: peak memory independent of the video's length); indexing
    (``len(video)``, ``video[i]``) reads in order with the same small window while the indices ascend (what
    evaluation does), and decodes the whole video into memory (at most ``max_frames`` frames) at the first
    index that goes back (training, which calls :meth:`preload` first, before its loader's workers fork).
    Cleaning streams too: it holds the letterbox samples and one thumbnail per frame. Frames above the pixel
    limit (``NCCFLOW_MAX_PIXELS``) are refused from the stream's header, before any is decoded.
    """

    name = "video"

    def __init__(self, path: str | Path, stride: int = 1, max_frames: int | None = None,
                 cleaning: CleaningConfig | None = None) -> None:
        path = Path(path)
        if stride < 1:
            raise ValueError(f"frame stride must be >= 1, got {stride}")
        if not path.is_file():
            raise DatasetLayoutError(f"{path}: no such video file")
        av = _require_av()
        try:  # open it now, so that a file that is not a video fails here and not halfway through a run
            with av.open(str(path)) as container:
                if not container.streams.video:
                    raise FlowFormatError(f"{path}: holds no video stream")
                stream = container.streams.video[0]
                self.frame_count = int(stream.frames or 0) or None
                width, height = int(stream.codec_context.width or 0), int(stream.codec_context.height or 0)
        except (av.error.FFmpegError, ValueError, IndexError) as e:
            raise FlowFormatError(f"{path}: not a readable video ({e})") from e
        limit = max_pixels()
        if width * height > limit:
            raise FlowFormatError(f"{path}: its {width}x{height} frames ({pixels_text(width * height)}) exceed the "
                                  f"limit of {pixels_text(limit)} per image (set NCCFLOW_MAX_PIXELS to allow "
                                  "larger frames)")
        self.path, self.stride, self.max_frames = path, stride, max_frames
        self.frame_size = (height, width) if width and height else None  # (H, W) from the stream's header
        self._frames: list[np.ndarray] | None = None
        self._cursor, self._decoded = None, None
        self.box, self.report, self.keep = None, None, None
        if cleaning is not None:  # streamed: the letterbox samples and one thumbnail per frame
            count = self._count()
            self.keep, self.box, self.report = _clean(self._pick, self._decode, count, stride, cleaning, path)

    def _count(self) -> int:
        """The number of frames (decoded once when the container does not say, or says wrong)."""
        if self.frame_count and not self.max_frames:
            return self.frame_count
        return sum(1 for _ in self._decode())

    def _pick(self, indices: list[int]) -> list[np.ndarray]:
        wanted, picked = set(indices), []
        for t, frame in enumerate(self._decode()):
            if t in wanted:
                picked.append(frame)
        if len(picked) != len(wanted):  # the container's frame count was wrong: count by decoding
            count = sum(1 for _ in self._decode())
            return self._pick(letterbox_samples(count)) if count else picked
        return picked

    def preload(self) -> None:
        """Decode the whole video into memory now (training's random access, shared by forked workers)."""
        _ = self.frames

    def _decode(self):
        av = _require_av()
        try:
            with av.open(str(self.path)) as container:
                for t, frame in enumerate(container.decode(video=0)):
                    if self.max_frames and t >= self.max_frames:
                        return
                    yield frame.to_ndarray(format="rgb24")
        except (av.error.FFmpegError, ValueError, IndexError) as e:
            raise FlowFormatError(f"{self.path}: not a readable video ({e})") from e

    def _sample(self, index: int, first: np.ndarray, second: np.ndarray) -> dict:
        images = torch.from_numpy(np.stack([first, second])).permute(0, 3, 1, 2).float() / 255.0
        meta = {"dataset": "video", "name": f"{self.path.stem}_{index:06d}", "img1": f"{self.path}#{index}",
                "img2": f"{self.path}#{index + self.stride}"}
        return {"images": images, "meta": meta}

    def stream(self):
        """Yield the pair samples in order, decoding each frame once and holding ``stride + 1`` frames (a
        cleaned video is already decoded: its kept pairs are yielded)."""
        if self.keep is not None:
            yield from (self[i] for i in range(len(self)))
            return
        window: list[np.ndarray] = []
        index = 0
        for frame in self._decode():
            window.append(frame)
            if len(window) > self.stride:
                yield self._sample(index, window[0], window[self.stride])
                window.pop(0)
                index += 1
        if index == 0:
            raise DatasetLayoutError(f"{self.path}: {len(window)} frame(s) decoded, need at least {self.stride + 1}")

    @property
    def frames(self) -> list[np.ndarray]:
        if self._frames is None:
            frames = list(self._decode())
            if len(frames) < self.stride + 1:
                raise DatasetLayoutError(f"{self.path}: {len(frames)} frame(s) decoded, need at least "
                                         f"{self.stride + 1}")
            self._frames = frames
        return self._frames

    def __len__(self) -> int:
        if self.keep is not None:
            return len(self.keep)
        if self._frames is not None:
            return len(self._frames) - self.stride
        if self._decoded is None:  # counted by decoding (flat memory): a container's count can be wrong
            self._decoded = sum(1 for _ in self._decode())
            if self._decoded < self.stride + 1:
                raise DatasetLayoutError(f"{self.path}: {self._decoded} frame(s) decoded, need at least "
                                         f"{self.stride + 1}")
        return self._decoded - self.stride

    def _pair(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames t and t + stride: from memory once preloaded, else from an ascending decoding window."""
        if self._frames is not None:
            return self._frames[t], self._frames[t + self.stride]
        cursor = self._cursor
        if cursor is None or t < cursor["next"] - len(cursor["window"]):
            if cursor is not None:  # an index that goes back: random access, decode it all once
                self._cursor = None
                self.preload()
                return self._pair(t)
            cursor = self._cursor = {"frames": self._decode(), "next": 0, "window": []}
        window = cursor["window"]
        while cursor["next"] <= t + self.stride:
            frame = next(cursor["frames"], None)
            if frame is None:
                raise IndexError(f"{self.path}: frame {t + self.stride} not in the video ({cursor['next']} decoded)")
            window.append(frame)
            cursor["next"] += 1
            if len(window) > self.stride + 1:
                window.pop(0)
        first = cursor["next"] - len(window)
        return window[t - first], window[t + self.stride - first]

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"Video index {index} out of range [0, {len(self)})")
        t = self.keep[index] if self.keep is not None else index
        return _crop(self._sample(t, *self._pair(t)), self.box)
