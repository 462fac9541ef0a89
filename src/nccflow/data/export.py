"""Write any dataset with ground truth to disk in the FlyingChairs layout, readable by other tools."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.io import write_flow, write_image
from ..core.outputs import OutputFolder

__all__ = ["export_chairs_layout"]


def export_chairs_layout(dataset, root: str | Path, overwrite: bool = False, progress: bool = True) -> Path:
    """Write ``dataset`` to ``root/data/NNNNN_img1.ppm, _img2.ppm, _flow.flo`` (plus ``_occ.png`` when the
    samples have occlusion masks) and ``root/FlyingChairs_train_val.txt`` (every pair marked 1 = train).

    Follows the output policy of :mod:`nccflow.core.outputs`: the folder is locked while writing, every file is
    written atomically and recorded in the folder's manifest; a folder that already holds pairs is refused
    unless ``overwrite``; with it, the files an earlier export wrote that this one does not rewrite are removed
    (only those: pairs nccflow did not write, e.g. a real FlyingChairs copy, are never deleted).
    """
    root = Path(root)
    data = root / "data"
    if data.is_dir() and any(data.glob("*_img1.ppm")) and not overwrite:
        raise FileExistsError(f"{data}: already holds pairs; pass --overwrite to replace them (pairs nccflow did "
                              "not write are kept)")
    first = dataset[0] if len(dataset) else {}
    kinds = ["img1.ppm", "img2.ppm"]
    kinds += [kind for key, kind in (("flow", "flow.flo"), ("occ", "occ.png")) if key in first]
    names = [f"{i + 1:05d}" for i in range(len(dataset))]
    with OutputFolder(root, overwrite, command="synth") as folder:
        folder.claim([*(f"data/{n}_{k}" for n in names for k in kinds), "FlyingChairs_train_val.txt"])
        for i in tqdm(range(len(dataset)), desc="export", disable=not progress):
            sample = first if i == 0 else dataset[i]
            name = data / names[i]
            frames = (sample["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
            write_image(f"{name}_img1.ppm", frames[0], folder=folder)
            write_image(f"{name}_img2.ppm", frames[1], folder=folder)
            if "flow" in sample:
                valid = sample.get("valid")
                write_flow(f"{name}_flow.flo", sample["flow"].permute(1, 2, 0).numpy(),
                           None if valid is None else valid.numpy(), folder=folder)
            if "occ" in sample:
                write_image(f"{name}_occ.png", sample["occ"].numpy().astype(np.uint8) * 255, folder=folder)
        folder.write_bytes(root / "FlyingChairs_train_val.txt", "1\n" * len(dataset))
    return root
