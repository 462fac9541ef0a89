"""Readers for the standard optical-flow benchmarks, pointed at the folders as downloaded (unchanged).

* FlyingChairs (Dosovitskiy et al. 2015): ``FlyingChairs_release/data/NNNNN_img1.ppm``, ``_img2.ppm``,
  ``_flow.flo``, split by ``FlyingChairs_train_val.txt`` (1 = train, 2 = validation).
* MPI-Sintel (Butler et al. 2012): ``training|test/clean|final/<scene>/frame_NNNN.png``, with
  ``training/flow``, ``training/occlusions`` and ``training/invalid``.
* KITTI 2015 / 2012 (Menze & Geiger 2015, Geiger et al. 2012): ``training|testing/image_2`` (2012:
  ``colored_0``) ``NNNNNN_10.png`` / ``_11.png``, with ``flow_occ`` / ``flow_noc``; and the multi-view
  extension frames ``NNNNNN_00.png`` ... ``_20.png`` for unsupervised training (``image_2`` only, frames 9-12
  left out).
* FlyingThings3D (Mayer et al. 2016): ``frames_cleanpass/TRAIN|TEST/A|B|C/NNNN/left/NNNN.png`` with
  ``optical_flow/.../into_future/left/OpticalFlowIntoFuture_NNNN_L.pfm``.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from ..core.io import read_sintel_mask
from .base import DatasetLayoutError, PairDataset, describe, natural_key, require_dir

__all__ = ["FlyingChairs", "Sintel", "KITTI2015", "KITTI2012", "KITTIMultiview", "FlyingThings3D"]


class FlyingChairs(PairDataset):
    """FlyingChairs pairs of one split: ``"train"`` (1 in the split file), ``"val"`` (2) or ``"all"``."""

    name = "chairs"
    SPLITS = {"train": "1", "val": "2", "validation": "2"}

    def __init__(self, root: str | Path, split: str = "train") -> None:
        super().__init__()
        root = Path(root)
        data = root / "data"
        if not data.is_dir() and root.name == "data":
            root, data = root.parent, root
        require_dir(data, "NNNNN_img1.ppm, NNNNN_img2.ppm, NNNNN_flow.flo")
        if split not in (*self.SPLITS, "all"):
            raise ValueError(f"FlyingChairs split must be 'train', 'val' or 'all', got {split!r}")
        images = sorted(data.glob("*_img1.ppm"), key=natural_key)
        if not images:
            raise DatasetLayoutError(f"{data}: expected NNNNN_img1.ppm / NNNNN_img2.ppm / NNNNN_flow.flo; "
                                     f"{describe(data)}")
        split_file = root / "FlyingChairs_train_val.txt"
        labels = None
        if split != "all":
            if not split_file.is_file():
                raise DatasetLayoutError(f"{split_file}: missing; it assigns each pair to train (1) or "
                                         f"validation (2); use split 'all' to read every pair")
            labels = split_file.read_text().split()
        for img1 in images:
            index = img1.name.split("_")[0]
            img2, flow = data / f"{index}_img2.ppm", data / f"{index}_flow.flo"
            for p in (img2, flow):
                if not p.is_file():
                    raise DatasetLayoutError(f"{p}: missing (its pair {img1.name} exists); a half-downloaded "
                                             "or partly extracted FlyingChairs?")
            if labels is not None:
                n = int(index)
                if n > len(labels):
                    raise DatasetLayoutError(f"{split_file}: {len(labels)} lines but pair {index} exists")
                if labels[n - 1] != self.SPLITS[split]:
                    continue
            self.items.append({"img1": img1, "img2": img2, "flow": flow, "name": index})
        if labels is not None and not self.items:
            raise DatasetLayoutError(f"{split_file}: no pair belongs to split {split!r}")


class Sintel(PairDataset):
    """Every consecutive pair of every scene of MPI-Sintel.

    Args:
        root: the folder holding ``training`` and/or ``test``.
        split: ``"training"`` (with flow, occlusions and invalid masks) or ``"test"``.

    Samples of ``training`` carry ``flow``, ``valid`` (every pixel: Sintel's official EPE includes the pixels
    its ``invalid/`` masks mark), ``occ`` and ``invalid``.
        passes: ``"clean"``, ``"final"`` or ``"both"``.
    """

    name = "sintel"

    def __init__(self, root: str | Path, split: str = "training", passes: str = "clean") -> None:
        super().__init__()
        if split not in ("training", "test"):
            raise ValueError(f"Sintel split must be 'training' or 'test', got {split!r}")
        if passes not in ("clean", "final", "both"):
            raise ValueError(f"Sintel passes must be 'clean', 'final' or 'both', got {passes!r}")
        root = Path(root)
        base = require_dir(root / split, "clean/ and final/ scene folders")
        for pass_name in ("clean", "final") if passes == "both" else (passes,):
            pass_dir = require_dir(base / pass_name, "<scene>/frame_NNNN.png")
            scenes = sorted((p for p in pass_dir.iterdir() if p.is_dir()), key=natural_key)
            for scene in scenes:
                frames = sorted(scene.glob("frame_*.png"), key=natural_key)
                for a, b in zip(frames[:-1], frames[1:]):
                    item = {"img1": a, "img2": b, "name": f"{pass_name}/{scene.name}/{a.stem}"}
                    if split == "training":
                        flow = base / "flow" / scene.name / f"{a.stem}.flo"
                        if not flow.is_file():
                            raise DatasetLayoutError(f"{flow}: missing ground truth for {a}; expected "
                                                     f"{base / 'flow'}/<scene>/frame_NNNN.flo; "
                                                     f"{describe(flow.parent)}")
                        item["flow"] = flow
                        # "invalid_mask", not "invalid": load_pair would drop those pixels from "valid",
                        # and Sintel's official EPE counts them.
                        for key, folder in (("occ", "occlusions"), ("invalid_mask", "invalid")):
                            mask = base / folder / scene.name / f"{a.stem}.png"
                            if mask.is_file():
                                item[key] = mask
                    self.items.append(item)
        self._check_nonempty(base, f"{base}/{{clean,final}}/<scene>/frame_NNNN.png (two or more per scene)")

    def __getitem__(self, index: int) -> dict:
        """The sample of :class:`PairDataset`, with ``valid`` True on every pixel of finite flow (Sintel's
        official EPE is over all pixels) and, where ``training/invalid/`` has the frame, ``invalid`` (H, W)
        bool, True where Sintel marks the pixel invalid (the ``epe_valid`` figure leaves those out)."""
        sample = super().__getitem__(index)
        mask = self.items[index].get("invalid_mask")
        if mask is not None:
            sample["invalid"] = torch.from_numpy(read_sintel_mask(mask))
        return sample


class _KITTI(PairDataset):
    """KITTI flow pairs. ``gt`` chooses the ground truth of the training split:

    * ``"both"`` (default): ``flow_occ`` (all pixels) as the flow, and ``flow_noc`` for the non-occluded
      subset, so that EPE / Fl are reported on all pixels and ``_noc`` on the non-occluded ones; when only
      one of the two folders exists, that one is used alone and :attr:`gt_folders` says which.
    * ``"occ"`` or ``"noc"``: that folder alone.
    """

    image_folder = "image_2"

    def __init__(self, root: str | Path, split: str = "training", gt: str = "both") -> None:
        super().__init__()
        if split not in ("training", "testing"):
            raise ValueError(f"KITTI split must be 'training' or 'testing', got {split!r}")
        if gt not in ("both", "occ", "noc"):
            raise ValueError(f"KITTI ground truth must be 'both', 'occ' or 'noc', got {gt!r}")
        root = Path(root)
        base = require_dir(root / split, f"{self.image_folder}/ (and flow_occ/, flow_noc/ for training)")
        images = require_dir(base / self.image_folder, "NNNNNN_10.png and NNNNNN_11.png")
        self.gt_folders = ""
        if split == "training":
            present = [g for g in ("occ", "noc") if (base / f"flow_{g}").is_dir()]
            if gt == "both":
                if not present:
                    raise DatasetLayoutError(f"{base}: expected flow_occ/ and flow_noc/ (KITTI ground truth); "
                                             f"{describe(base)}")
                folders = present
            else:
                folders = [gt]
            self.gt_folders = "+".join(f"flow_{g}" for g in folders)
        firsts = sorted(images.glob("*_10.png"), key=natural_key)
        for a in firsts:
            frame = a.name[:-len("_10.png")]
            b = images / f"{frame}_11.png"
            if not b.is_file():
                raise DatasetLayoutError(f"{b}: missing second frame of {a}")
            item = {"img1": a, "img2": b, "name": frame}
            if split == "training":
                paths = {g: base / f"flow_{g}" / a.name for g in folders}
                for path in paths.values():
                    if not path.is_file():
                        raise DatasetLayoutError(f"{path}: missing ground truth for {a}; expected "
                                                 f"{path.parent}/NNNNNN_10.png; {describe(path.parent)}")
                item["flow"] = paths.get("occ", paths.get("noc"))
                if len(paths) == 2:
                    item["flow_noc"] = paths["noc"]
            self.items.append(item)
        self._check_nonempty(images, "NNNNNN_10.png / NNNNNN_11.png pairs")


class KITTI2015(_KITTI):
    """KITTI 2015 flow pairs (``image_2``); ground truth ``gt="both"``, ``"occ"`` or ``"noc"``."""

    name = "kitti2015"


class KITTI2012(_KITTI):
    """KITTI 2012 flow pairs (``colored_0``); ground truth ``gt="both"``, ``"occ"`` or ``"noc"``."""

    name = "kitti2012"
    image_folder = "colored_0"


class KITTIMultiview(PairDataset):
    """Consecutive frames ``NNNNNN_00.png`` ... ``_20.png`` of the KITTI multi-view extension (no ground
    truth), for unsupervised training, as UFlow and the NccFlow authors read them
    (``convert_KITTI_multiview_to_tfrecords.py``): the left colour camera only (``image_2``; KITTI 2012:
    ``colored_0``), and no pair that touches frames 9-12, so that the evaluation pair 10 -> 11 and its
    neighbours are never trained on. That leaves 15 pairs of a full 21-frame sequence (0 -> 1 ... 7 -> 8 and
    13 -> 14 ... 19 -> 20).

    Args:
        root: the folder holding ``training`` and ``testing``.
        split: ``"training"``, ``"testing"`` or ``"all"`` (both, UFlow's and the authors' training set).
        include_eval_frames: also pair frames 8 -> 9 ... 12 -> 13 (every consecutive pair of the sequence,
            UFlow's ``entire_sequence``); never the default.
    """

    name = "kitti-multiview"
    SPLITS = ("training", "testing", "all")
    EVAL_FRAMES = range(9, 13)

    def __init__(self, root: str | Path, split: str = "training", include_eval_frames: bool = False) -> None:
        super().__init__()
        if split not in self.SPLITS:
            raise ValueError(f"KITTI multi-view split must be one of {self.SPLITS}, got {split!r}")
        root = Path(root)
        pattern = re.compile(r"^(\d{6})_(\d{2})\.png$")
        for sub in ("training", "testing") if split == "all" else (split,):
            base = require_dir(root / sub, "image_2/ (KITTI 2015) or colored_0/ (KITTI 2012) with NNNNNN_XX.png "
                                           "frames" + ("; split 'all' reads training/ and testing/" if split == "all"
                                                       else ""))
            folder = next((f for f in (base / "image_2", base / "colored_0") if f.is_dir()), None)
            if folder is None:
                raise DatasetLayoutError(f"{base}: expected image_2/ (KITTI 2015) or colored_0/ (KITTI 2012); "
                                         f"{describe(base)}")
            by_seq: dict[str, dict[int, Path]] = {}
            for p in folder.iterdir():
                m = pattern.match(p.name)
                if m:
                    by_seq.setdefault(m.group(1), {})[int(m.group(2))] = p
            for seq in sorted(by_seq):
                frames = by_seq[seq]
                for t in sorted(frames):
                    touches_eval = t in self.EVAL_FRAMES or t + 1 in self.EVAL_FRAMES
                    if t + 1 in frames and (include_eval_frames or not touches_eval):
                        self.items.append({"img1": frames[t], "img2": frames[t + 1],
                                           "name": f"{sub}/{seq}_{t:02d}"})
        self._check_nonempty(root, "consecutive NNNNNN_XX.png frames in training|testing/image_2/")


class FlyingThings3D(PairDataset):
    """FlyingThings3D forward pairs of the left camera, clean or final pass, ``"TRAIN"`` or ``"TEST"``."""

    name = "things"

    def __init__(self, root: str | Path, split: str = "TRAIN", dstype: str = "frames_cleanpass") -> None:
        super().__init__()
        root = Path(root)
        frames_root = require_dir(root / dstype / split, "A|B|C/NNNN/left/NNNN.png")
        flow_root = require_dir(root / "optical_flow" / split, "A|B|C/NNNN/into_future/left/*.pfm")
        for seq in sorted(frames_root.glob("*/*"), key=natural_key):
            frames = sorted((seq / "left").glob("*.png"), key=natural_key)
            for a, b in zip(frames[:-1], frames[1:]):
                flow = (flow_root / seq.parent.name / seq.name / "into_future" / "left"
                        / f"OpticalFlowIntoFuture_{a.stem}_L.pfm")
                if not flow.is_file():
                    raise DatasetLayoutError(f"{flow}: missing flow for {a}")
                name = f"{seq.parent.name}/{seq.name}/{a.stem}"
                self.items.append({"img1": a, "img2": b, "flow": flow, "name": name})
        self._check_nonempty(frames_root, "A|B|C/NNNN/left/NNNN.png")
