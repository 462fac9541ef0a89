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

from ..io import FlowFormatError, read_image
from .base import DatasetLayoutError, PairDataset, describe, natural_key
from .cleaning import CleaningConfig, clean_pairs, frame_summary, letterbox_box, letterbox_samples

__all__ = ["FrameFolder", "Video", "IMAGE_SUFFIXES"]


def _clean(frame, count: int, stride: int, cleaning: CleaningConfig, source) -> tuple[list[int], tuple | None, dict]:
    """Kept first-frame indices, the crop box (None for the whole frame) and the report of a clip of ``count``
    frames, ``frame(t)`` giving frame t as a uint8 (H, W, 3) array. The bars are found first, and each frame is
    summarised once inside them (black bars in both frames would dilute the difference of a cut)."""
    h, w = frame(0).shape[:2]
    box = letterbox_box([frame(t) for t in letterbox_samples(count)], cleaning) if cleaning.crop_letterbox else None
    if box == (0, h, 0, w):
        box = None
    top, bottom, left, right = box or (0, h, 0, w)
    summaries = [frame_summary(frame(t)[top:bottom, left:right]) for t in range(count)]
    keep, report = clean_pairs(summaries, stride, cleaning)
    report["box"] = list(box) if box else [0, h, 0, w]
    report["source"] = str(source)
    return keep, box, report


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
        self.box, self.report = None, None
        if cleaning is not None:
            keep, self.box, self.report = _clean(lambda t: read_image(frames[t]), len(frames), stride, cleaning, root)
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
    (``len(video)``, ``video[i]``, what training uses) decodes the whole video into memory on first use, at
    most ``max_frames`` frames.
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
                self.frame_count = int(container.streams.video[0].frames or 0) or None
        except (av.error.FFmpegError, ValueError, IndexError) as e:
            raise FlowFormatError(f"{path}: not a readable video ({e})") from e
        self.path, self.stride, self.max_frames = path, stride, max_frames
        self._frames: list[np.ndarray] | None = None
        self.box, self.report, self.keep = None, None, None
        if cleaning is not None:  # decodes the clip now, before any DataLoader worker forks
            self.keep, self.box, self.report = _clean(self.frames.__getitem__, len(self.frames), stride, cleaning, path)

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
        return len(self.keep) if self.keep is not None else len(self.frames) - self.stride

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"Video index {index} out of range [0, {len(self)})")
        t = self.keep[index] if self.keep is not None else index
        return _crop(self._sample(t, self.frames[t], self.frames[t + self.stride]), self.box)
