"""A user's own footage: a folder of frames or a video file, as consecutive pairs (no ground truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..io import FlowFormatError
from .base import DatasetLayoutError, PairDataset, describe, natural_key

__all__ = ["FrameFolder", "Video", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


class FrameFolder(PairDataset):
    """Consecutive pairs (frame t, frame t + stride) of the images in a folder, sorted naturally
    (frame_2 before frame_10)."""

    name = "frames"

    def __init__(self, root: str | Path, stride: int = 1) -> None:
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


class Video(Dataset):
    """Consecutive pairs (frame t, frame t + stride) of a video file, decoded with PyAV (``pip install av``).

    Frames are decoded once when the dataset is built and kept in memory as uint8; ``max_frames`` bounds
    that for long videos.
    """

    name = "video"

    def __init__(self, path: str | Path, stride: int = 1, max_frames: int | None = None) -> None:
        path = Path(path)
        if stride < 1:
            raise ValueError(f"frame stride must be >= 1, got {stride}")
        if not path.is_file():
            raise DatasetLayoutError(f"{path}: no such video file")
        try:
            import av
        except ImportError as e:
            raise ImportError("reading videos needs PyAV: pip install 'nccflow[video]'") from e
        frames = []
        try:
            with av.open(str(path)) as container:
                for frame in container.decode(video=0):
                    frames.append(frame.to_ndarray(format="rgb24"))
                    if max_frames and len(frames) >= max_frames:
                        break
        except (av.error.FFmpegError, ValueError, IndexError) as e:
            raise FlowFormatError(f"{path}: not a readable video ({e})") from e
        if len(frames) < stride + 1:
            raise DatasetLayoutError(f"{path}: {len(frames)} frame(s) decoded, need at least {stride + 1}")
        self.path, self.stride = path, stride
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames) - self.stride

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"Video index {index} out of range [0, {len(self)})")
        pair = np.stack([self.frames[index], self.frames[index + self.stride]])
        images = torch.from_numpy(pair).permute(0, 3, 1, 2).float() / 255.0
        meta = {"dataset": "video", "name": f"{self.path.stem}_{index:06d}", "img1": f"{self.path}#{index}",
                "img2": f"{self.path}#{index + self.stride}"}
        return {"images": images, "meta": meta}
