"""nccflow checkpoints: plain data (tensors, numbers, strings, lists, dicts) loaded with
``torch.load(weights_only=True)``, so that a checkpoint from a stranger cannot run code.

Layout: {"format": "nccflow-checkpoint", "format_version": 1, "nccflow_version", "model": {"name",
"options"}, "state_dict", and for training checkpoints "optimizer", "scheduler", "step", "rng", "config",
"metrics"}. Files are written to a temporary file in the same folder, then renamed, so a crash never leaves
a half-written checkpoint in place of a good one.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import torch
from torch import nn

from ..core.outputs import atomic_write
from ..core.version import __version__
from .registry import build_model, upgrade_options

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "model_from_checkpoint", "check_weights",
           "plain_data", "resolve_checkpoint", "training_size", "FORMAT", "WEIGHTS"]

FORMAT = "nccflow-checkpoint"
FORMAT_VERSION = 1
# The weights that ship with the package: ``WEIGHTS/<name>.pt`` is the shipped model ``name``
# (:data:`nccflow.inference.shipped.SHIPPED_MODELS` describes each).
WEIGHTS = Path(__file__).parents[1] / "weights"


class CheckpointError(ValueError):
    """A file is not an nccflow checkpoint, is corrupt, or comes from an incompatible version."""


def resolve_checkpoint(checkpoint: str | os.PathLike) -> Path:
    """The file of a checkpoint given as a path or as a shipped model's name: a bare name (no folder, no suffix)
    of a file ``<name>.pt`` in :data:`WEIGHTS` is that file, even where a path of that name exists; anything else
    is the path itself (checked when it is loaded)."""
    text = os.fspath(checkpoint)
    if text and "/" not in text and os.sep not in text and not Path(text).suffix and (WEIGHTS / f"{text}.pt").is_file():
        return WEIGHTS / f"{text}.pt"
    return Path(checkpoint)


def training_size(config: dict | None) -> tuple[int, int] | None:
    """The (H, W) a network was trained at when its pairs were resized to one size (``resize_to``), from its
    training configuration as plain data (a checkpoint's ``config`` entry, :meth:`TrainConfig.to_dict`); None when
    it trained at the frames' own scale (crops of native frames, as the ``footage`` preset does, are not a size to
    resize to) or there is no configuration."""
    geometric = (config or {}).get("augment", {}).get("geometric", {})
    size = geometric.get("resize_to")
    return (int(size[0]), int(size[1])) if size else None


def save_checkpoint(path: str | os.PathLike, model_name: str, model_options: dict, state_dict: dict,
                    folder=None, **extra) -> Path:
    """Atomically write a checkpoint (temporary file + fsync + rename, :func:`nccflow.core.outputs.atomic_write`;
    through ``folder``, an :class:`~nccflow.core.outputs.OutputFolder`, when given, which records it in the folder's
    manifest). ``extra`` entries must be plain data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "nccflow_version": __version__,
               "model": {"name": model_name, "options": plain_data(model_options)}, "state_dict": state_dict,
               **extra}
    # A full disk is one DiskFullError naming the file (torch.save itself wraps it in a RuntimeError).
    with (folder.atomic(path) if folder is not None else atomic_write(path)) as f:
        torch.save(payload, f)
    return path


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load and validate a checkpoint as plain data; raises :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights_only" in str(e) or "global" in str(e).lower():
            # torch's message suggests allow-listing the object, which would run the file's code: say what it is.
            raise CheckpointError(f"{path}: the file holds Python code or objects (not only tensors and plain "
                                  "data) and was not loaded; nccflow checkpoints are data only, so this one was "
                                  "not written by nccflow or has been tampered with") from None
        raise CheckpointError(f"{path}: not a readable nccflow checkpoint (expected a file written by nccflow; "
                              f"{type(e).__name__})") from e
    except Exception as e:  # zip errors, truncated files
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


def check_weights(model: nn.Module, state_dict: dict, path: str | os.PathLike = "<checkpoint>") -> None:
    """Raise :class:`CheckpointError` unless ``state_dict`` has exactly the tensors (names and shapes) of
    ``model`` (which may live on the ``meta`` device: nothing is allocated)."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state_dict.items() if isinstance(v, torch.Tensor)}
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    wrong = [k for k in expected if k in got and expected[k] != got[k]]
    if missing or extra or wrong:
        what = (f"{wrong[0]} is {list(got[wrong[0]])} in the file but {list(expected[wrong[0]])} for its options"
                if wrong else f"missing {missing[:3]}" if missing else f"unexpected {extra[:3]}")
        raise CheckpointError(f"{path}: its weights do not match the network its options describe ({what})")


def model_from_checkpoint(data: dict, path: str | os.PathLike = "<checkpoint>") -> nn.Module:
    """Rebuild the network of a loaded checkpoint and load its weights. The options are checked against the
    weights' shapes on the ``meta`` device first, so absurd options (``channels=30000``) allocate nothing."""
    spec = data["model"]
    try:
        options = upgrade_options(spec["name"], spec.get("options", {}), data.get("nccflow_version"))
        with torch.device("meta"):
            check_weights(build_model(spec["name"], **options), data["state_dict"], path)
        model = build_model(spec["name"], **options)
        model.load_state_dict(data["state_dict"])
    except (ValueError, TypeError, RuntimeError, KeyError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise CheckpointError(f"{path}: its model {spec!r} does not match this nccflow ({e})") from e
    return model


def plain_data(obj, strict: bool = True):
    """``obj`` as plain data (dicts with string keys, lists, numbers, strings, None); tuples become lists.
    With ``strict``, anything else is a TypeError (a checkpoint must not hold objects)."""
    if isinstance(obj, dict):
        return {str(k): plain_data(v, strict) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_data(v, strict) for v in obj]
    if not strict or obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"checkpoint entries must be plain data, got {type(obj).__name__}")
