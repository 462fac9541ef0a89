"""Common ground of the dataset readers: the sample dict, layout errors, and pair loading.

Every reader yields dicts with ``images`` (2, 3, H, W) float32 RGB in [0, 1] and, where the dataset has
them, ``flow`` (2, H, W) float32 pixels, ``valid`` (H, W) bool, ``occ`` (H, W) bool (True = occluded in
the second frame), and ``meta`` (dataset, name, paths as strings).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..core.io import read_flow, read_image, read_sintel_mask

__all__ = ["DatasetLayoutError", "MissingDependencyError", "PairDataset", "natural_key", "load_pair"]


class MissingDependencyError(ImportError):
    """An optional dependency a feature needs is not installed; the message says what to install."""


class DatasetLayoutError(ValueError):
    """A dataset folder does not have the expected layout; the message names the path, the pattern
    expected and what was found instead."""


def natural_key(path: Path | str):
    """Sort key ordering frame_2 before frame_10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(path))]


def describe(folder: Path, limit: int = 5) -> str:
    """What a folder holds, for error messages."""
    if not folder.exists():
        return "the folder does not exist"
    if not folder.is_dir():
        return "it is a file, not a folder"
    names = sorted(p.name for p in folder.iterdir())
    if not names:
        return "the folder is empty"
    shown = ", ".join(names[:limit]) + (f", ... ({len(names)} entries)" if len(names) > limit else "")
    return f"found: {shown}"


def require_dir(folder: Path, pattern: str) -> Path:
    if not folder.is_dir():
        raise DatasetLayoutError(f"{folder}: expected a folder holding {pattern}; {describe(folder)}")
    return folder


def load_pair(img1: Path, img2: Path, flow: Path | None = None, occ: Path | None = None,
              invalid: Path | None = None, flow_noc: Path | None = None) -> dict:
    """Read two frames (and optional ground truth) into the standard sample dict (without ``meta``).

    ``flow_noc`` (KITTI) is the ground truth of the non-occluded pixels only: ``occ`` is then True where
    ``flow`` is valid but ``flow_noc`` is not, so that the ``_noc`` / ``_occ`` metrics are KITTI's."""
    a, b = read_image(img1), read_image(img2)
    if a.shape != b.shape:
        raise DatasetLayoutError(f"{img1} and {img2} differ in size: {a.shape[:2]} vs {b.shape[:2]}")
    images = torch.from_numpy(np.stack([a, b])).permute(0, 3, 1, 2).float() / 255.0
    sample = {"images": images}
    if flow is not None:
        f, valid = read_flow(flow)
        if f.shape[:2] != a.shape[:2]:
            raise DatasetLayoutError(f"{flow}: flow of size {f.shape[:2]} does not match its image {img1} "
                                     f"of size {a.shape[:2]}")
        if invalid is not None:
            valid = valid & ~read_sintel_mask(invalid)
        sample["flow"] = torch.from_numpy(f).permute(2, 0, 1).contiguous()
        sample["valid"] = torch.from_numpy(valid)
    if occ is not None:
        sample["occ"] = torch.from_numpy(read_sintel_mask(occ))
    if flow_noc is not None:
        f_noc, valid_noc = read_flow(flow_noc)
        if f_noc.shape[:2] != a.shape[:2]:
            raise DatasetLayoutError(f"{flow_noc}: flow of size {f_noc.shape[:2]} does not match its image {img1} "
                                     f"of size {a.shape[:2]}")
        sample["occ"] = torch.from_numpy(~valid_noc)
    return sample


class PairDataset(Dataset):
    """A list of frame pairs with optional ground-truth files; readers fill ``self.items`` with dicts of
    paths (img1, img2, flow, occ, invalid) and names."""

    name = "pairs"

    def __init__(self) -> None:
        self.items: list[dict] = []

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        item = self.items[index]
        sample = load_pair(item["img1"], item["img2"], item.get("flow"), item.get("occ"), item.get("invalid"),
                           item.get("flow_noc"))
        sample["meta"] = {"dataset": self.name, "name": item["name"], "img1": str(item["img1"]),
                          "img2": str(item["img2"])}
        return sample

    def _check_nonempty(self, root: Path, pattern: str) -> None:
        if not self.items:
            raise DatasetLayoutError(f"{root}: no pairs found; expected {pattern}; {describe(root)}")
