"""Batch inference on a user's own images: two images, a folder of frames or a video file.

Writes, per pair, any of ``.flo``, KITTI 16-bit ``.png``, a colour-coded ``_flow.png`` and, with occlusion, a
``_visible.png`` mask (255 = visible in the next frame), under the output policy of :mod:`nccflow.core.outputs`
(the folder is locked for the command, every file written atomically and recorded in its manifest; nothing
existing is replaced without ``overwrite``; links are not followed). Videos are streamed: memory does not grow
with their length; a pair whose inference would not fit in the available memory is refused before it runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from ..core.devices import available_memory
from ..core.io import FLOW_FORMATS, FLOW_SUFFIXES, max_pixels, write_flow, write_image
from ..core.outputs import OutputFolder
from ..core.viz import flow_to_rgb
from ..data.base import PairDataset
from .settings import REFINE_BYTES_PER_PIXEL, InferenceSettings, NetworkBudget

__all__ = ["TwoImages", "infer_dataset", "check_outputs", "inference_memory", "fitting_batch",
           "MemoryLimitError", "REFINE_BYTES_PER_PIXEL"]


class TwoImages(PairDataset):
    """A single pair of image files."""

    name = "pair"

    def __init__(self, img1: str | Path, img2: str | Path) -> None:
        super().__init__()
        self.items.append({"img1": Path(img1), "img2": Path(img2), "name": Path(img1).stem})


def _outputs(name: str, formats, occlusion: bool) -> dict[str, str]:
    kinds = [f for f in FLOW_FORMATS if f in formats] + (["visible"] if occlusion else [])
    return {kind: f"{name}{FLOW_SUFFIXES[kind]}" for kind in kinds}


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


def _write(paths: dict[str, Path], flow: np.ndarray, visible: np.ndarray | None, folder: OutputFolder) -> None:
    if "flo" in paths:
        write_flow(paths["flo"], flow, folder=folder)
    if "kitti" in paths:
        write_flow(paths["kitti"], flow, folder=folder)
    if "color" in paths:
        write_image(paths["color"], flow_to_rgb(flow), folder=folder)
    if visible is not None:
        write_image(paths["visible"], (visible > 0.5).astype(np.uint8) * 255, folder=folder)


class MemoryLimitError(RuntimeError):
    """An inference would need more memory than the machine has available; the message names the input, the
    estimate and what to do."""


# Peak bytes per network-input pixel of one pair's forward pass, measured as the growth of the peak resident set
# of a first call (float32, CPU, one pair): about 320 B/px for the shipped footage-cpu network (0.68 M
# parameters) at 1024x1024 and 768x1536, about 790 B/px for the UFlow-size network of the chairs preset (5.7 M)
# at 512x512; interpolated linearly in the parameter count, plus 10 %. It overstates the need: footage-cpu
# inferred a 4000x4000 pair within a 6 GiB address space, which this estimate refuses.
BYTES_PER_PIXEL_BASE, BYTES_PER_PIXEL_PER_PARAMETER, MEMORY_MARGIN = 260.0, 9e-5, 1.1
# The pair, its flows at the input size and their conversions for writing, per input pixel of every pair.
BYTES_PER_INPUT_PIXEL = 64


def _bytes_per_pixel(estimator) -> float:
    params = sum(p.numel() for p in estimator.network.parameters())  # not .model: for bfloat16 a float32 copy
    return MEMORY_MARGIN * (BYTES_PER_PIXEL_BASE + BYTES_PER_PIXEL_PER_PARAMETER * params)


def inference_memory(estimator, height: int, width: int, batch: int = 1) -> int:
    """Estimated peak bytes of predicting ``batch`` pairs of ``height`` x ``width`` with ``estimator`` (an
    :class:`~nccflow.Estimator`, or any method with a ``predict_batch``, counted as one pass at the input size):
    what each stage of its settings estimates
    (:meth:`~nccflow.inference.settings.InferenceSettings.memory`: the largest network pass's input times the
    measured bytes per pixel of its network's size, ``BYTES_PER_PIXEL_BASE``, once per start that shares its route;
    with ``refine`` the refinement of one pair at the input size,
    :data:`~nccflow.inference.settings.REFINE_BYTES_PER_PIXEL`, host memory counted with the rest even on a GPU),
    plus the pairs and their flows (``BYTES_PER_INPUT_PIXEL``). Against the measured peak of footage-cpu's default
    inference (``benchmarks/inference_memory.txt``) it is 1.16-1.55 times as much, at 448x1024 to 2160x3840 and
    for a batch of four."""
    settings = getattr(estimator, "inference", None)
    if isinstance(settings, InferenceSettings):
        budget = NetworkBudget(estimator.multiple, _bytes_per_pixel(estimator), estimator.batches_chains)
    else:  # a method with a predict_batch only (a baseline): one pass at the input size of a network of no weights
        settings = InferenceSettings()
        budget = NetworkBudget(1, MEMORY_MARGIN * BYTES_PER_PIXEL_BASE, False)
    stages = settings.memory(height, width, batch, budget)
    return int(stages + BYTES_PER_INPUT_PIXEL * height * width * batch)


def fitting_batch(estimator, height: int, width: int, batch: int, what: str) -> int:
    """The largest batch (at most ``batch``) of ``height`` x ``width`` pairs whose estimated inference memory
    fits the memory available now; :class:`MemoryLimitError` naming ``what`` when not even one pair fits."""
    free = available_memory(getattr(estimator, "device", torch.device("cpu")))  # a baseline may have none
    if free is None:
        return batch
    one = inference_memory(estimator, height, width, 1)
    if one > free:
        raise MemoryLimitError(
            f"{what}: a {width}x{height} pair needs about {one / 2**30:.1f} GiB to infer, more than the "
            f"{free / 2**30:.1f} GiB available; downscale the frames (or free memory) and run again")
    return max(1, min(batch, int(free // one)))


def _first_size(dataset) -> tuple[tuple[int, int], str] | None:
    """The (H, W) of the first pair from the file headers (a video's stream, an image's header; nothing is
    decoded) and what to name in a message; None where unknown."""
    size, what = getattr(dataset, "frame_size", None), str(getattr(dataset, "path", "the video"))
    items = getattr(dataset, "items", None)
    if not size and items:
        import warnings

        from PIL import Image

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                with Image.open(items[0]["img1"]) as img:
                    size, what = (img.size[1], img.size[0]), str(items[0]["img1"])
        except Exception:  # unreadable, or a decompression bomb: the reader says so, naming the file
            return None
    if not size or size[0] * size[1] > max_pixels():  # beyond the pixel limit: the reader's refusal comes first
        return None
    return tuple(size), what


def _same_folder(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _stream_names(dataset) -> list[str] | None:
    """The pair names a streamed video will give, from its frame count (None when the container has none)."""
    count = getattr(dataset, "frame_count", None)
    if not count:
        return None
    prefix = Path(getattr(dataset, "path", "video")).stem
    return [f"{prefix}_{t:06d}" for t in range(max(count - dataset.stride, 0))]


def _source(dataset) -> str:
    """What the outputs are of, for the manifest (the scope of stale removal with ``overwrite``)."""
    for attr in ("path", "root"):
        if getattr(dataset, attr, None) is not None:
            return str(Path(getattr(dataset, attr)).resolve())
    items = getattr(dataset, "items", None) or []
    return "+".join(str(Path(items[0][k]).resolve()) for k in ("img1", "img2")) if items else type(dataset).__name__


def _pair_names(dataset) -> list[str]:
    names = [dataset.items[i]["name"] if hasattr(dataset, "items") else f"{i:06d}" for i in range(len(dataset))]
    return names if len(set(names)) == len(names) else [f"{i:06d}_{n}" for i, n in enumerate(names)]


def _claim_outputs(folder: OutputFolder, dataset, formats, occlusion: bool) -> list[str] | None:
    """Claim what inference of ``dataset`` will write (refusing before any work); the pair names, or None for
    a streamed video (named as it is decoded)."""
    out_dir = folder.root
    source = getattr(dataset, "root", None)
    if source is not None and _same_folder(Path(source), out_dir):
        raise ValueError(f"--out {out_dir}: is the folder of frames being read; the flows would be taken for "
                         "frames by the next run (choose another folder, e.g. a subfolder)")
    if hasattr(dataset, "stream"):
        prefix = Path(getattr(dataset, "path", "video")).stem
        expected = [rel for n in (_stream_names(dataset) or []) for rel in _outputs(n, formats, occlusion).values()]
        existing = [p.relative_to(folder.root) for kind in FLOW_SUFFIXES
                    for p in folder.root.glob(f"{prefix}_*{FLOW_SUFFIXES[kind]}")]
        folder.claim(dict.fromkeys([*expected, *existing]))
        return None
    names = _pair_names(dataset)
    folder.claim(rel for n in names for rel in _outputs(n, formats, occlusion).values())
    return names


def check_outputs(dataset, out_dir: str | Path, formats=("flo", "color"), occlusion: bool = False,
                  overwrite: bool = False) -> None:
    """The refusals of :func:`infer_dataset` (existing outputs, links, the input folder as output), before
    anything is loaded or adapted; writes nothing but the output folder."""
    _claim_outputs(OutputFolder(out_dir, overwrite, command="infer"), dataset, formats, occlusion)


def infer_dataset(estimator, dataset: Dataset, out_dir: str | Path, formats=("flo", "color"), occlusion: bool = False,
                  batch_size: int = 4, overwrite: bool = False, progress: bool = True) -> list[Path]:
    """Predict every pair of ``dataset`` and write the requested outputs into ``out_dir``.

    The output folder is owned for the whole command (:class:`~nccflow.core.outputs.OutputFolder`: a second
    inference into it is refused; every file is written atomically, never through a link, and recorded in the
    folder's manifest). Raises FileExistsError (or PermissionError for a link at an output name) before any
    work when an output exists and ``overwrite`` is False; for a streamed video, its expected outputs (from
    the frame count) and every existing ``<video name>_*`` output are checked first. With ``overwrite``, the
    outputs an earlier command wrote into the folder that this one does not write again are removed at the
    end (only those: the manifest lists them). An output folder that is the folder of frames read is refused.
    Pairs whose estimated inference memory exceeds what is available are refused
    (:class:`MemoryLimitError`), and batches shrink to fit.
    """
    unknown = set(formats) - set(FLOW_FORMATS)
    if unknown:
        raise ValueError(f"unknown output format(s) {sorted(unknown)}; choose from {FLOW_FORMATS}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    streamed = hasattr(dataset, "stream")
    with OutputFolder(out_dir, overwrite, command="infer", source=_source(dataset)) as folder:
        names = _claim_outputs(folder, dataset, formats, occlusion)
        first = _first_size(dataset)
        if first is not None:  # refused from the headers, before two huge frames are decoded
            fitting_batch(estimator, *first[0], batch_size, str(first[1]))
        written: list[Path] = []
        total = getattr(dataset, "frame_count", None)
        total = (total - dataset.stride) if streamed and total else (None if streamed else len(dataset))
        bar = tqdm(total=total, desc="infer", disable=not progress)
        done = 0
        fits: dict[tuple, int] = {}
        for chunk in _chunks(dataset, batch_size):
            shape = tuple(chunk[0]["images"].shape[-2:])
            if shape not in fits:
                what = (chunk[0].get("meta", {}).get("img1") or
                        (dataset.items[done]["img1"] if hasattr(dataset, "items") else f"pair {done}"))
                fits[shape] = fitting_batch(estimator, *shape, batch_size, str(what))
            for start in range(0, len(chunk), fits[shape]):
                part = chunk[start:start + fits[shape]]
                images = torch.stack([s["images"] for s in part])
                result = estimator.predict_batch(images[:, 0], images[:, 1], occlusion=occlusion)
                flows, visible = result.flow, result.visible
                for k, sample in enumerate(part):
                    name = sample.get("meta", {}).get("name") if streamed else names[done + k]
                    rel = _outputs(name, formats, occlusion)
                    if streamed:
                        paths = dict(zip(rel, folder.claim(rel.values())))
                    else:
                        paths = {kind: folder.root / v for kind, v in rel.items()}
                    _write(paths, flows[k].permute(1, 2, 0).cpu().numpy(),
                           None if visible is None else visible[k, 0].cpu().numpy(), folder)
                    written.extend(paths.values())
                done += len(part)
                bar.update(len(part))
        bar.close()
    return written
