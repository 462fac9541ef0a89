"""nccflow checkpoints: plain data (tensors, numbers, strings, lists, dicts) loaded with
``torch.load(weights_only=True)``, so that a checkpoint from a stranger cannot run code.

Layout: {"format": "nccflow-checkpoint", "format_version": 1, "nccflow_version", "model": {"name",
"options"}, "state_dict", and for training checkpoints "optimizer", "scheduler", "step", "rng", "config",
"metrics"}. Files are written to a temporary file in the same folder, then renamed, so a crash never leaves
a half-written checkpoint in place of a good one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from torch import nn

from . import __version__
from .models import build_model, upgrade_options

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "model_from_checkpoint", "FORMAT"]

FORMAT = "nccflow-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A file is not an nccflow checkpoint, is corrupt, or comes from an incompatible version."""


def save_checkpoint(path: str | os.PathLike, model_name: str, model_options: dict, state_dict: dict,
                    **extra) -> Path:
    """Atomically write a checkpoint (temporary file + rename). ``extra`` entries must be plain data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "nccflow_version": __version__,
               "model": {"name": model_name, "options": _plain(model_options)}, "state_dict": state_dict,
               **extra}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load and validate a checkpoint as plain data; raises :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # unpickling errors, zip errors, truncated files
        raise CheckpointError(f"{path}: not a readable nccflow checkpoint "
                              f"(expected a file written by nccflow; {type(e).__name__}: {e})") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an nccflow checkpoint (no 'format': '{FORMAT}' entry; "
                              "a bare state_dict or another tool's file?)")
    if data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {data.get('format_version')} written by "
                              f"nccflow {data.get('nccflow_version')}; this nccflow {__version__} reads "
                              f"version {FORMAT_VERSION}")
    for key in ("model", "state_dict"):
        if key not in data:
            raise CheckpointError(f"{path}: checkpoint lacks its '{key}' entry")
    return data


def model_from_checkpoint(data: dict, path: str | os.PathLike = "<checkpoint>") -> nn.Module:
    """Rebuild the network of a loaded checkpoint and load its weights."""
    spec = data["model"]
    try:
        options = upgrade_options(spec["name"], spec.get("options", {}), data.get("nccflow_version"))
        model = build_model(spec["name"], **options)
        model.load_state_dict(data["state_dict"])
    except (ValueError, TypeError, RuntimeError, KeyError) as e:
        raise CheckpointError(f"{path}: its model {spec!r} does not match this nccflow ({e})") from e
    return model


def _plain(obj):
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"checkpoint entries must be plain data, got {type(obj).__name__}")
