"""Flow and motion statistics over a corpus of videos: one model load, one results table, resumable.

A corpus is a glob, a folder of videos (and of frame folders), or a manifest (one path per line, or a CSV
with a ``path`` column and optionally an ``id`` column); :func:`corpus_items` lists it. For every clip,
:class:`FlowStatistics` decodes the frames as a stream, predicts the flow of each consecutive pair (and the
backward flow when the label-free figures or occlusion masks are asked for), and returns one row: frames, pairs,
size, mean and 95th-percentile motion magnitude, the label-free figures of :mod:`nccflow.evaluation.labelfree` (per-pair
means), time and status. :func:`nccflow.inference.corpus_run.run_corpus` runs it over the corpus, in this process or
on Ray
(:mod:`nccflow.inference.corpus_ray`), and writes ``results.csv`` (and ``results.parquet`` when pyarrow is installed).

The output folder::

    OUT/.nccflow.lock               the lock every nccflow command takes (one command per folder at a time)
    OUT/.nccflow-outputs.jsonl      the folder's manifest: corpus.json and the tables, with size and sha256
    OUT/corpus.json                 the run's settings (model, its sha256, precision, formats, stride, ...)
    OUT/results.csv, results.parquet one row per clip, in corpus order
    OUT/items/<id>/000000.flo ...   per-pair outputs (``--format``; none by default)
    OUT/items/<id>/done.json        the item's marker, written last
    OUT/items/<id>/.nccflow-outputs.jsonl  the item's manifest (what nccflow wrote there, size and sha256)

The corpus follows the policy of :mod:`nccflow.core.outputs` (:class:`~nccflow.core.outputs.OutputFolder`): the run
holds ``OUT``'s lock, and every file is written atomically (temporary name, fsync, rename) and recorded with its
size and sha256, in ``OUT``'s manifest or, for a clip's outputs, in its item folder's own manifest (one writer per
item, also on Ray). Resuming and faults: an item's marker (its row, its source's size and modification time, the
settings' digest, and each output's size and sha256) is written after its outputs. A rerun skips an item only when
its marker is readable, was made with the same settings from the same source, and every file it lists is there
with its size (and, with ``verify``, its sha256); anything else is redone: the files nccflow wrote in the item's
folder (by its manifest, unchanged since) are removed first, the marker first; one it wrote that changed since (a
truncated output) is kept as ``NAME.changed-N``; anything else there (a user's notes) stays as it is. A kill at
any moment therefore costs at most the item in flight. A clip that cannot be read is a row with ``status``
``error`` and the error; a rerun retries it (``retry_errors=False`` keeps it unless its source changed). The
table is rebuilt from the rows (every 30 s and at the end), so it never disagrees with the markers for long.

Motion magnitude is |flow| in pixels per frame pair at the frames' own size; the 95th percentile is read from a
histogram of 1/64 px bins (exact to 1/64 px; magnitudes beyond 2048 px fall in the last bin), so memory does not
grow with a clip's length.
"""

from __future__ import annotations

import csv
import glob
import hashlib
import io
import json
import logging
import math
import os
import re
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.io import FLOW_FORMATS, FLOW_SUFFIXES
from ..core.outputs import MANIFEST, DiskFullError, OutputFolder
from ..data.base import natural_key
from ..data.spec import DatasetSpecError

__all__ = ["CorpusError", "CorpusItem", "FlowStatistics", "corpus_items",
           "read_table", "write_table", "source_signature", "COLUMNS", "VIDEO_SUFFIXES"]

log = logging.getLogger("nccflow.inference.corpus")

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".avi", ".webm", ".mpg", ".mpeg", ".ts", ".wmv", ".flv", ".gif")
MANIFEST_SUFFIXES = (".txt", ".csv", ".lst", ".list")
MARKER = "done.json"
_MARKER_FORMAT = "nccflow-corpus-item/1"
_BINS_PER_PX, _MAX_PX = 64, 2048

# The table's columns and their types (str, int, float); missing numbers are NaN (empty in the CSV).
COLUMNS = {"id": str, "path": str, "status": str, "error": str, "frames": int, "pairs": int, "height": int,
           "width": int, "motion_mean": float, "motion_p95": float, "census": float, "photo": float, "fb": float,
           "occluded": float, "crossings": float, "blocked": float, "seconds": float, "outputs": int}
_LABEL_FREE = ("census", "photo", "fb", "occluded", "crossings", "blocked")


class CorpusError(DatasetSpecError):
    """A corpus that cannot be listed (no such folder, manifest or glob match; an empty or malformed manifest) or
    an output folder that holds something else; the message names the path or line."""


@dataclass(frozen=True)
class CorpusItem:
    """One clip of a corpus: ``id`` names its output folder (unique in the corpus), ``path`` is a video file or a
    folder of frames (absolute)."""

    id: str
    path: str


# ------------------------------------------------------------------------------------------ listing
def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")


def _folder_entries(folder: Path) -> list[Path]:
    """The videos (by suffix) and the frame folders (folders holding images) directly in ``folder``."""
    from ..data.footage import IMAGE_SUFFIXES

    found = []
    for p in sorted(folder.iterdir(), key=natural_key):
        if p.name.startswith("."):
            continue
        if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES:
            found.append(p)
        elif p.is_dir() and any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir()):
            found.append(p)
    return found


def _manifest_entries(manifest: Path) -> list[tuple[Path, str | None]]:
    """(path, id or None) per entry; relative paths are relative to the manifest's folder."""
    try:
        text = manifest.read_text()
    except UnicodeDecodeError:
        raise CorpusError(f"{manifest}: not a text manifest (one path per line, or CSV with a 'path' column)") from None
    lines = [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1)]
    lines = [(n, line) for n, line in lines if line and not line.startswith("#")]
    entries: list[tuple[Path, str | None]] = []
    if manifest.suffix.lower() == ".csv":
        rows = list(csv.reader(line for _, line in lines))
        header = [h.strip().lower() for h in rows[0]] if rows else []
        if "path" not in header:
            raise CorpusError(f"{manifest}: a CSV manifest needs a header row with a 'path' column (and optionally "
                              f"'id'), got {rows[0] if rows else 'nothing'}")
        col, id_col = header.index("path"), header.index("id") if "id" in header else None
        for (n, _), row in zip(lines[1:], rows[1:]):
            if len(row) <= col or not row[col].strip():
                raise CorpusError(f"{manifest}, line {n}: no path in column 'path'")
            ident = row[id_col].strip() if id_col is not None and len(row) > id_col and row[id_col].strip() else None
            entries.append((Path(row[col].strip()), ident))
    else:
        entries = [(Path(line), None) for _, line in lines]
    return [(p if p.is_absolute() else manifest.parent / p, ident) for p, ident in entries]


def _safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "clip"


def corpus_items(spec: str | os.PathLike) -> list[CorpusItem]:
    """List a corpus, in a stable order.

    Args:
        spec: a folder (its videos, by suffix among :data:`VIDEO_SUFFIXES`, and its sub-folders holding images,
            each a clip; sorted naturally), a manifest file (``.txt`` / ``.lst``: one path per line, ``#``
            comments; ``.csv``: a header with ``path`` and optionally ``id``; relative paths are relative to the
            manifest), a glob (``clips/**/*.mp4``; every match is a clip) or one video file.

    Returns:
        The items, duplicates (the same resolved path) listed once. Ids are the file stems or folder names
        (characters other than letters, digits, ``.``, ``_``, ``-`` replaced), made unique by a hash of the path
        where names repeat (``a.mp4`` and ``a.mov``); a manifest's ``id`` column wins.

    Raises:
        CorpusError: nothing matches, the manifest is malformed, or it lists nothing.
    """
    text = os.fspath(spec)
    path = Path(text)
    entries: list[tuple[Path, str | None]]
    if path.is_dir():
        entries = [(p, None) for p in _folder_entries(path)]
        what = f"{path}: no videos ({', '.join(VIDEO_SUFFIXES[:5])}, ...) or folders of frames in this folder"
    elif path.is_file() and path.suffix.lower() in MANIFEST_SUFFIXES:
        entries = _manifest_entries(path)
        what = f"{path}: the manifest lists no clips"
    elif path.is_file():
        entries, what = [(path, None)], ""
    elif _is_glob(text):
        entries = [(Path(p), None) for p in sorted(glob.glob(text, recursive=True), key=natural_key)]
        what = f"{text}: the pattern matches no file or folder"
    else:
        raise CorpusError(f"{text}: no such folder, manifest or video (and not a glob pattern)")
    if not entries:
        raise CorpusError(what)
    seen: dict[str, tuple[Path, str | None]] = {}
    for p, ident in entries:
        seen.setdefault(str(p.absolute().resolve()), (p, ident))
    names = {key: _safe_id(ident or (p.name if p.is_dir() else p.stem)) for key, (p, ident) in seen.items()}
    given = {key for key, (_, ident) in seen.items() if ident}
    counts: dict[str, int] = {}
    for name in names.values():
        counts[name] = counts.get(name, 0) + 1
    items = []
    for key, name in names.items():
        if counts[name] > 1:
            if key in given:
                raise CorpusError(f"{text}: the id {name!r} is given to {counts[name]} entries; ids must be unique")
            name = f"{name}-{hashlib.sha1(key.encode()).hexdigest()[:8]}"
        items.append(CorpusItem(name, key))
    return items


# ------------------------------------------------------------------------------------------ encoding
def _encode(kind: str, flow: np.ndarray, visible: np.ndarray | None) -> bytes:
    """One per-pair output as the bytes :mod:`nccflow.core.io` writes for it (the same file ``infer`` writes)."""
    from ..core.io import flow_bytes, image_bytes

    if kind in ("flo", "kitti"):
        return flow_bytes(flow, kind)
    if kind == "color":
        from ..core.viz import flow_to_rgb

        return image_bytes(flow_to_rgb(flow))
    return image_bytes((visible > 0.5).astype(np.uint8) * 255)


# ------------------------------------------------------------------------------------------ items
def source_signature(path: str | os.PathLike) -> dict | None:
    """What identifies a clip's content cheaply: a file's size and modification time (ns); for a folder of frames
    the number, total size and latest modification time of its images. None when the path does not exist."""
    from ..data.footage import IMAGE_SUFFIXES

    p = Path(path)
    try:
        if p.is_dir():
            stats = [q.stat() for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES]
            return {"images": len(stats), "size": sum(s.st_size for s in stats),
                    "mtime_ns": max((s.st_mtime_ns for s in stats), default=0)}
        s = p.stat()
        return {"size": s.st_size, "mtime_ns": s.st_mtime_ns}
    except FileNotFoundError:
        return None


def _empty_row(item: CorpusItem) -> dict:
    row = {k: (math.nan if t is float else 0 if t is int else "") for k, t in COLUMNS.items()}
    row.update(id=item.id, path=item.path)
    return row


def item_folder(folder: str | os.PathLike, item: CorpusItem | None = None) -> OutputFolder:
    """The :class:`~nccflow.core.outputs.OutputFolder` of a clip's folder ``OUT/items/<id>`` (its own manifest; no
    lock of its own: the corpus run holds ``OUT``'s). Nothing in it is replaced unless nccflow wrote it."""
    return OutputFolder(folder, overwrite=False, command="corpus", source=item.path if item else None, lock=False)


def _adopt_legacy(folder: OutputFolder) -> None:
    """An item folder of an nccflow before item manifests: its marker lists each output's size and sha256, so the
    outputs that still match it (and the marker itself) are recorded as nccflow's; nothing else is."""
    marker_path = folder.root / MARKER
    if (folder.root / MANIFEST).is_file() and folder.earlier or not marker_path.is_file() or marker_path.is_symlink():
        return
    try:
        marker = json.loads(marker_path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(marker, dict) or marker.get("format") != _MARKER_FORMAT:
        return
    for name, meta in (marker.get("files") or {}).items():
        p = folder.root / name
        if isinstance(meta, dict) and p.is_file() and not p.is_symlink() and "/" not in name and \
                p.stat().st_size == meta.get("size") and \
                hashlib.sha256(p.read_bytes()).hexdigest() == meta.get("sha256"):
            folder.record(name)
    folder.record(MARKER)


def clear_item(folder: OutputFolder) -> list[Path]:
    """Remove what nccflow wrote in a clip's folder (by its manifest, each file unchanged since; the marker first,
    so that no half-emptied folder is ever trusted). A file the manifest lists that changed since (a truncated
    output, a file edited in place) is not deleted but renamed ``NAME.changed-N`` beside it, so that the clip can be
    redone without losing it; a file the manifest does not list stays as it is. Returns the renamed files."""
    _adopt_legacy(folder)
    _, changed = folder.remove_owned(first=[MARKER])
    moved = []
    for p in changed:
        n = 1
        while os.path.lexists(p.with_name(f"{p.name}.changed-{n}")):
            n += 1
        aside = p.with_name(f"{p.name}.changed-{n}")
        os.rename(p, aside)
        moved.append(aside)
        log.warning("%s: changed since nccflow wrote it; kept as %s, the clip is redone", p, aside.name)
    return moved


def _pairs(path: Path, stride: int, max_frames: int | None) -> tuple[Iterator[dict], object]:
    """Pair samples ({"images": (2, 3, H, W) float in [0, 1]}) of a video (streamed) or a frame folder."""
    from ..data import FrameFolder, Video

    if not path.exists():
        raise FileNotFoundError(2, "no such video or folder of frames", str(path))
    if path.is_dir():
        ds = FrameFolder(path, stride)
        n = len(ds) if not max_frames else max(0, min(len(ds), max_frames - stride))
        if n < 1:
            from ..data import DatasetLayoutError

            raise DatasetLayoutError(f"{path}: --max-frames {max_frames} leaves no pair at stride {stride}")
        return (ds[i] for i in range(n)), ds
    ds = Video(path, stride, max_frames=max_frames)
    return ds.stream(), ds


class FlowStatistics:
    """Flow and motion statistics of clips, one row each: the callable class of the corpus run, in one process
    or as Ray Data's ``map_batches(FlowStatistics, fn_constructor_kwargs=..., batch_size=1, compute=...)``.

    Each instance loads the estimator once. Called on a batch ``{"id": (N,) str, "path": (N,) str}`` (what
    ``ray.data.from_items([{"id": ..., "path": ...}])`` gives), it processes each clip with :meth:`process` and
    returns the rows as columns: ``{column: (N,) array}`` for every column of :data:`COLUMNS`. Outputs go under
    ``out_dir/items/<id>/`` (a shared filesystem on a cluster); a clip whose marker says it is finished (see
    :meth:`finished`) is not recomputed, so a user's own pipeline resumes as the command does.

    Args:
        out_dir: the corpus output folder (created).
        checkpoint: a checkpoint file or shipped model name (:func:`nccflow.load_estimator`).
        formats: per-pair outputs among :data:`nccflow.core.io.FLOW_FORMATS` (``.flo``, KITTI ``_kitti.png``, colour
            ``_flow.png``); empty for none (statistics only).
        occlusion: also write ``_visible.png`` forward-backward visibility masks (255 = visible).
        label_free: compute the label-free figures (needs the backward flow: about twice the inference).
        stride: pair frame t with t + stride.
        max_frames: read at most this many frames of each clip (None: all).
        batch_size: pairs per network call.
        device, precision: the estimator's (:class:`nccflow.Estimator`).
        inference: the inference options that change the checkpoint's recommendation, by the keywords of
            :func:`nccflow.load_estimator` (the estimator's options such as ``max_side`` or ``classical``,
            ``pipeline``, ``resolution``; :meth:`nccflow.inference.settings.InferenceSettings.flags` gives the
            command line's); None or {} for the recommendation itself. Plain data, so that Ray's actors get them.
        num_threads: torch CPU threads of this process (None: leave as is; Ray sets one per CPU of the actor).
        verify: a marker counts only if every listed file's sha256 matches (reads every output).
        retry_errors: redo clips whose marker records an error (the default; False keeps an error row until the
            clip's source changes).
        estimator: an already loaded estimator to use instead of ``checkpoint`` (one process only).
    """

    def __init__(self, out_dir: str | os.PathLike, checkpoint: str | os.PathLike = "footage-cpu",
                 formats: Iterable[str] = (), occlusion: bool = False, label_free: bool = True, stride: int = 1,
                 max_frames: int | None = None, batch_size: int = 4, device=None, precision: str = "float32",
                 inference: dict | None = None, num_threads: int | None = None, verify: bool = False,
                 retry_errors: bool = True, estimator=None) -> None:
        import torch

        formats = list(dict.fromkeys(formats))
        bad = [f for f in formats if f not in FLOW_FORMATS]
        if bad:
            raise ValueError(f"unknown output format(s) {bad}; choose from {FLOW_FORMATS}")
        if stride < 1 or batch_size < 1 or (max_frames is not None and max_frames < 2):
            raise ValueError(f"stride and batch_size must be >= 1 and max_frames >= 2, got {stride}, {batch_size}, "
                             f"{max_frames}")
        if num_threads:
            torch.set_num_threads(int(num_threads))
        if estimator is None:
            from .estimator import load_estimator

            estimator = load_estimator(checkpoint, device=device, precision=precision, **dict(inference or {}))
        self.estimator = estimator
        self.out = Path(out_dir)
        self.kinds = [f for f in FLOW_FORMATS if f in formats] + (["visible"] if occlusion else [])
        self.label_free, self.stride, self.max_frames, self.batch_size = label_free, stride, max_frames, batch_size
        self.verify, self.retry_errors = verify, retry_errors
        self.settings = self._settings(formats, occlusion)
        self.digest = hashlib.sha256(json.dumps(self.settings, sort_keys=True).encode()).hexdigest()[:16]

    def _settings(self, formats: list[str], occlusion: bool) -> dict:
        est = self.estimator
        ckpt = est.checkpoint.get("path")
        sha = hashlib.sha256(Path(ckpt).read_bytes()).hexdigest() if ckpt and Path(ckpt).is_file() else None
        # The file's name and hash, not its path: the nodes of a cluster install the weights in different places.
        from ..core.version import __version__

        # Every stage's record of the estimator's settings (as results record them), so that a change of a shipped
        # model's default inference redoes the clips rather than mixing two.
        inference = est.settings
        return {"nccflow": __version__, "checkpoint": Path(ckpt).name if ckpt else None, "checkpoint_sha256": sha,
                "step": est.checkpoint.get("step"), **inference,
                "formats": [f for f in FLOW_FORMATS if f in formats], "occlusion": occlusion,
                "label_free": self.label_free, "stride": self.stride, "max_frames": self.max_frames}

    # ---------------------------------------------------------------- markers
    def folder(self, item: CorpusItem) -> Path:
        """``out_dir/items/<id>``: the item's outputs and marker."""
        return self.out / "items" / item.id

    def finished(self, item: CorpusItem) -> dict | None:
        """The row of ``item`` when its marker proves it finished under these settings from the same source
        with every listed output intact (sizes; sha256 with ``verify``); None when it must be (re)done."""
        try:
            marker = json.loads((self.folder(item) / MARKER).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(marker, dict) or marker.get("format") != _MARKER_FORMAT or \
                marker.get("settings") != self.digest or marker.get("path") != item.path or \
                marker.get("source") != source_signature(item.path):
            return None
        row = marker.get("row") or {}
        if row.get("status") != "ok":
            return None if self.retry_errors else row
        for name, meta in (marker.get("files") or {}).items():
            p = self.folder(item) / name
            try:
                if p.is_symlink() or p.stat().st_size != meta["size"]:
                    return None
                if self.verify and hashlib.sha256(p.read_bytes()).hexdigest() != meta["sha256"]:
                    return None
            except OSError:
                return None
        return row

    def _mark(self, folder: OutputFolder, item: CorpusItem, row: dict, source: dict | None, files: dict) -> None:
        marker = {"format": _MARKER_FORMAT, "settings": self.digest, "path": item.path, "source": source,
                  "row": row, "files": files}
        folder.write_bytes(MARKER, json.dumps(marker, indent=1, default=_json_default))

    def _item(self, item: CorpusItem) -> OutputFolder:
        path = self.folder(item)
        if path.is_symlink() or (path.exists() and not path.is_dir()):
            raise CorpusError(f"{path}: is a link or a file; nccflow writes a clip's outputs only into a folder of "
                              "its own (move it away)")
        return item_folder(path, item)

    # ---------------------------------------------------------------- work
    def __call__(self, batch: dict) -> dict:
        """``{"id": (N,), "path": (N,)}`` -> the N rows as ``{column: (N,) array}`` (str columns as object arrays,
        int64, float64 with NaN for a figure a failed clip lacks)."""
        ids, paths = list(batch["id"]), list(batch["path"])
        rows = [self.process(CorpusItem(str(i), str(p))) for i, p in zip(ids, paths)]
        return {k: np.array([r[k] for r in rows], dtype=object if t is str else t) for k, t in COLUMNS.items()}

    def process(self, item: CorpusItem) -> dict:
        """Compute (or, when :meth:`finished`, read back) the row of one clip; a clip that cannot be read is a row
        with ``status`` ``"error"`` and the error, never an exception (a full disk still raises
        :class:`~nccflow.core.outputs.DiskFullError`: every later item would fail the same way)."""
        done = self.finished(item)
        if done is not None:
            return done
        start = time.perf_counter()
        source = source_signature(item.path)
        row = _empty_row(item)
        files: dict[str, dict] = {}
        with self._item(item) as folder:
            clear_item(folder)
            try:
                row.update(self._clip(item, files, folder))
                row["status"] = "ok"
            except DiskFullError:
                raise
            except Exception as e:  # the clip's fault (unreadable, too small, ...): a row, and the corpus goes on
                log.debug("%s failed", item.path, exc_info=True)
                return self._error(folder, item, f"{type(e).__name__}: {_describe(e)}", source,
                                   time.perf_counter() - start)
            row["outputs"] = len(files)
            row["seconds"] = time.perf_counter() - start
            self._mark(folder, item, row, source, files)
        return row

    def record_error(self, item: CorpusItem, message: str, source: dict | None = None, seconds: float = 0.0) -> dict:
        """Remove what nccflow wrote in the item's folder and mark it failed with ``message`` (one line); returns
        the error row. ``source`` defaults to the clip's current :func:`source_signature`."""
        with self._item(item) as folder:
            return self._error(folder, item, message, source, seconds)

    def _error(self, folder: OutputFolder, item: CorpusItem, message: str, source: dict | None,
               seconds: float) -> dict:
        clear_item(folder)
        row = _empty_row(item)
        row.update(status="error", error=" ".join(message.split()), seconds=seconds)
        self._mark(folder, item, row, source_signature(item.path) if source is None else source, {})
        return row

    def _clip(self, item: CorpusItem, files: dict, folder: OutputFolder) -> dict:
        import torch

        from ..evaluation.labelfree import label_free_metrics
        from ..losses.occlusion import brox_visibility

        samples, _ = _pairs(Path(item.path), self.stride, self.max_frames)
        est = self.estimator
        both = self.label_free or "visible" in self.kinds
        hist = None
        total, count, pairs = 0.0, 0, 0
        sums = dict.fromkeys(_LABEL_FREE, 0.0)
        height = width = 0
        chunk: list = []

        def run(chunk: list) -> None:
            nonlocal hist, total, count, pairs
            x1 = torch.stack([s["images"][0] for s in chunk])
            x2 = torch.stack([s["images"][1] for s in chunk])
            b = x1.shape[0]
            if both:
                flows = est.predict_batch(torch.cat([x1, x2]), torch.cat([x2, x1])).flow
                fw, bw = flows[:b], flows[b:]
            else:
                fw, bw = est.predict_batch(x1, x2).flow, None
            # One torch operation, the rest in numpy: on a busy CPU every small multi-threaded torch operation
            # waits for its threads to be scheduled (measured: 1.45x the CPU time of a loop with torch histograms).
            mag = fw.norm(dim=1).cpu().numpy().ravel()
            idx = np.nan_to_num(mag * _BINS_PER_PX, nan=np.inf).clip(0, _BINS_PER_PX * _MAX_PX - 1).astype(np.int64)
            h = np.bincount(idx, minlength=_BINS_PER_PX * _MAX_PX)
            hist = h if hist is None else hist + h
            total += float(mag.sum(dtype=np.float64))
            count += mag.size
            if self.label_free:
                for r in label_free_metrics(x1, x2, fw, bw):
                    for k in _LABEL_FREE:
                        sums[k] += r[k]
            visible = brox_visibility(fw, bw) if "visible" in self.kinds else None
            for k in range(b if self.kinds else 0):
                flow = fw[k].permute(1, 2, 0).cpu().numpy()
                vis = None if visible is None else visible[k, 0].cpu().numpy()
                for kind in self.kinds:
                    name = f"{pairs + k:06d}{FLOW_SUFFIXES[kind]}"
                    data = _encode(kind, flow, vis)
                    folder.write_bytes(name, data)
                    files[name] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            pairs += b

        for sample in samples:
            if chunk and (len(chunk) == self.batch_size or sample["images"].shape != chunk[0]["images"].shape):
                run(chunk)
                chunk = []
            chunk.append(sample)
            height, width = sample["images"].shape[-2:]
        if chunk:
            run(chunk)
        row = {"frames": pairs + self.stride, "pairs": pairs, "height": int(height), "width": int(width),
               "motion_mean": total / max(count, 1), "motion_p95": _quantile(hist, count, 0.95)}
        if self.label_free:
            row.update({k: v / pairs for k, v in sums.items()})
        return row


def _quantile(hist: np.ndarray, count: int, q: float) -> float:
    """The q-quantile of ``count`` values binned at 1/64 px (``hist``: (64 * 2048,) counts): the value at rank
    q (n - 1) in sorted order, the values of its bin taken as spread evenly over it. Within a bin of numpy's
    ``percentile`` wherever the neighbouring values lie in the same or the next bin, as a frame's pixels do."""
    if count == 0:
        return math.nan
    rank = q * (count - 1)
    cum = np.cumsum(hist)
    k = int(np.searchsorted(cum, rank, side="right"))
    before = cum[k - 1] if k else 0
    return float((k + (rank - before + 0.5) / hist[k]) / _BINS_PER_PX)


def _describe(e: BaseException) -> str:
    """One line for a clip's error: the file and the system's words for an OSError (not ``[Errno N]``)."""
    if isinstance(e, OSError) and e.strerror:
        return f"{e.filename}: {e.strerror}" if e.filename else e.strerror
    return str(e)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


# ------------------------------------------------------------------------------------------ the table
def _cell(value, kind) -> str:
    if kind is float:
        return "" if value is None or (isinstance(value, float) and math.isnan(value)) else repr(float(value))
    return str(value)


def write_table(rows: list[dict], out: Path, folder: OutputFolder | None = None) -> list[Path]:
    """Write ``rows`` (dicts with the keys of :data:`COLUMNS`) to ``out/results.csv`` and, when pyarrow is
    installed, ``out/results.parquet``, each atomically (through ``folder``, the corpus run's
    :class:`~nccflow.core.outputs.OutputFolder` of ``out``, when given: recorded, and a file nccflow did not write
    is never replaced); returns the paths written."""
    folder = folder or OutputFolder(out, overwrite=True, command="corpus")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(COLUMNS))
    for row in rows:
        writer.writerow([_cell(row.get(k), t) for k, t in COLUMNS.items()])
    written = [folder.write_bytes("results.csv", buf.getvalue())]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    types = {str: pa.string(), int: pa.int64(), float: pa.float64()}
    schema = pa.schema([(k, types[t]) for k, t in COLUMNS.items()])
    table = pa.Table.from_pylist([{k: (t(r[k]) if r.get(k) is not None else None) for k, t in COLUMNS.items()}
                                  for r in rows], schema=schema)
    sink = io.BytesIO()
    pq.write_table(table, sink)
    written.append(folder.write_bytes("results.parquet", sink.getvalue()))
    return written


def read_table(path: str | os.PathLike) -> list[dict]:
    """Rows of a ``results.csv`` with the types of :data:`COLUMNS` (NaN for an empty number)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        out.append({k: (float(r[k]) if r[k] else math.nan) if t is float else t(r[k] or 0) if t is int else r[k]
                    for k, t in COLUMNS.items()})
    return out


# ------------------------------------------------------------------------------------------ the run
