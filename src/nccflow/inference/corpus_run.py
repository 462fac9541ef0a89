"""The corpus command's job: :class:`~nccflow.inference.corpus.FlowStatistics` over every clip of a collection,
in this process or on Ray (:mod:`nccflow.inference.corpus_ray`), resumable, with the table written as it goes
(the folder layout and the columns are in :mod:`nccflow.inference.corpus`)."""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from ..core.outputs import LOCK, MANIFEST, OutputFolder
from .corpus import CorpusError, FlowStatistics, clear_item, corpus_items, item_folder, write_table

__all__ = ["CorpusSummary", "run_corpus"]

_TABLE_EVERY_S = 30.0  # the table is rewritten from the rows this often, and at the end
log = logging.getLogger("nccflow.inference.corpus")


@dataclass
class CorpusSummary:
    """What a run did: ``items`` in the corpus, ``skipped`` (finished earlier), ``done`` now (ok), ``errors``
    (rows with status error, earlier ones included), ``pairs`` computed now, wall ``seconds``, and the table's
    paths."""

    items: int
    skipped: int
    done: int
    errors: int
    pairs: int
    seconds: float
    tables: list[Path]
    error_rows: list[dict]


_OURS = {LOCK, MANIFEST, ".nccflow-corpus.lock"}  # the last: the corpus lock of nccflow 0.7 and before


def _prepare(out: OutputFolder, settings: dict, overwrite: bool) -> None:
    """Refuse a folder that holds another run (other settings) or other files, unless ``overwrite``; write
    ``corpus.json``. Nothing nccflow did not write is replaced or removed, with ``overwrite`` or without."""
    root = out.root
    meta = root / "corpus.json"
    earlier = None
    if meta.is_file() and not meta.is_symlink():
        try:
            earlier = json.loads(meta.read_text()).get("settings")
        except (OSError, ValueError, AttributeError):
            earlier = None
    if earlier is not None or meta.exists():
        if earlier != settings and not overwrite:
            changed = sorted(k for k in set(settings) | set(earlier or {}) if (earlier or {}).get(k) != settings.get(k))
            raise CorpusError(f"{root}: holds a corpus run with other settings ({', '.join(changed) or 'unreadable'}); "
                              "pass --overwrite to redo it with these (only files nccflow wrote are replaced), or "
                              "use another --out")
    elif any(p.name not in _OURS for p in root.iterdir()) and not overwrite:
        raise CorpusError(f"{root}: not empty and not a corpus run's folder (no corpus.json); use an empty or new "
                          "--out, or pass --overwrite to write into it (files nccflow did not write are kept)")
    items = root / "items"
    if items.is_symlink() or (items.exists() and not items.is_dir()):
        raise CorpusError(f"{items}: is a link or a file; nccflow writes the items only into a folder of its own")
    if earlier is not None and not (root / MANIFEST).is_file():  # a corpus run of nccflow 0.7 or before
        adopted = [name for name in ("corpus.json", "results.csv", "results.parquet")
                   if (root / name).is_file() and not (root / name).is_symlink()]
        for name in adopted:
            out.record(name)
        log.info("%s: a corpus run from before manifests; its %s recorded as nccflow's", root, ", ".join(adopted))
    for name in ("corpus.json", "results.csv", "results.parquet"):
        if os.path.lexists(root / name) and not out.owns(name):
            raise CorpusError(f"{root / name}: exists, and nccflow did not write it (or it changed since); the corpus "
                              "never replaces such a file: move it away, or use another --out")
    out.write_bytes("corpus.json", json.dumps({"settings": settings}, indent=1))


def run_corpus(spec, out_dir: str | os.PathLike, *, checkpoint: str | os.PathLike = "footage-cpu",
               formats: Iterable[str] = (), occlusion: bool = False, label_free: bool = True, stride: int = 1,
               max_frames: int | None = None, batch_size: int = 4, device=None, precision: str = "float32",
               inference: dict | None = None, verify: bool = False,
               retry_errors: bool = True, overwrite: bool = False, progress: bool = True,
               ray: str | bool | None = None, actors: int | None = None, estimator=None,
               fn: type[FlowStatistics] | None = None) -> CorpusSummary:
    """Run :class:`FlowStatistics` over a corpus and write its table; see the module docstring.

    Args:
        spec: what :func:`corpus_items` takes, or a list of :class:`CorpusItem`.
        out_dir: the output folder (one corpus run; resumed when it holds this run's settings).
        ray: None / False for this process; True for Ray (``ray.init()``: the cluster of ``RAY_ADDRESS``, or a
            local one); a string for that cluster's address (:func:`nccflow.inference.corpus_ray.run_on_ray`).
        actors: Ray actors (default: one per GPU, else one per CPU of the cluster).
        estimator: an already loaded estimator for the one-process run (instead of loading ``checkpoint``).
        fn: the callable class that computes the rows (default :class:`FlowStatistics`; a subclass must keep its
            columns).
        overwrite: redo a folder that holds a run with other settings, or write into a folder that holds other
            files; with it, what nccflow wrote in the item folders of clips no longer in the corpus is removed.
            Files nccflow did not write (or that changed since) are never replaced or removed, with it or without.
        retry_errors: redo the clips an earlier run recorded as errors (default); False keeps their rows unless
            their source changed.
        other arguments: those of :class:`FlowStatistics`.

    Returns:
        A :class:`CorpusSummary`.
    """
    from tqdm import tqdm

    started = time.perf_counter()
    items = list(spec) if isinstance(spec, (list, tuple)) else corpus_items(spec)
    out = Path(out_dir)
    options = dict(formats=list(formats), occlusion=occlusion, label_free=label_free, stride=stride,
                   max_frames=max_frames, batch_size=batch_size, precision=precision,
                   inference=dict(inference or {}), verify=verify, retry_errors=retry_errors)
    # The lock and manifest every command uses: corpus and infer into one --out cannot both run.
    with OutputFolder(out, overwrite=False, command="corpus") as folder:
        # On Ray the actors load their own copies on their devices; this one only checks the markers.
        fn = fn or FlowStatistics
        local = fn(out, checkpoint, device=device if not ray else "cpu", estimator=estimator if not ray else None,
                   **options)
        _prepare(folder, local.settings, overwrite)
        if overwrite and (out / "items").is_dir():
            wanted = {i.id for i in items}
            for p in sorted((out / "items").iterdir()):
                if p.name not in wanted and p.is_dir() and not p.is_symlink():
                    _remove_item(p)
        rows: dict[str, dict] = {}
        for item in items:
            row = local.finished(item)
            if row is not None:
                rows[item.id] = row
        todo = [i for i in items if i.id not in rows]
        skipped = len(rows)
        bar = tqdm(total=len(items), initial=skipped, unit="clip", desc="corpus", disable=not progress,
                   dynamic_ncols=True)
        pairs, errors_now, last_table = 0, 0, time.monotonic()
        if ray:
            from .corpus_ray import run_on_ray

            # "auto" precision is resolved here, once, so that every actor computes alike (and marks alike)
            options["precision"] = local.estimator.precision
            source = run_on_ray(todo, out, dict(checkpoint=str(checkpoint), device=device, **options),
                                address=None if ray is True else str(ray), actors=actors, fn=fn,
                                lost=local.record_error)
        else:
            source = (local.process(item) for item in todo)
        for row in source:
            rows[row["id"]] = row
            pairs += int(row["pairs"])
            errors_now += row["status"] != "ok"
            bar.set_postfix(pairs=pairs, errors=errors_now, refresh=False)
            bar.update(1)
            if time.monotonic() - last_table > _TABLE_EVERY_S:
                write_table([rows[i.id] for i in items if i.id in rows], out, folder)
                last_table = time.monotonic()
        bar.close()
        table = [rows[i.id] for i in items if i.id in rows]
        tables = write_table(table, out, folder)
    errors = [r for r in table if r["status"] != "ok"]
    return CorpusSummary(items=len(items), skipped=skipped, done=len(todo) - errors_now, errors=len(errors),
                         pairs=pairs, seconds=time.perf_counter() - started, tables=tables, error_rows=errors)


def _remove_item(path: Path) -> None:
    """What nccflow wrote in the folder of a clip no longer in the corpus (by its manifest, unchanged since); the
    folder goes too when nothing else is left in it."""
    folder = item_folder(path)
    with folder:
        clear_item(folder)
    (path / MANIFEST).unlink(missing_ok=True)  # what it listed is gone (a changed file is kept as NAME.changed-N)
    left = sorted(p.name for p in path.iterdir())
    if left:
        log.warning("%s: not in the corpus; kept %d file(s) nccflow did not write (or that changed since), e.g. %s",
                    path, len(left), left[0])
        return
    path.rmdir()
