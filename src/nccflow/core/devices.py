"""Devices: a torch device from the name a user gives, and the memory this process may still allocate on it."""

from __future__ import annotations

import torch

__all__ = ["device_from_name", "available_memory"]


def device_from_name(name: str) -> torch.device:
    """``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N`` or ``mps`` as a torch device; a device
    this build cannot use is a ``ValueError`` naming it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device {name!r}: not a device (expected auto, cpu, cuda, cuda:N or mps)") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r}: this PyTorch has no usable CUDA (build {torch.__version__}); use 'cpu'")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    if device.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device {name!r}: unsupported (expected auto, cpu, cuda, cuda:N or mps)")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {name!r}: MPS is not available here; use 'cpu'")
    return device


def available_memory(device=None) -> int | None:
    """Bytes this process may still allocate on ``device`` (None where unknown): a CUDA device's free memory;
    on the CPU the system's available memory, within this process's address-space limit (``ulimit -v``)."""
    if getattr(device, "type", "cpu") == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    free = None
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        free = int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        pass
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/status") as f:
                used = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
            free = soft - used if free is None else min(free, soft - used)
    except (ImportError, OSError, StopIteration, ValueError):
        pass
    return None if free is None else max(free, 0)
