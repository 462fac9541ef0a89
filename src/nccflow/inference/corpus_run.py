"""The corpus command's job: :class:`~nccflow.inference.corpus.FlowStatistics` over every clip of a collection,
in this process or on Ray (:mod:`nccflow.inference.corpus_ray`), resumable, with the table written as it goes
(the folder layout and the columns are in :mod:`nccflow.inference.corpus`)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from ..core.outputs import TEMP_SUFFIX, write_atomic
from .corpus import (
    LOCK,
    CorpusError,
    FlowStatistics,
    corpus_items,
    write_table,
)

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


class _Lock:
    """``OUT/.nccflow-corpus.lock``: one corpus run per output folder (a dead owner's lock is taken over)."""

    def __init__(self, out: Path) -> None:
        self.path, self.held = out / LOCK, False

    def __enter__(self):
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0), 0o644)
            except FileExistsError:
                try:
                    owner = json.loads(self.path.read_text())
                except (OSError, ValueError):
                    owner = {}
                if owner.get("host") == me["host"] and isinstance(owner.get("pid"), int) and not _alive(owner["pid"]):
                    log.warning("%s: removed the lock of pid %s, which no longer runs", self.path, owner["pid"])
                    self.path.unlink(missing_ok=True)
                    continue
                raise CorpusError(f"{self.path.parent}: in use by another corpus run (pid {owner.get('pid', '?')} on "
                                  f"{owner.get('host', '?')}, since {owner.get('started', '?')}); wait for it or use "
                                  "another --out") from None
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            self.held = True
            return self
        raise CorpusError(f"{self.path}: could not take the lock")

    def __exit__(self, *exc) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prepare(out: Path, settings: dict, overwrite: bool) -> None:
    """Refuse a folder that holds another run (other settings) or other files, unless ``overwrite``; write
    ``corpus.json``; remove temporary files of killed writes."""
    meta = out / "corpus.json"
    if meta.is_file():
        try:
            earlier = json.loads(meta.read_text()).get("settings")
        except (OSError, ValueError, AttributeError):
            earlier = None
        if earlier != settings and not overwrite:
            changed = sorted(k for k in set(settings) | set(earlier or {}) if (earlier or {}).get(k) != settings.get(k))
            raise CorpusError(f"{out}: holds a corpus run with other settings ({', '.join(changed) or 'unreadable'}); "
                              "pass --overwrite to redo it with these, or use another --out")
    elif any(p.name != LOCK for p in out.iterdir()) and not overwrite:
        raise CorpusError(f"{out}: not empty and not a corpus run's folder (no corpus.json); use an empty or new "
                          "--out, or pass --overwrite to write into it")
    items = out / "items"
    if items.is_symlink() or (items.exists() and not items.is_dir()):
        raise CorpusError(f"{items}: is a link or a file; nccflow writes the items only into a folder of its own")
    write_atomic(meta, json.dumps({"settings": settings}, indent=1), root=out)
    if items.is_dir():
        for p in items.glob(f"*/.*{TEMP_SUFFIX}"):
            p.unlink(missing_ok=True)


def run_corpus(spec, out_dir: str | os.PathLike, *, checkpoint: str | os.PathLike = "footage-cpu",
               formats: Iterable[str] = (), occlusion: bool = False, label_free: bool = True, stride: int = 1,
               max_frames: int | None = None, batch_size: int = 4, device=None, precision: str = "float32",
               inference: dict | None = None, verify: bool = False,
               retry_errors: bool = False, overwrite: bool = False, progress: bool = True,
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
        overwrite: redo a folder that holds a run with other settings; with it, item folders of clips no longer in
            the corpus are removed.
        other arguments: those of :class:`FlowStatistics`.

    Returns:
        A :class:`CorpusSummary`.
    """
    from tqdm import tqdm

    started = time.perf_counter()
    items = list(spec) if isinstance(spec, (list, tuple)) else corpus_items(spec)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    options = dict(formats=list(formats), occlusion=occlusion, label_free=label_free, stride=stride,
                   max_frames=max_frames, batch_size=batch_size, precision=precision,
                   inference=dict(inference or {}), verify=verify, retry_errors=retry_errors)
    with _Lock(out):
        # On Ray the actors load their own copies on their devices; this one only checks the markers.
        fn = fn or FlowStatistics
        local = fn(out, checkpoint, device=device if not ray else "cpu", estimator=estimator if not ray else None,
                   **options)
        _prepare(out, local.settings, overwrite)
        if overwrite and (out / "items").is_dir():
            wanted = {i.id for i in items}
            for p in (out / "items").iterdir():
                if p.name not in wanted and p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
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
                write_table([rows[i.id] for i in items if i.id in rows], out)
                last_table = time.monotonic()
        bar.close()
        table = [rows[i.id] for i in items if i.id in rows]
        tables = write_table(table, out)
    errors = [r for r in table if r["status"] != "ok"]
    return CorpusSummary(items=len(items), skipped=skipped, done=len(todo) - errors_now, errors=len(errors),
                         pairs=pairs, seconds=time.perf_counter() - started, tables=tables, error_rows=errors)
