"""Batch inference on a user's own images: two images, a folder of frames or a video file.

Writes, per pair, any of ``.flo``, KITTI 16-bit ``.png``, a colour-coded ``_flow.png`` and, with occlusion, a
``_visible.png`` mask (255 = visible in the next frame). Existing outputs are never overwritten unless asked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from .data.base import PairDataset
from .io import write_flow, write_image
from .viz import flow_to_rgb

__all__ = ["OUTPUT_FORMATS", "TwoImages", "infer_dataset"]

OUTPUT_FORMATS = ("flo", "kitti", "color")


class TwoImages(PairDataset):
    """A single pair of image files."""

    name = "pair"

    def __init__(self, img1: str | Path, img2: str | Path) -> None:
        super().__init__()
        self.items.append({"img1": Path(img1), "img2": Path(img2), "name": Path(img1).stem})


def _outputs(out_dir: Path, name: str, formats, occlusion: bool) -> dict[str, Path]:
    paths = {}
    if "flo" in formats:
        paths["flo"] = out_dir / f"{name}.flo"
    if "kitti" in formats:
        paths["kitti"] = out_dir / f"{name}_kitti.png"
    if "color" in formats:
        paths["color"] = out_dir / f"{name}_flow.png"
    if occlusion:
        paths["visible"] = out_dir / f"{name}_visible.png"
    return paths


def infer_dataset(estimator, dataset: Dataset, out_dir: str | Path, formats=("flo", "color"), occlusion: bool = False,
                  batch_size: int = 4, overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Predict every pair of ``dataset`` and write the requested outputs into ``out_dir``.

    Raises FileExistsError before any work if an output exists and ``overwrite`` is False.
    """
    unknown = set(formats) - set(OUTPUT_FORMATS)
    if unknown:
        raise ValueError(f"unknown output format(s) {sorted(unknown)}; choose from {OUTPUT_FORMATS}")
    out_dir = Path(out_dir)
    names = [(dataset.items[i]["name"] if hasattr(dataset, "items") else f"{i:06d}") for i in range(len(dataset))]
    if len(set(names)) != len(names):
        names = [f"{i:06d}_{n}" for i, n in enumerate(names)]
    if not overwrite:
        clash = [p for n in names for p in _outputs(out_dir, n, formats, occlusion).values() if p.exists()]
        if clash:
            raise FileExistsError(f"{clash[0]} exists ({len(clash)} output file(s) would be replaced); "
                                  "pass --overwrite to replace them")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    bar = tqdm(total=len(dataset), desc="infer", disable=not progress)
    i = 0
    while i < len(dataset):
        chunk = [dataset[j] for j in range(i, min(i + batch_size, len(dataset)))]
        shapes = {tuple(s["images"].shape) for s in chunk}
        if len(shapes) > 1:  # mixed sizes cannot be batched: one at a time
            chunk = chunk[:1]
        images = torch.stack([s["images"] for s in chunk])
        result = estimator.predict_batch(images[:, 0], images[:, 1], occlusion=occlusion)
        flows, visible = (result if occlusion else (result, None))
        for k in range(len(chunk)):
            name = names[i + k]
            flow = flows[k].permute(1, 2, 0).cpu().numpy()
            paths = _outputs(out_dir, name, formats, occlusion)
            if "flo" in paths:
                write_flow(paths["flo"], flow)
            if "kitti" in paths:
                write_flow(paths["kitti"], flow)
            if "color" in paths:
                write_image(paths["color"], flow_to_rgb(flow))
            if visible is not None:
                write_image(paths["visible"], (visible[k, 0].cpu().numpy() > 0.5).astype(np.uint8) * 255)
            written.extend(paths.values())
        bar.update(len(chunk))
        i += len(chunk)
    bar.close()
    return written
