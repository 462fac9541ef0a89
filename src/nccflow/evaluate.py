"""Evaluation on benchmarks with ground truth, result tables, and test-server submission writers.

:func:`evaluate` runs an :class:`~nccflow.Estimator` over a dataset and aggregates the metrics of
:mod:`nccflow.metrics` both per image (KITTI's convention, and the paper's KITTI numbers) and pixel-pooled
(Sintel's server); every table says which is which. ``_noc`` / ``_occ`` figures appear where the dataset has
occlusion masks, Sintel speed bands always.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .data.base import DatasetLayoutError
from .io import write_flow
from .metrics import MetricAggregator
from .outputs import OutputFolder

__all__ = ["evaluate", "evaluate_shard", "summarize", "format_table", "write_results", "write_sintel_submission",
           "write_kitti_submission",
           "zero_flow_estimator"]

TABLE_KEYS = ("epe", "epe_noc", "epe_occ", "flall", "px1", "px3", "px5", "s0-10", "s10-40", "s40+")


class _ZeroFlow:
    """Stand-in estimator predicting zero flow: the floor every method must beat."""

    def predict_batch(self, image1, image2, occlusion=False):
        import torch

        return torch.zeros(image1.shape[0], 2, *image1.shape[-2:])


def zero_flow_estimator():
    """An estimator-like object that always predicts zero flow (a baseline for reports)."""
    return _ZeroFlow()


def evaluate_shard(estimator, dataset, indices, write_flow_dir: str | Path | None = None, progress: bool = True,
                   flow_format: str = ".flo", overwrite: bool = False) -> tuple[MetricAggregator, list[dict]]:
    """Metrics of ``estimator`` on the samples ``indices`` of ``dataset``: the aggregator and per-sample rows
    (one process's share of a validation; :func:`evaluate` for a whole set). Predictions written to
    ``write_flow_dir`` follow the output policy of :mod:`nccflow.outputs`."""
    agg = MetricAggregator()
    per_sample = []
    out_dir = OutputFolder(write_flow_dir, overwrite) if write_flow_dir else None
    for i in tqdm(list(indices), desc="eval", disable=not progress):
        sample = dataset[i]
        if "flow" not in sample:
            raise DatasetLayoutError(f"evaluate: sample {i} of {type(dataset).__name__} has no ground-truth flow "
                                     "(evaluation needs a dataset with ground truth)")
        images = sample["images"]
        flow = estimator.predict_batch(images[0:1], images[1:2])
        flow = flow.detach().cpu()
        noc = None if "occ" not in sample else ~sample["occ"][None]
        metrics = agg.update(flow, sample["flow"][None], sample["valid"][None], noc)[0]
        name = sample.get("meta", {}).get("name", str(i))
        per_sample.append({"name": name, **metrics})
        if out_dir is not None:
            (target,) = out_dir.claim([f"{name}{flow_format}"])
            write_flow(target, flow[0].permute(1, 2, 0).numpy())
    return agg, per_sample


def summarize(agg: MetricAggregator, per_sample: list[dict]) -> dict:
    """The result dict of :func:`evaluate` from an aggregator and its per-sample rows."""
    return {"image": agg.compute("image"), "pixel": agg.compute("pixel"), "count": len(per_sample),
            "per_sample": per_sample}


def evaluate(estimator, dataset, max_samples: int | None = None, write_flow_dir: str | Path | None = None,
             progress: bool = True, flow_format: str = ".flo", overwrite: bool = False) -> dict:
    """Metrics of ``estimator`` on ``dataset`` (samples must have ``flow``).

    Args:
        estimator: an :class:`~nccflow.Estimator` (or anything with ``predict_batch``).
        dataset: a reader of :mod:`nccflow.data` yielding ground truth.
        max_samples: evaluate only the first N pairs.
        write_flow_dir: also save every prediction there (``<name>.flo`` or ``.png`` by ``flow_format``).

    Returns:
        ``{"image": {...}, "pixel": {...}, "count": n, "per_sample": [...]}``; where the dataset says which
        ground truth it used (KITTI), also ``"ground_truth"``; where the estimator ran at a fixed size,
        ``"resolution"`` ("HxW", else "native"); and the ``"checkpoint"`` (path, step) it came from.
    """
    count = len(dataset) if max_samples is None else min(max_samples, len(dataset))
    agg, per_sample = evaluate_shard(estimator, dataset, range(count), write_flow_dir, progress, flow_format, overwrite)
    result = summarize(agg, per_sample)
    size = getattr(estimator, "size", None)
    result["resolution"] = f"{size[0]}x{size[1]}" if size else "native"
    if getattr(dataset, "gt_folders", ""):
        result["ground_truth"] = dataset.gt_folders
    if getattr(estimator, "checkpoint", None):
        result["checkpoint"] = estimator.checkpoint
    return result


def format_table(results: dict[str, dict]) -> str:
    """Markdown table, one row per (dataset, aggregation), columns :data:`TABLE_KEYS` (px fractions in %)."""
    header = "| dataset | aggregation | pairs | " + " | ".join(TABLE_KEYS) + " |"
    lines = [header, "|" + "---|" * (len(TABLE_KEYS) + 3)]
    for name, res in results.items():
        for agg, label in (("image", "per-image mean"), ("pixel", "pixel-pooled")):
            cells = []
            for key in TABLE_KEYS:
                v = res[agg].get(key, math.nan)
                if key.startswith("px"):
                    v = 100 * v
                cells.append("-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}")
            lines.append(f"| {name} | {label} | {res['count']} | " + " | ".join(cells) + " |")
    lines.append("")
    for name, res in results.items():
        notes = [f"{k}: {res[k]}" for k in ("ground_truth", "resolution") if res.get(k)]
        if res.get("checkpoint"):
            notes.append(f"checkpoint: {res['checkpoint']['path']} (step {res['checkpoint']['step']})")
        if notes:
            lines.append(f"{name}: " + "; ".join(notes))
    lines.append("EPE in px; flall = % of pixels with EPE > 3 px and > 5 % of |gt|; px1/px3/px5 = % of pixels with "
                 "EPE below 1/3/5 px; s0-10 etc. = EPE over pixels of that ground-truth speed.")
    return "\n".join(lines)


def write_results(results: dict[str, dict], json_path: str | Path, csv_path: str | Path,
                  overwrite: bool = True) -> None:
    """Write results as JSON (everything, per-sample included) and CSV (one row per dataset x aggregation,
    with the resolution and the checkpoint that produced it)."""
    folder = OutputFolder(Path(json_path).parent, overwrite)
    json_path, csv_path = folder.claim([Path(json_path).name, Path(csv_path).name])
    Path(json_path).write_text(json.dumps(results, indent=2, default=float))
    with open(csv_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["dataset", "aggregation", "pairs", *TABLE_KEYS, "resolution", "checkpoint", "step"])
        for name, res in results.items():
            ckpt = res.get("checkpoint") or {}
            for agg in ("image", "pixel"):
                writer.writerow([name, agg, res["count"], *(res[agg].get(k, math.nan) for k in TABLE_KEYS),
                                 res.get("resolution", ""), ckpt.get("path", ""), ckpt.get("step", "")])


def write_sintel_submission(estimator, root: str | Path, out_dir: str | Path, progress: bool = True,
                            overwrite: bool = False) -> Path:
    """Predict every test pair of Sintel (clean and final) into the server's layout:
    ``out_dir/<pass>/<scene>/frame_NNNN.flo`` (existing files refused unless ``overwrite``)."""
    from .data import Sintel

    sets = [Sintel(root, "test", pass_name) for pass_name in ("clean", "final")]
    folder = OutputFolder(out_dir, overwrite)
    targets = iter(folder.claim(f"{item['name']}.flo" for ds in sets for item in ds.items))
    for ds in sets:
        for i in tqdm(range(len(ds)), desc=f"sintel {ds.items[0]['name'].split('/')[0]}", disable=not progress):
            sample = ds[i]
            flow = estimator.predict_batch(sample["images"][0:1], sample["images"][1:2])[0]
            write_flow(next(targets), flow.permute(1, 2, 0).cpu().numpy())
    return Path(out_dir)


def write_kitti_submission(estimator, root: str | Path, out_dir: str | Path, year: int = 2015,
                           progress: bool = True, overwrite: bool = False) -> Path:
    """Predict every KITTI test pair into ``out_dir/flow/NNNNNN_10.png`` (16-bit KITTI format), the layout
    the KITTI server expects zipped (existing files refused unless ``overwrite``)."""
    from .data import KITTI2012, KITTI2015

    ds = (KITTI2015 if year == 2015 else KITTI2012)(root, "testing")
    targets = OutputFolder(out_dir, overwrite).claim(f"flow/{item['name']}_10.png" for item in ds.items)
    for i in tqdm(range(len(ds)), desc=f"kitti {year}", disable=not progress):
        sample = ds[i]
        flow = estimator.predict_batch(sample["images"][0:1], sample["images"][1:2])[0]
        write_flow(targets[i], flow.permute(1, 2, 0).cpu().numpy(), np.ones(flow.shape[-2:], bool))
    return Path(out_dir)
