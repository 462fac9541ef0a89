"""Numeric precision and memory layout of the network: the float32 reference and the bfloat16 fast path.

``"float32"`` is the reference: every published number of this project is float32 unless it says otherwise.
``"bfloat16"`` runs the network with bfloat16 weights and activations in channels-last (NHWC) memory: oneDNN's
AMX / AVX-512-BF16 convolutions on recent x86 CPUs and the tensor cores of GPUs are several times faster in that
format (``benchmarks/speed.py``). The network keeps its flow estimates, warping grids and sampling in float32
(see :class:`nccflow.models.PWCFlow`), so only the features lose precision (8 mantissa bits); the effect on the
shipped models' benchmark errors is measured by ``benchmarks/precision_accuracy.py`` and stated in docs/performance.md.
Training under ``train.amp`` uses the same layout (:func:`channels_last`) with float32 master weights. Inference
runs channels-last in float32 too (:func:`inference_network`): faster on CPU as well, the same flows to rounding.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where it is used, so that the command line's --help lists the choices
    import torch
    from torch import Tensor, nn

__all__ = ["PRECISIONS", "PRECISION_CHOICES", "check_precision", "resolve_precision", "inference_network",
           "network_input", "channels_last", "fast_bfloat16"]

PRECISIONS = ("float32", "bfloat16")
# What a user may ask for: a precision, or "auto" (bfloat16 where the device runs it in hardware, else float32).
PRECISION_CHOICES = ("auto", *PRECISIONS)


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming the choices."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision to run at on ``device``: ``precision`` itself, or for ``"auto"`` bfloat16 where
    :func:`fast_bfloat16` holds (its effect on the shipped models' EPE on the real samples: at most 0.005 px on
    chairs and Sintel, up to 0.08 px on the KITTI pair, ``benchmarks/precision_accuracy.txt``) and float32
    elsewhere."""
    if precision not in PRECISION_CHOICES:
        raise ValueError(f"precision must be one of {PRECISION_CHOICES}, got {precision!r}")
    if precision == "auto":
        return "bfloat16" if fast_bfloat16(device) else "float32"
    return precision


# The CPU feature flags of bfloat16 arithmetic in hardware, as Linux's /proc/cpuinfo names them: x86 AVX-512-BF16
# and AMX, Arm's BF16 extension.
BF16_CPU_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def cpu_flags() -> frozenset[str] | None:
    """The feature flags the CPU reports (the ``flags`` or ``Features`` line of /proc/cpuinfo), None where that
    file cannot be read (not Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):
                    return frozenset(value.split())
    except OSError:
        return None
    return None


def fast_bfloat16(device: torch.device) -> bool:
    """Whether ``device`` has bfloat16 arithmetic in hardware: CUDA with bf16 support, or a CPU whose feature flags
    name AVX-512-BF16, AMX-BF16 or Arm BF16 (:data:`BF16_CPU_FLAGS`; where the flags cannot be read, oneDNN's
    answer). Elsewhere bfloat16 is emulated and slower than float32. oneDNN alone is not asked on Linux because
    it reports bfloat16 as supported on any AVX-512 CPU, where it emulates it."""
    import torch

    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        flags = cpu_flags()
        if flags is not None:
            return bool(flags & BF16_CPU_FLAGS)
        try:
            return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):  # a torch build without that (private) query
            return False
    return False


def channels_last(module: nn.Module) -> nn.Module:
    """``module`` with its 4-D weights in channels-last memory format (in place; values unchanged)."""
    import torch

    return module.to(memory_format=torch.channels_last)


def inference_network(model: nn.Module, precision: str) -> nn.Module:
    """The module to run for inference at ``precision``: a channels-last copy of ``model`` in eval mode, in
    bfloat16 for ``"bfloat16"`` (``model`` is left as it is, the master copy). Channels-last is also faster in
    float32: on this project's 2-core CPU ``footage-cpu``'s network (the architecture of both shipped models) takes
    0.69-0.80x the time it takes in the contiguous layout, flows equal to 1e-5 px (``benchmarks/layout.txt``)."""
    import torch

    copied = copy.deepcopy(model)
    if check_precision(precision) == "bfloat16":
        copied = copied.to(torch.bfloat16)
    return channels_last(copied).eval()


def network_input(x: Tensor, network: nn.Module) -> Tensor:
    """(B, C, H, W) images in the dtype and memory format of ``network``'s first weight (a no-op for a
    float32 contiguous network)."""
    import torch

    weight = next(network.parameters(), None)
    if weight is None:  # a network without weights (a test double, a classical method) takes float32 as given
        return x
    if weight.dim() == 4 and weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous():
        x = x.contiguous(memory_format=torch.channels_last)
    return x.to(weight.dtype)
