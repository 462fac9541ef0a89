"""Batch inference on a user's own images: two images, a folder of frames or a video file.

Writes, per pair, any of ``.flo``, KITTI 16-bit ``.png``, a colour-coded ``_flow.png`` and, with occlusion, a
``_visible.png`` mask (255 = visible in the next frame), under the output policy of :mod:`nccflow.outputs`
(nothing existing is replaced without ``overwrite``; links are not followed). Videos are streamed: memory does
not grow with their length.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from .data.base import PairDataset
from .io import write_flow, write_image
from .outputs import OutputFolder
from .viz import flow_to_rgb

__all__ = ["OUTPUT_FORMATS", "TwoImages", "infer_dataset"]

OUTPUT_FORMATS = ("flo", "kitti", "color")
_SUFFIXES = {"flo": ".flo", "kitti": "_kitti.png", "color": "_flow.png", "visible": "_visible.png"}


class TwoImages(PairDataset):
    """A single pair of image files."""

    name = "pair"

    def __init__(self, img1: str | Path, img2: str | Path) -> None:
        super().__init__()
        self.items.append({"img1": Path(img1), "img2": Path(img2), "name": Path(img1).stem})


def _outputs(name: str, formats, occlusion: bool) -> dict[str, str]:
    kinds = [f for f in OUTPUT_FORMATS if f in formats] + (["visible"] if occlusion else [])
    return {kind: f"{name}{_SUFFIXES[kind]}" for kind in kinds}


def _chunks(dataset: Dataset, batch_size: int):
    """Lists of up to ``batch_size`` samples of one size, in order; a dataset with ``stream()`` (a video) is
    read front to back without indexing."""
    source = dataset.stream() if hasattr(dataset, "stream") else (dataset[i] for i in range(len(dataset)))
    chunk: list[dict] = []
    for sample in source:
        if chunk and (len(chunk) == batch_size or sample["images"].shape != chunk[0]["images"].shape):
            yield chunk
            chunk = []
        chunk.append(sample)
    if chunk:
        yield chunk


def _write(paths: dict[str, Path], flow: np.ndarray, visible: np.ndarray | None) -> None:
    if "flo" in paths:
        write_flow(paths["flo"], flow)
    if "kitti" in paths:
        write_flow(paths["kitti"], flow)
    if "color" in paths:
        write_image(paths["color"], flow_to_rgb(flow))
    if visible is not None:
        write_image(paths["visible"], (visible > 0.5).astype(np.uint8) * 255)


def infer_dataset(estimator, dataset: Dataset, out_dir: str | Path, formats=("flo", "color"), occlusion: bool = False,
                  batch_size: int = 4, overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Predict every pair of ``dataset`` and write the requested outputs into ``out_dir``.

    Raises FileExistsError (or PermissionError for a link at an output name) before any work when an output
    exists and ``overwrite`` is False; for a streamed video, every ``<video name>_*`` output is checked first.
    """
    unknown = set(formats) - set(OUTPUT_FORMATS)
    if unknown:
        raise ValueError(f"unknown output format(s) {sorted(unknown)}; choose from {OUTPUT_FORMATS}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    folder = OutputFolder(out_dir, overwrite)
    streamed = hasattr(dataset, "stream")
    if streamed:
        prefix = Path(getattr(dataset, "path", "video")).stem
        folder.claim(p.relative_to(folder.root) for kind in _SUFFIXES
                     for p in folder.root.glob(f"{prefix}_*{_SUFFIXES[kind]}"))
    else:
        names = [dataset.items[i]["name"] if hasattr(dataset, "items") else f"{i:06d}" for i in range(len(dataset))]
        if len(set(names)) != len(names):
            names = [f"{i:06d}_{n}" for i, n in enumerate(names)]
        folder.claim(rel for n in names for rel in _outputs(n, formats, occlusion).values())
    written: list[Path] = []
    total = getattr(dataset, "frame_count", None)
    total = (total - dataset.stride) if streamed and total else (None if streamed else len(dataset))
    bar = tqdm(total=total, desc="infer", disable=not progress)
    done = 0
    for chunk in _chunks(dataset, batch_size):
        images = torch.stack([s["images"] for s in chunk])
        result = estimator.predict_batch(images[:, 0], images[:, 1], occlusion=occlusion)
        flows, visible = (result if occlusion else (result, None))
        for k, sample in enumerate(chunk):
            name = sample.get("meta", {}).get("name") if streamed else names[done + k]
            rel = _outputs(name, formats, occlusion)
            if streamed:
                paths = dict(zip(rel, folder.claim(rel.values())))
            else:
                paths = {kind: folder.root / v for kind, v in rel.items()}
            _write(paths, flows[k].permute(1, 2, 0).cpu().numpy(),
                   None if visible is None else visible[k, 0].cpu().numpy())
            written.extend(paths.values())
        done += len(chunk)
        bar.update(len(chunk))
    bar.close()
    return written
