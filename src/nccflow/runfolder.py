"""A training run's folder belongs to one run.

* :meth:`RunFolder.acquire` takes ``.nccflow.lock`` (the owner's pid, host and start time, created
  exclusively); a second run into the same folder is refused naming the owner, and a lock left by a process
  that no longer exists on this host is reported and taken over.
* A folder that already holds a run (checkpoints or metrics) is refused for a new run unless the user resumes
  it, or asked to overwrite it: :meth:`RunFolder.clear` then moves the old run aside into
  ``<folder>.old-<time>`` (``move``) or deletes it (``delete``), before anything new is written.
* :meth:`RunFolder.remove_stale_temps` deletes the temporary files of a checkpoint save that was killed.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import time
from pathlib import Path

__all__ = ["RunFolder", "RunFolderError", "OVERWRITE_MODES"]

log = logging.getLogger("nccflow.runfolder")
OVERWRITE_MODES = ("move", "delete")
LOCK = ".nccflow.lock"


class RunFolderError(RuntimeError):
    """The run folder is in use or holds another run; the message says by whom and what to do."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class RunFolder:
    """The folder ``out`` of a training run (``checkpoints/``, ``metrics.jsonl``, ``config.json``, ...)."""

    def __init__(self, out: str | os.PathLike) -> None:
        self.out = Path(out)
        self.lock = self.out / LOCK
        self.owned = False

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
        """Take the folder's lock, or raise :class:`RunFolderError` naming its owner."""
        self.out.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        for _ in range(2):
            try:
                fd = os.open(self.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                same_host = owner.get("host") == me["host"]
                if same_host and isinstance(owner.get("pid"), int) and not _alive(owner["pid"]):
                    log.warning("%s: removed the stale lock of pid %s (started %s), which no longer runs", self.lock,
                                owner.get("pid"), owner.get("started", "?"))
                    self.lock.unlink(missing_ok=True)
                    continue
                raise RunFolderError(
                    f"{self.out}: in use by another training run (pid {owner.get('pid', '?')} on "
                    f"{owner.get('host', '?')}, since {owner.get('started', '?')}); use another --out, or wait for "
                    f"it to finish{'' if same_host else f' (if that process is gone, delete {self.lock})'}") from None
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            self.owned = True
            return
        raise RunFolderError(f"{self.lock}: could not take the lock")

    def _owner(self) -> dict:
        try:
            return json.loads(self.lock.read_text())
        except (OSError, ValueError):
            return {}

    def release(self) -> None:
        if self.owned:
            self.lock.unlink(missing_ok=True)
            self.owned = False

    def clear(self, mode: str) -> Path | None:
        """Move the folder's earlier run aside (``move``; returns where) or delete it (``delete``), keeping
        the lock. Only nccflow's own entries are touched when deleting; moving takes everything."""
        if mode not in OVERWRITE_MODES:
            raise ValueError(f"overwrite must be one of {OVERWRITE_MODES}, got {mode!r}")
        entries = [p for p in self.out.iterdir() if p.name != LOCK]
        if mode == "delete":
            for p in entries:
                if p.name in ("checkpoints", "tensorboard") and p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                elif p.name in ("metrics.jsonl", "config.json"):
                    p.unlink()
            return None
        target = self.out.with_name(f"{self.out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        n = 1
        while target.exists():
            n += 1
            target = self.out.with_name(f"{self.out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}-{n}")
        target.mkdir()
        for p in entries:
            p.rename(target / p.name)
        return target

    def remove_stale_temps(self) -> list[Path]:
        """Delete the ``.*.tmp`` files of checkpoint saves that were killed (only while holding the lock)."""
        stale = list((self.out / "checkpoints").glob(".*.tmp")) if self.owned else []
        for p in stale:
            p.unlink(missing_ok=True)
        if stale:
            log.warning("removed %d temporary file(s) of an interrupted checkpoint save in %s", len(stale),
                        self.out / "checkpoints")
        return stale
