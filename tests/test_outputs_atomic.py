"""The atomic-write API every command writes through (nccflow.core.outputs.atomic_write): a temporary name in the
target folder, opened without following links, fsynced and renamed; a full disk is one error naming the file."""

import os
import subprocess
import sys

import pytest

from nccflow.core.outputs import DiskFullError, atomic_write, write_atomic


def test_atomic_write_replaces_whole_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "a.txt"
    write_atomic(target, "old")
    with pytest.raises(KeyError):
        with atomic_write(target, "w") as f:
            f.write("half of the new")
            raise KeyError("killed half-way")
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["a.txt"]
    write_atomic(target, b"new")
    assert target.read_bytes() == b"new" and os.listdir(tmp_path) == ["a.txt"]


def test_no_overwrite_refuses_a_file_that_appeared_meanwhile(tmp_path):
    target = tmp_path / "a.txt"
    with pytest.raises(FileExistsError, match="a.txt"):
        with atomic_write(target, "w", overwrite=False) as f:
            f.write("mine")
            target.write_text("someone else's")
    assert target.read_text() == "someone else's" and os.listdir(tmp_path) == ["a.txt"]


def test_a_link_made_inside_the_output_folder_is_not_followed(tmp_path):
    root, outside = tmp_path / "out", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (root / "sub").symlink_to(outside)
    with pytest.raises(PermissionError, match="symbolic link"):
        write_atomic(root / "sub" / "x.flo", b"x", root=root)
    victim = outside / "victim"
    victim.write_text("precious")
    (root / "x.flo").symlink_to(victim)
    write_atomic(root / "x.flo", b"x", root=root)  # the link itself is replaced, its target untouched
    assert victim.read_text() == "precious" and not (root / "x.flo").is_symlink()
    with pytest.raises(PermissionError, match="outside the output folder"):
        write_atomic(outside / "y", b"x", root=root)


def test_real_file_size_limit_is_one_error_naming_the_file(tmp_path):
    target = tmp_path / "big.bin"
    target.write_bytes(b"earlier")
    code = ("import sys\nfrom nccflow.core.outputs import write_atomic\n"
            f"write_atomic({str(target)!r}, b'x' * 200_000)\n")
    r = subprocess.run(["bash", "-c", f"ulimit -f 16; exec {sys.executable} -c \"$0\"", code],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "DiskFullError" in r.stderr and str(target) in r.stderr, r.stderr
    assert "file-size limit" in r.stderr
    assert target.read_bytes() == b"earlier" and os.listdir(tmp_path) == ["big.bin"]
    assert issubclass(DiskFullError, OSError)
