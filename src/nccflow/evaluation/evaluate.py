"""Evaluation on benchmarks with ground truth, on footage without it, result tables, and test-server
submission writers.

:func:`evaluate` runs an :class:`~nccflow.Estimator` over a dataset. With ground truth it aggregates the
metrics of :mod:`nccflow.core.metrics` both per image (KITTI's convention, and the paper's KITTI numbers) and
pixel-pooled (Sintel's server); every table says which is which. ``_noc`` / ``_occ`` figures appear where the
dataset has occlusion masks, Sintel speed bands always. Without ground truth (``video:`` and ``frames:``
specs, a user's own clips) it reports the label-free figures of :mod:`nccflow.evaluation.labelfree`, per-image means.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.io import write_flow
from ..core.metrics import MetricAggregator
from ..core.outputs import OutputFolder
from ..data.base import DatasetLayoutError
from ..models.base import FlowPrediction

__all__ = ["evaluate", "evaluate_shard", "evaluate_label_free", "inference_label", "geometric_mean_epe",
           "summarize", "format_table", "write_results", "write_sintel_submission",
           "write_kitti_submission",
           "zero_flow_estimator"]

TABLE_KEYS = ("epe", "epe_noc", "epe_occ", "epe_valid", "flall", "px1", "px3", "px5", "s0-10", "s10-40", "s40+")
LABEL_FREE_NOTE = ("label-free (no ground truth): census = census loss of eq. (1) and photo = mean |grey "
                   "difference| (0-255) between frame 1 and frame 2 warped back, over visible in-frame pixels; fb = "
                   "mean forward-backward inconsistency (px); occluded = fraction not visible or out of frame; "
                   "crossings / blocked = non-intersection / non-blocking violations per 1000 visible pixels.")


class _ZeroFlow:
    """Stand-in estimator predicting zero flow: the floor every method must beat."""

    def predict_batch(self, image1, image2, occlusion=False) -> FlowPrediction:
        import torch

        b, (h, w) = image1.shape[0], image1.shape[-2:]
        return FlowPrediction(torch.zeros(b, 2, h, w), torch.ones(b, 1, h, w) if occlusion else None)


def zero_flow_estimator():
    """An estimator-like object that always predicts zero flow (a baseline for reports)."""
    return _ZeroFlow()


def evaluate_shard(estimator, dataset, indices, write_flow_dir: str | Path | None = None, progress: bool = True,
                   flow_format: str = ".flo", overwrite: bool = False) -> tuple[MetricAggregator, list[dict]]:
    """Metrics of ``estimator`` on the samples ``indices`` of ``dataset``: the aggregator and per-sample rows
    (one process's share of a validation; :func:`evaluate` for a whole set). Predictions written to
    ``write_flow_dir`` follow the output policy of :mod:`nccflow.core.outputs`."""
    agg = MetricAggregator()
    per_sample = []
    with _flow_folder(write_flow_dir, overwrite) as out_dir:
        for i in tqdm(list(indices), desc="eval", disable=not progress):
            sample = dataset[i]
            if "flow" not in sample:
                raise DatasetLayoutError(f"evaluate: sample {i} of {type(dataset).__name__} has no ground-truth flow "
                                         "(evaluation needs a dataset with ground truth)")
            images = sample["images"]
            flow = estimator.predict_batch(images[0:1], images[1:2]).flow
            flow = flow.detach().cpu()
            noc = None if "occ" not in sample else ~sample["occ"][None]
            invalid = sample["invalid"][None] if "invalid" in sample else None  # Sintel: epe_valid beside epe
            metrics = agg.update(flow, sample["flow"][None], sample["valid"][None], noc, invalid)[0]
            name = sample.get("meta", {}).get("name", str(i))
            per_sample.append({"name": name, **metrics})
            if out_dir is not None:
                (target,) = out_dir.claim([f"{name}{flow_format}"])
                write_flow(target, flow[0].permute(1, 2, 0).numpy(), folder=out_dir)
    return agg, per_sample


def _flow_folder(write_flow_dir, overwrite: bool):
    """The ``--write-flow`` folder of one dataset, owned while it is written (or nothing to write)."""
    return OutputFolder(write_flow_dir, overwrite, command="eval") if write_flow_dir else contextlib.nullcontext()


def evaluate_label_free(estimator, dataset, indices, write_flow_dir: str | Path | None = None,
                        progress: bool = True, flow_format: str = ".flo", overwrite: bool = False) -> dict:
    """Label-free figures (:func:`nccflow.evaluation.labelfree.label_free_metrics`) of ``estimator`` on the samples
    ``indices`` of a dataset without ground truth: ``{"label_free": {key: per-image mean}, "count",
    "per_sample"}``. Each pair is run both ways in one batch; forward flows may be written as in
    :func:`evaluate_shard`."""
    import torch

    from .labelfree import LABEL_FREE_KEYS, label_free_metrics

    per_sample = []
    with _flow_folder(write_flow_dir, overwrite) as out_dir:
        for i in tqdm(list(indices), desc="eval (label-free)", disable=not progress):
            sample = dataset[i]
            x1, x2 = sample["images"][0:1], sample["images"][1:2]
            flows = estimator.predict_batch(torch.cat([x1, x2]), torch.cat([x2, x1])).flow.detach().cpu()
            row = label_free_metrics(x1, x2, flows[0:1], flows[1:2])[0]
            name = sample.get("meta", {}).get("name", str(i))
            per_sample.append({"name": name, **row})
            if out_dir is not None:
                (target,) = out_dir.claim([f"{name}{flow_format}"])
                write_flow(target, flows[0].permute(1, 2, 0).numpy(), folder=out_dir)
    means = {k: float(np.mean([r[k] for r in per_sample])) if per_sample else math.nan for k in LABEL_FREE_KEYS}
    return {"label_free": means, "count": len(per_sample), "per_sample": per_sample}


def _has_ground_truth(dataset) -> bool:
    return len(dataset) > 0 and "flow" in dataset[0]


# Floor of a pair's EPE inside the geometric mean (px): a pair solved exactly must not send the mean to zero.
GEOMEAN_FLOOR = 1e-3


def geometric_mean_epe(per_sample: list[dict]) -> float:
    """Per-pair geometric mean of the EPE, exp(mean_i log max(EPE_i, 1e-3)) (px): the figure in which every pair
    weighs the same in ratio, so one pair with a large error does not decide a comparison as it does a mean.

    Args:
        per_sample: rows of :func:`evaluate_shard`, each with ``"epe"`` (px). Rows without a finite EPE are skipped.

    Returns:
        The geometric mean in px, NaN when no row has one.
    """
    epes = [r["epe"] for r in per_sample if "epe" in r and math.isfinite(r["epe"])]
    if not epes:
        return math.nan
    return float(math.exp(np.mean([math.log(max(e, GEOMEAN_FLOOR)) for e in epes])))


def summarize(agg: MetricAggregator, per_sample: list[dict]) -> dict:
    """The result dict of :func:`evaluate` from an aggregator and its per-sample rows; the per-image figures gain
    ``epe_geomean`` (:func:`geometric_mean_epe`)."""
    image = agg.compute("image")
    if image:
        image["epe_geomean"] = geometric_mean_epe(per_sample)
    return {"image": image, "pixel": agg.compute("pixel"), "count": len(per_sample), "per_sample": per_sample}


def inference_label(settings: dict) -> str:
    """Which inference made a result, in one line: whether the network ran alone (one pass from zero flow, nothing
    added) or inside a pipeline (which stages), at which size and in which precision.

    Args:
        settings: an estimator's :attr:`~nccflow.Estimator.settings` (``size``, ``max_side``, ``precision``,
            ``coarse_to_fine``, ``starts``, ``classical``, ``fuse``, ``refine``; missing keys read as off).

    Returns:
        e.g. ``"network alone, one pass at 448x1024, float32"`` or ``"pipeline: passes at 192 px then at a longer
        side of at most 384 px, starts zero+global, + dis+homography chosen per pixel, variational refinement;
        float32"``. Sizes are of the network's input (H x W in px) before padding to its multiple.
    """
    size = settings.get("size")
    max_side = settings.get("max_side")
    final = (f"{int(size[0])}x{int(size[1])}" if size else
             f"a longer side of at most {max_side} px" if max_side else "the pair's own size")
    coarse = list(settings.get("coarse_to_fine") or [])
    starts = settings.get("starts") or ["zero"]
    starts = [starts] if isinstance(starts, str) else list(starts)
    classical = settings.get("classical") or []
    classical = [classical] if isinstance(classical, str) else list(classical)
    stages = []
    if starts != ["zero"]:
        stages.append(f"starts {'+'.join(starts)}")
    if classical:
        stages.append(f"+ {'+'.join(classical)} chosen per pixel")
    if settings.get("fuse") and (coarse or starts != ["zero"]):
        stages.append("fused with a single pass")
    if settings.get("refine"):
        stages.append("variational refinement")
    precision = settings.get("precision") or "float32"
    if not coarse and not stages:
        return f"network alone, one pass at {final}, {precision}"
    passes = f"passes at {', '.join(f'{s} px' for s in coarse)} then at {final}" if coarse else f"one pass at {final}"
    return f"pipeline: {', '.join([passes, *stages])}; {precision}"


def evaluate(estimator, dataset, max_samples: int | None = None, write_flow_dir: str | Path | None = None,
             progress: bool = True, flow_format: str = ".flo", overwrite: bool = False) -> dict:
    """Metrics of ``estimator`` on ``dataset``: against the ground truth where its samples have ``flow``, the
    label-free figures of :mod:`nccflow.evaluation.labelfree` where they have none (footage).

    Args:
        estimator: an :class:`~nccflow.Estimator` (or anything with ``predict_batch``).
        dataset: a reader of :mod:`nccflow.data`.
        max_samples: evaluate only the first N pairs.
        write_flow_dir: also save every prediction there (``<name>.flo`` or ``.png`` by ``flow_format``).

    Returns:
        ``{"image": {...}, "pixel": {...}, "count": n, "per_sample": [...]}`` with ground truth, ``{"label_free":
        {...}, "count": n, "per_sample": [...]}`` without; where the dataset says which
        ground truth it used (KITTI), also ``"ground_truth"``; where the estimator ran at a fixed size,
        ``"resolution"`` ("HxW", else "native"); the network's ``"precision"``; ``"inference"``, the line of
        :func:`inference_label` (network alone or which pipeline, size, precision) for an estimator with
        ``settings``; and the ``"checkpoint"`` (path, step) it came from. ``px1``/``px3``/``px5`` and ``flall``
        are percentages (:mod:`nccflow.core.metrics`).
    """
    count = len(dataset) if max_samples is None else min(max_samples, len(dataset))
    if _has_ground_truth(dataset):
        agg, per_sample = evaluate_shard(estimator, dataset, range(count), write_flow_dir, progress, flow_format,
                                         overwrite)
        result = summarize(agg, per_sample)
    else:
        result = evaluate_label_free(estimator, dataset, range(count), write_flow_dir, progress, flow_format, overwrite)
    size = getattr(estimator, "size", None)
    max_side = getattr(estimator, "max_side", None)
    result["resolution"] = (f"{size[0]}x{size[1]}" if size else
                            f"native, longer side at most {max_side} px" if max_side else "native")
    result["precision"] = getattr(estimator, "precision", "float32")
    if getattr(dataset, "gt_folders", ""):
        result["ground_truth"] = dataset.gt_folders
    if getattr(estimator, "checkpoint", None):
        result["checkpoint"] = estimator.checkpoint
    if isinstance(getattr(estimator, "settings", None), dict):
        result["settings"] = estimator.settings  # how the numbers were made: passes, starts, fusion
        result["inference"] = inference_label(estimator.settings)
    return result


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f}"


def _ground_truth_rows(results: dict[str, dict]) -> list[str]:
    lines = ["| dataset | aggregation | pairs | " + " | ".join(TABLE_KEYS) + " |", "|" + "---|" * (len(TABLE_KEYS) + 3)]
    for name, res in results.items():
        for agg, label in (("image", "per-image mean"), ("pixel", "pixel-pooled")):
            cells = [_cell(res[agg].get(key, math.nan)) for key in TABLE_KEYS]
            lines.append(f"| {name} | {label} | {res['count']} | " + " | ".join(cells) + " |")
    return lines


def _label_free_rows(results: dict[str, dict]) -> list[str]:
    from .labelfree import LABEL_FREE_KEYS

    lines = ["| dataset | pairs | " + " | ".join(LABEL_FREE_KEYS) + " |", "|" + "---|" * (len(LABEL_FREE_KEYS) + 2)]
    for name, res in results.items():
        lines.append(f"| {name} | {res['count']} | " + " | ".join(_cell(res["label_free"][k]) for k in LABEL_FREE_KEYS)
                     + " |")
    return lines


def format_table(results: dict[str, dict]) -> str:
    """Markdown tables: with ground truth one row per (dataset, aggregation), columns :data:`TABLE_KEYS` (flall and
    px1/px3/px5 in %, as stored); without, one row per dataset of label-free figures; then, per dataset, the
    notes that say which inference made its row (network alone or pipeline, size, precision), and legends."""
    truth = {name: res for name, res in results.items() if "label_free" not in res}
    free = {name: res for name, res in results.items() if "label_free" in res}
    lines = _ground_truth_rows(truth) if truth else []
    if free:
        lines += ([""] if lines else []) + _label_free_rows(free)
    lines.append("")
    for name, res in results.items():
        notes = [f"{k}: {res[k]}" for k in ("inference", "ground_truth", "resolution", "precision") if res.get(k)]
        if res.get("checkpoint"):
            notes.append(f"checkpoint: {res['checkpoint']['path']} (step {res['checkpoint']['step']})")
        if notes:
            lines.append(f"{name}: " + "; ".join(notes))
    if truth:
        lines.append("EPE in px; flall = % of pixels with EPE > 3 px and > 5 % of |gt|; px1/px3/px5 = % of pixels "
                     "with EPE below 1/3/5 px; s0-10 etc. = EPE over pixels of that ground-truth speed; "
                     "epe_valid (Sintel) = EPE without the pixels of its invalid/ masks (epe is over all pixels, the "
                     "official figure).")
    if free:
        lines.append(LABEL_FREE_NOTE)
    return "\n".join(lines)


def write_results(results: dict[str, dict], json_path: str | Path, csv_path: str | Path,
                  overwrite: bool = True) -> None:
    """Write results as JSON (everything, per-sample included) and CSV (one row per dataset x aggregation,
    with the resolution, the precision, the inference label, the checkpoint and the inference settings that
    produced it; label-free results get the aggregation ``label-free`` and their own columns), each atomically.
    EPE figures are in px; ``flall`` and ``px1``/``px3``/``px5`` in percent."""
    with OutputFolder(Path(json_path).parent, overwrite, command="eval") as folder:
        json_path, csv_path = folder.claim([Path(json_path).name, Path(csv_path).name])
        folder.write_bytes(json_path, json.dumps(results, indent=2, default=float))
        with folder.atomic(csv_path, "w") as f:
            _write_csv(f, results)


def _write_csv(f, results: dict[str, dict]) -> None:
    from .labelfree import LABEL_FREE_KEYS

    writer = csv.writer(f)
    writer.writerow(["dataset", "aggregation", "pairs", *TABLE_KEYS, *LABEL_FREE_KEYS, "resolution", "precision",
                     "inference", "checkpoint", "step", "settings"])
    for name, res in results.items():
        ckpt = res.get("checkpoint") or {}
        # the estimator's inference settings (passes, starts, fusion, refinement) as compact JSON, as results.json
        settings = json.dumps(res["settings"], sort_keys=True, separators=(",", ":")) if res.get("settings") else ""
        tail = [res.get("resolution", ""), res.get("precision", ""), res.get("inference", ""), ckpt.get("path", ""),
                ckpt.get("step", ""), settings]
        if "label_free" in res:
            writer.writerow([name, "label-free", res["count"], *([""] * len(TABLE_KEYS)),
                             *(res["label_free"][k] for k in LABEL_FREE_KEYS), *tail])
            continue
        for agg in ("image", "pixel"):
            writer.writerow([name, agg, res["count"], *(res[agg].get(k, math.nan) for k in TABLE_KEYS),
                             *([""] * len(LABEL_FREE_KEYS)), *tail])


def write_sintel_submission(estimator, root: str | Path, out_dir: str | Path, progress: bool = True,
                            overwrite: bool = False) -> Path:
    """Predict every test pair of Sintel (clean and final) into the server's layout:
    ``out_dir/<pass>/<scene>/frame_NNNN.flo`` (existing files refused unless ``overwrite``)."""
    from ..data import Sintel

    sets = [Sintel(root, "test", pass_name) for pass_name in ("clean", "final")]
    with OutputFolder(out_dir, overwrite, command="submit") as folder:
        targets = iter(folder.claim(f"{item['name']}.flo" for ds in sets for item in ds.items))
        for ds in sets:
            for i in tqdm(range(len(ds)), desc=f"sintel {ds.items[0]['name'].split('/')[0]}", disable=not progress):
                sample = ds[i]
                flow = estimator.predict_batch(sample["images"][0:1], sample["images"][1:2]).flow[0]
                write_flow(next(targets), flow.permute(1, 2, 0).cpu().numpy(), folder=folder)
    return Path(out_dir)


def write_kitti_submission(estimator, root: str | Path, out_dir: str | Path, year: int = 2015,
                           progress: bool = True, overwrite: bool = False) -> Path:
    """Predict every KITTI test pair into ``out_dir/flow/NNNNNN_10.png`` (16-bit KITTI format), the layout
    the KITTI server expects zipped (existing files refused unless ``overwrite``)."""
    from ..data import KITTI2012, KITTI2015

    ds = (KITTI2015 if year == 2015 else KITTI2012)(root, "testing")
    with OutputFolder(out_dir, overwrite, command="submit") as folder:
        targets = folder.claim(f"flow/{item['name']}_10.png" for item in ds.items)
        for i in tqdm(range(len(ds)), desc=f"kitti {year}", disable=not progress):
            sample = ds[i]
            flow = estimator.predict_batch(sample["images"][0:1], sample["images"][1:2]).flow[0]
            write_flow(targets[i], flow.permute(1, 2, 0).cpu().numpy(), np.ones(flow.shape[-2:], bool), folder=folder)
    return Path(out_dir)
