"""Export a trained network to ONNX (opset >= 16, needed for ``grid_sample``) and TorchScript, and verify
the exported model against PyTorch on a random pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

__all__ = ["FlowOnly", "export_onnx", "export_torchscript"]


class FlowOnly(nn.Module):
    """Wraps a network to return only its full-resolution flow, (B, 2, H, W), for deployment."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model.eval()

    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        flow = self.model(image1, image2)[0]
        h, w = image1.shape[-2:]
        up = nn.functional.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False)
        scale = torch.stack([torch.tensor(w / flow.shape[-1]), torch.tensor(h / flow.shape[-2])]).view(1, 2, 1, 1)
        return up * scale.to(up.dtype)


def export_onnx(model: nn.Module, path: str | Path, size: tuple[int, int] = (384, 512), opset: int = 17) -> dict:
    """Export to ONNX at a fixed input size; verify with onnxruntime when it is installed.

    Returns ``{"path", "max_abs_diff"}`` (the difference is None without onnxruntime).
    """
    if opset < 16:
        raise ValueError(f"ONNX opset must be >= 16 (grid_sample), got {opset}")
    wrapper = FlowOnly(model)
    x1, x2 = torch.rand(1, 3, *size), torch.rand(1, 3, *size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(wrapper, (x1, x2), str(path), input_names=["image1", "image2"], output_names=["flow"],
                      opset_version=opset, dynamo=False)
    diff = None
    try:
        import onnxruntime as ort
    except ImportError:
        return {"path": path, "max_abs_diff": None}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"image1": x1.numpy(), "image2": x2.numpy()})[0]
    with torch.no_grad():
        ref = wrapper(x1, x2).numpy()
    diff = float(np.abs(got - ref).max())
    return {"path": path, "max_abs_diff": diff}


def export_torchscript(model: nn.Module, path: str | Path, size: tuple[int, int] = (384, 512)) -> dict:
    """Trace to TorchScript and verify against eager PyTorch; returns ``{"path", "max_abs_diff"}``."""
    wrapper = FlowOnly(model)
    x1, x2 = torch.rand(1, 3, *size), torch.rand(1, 3, *size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        traced = torch.jit.trace(wrapper, (x1, x2), check_trace=False)
        traced.save(str(path))
        loaded = torch.jit.load(str(path))
        diff = float((loaded(x1, x2) - wrapper(x1, x2)).abs().max())
    return {"path": path, "max_abs_diff": diff}
