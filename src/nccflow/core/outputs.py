"""The one policy of every command that writes results (train, infer, eval, export, synth, submit, demo, corpus).

* Every output is written atomically (:func:`atomic_write`): into a temporary name in the target folder,
  opened with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (never through a link, never onto an existing file), fsynced,
  then renamed onto its final name. A killed command or a full disk leaves the previous file (or none), never
  a truncated one; the temporary file is removed on any error, and a killed command's by the next one.
* A full disk, a quota or the file-size limit (``ulimit -f``) is one :class:`DiskFullError` naming the file.
* A command owns its output folder while it writes (:class:`OutputFolder` as a context manager): it takes the
  folder's lock ``.nccflow.lock`` (:class:`FolderLock`; a second command is refused naming the first) and
  records every file it writes in the folder's manifest ``.nccflow-outputs.jsonl`` (:func:`read_manifest`),
  with the file's size and sha256.
* **The ownership rule.** A file is deleted, or replaced without ``--overwrite``, only if nccflow wrote it and
  it is unchanged since: the manifest lists it and its size and sha256 still match (:meth:`OutputFolder.owns`).
  A manifest row alone (one without a hash, or one a user appended) proves nothing, and a folder without a
  manifest is never cleaned by file names.
* An existing file is never replaced unless the user asked for it (``--overwrite``); the refusal comes
  before any work and names the first file and how many would be replaced. Nor is a file that appears while
  the command runs, or one nccflow did not write.
* With ``--overwrite`` a command replaces exactly the files it writes, and removes the files an earlier run of
  the same command on the same source wrote (by the manifest) that this run did not write again
  (:meth:`OutputFolder.remove_stale`), so no stale result is left beside the new ones; a file the manifest does
  not list, or that changed since nccflow wrote it, is never removed.
* Writes never follow a symbolic link: a link at an output name (dangling or not) is refused, or with
  ``--overwrite`` replaced by a regular file; folders below the output folder are opened one component at a
  time without following links, so a link made while the command runs is refused, never followed.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import logging
import os
import re
import secrets
import shutil
import socket
import stat
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

__all__ = ["OutputFolder", "OutputFolderError", "FolderLock", "DiskFullError", "atomic_write", "write_atomic",
           "read_manifest", "manifest_rows", "TEMP_SUFFIX", "LOCK", "MANIFEST"]

log = logging.getLogger("nccflow.core.outputs")

TEMP_SUFFIX = ".tmp"  # temporary names are ``.<final name>.<random>.tmp`` in the final folder
_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_DIRECTORY = getattr(os, "O_DIRECTORY", 0)


class DiskFullError(OSError):
    """An output could not be written for lack of room: a full disk, a quota or the file-size limit
    (``ulimit -f``). ``filename`` is the output's final name; nothing was left under that name or a
    temporary one (an earlier file of that name is intact)."""

    def __init__(self, path: str | os.PathLike, cause: OSError) -> None:
        what = os.strerror(cause.errno) + (" (the file-size limit, ulimit -f)" if cause.errno == errno.EFBIG else "")
        super().__init__(cause.errno, f"{what}; not written (a file of that name from before is intact)", str(path))


def _walk(fd: int, parts, shown: Path, root: Path) -> int:
    """A new descriptor of the folder ``parts`` below the folder open as ``fd``, every component opened with
    ``O_NOFOLLOW`` (a link there is refused, never followed). ``fd`` itself stays open."""
    fd = os.dup(fd)
    try:
        for part in parts:
            if part in ("..", "."):
                raise PermissionError(errno.EACCES, f"leads outside the output folder {root}", str(shown))
            try:
                nxt = os.open(part, os.O_RDONLY | _DIRECTORY | _NOFOLLOW, dir_fd=fd)
            except OSError as e:
                if e.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise PermissionError(errno.EACCES, "is a symbolic link (or not a folder) inside the output "
                                          f"folder {root}; nccflow does not write through links", str(shown)) from None
                raise
            os.close(fd)
            fd = nxt
    except BaseException:
        os.close(fd)
        raise
    return fd


def _open_folder(folder: Path, root: Path | None) -> int:
    """A descriptor of ``folder``; below ``root`` every component is opened without following links."""
    if root is None:
        return os.open(folder, os.O_RDONLY | _DIRECTORY)
    try:
        rel = folder.relative_to(root)
    except ValueError:
        raise PermissionError(errno.EACCES, f"outside the output folder {root}; nccflow writes only inside it",
                              str(folder)) from None
    fd = os.open(root, os.O_RDONLY | _DIRECTORY)
    try:
        return _walk(fd, rel.parts, folder, root)
    finally:
        os.close(fd)


def _full(e: BaseException) -> OSError | None:
    """The ENOSPC / EFBIG / EDQUOT error behind ``e``, if any (torch.save wraps it in a RuntimeError)."""
    seen = 0
    while e is not None and seen < 8:
        if isinstance(e, OSError) and e.errno in _FULL:
            return e
        e, seen = e.__cause__ or e.__context__, seen + 1
    return None


def _digest_fd(fd: int) -> dict:
    """``{"size": bytes, "sha256": hex}`` of the open file ``fd`` (read from its start; its offset is kept)."""
    h, size = hashlib.sha256(), 0
    while True:
        block = os.pread(fd, 1 << 20, size)
        if not block:
            return {"size": size, "sha256": h.hexdigest()}
        h.update(block)
        size += len(block)


def _digest_at(dir_fd: int | None, path: str | os.PathLike) -> dict | None:
    """The size and sha256 of the regular file ``path`` (relative to ``dir_fd`` when given), opened without
    following a link; None when it is missing, a link or not a regular file."""
    try:
        fd = os.open(path, os.O_RDONLY | _NOFOLLOW | getattr(os, "O_CLOEXEC", 0), dir_fd=dir_fd)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        return _digest_fd(fd)
    finally:
        os.close(fd)


def _link_unsupported(e: OSError) -> bool:
    return e.errno in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK, errno.ENOSYS)


@contextlib.contextmanager
def _atomic_in(dir_fd: int, path: Path, mode: str, overwrite: bool, encoding: str,
               meta: dict | None = None, digested=None) -> Iterator[IO]:
    """:func:`atomic_write` into the folder open as ``dir_fd`` (not closed here); ``path`` names the result.
    ``meta``, when given, receives the written file's ``size`` and ``sha256`` (read back before the rename), and
    ``digested(meta)`` is called then, before the rename (a manifest row of the new content: if the rename never
    happens, the row matches nothing there, so it proves nothing)."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write: mode must be 'wb' or 'w', got {mode!r}")
    name = path.name
    if not name or name in (".", ".."):
        raise IsADirectoryError(errno.EISDIR, "not a file name", str(path))
    temp = f".{name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
    done = False
    try:
        fd = os.open(temp, os.O_RDWR | os.O_CREAT | os.O_EXCL | _NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o644,
                     dir_fd=dir_fd)
        with open(fd, "wb", closefd=True) as raw:
            f = io.TextIOWrapper(raw, encoding=encoding, newline="") if mode == "w" else raw
            yield f
            f.flush()
            os.fsync(raw.fileno())
            if meta is not None:
                meta.update(_digest_fd(raw.fileno()))
                if digested is not None:
                    digested(meta)
            if mode == "w":
                f.detach()
        if overwrite:
            os.replace(temp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
        else:
            try:  # a hard link never replaces what is there, even what appeared a moment ago
                os.link(temp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd, follow_symlinks=False)
            except FileExistsError:
                raise FileExistsError(errno.EEXIST, "exists and nccflow did not write it (or it changed since, or "
                                      "appeared while nccflow ran); not replaced", str(path)) from None
            except OSError as e:
                if not _link_unsupported(e):
                    raise
                if os.path.lexists(os.path.join(f"/proc/self/fd/{dir_fd}", name)):
                    raise FileExistsError(errno.EEXIST, "exists (pass --overwrite to replace it)", str(path)) from None
                os.replace(temp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
            else:
                os.unlink(temp, dir_fd=dir_fd)
        done = True
        with contextlib.suppress(OSError):
            os.fsync(dir_fd)
    except BaseException as e:
        full = _full(e)
        if full is not None:
            raise DiskFullError(path, full) from e
        raise
    finally:
        if not done:
            with contextlib.suppress(OSError):
                os.unlink(temp, dir_fd=dir_fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", *, root: str | os.PathLike | None = None,
                 overwrite: bool = True, encoding: str = "utf-8") -> Iterator[IO]:
    """Write ``path`` atomically: yields a file open on a temporary name beside it; on a normal exit the data
    is flushed, fsynced and renamed onto ``path`` (then the folder is fsynced); on any exception the temporary
    file is removed and ``path`` is untouched.

    Args:
        path: the final file name. Its folder must exist.
        mode: ``"wb"`` (default) or ``"w"`` (text, ``encoding``).
        root: the output folder the command owns, if any: every folder component of ``path`` below ``root`` is
            opened with ``O_NOFOLLOW``, so a link made inside it during the run is refused (PermissionError),
            never followed. ``path`` must lie inside ``root``.
        overwrite: if False, an existing ``path`` (or a link there) is never replaced: FileExistsError, even
            when it appeared while writing (the final step is a hard link, which cannot clobber).

    Raises:
        DiskFullError: no room (ENOSPC, EFBIG, EDQUOT), naming ``path``; also when the body's writer wrapped
            that error in another exception (``torch.save`` raises a RuntimeError).
        PermissionError: ``path`` leads through a link below ``root`` or outside it.

    A link at ``path`` itself is replaced (renaming onto a link replaces the link, never its target).

    Example::

        with atomic_write(out / "results.json", "w", root=out) as f:
            json.dump(results, f)
    """
    path = Path(path)
    dir_fd = _open_folder(path.parent, None if root is None else Path(root))
    try:
        with _atomic_in(dir_fd, path, mode, overwrite, encoding) as f:
            yield f
    finally:
        os.close(dir_fd)


def write_atomic(path: str | os.PathLike, data: bytes | str, *, root: str | os.PathLike | None = None,
                 overwrite: bool = True) -> Path:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` with :func:`atomic_write`; returns ``path``."""
    with atomic_write(path, "w" if isinstance(data, str) else "wb", root=root, overwrite=overwrite) as f:
        f.write(data)
    return Path(path)


# ------------------------------------------------------------------------------------------------ the lock
LOCK = ".nccflow.lock"
MANIFEST = ".nccflow-outputs.jsonl"
_TEMP_NAME = re.compile(r"^\..+\.[0-9a-f]{8}" + re.escape(TEMP_SUFFIX) + "$")


class OutputFolderError(RuntimeError):
    """An output folder is in use by another nccflow command, or holds what this command must not touch; the
    message says by whom or what, and what to do."""


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, from /proc), or None where unknown: with
    the pid it identifies a process, so a lock whose pid was reused by an unrelated process is seen as stale."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[19].decode()
    except (OSError, IndexError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class FolderLock:
    """``FOLDER/.nccflow.lock``: the pid, host, process start time and command of the nccflow process that owns
    the folder, created exclusively. A lock whose process has ended (or whose pid now belongs to another
    process, told by its start time) is reported and taken over."""

    def __init__(self, folder: str | os.PathLike, command: str = "nccflow") -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK
        self.command = command
        self.owned = False

    def _owner(self) -> tuple[dict, bytes]:
        try:
            raw = self.path.read_bytes()
            owner = json.loads(raw)
            return (owner if isinstance(owner, dict) else {}), raw
        except (OSError, ValueError):
            return {}, b""

    def _not_a_lock(self) -> str | None:
        """What is wrong with an existing lock path that is not an nccflow lock file (a folder, a link, an
        unreadable or malformed file), or None."""
        if self.path.is_symlink():
            return "is a symbolic link, not nccflow's lock file"
        if self.path.is_dir():
            return "is a folder, not nccflow's lock file"
        if not self.path.is_file():
            return "is not a regular file, not nccflow's lock file"
        try:
            owner = json.loads(self.path.read_bytes())
        except OSError as e:
            return f"cannot be read ({e.strerror})"
        except ValueError:
            owner = None
        if not isinstance(owner, dict) or not isinstance(owner.get("pid"), int):
            return "is not an nccflow lock (no pid in it)"
        return None

    def acquire(self) -> None:
        """Take the lock, or raise :class:`OutputFolderError` naming its owner and the lock file."""
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
              "process_start": _process_start(os.getpid()), "command": self.command}
        for attempt in range(3):
            try:
                self._create(json.dumps(me).encode())
            except FileExistsError:
                owner, raw = self._owner()
                wrong = self._not_a_lock()
                if wrong is not None:
                    if attempt == 0 and "no pid" in wrong and raw == b"":  # being written by another process
                        time.sleep(0.05)
                        continue
                    raise OutputFolderError(
                        f"{self.path}: {wrong}; nccflow cannot tell whether another command uses {self.folder}. "
                        f"If none does, remove {self.path} and run again") from None
                pid, same_host = owner.get("pid"), owner.get("host") == me["host"]
                why = None
                if same_host and isinstance(pid, int):
                    if not _alive(pid):
                        why = "which no longer runs"
                    elif owner.get("process_start") and _process_start(pid) not in (None, owner["process_start"]):
                        why = "whose pid now belongs to an unrelated process"
                if why is None:
                    hint = (f"if that process is gone, delete {self.path}" if not same_host else
                            f"if pid {pid} is not an nccflow process (check: ps -p {pid}), delete {self.path}"
                            if not owner.get("process_start") else f"wait for it to finish (lock: {self.path})")
                    command = owner.get("command")
                    what = ("training run" if command == "train" else f"nccflow {command}" if command else
                            "nccflow command (a lock of an older nccflow, without the process's start time)")
                    raise OutputFolderError(
                        f"{self.folder}: in use by another {what} (pid "
                        f"{pid if pid is not None else '?'} on {owner.get('host', '?')}, since "
                        f"{owner.get('started', '?')}); use another folder, or {hint}") from None
                log.warning("%s: removed the stale lock of pid %s (started %s), %s", self.path, pid,
                            owner.get("started", "?"), why)
                if self._owner()[1] == raw:  # not taken over meanwhile by another process
                    self.path.unlink(missing_ok=True)
                continue
            self.owned = True
            return
        raise OutputFolderError(f"{self.path}: could not take the lock")

    def _create(self, content: bytes) -> None:
        """Create the lock file with its content in one step (a hard link of a complete temporary file), so that
        no other process ever reads a half-written lock; FileExistsError when it exists."""
        temp = self.folder / f".{LOCK}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
        fd = os.open(temp, os.O_CREAT | os.O_EXCL | os.O_WRONLY | _NOFOLLOW, 0o644)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(content)
            try:
                os.link(temp, self.path, follow_symlinks=False)
            except OSError as e:
                if isinstance(e, FileExistsError) or not _link_unsupported(e):
                    raise
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY | _NOFOLLOW, 0o644)
                with os.fdopen(fd, "wb") as f:
                    f.write(content)
        finally:
            temp.unlink(missing_ok=True)

    def release(self) -> None:
        """Remove the lock file if this object holds it."""
        if self.owned:
            self.path.unlink(missing_ok=True)
            self.owned = False


# ------------------------------------------------------------------------------------------------ the folder
class OutputFolder:
    """An output folder a command owns while it writes into it, and the files it writes there.

    Used as a context manager (the full policy)::

        with OutputFolder(out, overwrite, command="infer", source="clip.mp4") as folder:
            paths = folder.claim(["a.flo", "b.flo"])   # refuses before any work
            write_flow(paths[0], flow, folder=folder)  # atomic, no link followed, recorded
            with folder.atomic(paths[1]) as f: ...

    Entering takes ``.nccflow.lock`` (a second command into the same folder is refused naming the first),
    reads the folder's manifest ``.nccflow-outputs.jsonl`` (every file nccflow wrote there, with the command,
    the source it came from, its size and sha256; a later row of a file replaces an earlier one) and removes
    the temporary files of killed writes. Every write is atomic and recorded in the manifest. Leaving without
    an error, with ``overwrite``, removes the files that an earlier run of the same command on the same
    ``source`` wrote and this one did not write again (the results of an earlier, larger run: ``infer --stride
    20`` over a stride-1 run). A file is removed (or replaced without ``overwrite``) only when :meth:`owns` it:
    listed with a size and sha256 that still match. A user's file is never removed, even one whose name a
    manifest row lists, nor are the outputs of other sources (another clip inferred into the folder).

    Without ``with``, :meth:`claim` and the writes still check and write atomically, without lock or manifest.

    Args:
        root: the folder (created if missing).
        overwrite: whether existing outputs (and links at output names) may be replaced.
        command: the command's name, for the lock and the manifest.
        source: what the outputs are of (an input path, a dataset spec, an export's name), the scope of stale
            removal; by default the whole folder's outputs of ``command``.
        lock: take the folder's own lock on entering (False for a folder inside one whose lock the command
            already holds: a corpus clip's folder ``OUT/items/<id>``, which has a manifest of its own).
    """

    def __init__(self, root: str | os.PathLike, overwrite: bool = False, command: str = "nccflow",
                 source: str | None = None, lock: bool = True) -> None:
        if str(root) == "":
            raise OutputFolderError("the output folder is an empty path; name a folder")
        self.root = Path(root)
        self.overwrite = overwrite
        self.command = command
        self.source = source
        self.lock = FolderLock(self.root, command)
        self.locking = lock
        self.earlier: dict[str, dict] = {}  # the manifest's entries (of files that exist), by relative path
        self.written: set[str] = set()  # what this command wrote (relative, posix)
        self._meta: dict[str, dict] = {}  # size and sha256 of what this command wrote, by relative path
        self._owned_cache: dict[str, tuple] = {}
        self._fd: int | None = None
        self._journal = None
        self._created: list[Path] = []  # the folders this command made (the output folder and missing parents)
        self._new_manifest = False  # whether this command started the folder's manifest

    # ---- the session
    def __enter__(self) -> OutputFolder:
        self.acquire()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.release(completed=exc_type is None)

    def acquire(self) -> None:
        """Create the folder, take its lock, read its manifest and remove temporary files of killed writes."""
        self._make_root()
        if self.locking:
            self.lock.acquire()
        try:
            self._fd = os.open(self.root, os.O_RDONLY | _DIRECTORY)
            if _foreign_manifest(self.root / MANIFEST):  # a user's file at the manifest's name: kept, not replaced
                kept = keep_aside(self.root / MANIFEST)
                log.warning("%s: not an nccflow manifest; kept as %s", self.root / MANIFEST, kept.name)
            self._new_manifest = not os.path.lexists(self.root / MANIFEST)
            self.earlier = {rel: e for rel, e in _manifest_entries(self.root).items() if self._is_file(rel)}
            self._remove_temps()
            self._start_manifest()
        except BaseException:
            self.release(completed=False)
            raise

    def _make_root(self) -> None:
        """Create the folder; a path that exists and is not a folder (or is a dangling link) is one line."""
        if self.root.is_symlink() and not self.root.is_dir():
            raise PermissionError(errno.EACCES, "is a dangling symbolic link; not written", str(self.root))
        if self.root.exists() and not self.root.is_dir():
            raise OutputFolderError(f"{self.root}: exists and is not a folder; the output folder (--out) must be a "
                                    "folder, new or one nccflow wrote into")
        parent = next((q for q in self.root.parents if q.exists()), None)
        if parent is not None and not parent.is_dir():
            raise OutputFolderError(f"{self.root}: {parent} is a file, not a folder; the output folder (--out) "
                                    "must lie in a folder")
        self._created = [q for q in (self.root, *self.root.parents) if not q.exists()]  # deepest first
        self.root.mkdir(parents=True, exist_ok=True)

    def _start_manifest(self) -> None:
        if self._journal is not None:
            self._journal.close()
        entries = {**self.earlier, **{rel: self._entry(rel) for rel in self.written}}
        text = "".join(json.dumps(entries[rel]) + "\n" for rel in sorted(entries))
        with _atomic_in(self._fd, self.root / MANIFEST, "w", True, "utf-8") as f:
            f.write(text)
        fd = os.open(MANIFEST, os.O_WRONLY | os.O_APPEND | os.O_CREAT | _NOFOLLOW, 0o644, dir_fd=self._fd)
        self._journal = open(fd, "a", encoding="utf-8")

    def _entry(self, rel: str) -> dict:
        entry = {"file": rel, "command": self.command}
        if self.source is not None:
            entry["source"] = self.source
        return {**entry, **self._meta.get(rel, {})}

    def forget_earlier(self) -> None:
        """The earlier outputs were moved away or deleted (a training run's ``--overwrite``): start the manifest
        afresh with what this command wrote, keeping the lock."""
        self.earlier = {}
        if self._fd is not None:
            self._start_manifest()

    def release(self, completed: bool = True) -> list[Path]:
        """Remove stale outputs (with ``overwrite``, after a completed command), flush the manifest and
        release the lock. A command that fails before writing anything (a checkpoint that does not load, a refused
        input) leaves the folder as it found it: the empty manifest it started is removed, and so are the folders
        it made (only while empty: a file someone else put there keeps them). Returns the stale files removed."""
        removed = []
        abandoned = not completed and not self.written
        try:
            if completed and self.overwrite and self._fd is not None:
                removed = self.remove_stale()
            if self._journal is not None:
                with contextlib.suppress(OSError):
                    self._journal.flush()
                    os.fsync(self._journal.fileno())
                if removed:
                    self._start_manifest()
                self._journal.close()
                self._journal = None
        finally:
            if self._fd is not None:
                if abandoned and self._new_manifest:
                    with contextlib.suppress(OSError):
                        if os.stat(MANIFEST, dir_fd=self._fd, follow_symlinks=False).st_size == 0:
                            os.unlink(MANIFEST, dir_fd=self._fd)
                os.close(self._fd)
                self._fd = None
            if self.locking:
                self.lock.release()
            if abandoned:
                for folder in self._created:
                    with contextlib.suppress(OSError):
                        folder.rmdir()
        return removed

    # ---- paths
    def _rel(self, path: str | os.PathLike) -> str:
        path = Path(path)
        if path.is_absolute():
            try:
                path = Path(os.path.abspath(path)).relative_to(os.path.abspath(self.root))
            except ValueError:
                raise PermissionError(errno.EACCES, f"outside the output folder {self.root}; nccflow writes only "
                                      "inside it", str(path)) from None
        elif self.root.parts and path.parts[:len(self.root.parts)] == self.root.parts:
            path = path.relative_to(self.root)
        return path.as_posix()

    def _is_file(self, rel: str) -> bool:
        p = self.root / rel
        return p.is_file() and not p.is_symlink() and self._inside(p)

    def _inside(self, path: Path) -> bool:
        root = self.root.resolve()
        parent = path.parent.resolve()
        return parent == root or root in parent.parents

    def claim(self, relative: Iterable[str | os.PathLike]) -> list[Path]:
        """Check every output ``root / rel`` before anything is written, create the folders, and return the
        paths. Raises FileExistsError (an output exists, without ``overwrite``) or PermissionError (a link or
        a path outside the folder), naming the file. Files this command already wrote are not clashes."""
        if self._fd is None:
            self._make_root()
        paths = list(dict.fromkeys(self.root / self._rel(rel) for rel in relative))  # each name counted once
        clash, links = [], []
        for path in paths:
            if path.is_symlink():
                links.append(path)
            elif path.exists() and self._rel(path) not in self.written:
                clash.append(path)
        outside = [p for p in paths if not self._inside(p)]
        if outside:
            raise PermissionError(f"{outside[0]}: leads outside the output folder {self.root} (through a link); "
                                  "nccflow writes only inside it")
        if links and not self.overwrite:
            raise PermissionError(f"{links[0]}: is a symbolic link ({len(links)} output name(s) are links); nccflow "
                                  "does not write through links (pass --overwrite to replace a link by a file)")
        if clash and not self.overwrite:
            raise FileExistsError(f"{clash[0]} exists ({len(clash)} output file(s) would be replaced); pass "
                                  "--overwrite to replace them")
        # --overwrite replaces what nccflow wrote and is unchanged since; anything else at an output's name (a user's
        # file, an output edited after nccflow wrote it) is kept as NAME.changed-N, never replaced
        for path in clash:
            if not self.owns(path):
                kept = keep_aside(path)
                log.warning("%s: not written by nccflow or changed since; kept as %s", path, kept.name)
        for link in links:
            link.unlink()
        for folder in {p.parent for p in paths}:
            folder.mkdir(parents=True, exist_ok=True)
            if not self._inside(folder / "x"):
                raise PermissionError(f"{folder}: leads outside the output folder {self.root}; not written")
        return paths

    # ---- writing
    @contextlib.contextmanager
    def atomic(self, path: str | os.PathLike, mode: str = "wb", encoding: str = "utf-8") -> Iterator[IO]:
        """:func:`atomic_write` of ``path`` (inside the folder; absolute, or relative to it) through the folder
        descriptor taken on entering, every folder below it opened without following links; the file is
        recorded in the manifest. An existing file is replaced only when nccflow wrote it and it is unchanged
        since (this command, or an earlier one by the manifest's size and sha256); with ``overwrite`` any other
        file there is kept as ``NAME.changed-N`` (:func:`keep_aside`) and a link there is replaced; without it,
        FileExistsError, also for one that appeared during the run."""
        rel = self._rel(path)
        shown = self.root / rel
        # claim() is the gate where the user is asked; here only what nccflow wrote (or was allowed to replace)
        # is replaced, never a file that appeared meanwhile or that the manifest does not list.
        replace = self.owns(rel) or rel in self.written
        if self.overwrite and not replace and (os.path.lexists(shown)):
            if shown.is_symlink():
                replace = True  # a link at an output's name is replaced by the file (its target is untouched)
            else:
                kept = keep_aside(shown)
                log.warning("%s: not written by nccflow or changed since; kept as %s", shown, kept.name)
        meta: dict = {}
        dir_fd = (_walk(self._fd, Path(rel).parent.parts, shown.parent, self.root) if self._fd is not None else
                  _open_folder(shown.parent, self.root))
        try:
            # The row goes to the manifest before the rename: a kill between the two leaves a row whose hash
            # matches the new file (nccflow's) or nothing there (the old file stays unowned), never a user's file.
            with _atomic_in(dir_fd, shown, mode, replace, encoding, meta, lambda m: self._journal_row(rel, m)) as f:
                yield f
        finally:
            os.close(dir_fd)
        self.record(rel, meta, journaled=True)

    def write_bytes(self, path: str | os.PathLike, data: bytes | str) -> Path:
        """Write ``data`` (bytes, or text as UTF-8) to ``path`` with :meth:`atomic`; returns the path."""
        with self.atomic(path, "w" if isinstance(data, str) else "wb") as f:
            f.write(data)
        return self.root / self._rel(path)

    def record(self, path: str | os.PathLike, meta: dict | None = None, journaled: bool = False) -> None:
        """Add a file this command wrote (by other means than :meth:`atomic`) to the manifest with its size and
        sha256 (``meta``, or read now); call it again after appending to a file (a log), so that the manifest
        holds its current content. A path that is not a regular file is not recorded."""
        rel = self._rel(path)
        if meta is None or not meta:
            meta = self._digest(rel)
            if meta is None:
                return
        if rel in self.written and self._meta.get(rel) == meta:
            return
        self.written.add(rel)
        self._meta[rel] = dict(meta)
        self._owned_cache.pop(rel, None)
        if not journaled:
            self._journal_row(rel, meta)

    def _journal_row(self, rel: str, meta: dict) -> None:
        if self._journal is not None:
            entry = {"file": rel, "command": self.command, **({"source": self.source} if self.source else {}), **meta}
            self._journal.write(json.dumps(entry) + "\n")
            self._journal.flush()

    def _digest(self, rel: str) -> dict | None:
        if self._fd is None:
            return _digest_at(None, self.root / rel)
        try:
            dir_fd = _walk(self._fd, Path(rel).parent.parts, self.root / rel, self.root)
        except OSError:
            return None
        try:
            return _digest_at(dir_fd, Path(rel).name)
        finally:
            os.close(dir_fd)

    def owns(self, path: str | os.PathLike) -> bool:
        """Whether nccflow wrote the file ``path`` (inside the folder) and it is unchanged since: this command
        wrote it, or the manifest lists it, with the size and sha256 it has now. A row without them (an older
        nccflow's, or one a user added) proves nothing; a link or a folder is never owned."""
        rel = self._rel(path)
        entry = self._meta.get(rel) or (self.earlier if self._fd is not None else _manifest_entries(self.root)).get(rel)
        if not entry or not isinstance(entry.get("size"), int) or not isinstance(entry.get("sha256"), str):
            return False
        try:
            st = os.lstat(self.root / rel)
        except OSError:
            return False
        if not stat.S_ISREG(st.st_mode) or st.st_size != entry["size"] or not self._inside(self.root / rel):
            return False
        key = (st.st_ino, st.st_size, st.st_mtime_ns, entry["sha256"])
        cached = self._owned_cache.get(rel)
        if cached is not None and cached[0] == key:
            return cached[1]
        meta = self._digest(rel)
        owned = meta is not None and meta["size"] == entry["size"] and meta["sha256"] == entry["sha256"]
        self._owned_cache[rel] = (key, owned)
        return owned

    def remove_owned(self, relative: Iterable[str | os.PathLike] | None = None,
                     first: Iterable[str | os.PathLike] = ()) -> tuple[list[Path], list[Path]]:
        """Delete the files (``relative``; by default every file the manifest lists) that the folder
        :meth:`owns`, those of ``first`` before the others (a marker, so that no half-emptied folder is
        trusted). Returns (removed, kept): kept are the listed files that exist but are not nccflow's as
        written (a user's, or changed since); they stay."""
        listed = self.earlier if self._fd is not None else _manifest_entries(self.root)
        names = [self._rel(p) for p in (relative if relative is not None else [*listed, *self.written])]
        order = [self._rel(p) for p in first]
        names = list(dict.fromkeys([*(n for n in order if n in names), *names]))
        removed, kept = [], []
        for rel in names:
            target = self.root / rel
            if not os.path.lexists(target):
                continue
            if self.owns(rel):
                target.unlink(missing_ok=True)
                removed.append(target)
                self.earlier.pop(rel, None)
                self.written.discard(rel)
                self._meta.pop(rel, None)
            else:
                kept.append(target)
        _remove_empty_folders(self.root, [self._rel(p) for p in removed])
        if removed and self._journal is not None:
            self._start_manifest()
        return removed, kept

    # ---- removing
    def _same_run(self, entry: dict) -> bool:
        return entry.get("command") == self.command and entry.get("source") == self.source

    def remove_stale(self, pattern: str | None = None, keep: Iterable[str | os.PathLike] = ()) -> list[Path]:
        """With ``overwrite``, delete the files an earlier run of this command on this source wrote (by the
        manifest) that match ``pattern`` (a glob relative to the root; all when None) and are neither in
        ``keep`` nor written by this command. A file the manifest does not list is never deleted. Returns what
        was removed."""
        if not self.overwrite:
            return []
        keep = {self._rel(p) for p in keep} | self.written
        listed = self.earlier if self._fd is not None else _manifest_entries(self.root)
        stale = [rel for rel, entry in sorted(listed.items()) if rel not in keep and self._same_run(entry)
                 and (pattern is None or Path(rel).match(pattern)) and self._is_file(rel) and self.owns(rel)]
        for rel in stale:
            (self.root / rel).unlink(missing_ok=True)
            self.earlier.pop(rel, None)
        _remove_empty_folders(self.root, stale)
        return [self.root / rel for rel in stale]

    def _remove_temps(self) -> None:
        folders = {Path(rel).parent for rel in self.earlier} | {Path(".")}
        for folder in folders:
            target = self.root / folder
            if target.is_symlink() or not target.is_dir():
                continue
            for p in target.iterdir():
                if not _TEMP_NAME.match(p.name) or p.is_symlink():
                    continue
                if p.is_file():
                    p.unlink(missing_ok=True)
                elif p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                log.warning("%s: removed the temporary file of an interrupted write", p)

    def staging(self, name: str) -> Path:
        """A new temporary folder in the output folder (removed on the next entry if left behind), for tools
        that write several files at once (ONNX and its external data); see :meth:`commit`."""
        path = self.root / f".{Path(name).name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
        path.mkdir(mode=0o700)
        return path

    def commit(self, staged: Path, last: str | None = None) -> list[Path]:
        """Move every file of the :meth:`staging` folder ``staged`` into the output folder under its own name
        (fsynced, renamed; ``last`` moved last, so that it never appears without its companions), record them
        and remove ``staged``. Replacing follows :meth:`atomic`'s rule."""
        files = sorted((p for p in staged.iterdir() if p.is_file() and not p.is_symlink()),
                       key=lambda p: (p.name == last, p.name))
        moved = []
        try:
            for p in files:
                with open(p, "rb") as f:
                    os.fsync(f.fileno())
                rel = self._rel(self.root / p.name)
                target = self.root / rel
                if os.path.lexists(target) and not (self.overwrite or self.owns(rel)):
                    raise FileExistsError(errno.EEXIST, "exists and was not written by nccflow (or changed since, or "
                                          "appeared while it ran); not replaced (--overwrite replaces it)", str(target))
                meta = _digest_at(None, p)
                os.replace(p, target)
                self.record(rel, meta)
                moved.append(target)
        finally:
            shutil.rmtree(staged, ignore_errors=True)
        return moved


def keep_aside(path: Path) -> Path:
    """Rename ``path`` (a file or a link) to the first free ``NAME.changed-N`` beside it and return the new path:
    how a file nccflow may not replace (it did not write it, or it changed since) is kept when an output must be
    written at its name. The new name is taken by a hard link, which cannot clobber, then the old one removed; a
    file system without hard links gets a rename to a name checked free."""
    for n in range(1, 10_000):
        target = path.with_name(f"{path.name}.changed-{n}")
        if target.exists() or target.is_symlink():
            continue
        try:
            os.link(path, target, follow_symlinks=False)
        except FileExistsError:
            continue
        except OSError as e:
            if not _link_unsupported(e):
                raise
            os.rename(path, target)
            return target
        os.unlink(path)
        return target
    raise FileExistsError(errno.EEXIST, "no free NAME.changed-N name to keep it under", str(path))


def _foreign_manifest(path: Path) -> bool:
    """Whether a file at the manifest's name is not a manifest: a link, or text none of whose lines is a row."""
    if path.is_symlink():
        return True
    if not path.is_file():
        return False
    lines = [line for line in path.read_text(encoding="utf-8", errors="replace").splitlines() if line.strip()]
    for line in lines:
        try:
            if isinstance(json.loads(line), dict) and "file" in json.loads(line):
                return False
        except ValueError:
            continue
    return bool(lines)


def _manifest_entries(folder: str | os.PathLike) -> dict[str, dict]:
    path = Path(folder) / MANIFEST
    if path.is_symlink() or not path.is_file():
        return {}
    entries = {}
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            entry = json.loads(line)
            rel = entry["file"]
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line
        if isinstance(rel, str) and rel and not Path(rel).is_absolute() and ".." not in Path(rel).parts:
            entries[rel] = entry
    return entries


def manifest_rows(folder: str | os.PathLike) -> dict[str, dict]:
    """The rows of ``folder``'s manifest by file (relative path): ``command``, ``source``, ``size``, ``sha256``
    as recorded (the last row of a file wins; a torn line is ignored). Empty when there is no manifest."""
    return _manifest_entries(folder)


def read_manifest(folder: str | os.PathLike) -> list[str]:
    """The files (relative paths) nccflow recorded as written into ``folder`` (its ``.nccflow-outputs.jsonl``;
    a torn last line is ignored). Empty when there is no manifest."""
    return list(_manifest_entries(folder))


def _remove_empty_folders(root: Path, removed: Iterable[str]) -> None:
    for rel in sorted({Path(r).parent for r in removed}, key=lambda p: -len(p.parts)):
        folder = root / rel
        while folder != root and folder.is_dir() and not folder.is_symlink():
            try:
                folder.rmdir()
            except OSError:
                break
            folder = folder.parent
