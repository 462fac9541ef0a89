"""Write any dataset with ground truth to disk in the FlyingChairs layout, readable by other tools."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..io import write_flow, write_image
from ..outputs import OutputFolder

__all__ = ["export_chairs_layout"]


def export_chairs_layout(dataset, root: str | Path, overwrite: bool = False, progress: bool = True) -> Path:
    """Write ``dataset`` to ``root/data/NNNNN_img1.ppm, _img2.ppm, _flow.flo`` (plus ``_occ.png`` when the
    samples have occlusion masks) and ``root/FlyingChairs_train_val.txt`` (every pair marked 1 = train).

    Follows the output policy of :mod:`nccflow.outputs`: a folder that already holds pairs is refused unless
    ``overwrite``; with it, the pairs of an earlier, larger export that this one does not rewrite are removed,
    so that the folder holds exactly this dataset.
    """
    root = Path(root)
    data = root / "data"
    if data.is_dir() and any(data.glob("*_img1.ppm")) and not overwrite:
        raise FileExistsError(f"{data}: already holds pairs; pass overwrite=True (--overwrite) to replace them")
    first = dataset[0] if len(dataset) else {}
    kinds = ["img1.ppm", "img2.ppm"]
    kinds += [kind for key, kind in (("flow", "flow.flo"), ("occ", "occ.png")) if key in first]
    folder = OutputFolder(root, overwrite)
    names = [f"{i + 1:05d}" for i in range(len(dataset))]
    paths = folder.claim([*(f"data/{n}_{k}" for n in names for k in kinds), "FlyingChairs_train_val.txt"])
    for pattern in ("data/*_img1.ppm", "data/*_img2.ppm", "data/*_flow.flo", "data/*_occ.png"):
        folder.remove_stale(pattern, paths)
    for i in tqdm(range(len(dataset)), desc="export", disable=not progress):
        sample = first if i == 0 else dataset[i]
        name = data / names[i]
        frames = (sample["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
        write_image(f"{name}_img1.ppm", frames[0])
        write_image(f"{name}_img2.ppm", frames[1])
        if "flow" in sample:
            valid = sample.get("valid")
            write_flow(f"{name}_flow.flo", sample["flow"].permute(1, 2, 0).numpy(),
                       None if valid is None else valid.numpy())
        if "occ" in sample:
            write_image(f"{name}_occ.png", sample["occ"].numpy().astype(np.uint8) * 255)
    (root / "FlyingChairs_train_val.txt").write_text("1\n" * len(dataset))
    return root
