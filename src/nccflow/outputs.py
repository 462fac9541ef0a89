"""The one policy of every command that writes results (train, infer, eval, export, synth, submit, demo).

* Every output is written atomically (:func:`atomic_write`): into a temporary name in the target folder,
  opened with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (never through a link, never onto an existing file), fsynced,
  then renamed onto its final name. A killed command or a full disk leaves the previous file (or none), never
  a truncated one; the temporary file is removed on any error.
* A full disk, a quota or the file-size limit (``ulimit -f``) is one :class:`DiskFullError` naming the file.
* An existing file is never replaced unless the user asked for it (``--overwrite``); the refusal comes
  before any work and names the first file and how many would be replaced.
* With ``--overwrite`` a command replaces exactly the files it writes, and removes the files it wrote on an
  earlier run that this run would not write again (:meth:`OutputFolder.remove_stale`), so no stale result is
  left beside the new ones.
* Writes never follow a symbolic link: a link at an output name (dangling or not) is refused, or with
  ``--overwrite`` replaced by a regular file; an output whose folder resolves outside the output folder is
  refused.
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import secrets
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

__all__ = ["OutputFolder", "DiskFullError", "atomic_write", "write_atomic", "TEMP_SUFFIX"]

TEMP_SUFFIX = ".tmp"  # temporary names are ``.<final name>.<random>.tmp`` in the final folder
_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_DIRECTORY = getattr(os, "O_DIRECTORY", 0)


class DiskFullError(OSError):
    """An output could not be written for lack of room: a full disk, a quota or the file-size limit
    (``ulimit -f``). ``filename`` is the output's final name; nothing was left under that name or a
    temporary one (an earlier file of that name is intact)."""

    def __init__(self, path: str | os.PathLike, cause: OSError) -> None:
        what = {errno.EFBIG: "file too large for the file-size limit (ulimit -f)",
                errno.EDQUOT: "disk quota exceeded"}.get(cause.errno, "no space left on the device")
        super().__init__(cause.errno, f"not written: {what}; earlier outputs are intact", str(path))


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
        for part in rel.parts:
            if part in ("..", "."):
                raise PermissionError(errno.EACCES, f"leads outside the output folder {root}", str(folder))
            try:
                nxt = os.open(part, os.O_RDONLY | _DIRECTORY | _NOFOLLOW, dir_fd=fd)
            except OSError as e:
                if e.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise PermissionError(errno.EACCES, "is a symbolic link (or not a folder) inside the output "
                                          "folder; nccflow does not write through links", str(folder)) from None
                raise
            os.close(fd)
            fd = nxt
    except BaseException:
        os.close(fd)
        raise
    return fd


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
        DiskFullError: no room (ENOSPC, EFBIG, EDQUOT), naming ``path``.
        PermissionError: ``path`` leads through a link below ``root`` or outside it.

    Example::

        with atomic_write(out / "results.json", "w", root=out) as f:
            json.dump(results, f)
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write: mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    if not path.name or path.name in (".", ".."):
        raise IsADirectoryError(errno.EISDIR, "not a file name", str(path))
    root = None if root is None else Path(root)
    dir_fd = _open_folder(path.parent, root)
    temp = f".{path.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
    done = False
    try:
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o644,
                     dir_fd=dir_fd)
        try:
            with open(fd, "wb", closefd=True) as raw:
                f = io.TextIOWrapper(raw, encoding=encoding, newline="") if mode == "w" else raw
                yield f
                f.flush()
                os.fsync(raw.fileno())
                if mode == "w":
                    f.detach()
            if overwrite:
                os.replace(temp, path.name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
            else:
                try:
                    os.link(temp, path.name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd, follow_symlinks=False)
                except FileExistsError:
                    raise FileExistsError(errno.EEXIST, "exists (pass --overwrite to replace it)", str(path)) from None
                os.unlink(temp, dir_fd=dir_fd)
            done = True
            with contextlib.suppress(OSError):
                os.fsync(dir_fd)
        except OSError as e:
            if e.errno in _FULL:
                raise DiskFullError(path, e) from e
            raise
        finally:
            if not done:
                with contextlib.suppress(OSError):
                    os.unlink(temp, dir_fd=dir_fd)
    finally:
        os.close(dir_fd)


def write_atomic(path: str | os.PathLike, data: bytes | str, *, root: str | os.PathLike | None = None,
                 overwrite: bool = True) -> Path:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` with :func:`atomic_write`; returns ``path``."""
    with atomic_write(path, "w" if isinstance(data, str) else "wb", root=root, overwrite=overwrite) as f:
        f.write(data)
    return Path(path)


class OutputFolder:
    """An output folder and the files a command will write into it.

    Args:
        root: the folder (created by :meth:`claim` if missing).
        overwrite: whether existing outputs (and links at output names) may be replaced.
    """

    def __init__(self, root: str | os.PathLike, overwrite: bool = False) -> None:
        self.root = Path(root)
        self.overwrite = overwrite

    def _inside(self, path: Path) -> bool:
        root = self.root.resolve()
        parent = path.parent.resolve()
        return parent == root or root in parent.parents

    def claim(self, relative: Iterable[str | os.PathLike]) -> list[Path]:
        """Check every output ``root / rel`` before anything is written, create the folders, and return the
        paths. Raises FileExistsError (an output exists, without ``overwrite``) or PermissionError (a link or
        a path outside the folder), naming the file."""
        paths = [self.root / rel for rel in relative]
        clash, links = [], []
        for path in paths:
            if path.is_symlink():
                links.append(path)
            elif path.exists():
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
        for link in links:
            link.unlink()
        for folder in {p.parent for p in paths}:
            folder.mkdir(parents=True, exist_ok=True)
            if not self._inside(folder / "x"):
                raise PermissionError(f"{folder}: leads outside the output folder {self.root}; not written")
        return paths

    def remove_stale(self, pattern: str, keep: Iterable[Path]) -> list[Path]:
        """With ``overwrite``, delete the files matching ``pattern`` (a glob relative to the root) that are not
        in ``keep`` (what this run writes): results of an earlier, larger run. Returns what was removed."""
        if not self.overwrite:
            return []
        keep = {Path(p).resolve() for p in keep}
        stale = [p for p in self.root.glob(pattern) if p.is_file() and not p.is_symlink() and p.resolve() not in keep]
        for path in stale:
            path.unlink()
        return stale
