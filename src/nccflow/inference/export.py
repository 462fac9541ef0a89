"""Export a trained network for deployment, each export checked numerically against eager PyTorch on the
device the model is on:

* :func:`export_program`: ``torch.export`` (an ``ExportedProgram`` saved as ``.pt2``, loaded back with
  ``torch.export.load``), the successor of TorchScript in torch 2.x;
* :func:`export_onnx`: ONNX (opset >= 16, needed for ``grid_sample``) with the ``torch.export``-based exporter
  when ``onnxscript`` is installed, else with the older TorchScript-based one; checked with onnxruntime;
* :func:`export_torchscript`: TorchScript tracing (deprecated by torch 2.13; kept for older runtimes).

Every export is written into a temporary folder beside its target (ONNX may write an external-data sidecar
``NAME.onnx.data`` beside the model), checked from there, and only then renamed into place, the main file last
(:meth:`nccflow.core.outputs.OutputFolder.commit`): a failed or killed export leaves no half-written file, and an
``OutputFolder`` given as ``folder`` records the files in its manifest.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..core.outputs import OutputFolder
from ..models.fitting import fit_to_network

__all__ = ["FlowOnly", "check_export_size", "export_program", "export_onnx", "export_torchscript", "onnx_opsets",
           "ONNX_MIN_OPSET"]

ONNX_MIN_OPSET = 16  # grid_sample


def onnx_opsets() -> range:
    """The ONNX opsets this torch can export the network to: from 16 (``grid_sample``) to the newest its
    exporter writes (the ``torch.export``-based one with onnxscript, else the older TorchScript-based one)."""
    from torch.onnx import _constants

    dynamo = importlib.util.find_spec("onnxscript") is not None
    top = getattr(_constants, "ONNX_MAX_OPSET" if dynamo else "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", 18)
    return range(ONNX_MIN_OPSET, int(top) + 1)


@contextlib.contextmanager
def _staged(path: Path, folder: OutputFolder | None):
    """A path of ``path``'s name in a temporary folder beside it; on success its folder's files are moved into
    ``path``'s folder (``path`` last), through ``folder`` when given."""
    path = Path(path)
    if folder is None:
        folder = OutputFolder(path.parent, overwrite=True, command="export")
        path.parent.mkdir(parents=True, exist_ok=True)
    stage = folder.staging(path.name)
    try:
        yield stage / path.name
        folder.commit(stage, last=path.name)
    finally:
        if os.path.lexists(stage):
            shutil.rmtree(stage, ignore_errors=True)


class FlowOnly(nn.Module):
    """Wraps a network to return only its full-resolution flow, (B, 2, H, W) in pixels, for deployment: the
    network's finest flow brought back to the input by :class:`nccflow.models.fitting.Fit` (the export size is a
    multiple of the network's, so nothing is padded or resized on the way in)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model.eval()
        self.eval()

    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        fit = fit_to_network(*image1.shape[-2:], self.model.multiple)
        return fit.flow(self.model(image1, image2)[0])


def _inputs(model: nn.Module, size: tuple[int, int]):
    device = next(model.parameters()).device
    g = torch.Generator().manual_seed(0)
    x1, x2 = torch.rand(1, 3, *size, generator=g), torch.rand(1, 3, *size, generator=g)
    return device, x1.to(device), x2.to(device)


def check_export_size(model: nn.Module, size: tuple[int, int]) -> None:
    """ValueError unless ``size`` = (H, W) are two positive multiples of the network's ``multiple`` (the
    :class:`~nccflow.models.FlowNetwork` contract; an exported program runs at one fixed size, unfitted)."""
    m = model.multiple
    if len(size) != 2 or min(size) < 1 or size[0] % m or size[1] % m:
        raise ValueError(f"export size must be two positive multiples of {m} (H W), got {list(size)}")


def export_program(model: nn.Module, path: str | Path, size: tuple[int, int] = (384, 512),
                   folder: OutputFolder | None = None) -> dict:
    """``torch.export`` the flow network at a fixed input size to ``path`` (``.pt2``), reload it and compare
    with eager PyTorch on the model's device. Returns ``{"path", "max_abs_diff", "device"}`` (px)."""
    check_export_size(model, size)
    wrapper = FlowOnly(model)
    device, x1, x2 = _inputs(model, size)
    path = Path(path)
    with torch.no_grad(), _staged(path, folder) as staged:
        program = torch.export.export(wrapper, (x1, x2))
        torch.export.save(program, str(staged))
        loaded = torch.export.load(str(staged)).module()
        diff = float((loaded(x1, x2) - wrapper(x1, x2)).abs().max())
    return {"path": path, "max_abs_diff": diff, "device": str(device)}


def export_onnx(model: nn.Module, path: str | Path, size: tuple[int, int] = (384, 512), opset: int = 18,
                folder: OutputFolder | None = None) -> dict:
    """Export to ONNX at a fixed input size; verify with onnxruntime when it is installed (its CUDA provider
    when the model is on CUDA and the provider exists, else the CPU one), against PyTorch on the model's device.

    Returns ``{"path", "max_abs_diff", "device", "exporter", "opset"}``; the difference is None without
    onnxruntime. An opset outside :func:`onnx_opsets`, or a model the exporter wrote at another opset than the
    one asked for, is a ValueError (and nothing is left at ``path``).
    """
    allowed = onnx_opsets()
    if opset not in allowed:
        raise ValueError(f"ONNX opset must be between {allowed.start} (grid_sample) and {allowed.stop - 1} (the "
                         f"newest this torch's exporter writes), got {opset}")
    check_export_size(model, size)
    wrapper = FlowOnly(model)
    device, x1, x2 = _inputs(model, size)
    path = Path(path)
    dynamo = importlib.util.find_spec("onnxscript") is not None
    result = {"path": path, "max_abs_diff": None, "device": str(device),
              "exporter": "torch.export" if dynamo else "torchscript (onnxscript not installed)"}
    with _staged(path, folder) as staged:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(wrapper, (x1, x2), str(staged), input_names=["image1", "image2"],
                              output_names=["flow"], opset_version=opset, dynamo=dynamo,
                              **({"verbose": False} if dynamo else {}))
            ref = wrapper(x1, x2).cpu().numpy()
        written = _onnx_opset(staged)
        if written is not None and written != opset:
            raise ValueError(f"{path}: the ONNX exporter wrote opset {written}, not the requested {opset}; not "
                             f"written (ask for --opset {written})")
        result["opset"] = written if written is not None else opset
        try:
            import onnxruntime as ort
        except ImportError:
            return result
        providers = ["CPUExecutionProvider"]
        if device.type == "cuda" and "CUDAExecutionProvider" in ort.get_available_providers():
            providers.insert(0, "CUDAExecutionProvider")
        session = ort.InferenceSession(str(staged), providers=providers)
        got = session.run(None, {"image1": x1.cpu().numpy(), "image2": x2.cpu().numpy()})[0]
        result["max_abs_diff"] = float(np.abs(got - ref).max())
    return result


def _onnx_opset(path: Path) -> int | None:
    """The default-domain opset an ONNX file declares (None without the onnx package)."""
    try:
        import onnx
    except ImportError:
        return None
    model = onnx.load(str(path), load_external_data=False)
    return next((int(o.version) for o in model.opset_import if o.domain in ("", "ai.onnx")), None)


def export_torchscript(model: nn.Module, path: str | Path, size: tuple[int, int] = (384, 512),
                       folder: OutputFolder | None = None) -> dict:
    """Trace to TorchScript (deprecated in torch 2.13) and verify against eager PyTorch on the model's device;
    returns ``{"path", "max_abs_diff", "device"}``."""
    check_export_size(model, size)
    wrapper = FlowOnly(model)
    device, x1, x2 = _inputs(model, size)
    path = Path(path)
    with torch.no_grad(), warnings.catch_warnings(), _staged(path, folder) as staged:
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(wrapper, (x1, x2), check_trace=False)
        traced.save(str(staged))
        loaded = torch.jit.load(str(staged), map_location=device)
        diff = float((loaded(x1, x2) - wrapper(x1, x2)).abs().max())
    return {"path": path, "max_abs_diff": diff, "device": str(device)}
