"""The one policy of every command that writes results (infer, eval, export, synth, submit).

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

import os
from collections.abc import Iterable
from pathlib import Path

__all__ = ["OutputFolder"]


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
