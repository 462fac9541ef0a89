"""A training run's folder belongs to one run (the training side of the policy of :mod:`nccflow.core.outputs`).

* :meth:`RunFolder.acquire` takes ``.nccflow.lock`` (the owner's pid, host, process start time, created
  exclusively; the lock every nccflow command takes on its output folder); a second run into the same folder
  is refused naming the owner, and a lock left by a process that no longer exists on this host (or whose pid
  now belongs to an unrelated process) is reported and taken over.
* Every file the run writes (checkpoints, ``config.json``, ``metrics.jsonl``, TensorBoard events) is recorded in
  the folder's manifest ``.nccflow-outputs.jsonl`` with its size and sha256; :meth:`RunFolder.own_checkpoints`
  are the checkpoints it lists that are unchanged since, the only ones rotation may delete.
* A folder that already holds a run (checkpoints or metrics) is refused for a new run unless the user resumes
  it, or asked to overwrite it: :meth:`RunFolder.clear` then moves the old run's files aside into
  ``<folder>.old-<time>`` (``move``) or deletes them (``delete``), before anything new is written. Only what the
  manifest lists, unchanged since nccflow wrote it, is moved or deleted: a file of the user's stays where it
  is, even one with a checkpoint's name. A folder without a manifest (a run of an nccflow before manifests, or
  files of the user's) is never cleared by file names: a new run there is refused with what to do; resuming it
  (the user says it is their run) adopts the files of nccflow's names and kinds into the manifest (a checkpoint is a
  zip archive: a user's notes named like one are left alone), and a checkpoint that does not load is set aside
  as ``*.unreadable`` only when the manifest lists it.
* :meth:`RunFolder.remove_stale_temps` deletes the temporary files of a checkpoint save that was killed.
"""

from __future__ import annotations

import logging
import os
import time
import zipfile
from pathlib import Path

from ..core.outputs import LOCK, MANIFEST, OutputFolder, OutputFolderError, manifest_rows, read_manifest

__all__ = ["RunFolder", "RunFolderError", "OVERWRITE_MODES"]

log = logging.getLogger("nccflow.training.runfolder")
OVERWRITE_MODES = ("move", "delete")
# What a run folder written before manifests existed holds of nccflow's own (moved or deleted with its run).
_LEGACY = ("checkpoints/step_*.pt", "checkpoints/best.pt", "checkpoints/best-*.pt", "checkpoints/*.pt.unreadable",
           "metrics.jsonl", "config.json", "tensorboard/events.out.tfevents.*")


def _looks_ours(path: Path) -> bool:
    """Whether a file of one of nccflow's names is of the kind nccflow writes there: a checkpoint is a zip archive
    (``torch.save``'s format); anything else (a user's notes named like a checkpoint) is not adopted."""
    return zipfile.is_zipfile(path) if path.suffix == ".pt" or path.name.endswith(".pt.unreadable") else True


class RunFolderError(OutputFolderError):
    """The run folder is in use or holds another run; the message says by whom and what to do."""


class RunFolder:
    """The folder ``out`` of a training run (``checkpoints/``, ``metrics.jsonl``, ``config.json``, ...)."""

    def __init__(self, out: str | os.PathLike) -> None:
        if str(out) == "":
            raise RunFolderError("out_dir: an empty path; name the run folder")
        self.out = Path(out)
        self.lock = self.out / LOCK
        self.outputs = OutputFolder(self.out, overwrite=False, command="train")
        self.had_manifest = False

    @property
    def owned(self) -> bool:
        return self.outputs.lock.owned

    def holds_run(self) -> str | None:
        """What of an earlier run the folder holds (for messages), or None when it holds none."""
        steps = sorted((self.out / "checkpoints").glob("step_*.pt"))
        if steps:
            return f"checkpoints up to {steps[-1].name}"
        if list((self.out / "checkpoints").glob("best*.pt")):
            return "best checkpoints"
        if (self.out / "metrics.jsonl").is_file():
            return "a metrics.jsonl"
        return None

    def acquire(self) -> None:
        """Take the folder's lock and read its manifest, or raise :class:`RunFolderError` naming the owner."""
        self.had_manifest = (self.out / MANIFEST).is_file()  # entering writes one
        try:
            self.outputs.acquire()
        except OutputFolderError as e:
            raise RunFolderError(str(e)) from None

    def _named(self) -> list[Path]:
        """The files of nccflow's own names (what a run folder from before manifests holds)."""
        found = {p for pattern in _LEGACY for p in self.out.glob(pattern)}
        return sorted(p for p in found if p.is_file() and not p.is_symlink())

    def adopt_legacy(self) -> list[Path]:
        """Resuming a run folder of an older nccflow (no manifest, or manifest rows without size and sha256):
        record its files of nccflow's names in the manifest as they are now, so that the resumed run may replace
        and rotate them. Only on the user's word (``--resume`` of this folder); a new run never adopts them."""
        rows = manifest_rows(self.out)
        has_manifest = self.had_manifest
        adopted = [p for p in self.foreign_run() if (not has_manifest or
                   ("sha256" not in rows.get(p.relative_to(self.out).as_posix(), {"sha256": ""}))) and _looks_ours(p)]
        for p in adopted:
            self.outputs.record(p)
        if adopted:
            log.warning("%s: resuming a run of an older nccflow; its %d file(s) of nccflow's names are now in the "
                        "manifest", self.out, len(adopted))
        return adopted

    def release(self) -> None:
        """Flush the manifest and release the folder's lock (nothing is removed)."""
        self.outputs.release(completed=False)

    def lists(self, path: Path) -> bool:
        """Whether the folder's manifest has a row for ``path`` (nccflow wrote a file there, whatever it holds now)
        or this run wrote it."""
        rel = path.relative_to(self.out).as_posix()
        return rel in self.outputs.written or rel in manifest_rows(self.out)

    def has_manifest(self) -> bool:
        return (self.out / MANIFEST).is_file()

    def own_files(self) -> list[Path]:
        """The files of the folder's run: what its manifest lists (or this run wrote) with the size and sha256
        they still have; never a file by its name alone."""
        listed = sorted(set(read_manifest(self.out)) | self.outputs.written)
        return [self.out / rel for rel in listed if self.outputs.owns(rel)]

    def foreign_run(self) -> list[Path]:
        """The files of nccflow's names (checkpoints, metrics, config) that the folder holds but nccflow has no
        record of writing as they are (no manifest row with a matching hash): a run it must not clear."""
        own = set(self.own_files())
        return [p for p in self._named() if p not in own and not p.name.endswith(".unreadable")]

    def own_checkpoints(self, up_to: int | None = None) -> set[Path]:
        """The ``step_*.pt`` checkpoints this folder's run wrote and that are unchanged since (by its manifest),
        at most ``up_to``."""
        files = self.own_files()
        steps = {p for p in files if p.parent.name == "checkpoints" and p.name.startswith("step_")
                 and p.suffix == ".pt" and p.stem[5:].isdigit()}
        return {p for p in steps if up_to is None or int(p.stem[5:]) <= up_to}

    def clear(self, mode: str) -> Path | None:
        """Move the folder's earlier run aside (``move``; returns where) or delete it (``delete``), keeping
        the lock. Only the run's own files (:meth:`own_files`) and its manifest are touched."""
        if mode not in OVERWRITE_MODES:
            raise ValueError(f"overwrite must be one of {OVERWRITE_MODES}, got {mode!r}")
        foreign = self.foreign_run()
        if foreign:
            why = ("the folder has no manifest (.nccflow-outputs.jsonl: a run of an older nccflow, or files of "
                   "your own)" if not self.had_manifest else "its manifest does not list them as they are "
                   "(changed since, or not written by nccflow)")
            raise RunFolderError(f"{self.out}: holds {foreign[0].relative_to(self.out)} ({len(foreign)} file(s) of "
                                 f"nccflow's names) but {why}; nccflow moves or deletes only files it recorded "
                                 "writing: move them away yourself, pass --resume to continue that run, or use "
                                 "another --out")
        files = self.own_files()
        if self.has_manifest():
            files.append(self.out / MANIFEST)
        root = self.out.resolve()
        if mode == "delete":
            for p in files:
                p.unlink(missing_ok=True)
            self._remove_empty(files)
            self._forget()
            return None
        target = root.with_name(f"{root.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        n = 1
        while target.exists():
            n += 1
            target = root.with_name(f"{root.name}.old-{time.strftime('%Y%m%d-%H%M%S')}-{n}")
        target.mkdir()
        for p in files:
            dest = target / p.relative_to(self.out)
            dest.parent.mkdir(parents=True, exist_ok=True)
            p.rename(dest)
        self._remove_empty(files)
        self._forget()
        return target

    def _forget(self) -> None:
        self.outputs.forget_earlier()

    def _remove_empty(self, files: list[Path]) -> None:
        for folder in sorted({p.parent for p in files}, key=lambda p: -len(p.parts)):
            if folder != self.out and folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
                folder.rmdir()

    def remove_stale_temps(self) -> list[Path]:
        """Delete the ``.*.tmp`` files of checkpoint saves that were killed (only while holding the lock)."""
        stale = list((self.out / "checkpoints").glob(".*.tmp")) if self.owned else []
        for p in stale:
            p.unlink(missing_ok=True)
        if stale:
            log.warning("removed %d temporary file(s) of an interrupted checkpoint save in %s", len(stale),
                        self.out / "checkpoints")
        return stale
