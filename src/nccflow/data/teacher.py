"""Pairs labelled by a teacher: real frames with the flow another method computed for them, and where to trust it.

A folder of ``NNNNNN.npz`` files, each one pair: ``images`` (2, H, W, 3) uint8 RGB, ``flow`` (H, W, 2) float16 px
(the teacher's flow from frame 1 to frame 2) and ``valid`` (H, W) bool (where the teacher passed its own
confidence test, e.g. its forward-backward consistency), plus ``teacher.json`` saying which teacher made them and
from what. :func:`nccflow.inference.teacher.write_teacher_pairs` writes such a folder; ``teacher:FOLDER`` dataset
specs read it. No ground truth is involved: the labels are a classical method's, distilled into the network beside
the paper's unsupervised objective (``experiments/train_distilled_model.py``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from .base import DatasetLayoutError, describe, natural_key

__all__ = ["TeacherPairs", "TEACHER_MANIFEST", "teacher_sample"]

TEACHER_MANIFEST = "teacher.json"


def teacher_sample(path: Path) -> dict:
    """One teacher pair file as the standard sample dict: ``images`` (2, 3, H, W) float32 in [0, 1], ``flow``
    (2, H, W) float32 px, ``valid`` (H, W) bool; a file that is not such a pair is a DatasetLayoutError naming it."""
    try:
        with np.load(path) as data:
            images, flow, valid = data["images"], data["flow"], data["valid"]
    except (OSError, KeyError, ValueError) as e:
        raise DatasetLayoutError(f"{path}: not a teacher pair (expected images, flow and valid arrays): {e}") from e
    if images.ndim != 4 or images.shape[0] != 2 or images.shape[-1] != 3 or images.dtype != np.uint8 \
            or flow.shape != (*images.shape[1:3], 2) or valid.shape != images.shape[1:3]:
        raise DatasetLayoutError(f"{path}: not a teacher pair: images {images.shape} {images.dtype}, flow "
                                 f"{flow.shape}, valid {valid.shape}; expected (2, H, W, 3) uint8, (H, W, 2), (H, W)")
    return {"images": torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0,
            "flow": torch.from_numpy(flow.astype(np.float32)).permute(2, 0, 1).contiguous(),
            "valid": torch.from_numpy(valid.astype(bool))}


class TeacherPairs(Dataset):
    """The pairs of a teacher folder (module docstring), in natural order of their file names.

    Attributes:
        info: the folder's ``teacher.json`` (which teacher, from which clips, its confidence test).
    """

    name = "teacher"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        manifest = self.root / TEACHER_MANIFEST
        if not manifest.is_file():
            raise DatasetLayoutError(f"{self.root}: expected a teacher folder with {TEACHER_MANIFEST} and NNNNNN.npz "
                                     f"pairs; {describe(self.root)}")
        self.info = json.loads(manifest.read_text())
        self.files = sorted(self.root.glob("[0-9]*.npz"), key=natural_key)
        if not self.files:
            raise DatasetLayoutError(f"{self.root}: a teacher folder without pairs (NNNNNN.npz); {describe(self.root)}")

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> dict:
        sample = teacher_sample(self.files[index])
        sample["meta"] = {"dataset": self.name, "name": self.files[index].stem, "path": str(self.files[index])}
        return sample
