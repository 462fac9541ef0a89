"""Write any dataset with ground truth to disk in the FlyingChairs layout, readable by other tools."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..io import write_flow, write_image

__all__ = ["export_chairs_layout"]


def export_chairs_layout(dataset, root: str | Path, overwrite: bool = False, progress: bool = True) -> Path:
    """Write ``dataset`` to ``root/data/NNNNN_img1.ppm, _img2.ppm, _flow.flo`` (plus ``_occ.png`` when the
    samples have occlusion masks) and ``root/FlyingChairs_train_val.txt`` (every pair marked 1 = train).

    Refuses to write into a folder that already holds pairs unless ``overwrite``.
    """
    root = Path(root)
    data = root / "data"
    if data.is_dir() and any(data.glob("*_img1.ppm")) and not overwrite:
        raise FileExistsError(f"{data}: already holds pairs; pass overwrite=True (--overwrite) to replace them")
    data.mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(len(dataset)), desc="export", disable=not progress):
        sample = dataset[i]
        name = f"{i + 1:05d}"
        frames = (sample["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
        write_image(data / f"{name}_img1.ppm", frames[0])
        write_image(data / f"{name}_img2.ppm", frames[1])
        if "flow" in sample:
            valid = sample.get("valid")
            write_flow(data / f"{name}_flow.flo", sample["flow"].permute(1, 2, 0).numpy(),
                       None if valid is None else valid.numpy())
        if "occ" in sample:
            write_image(data / f"{name}_occ.png", sample["occ"].numpy().astype(np.uint8) * 255)
    (root / "FlyingChairs_train_val.txt").write_text("1\n" * len(dataset))
    return root
