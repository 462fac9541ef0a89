"""Shared timing and memory helpers for the benchmark scripts (not part of the package)."""

from __future__ import annotations

import resource
import subprocess
import sys
import time

import torch


def time_call(fn, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time in seconds of ``fn()`` after ``warmup`` calls (CUDA synchronised)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]


def _vm_hwm_kib() -> float:
    # VmHWM belongs to the current address space: unlike ru_maxrss it is not inherited across fork/exec
    # from a parent that already used a lot of memory.
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def peak_rss_growth(fn) -> float:
    """MiB by which the process's peak resident set grows while running ``fn()``.

    Meaningful in a fresh process that has only built its inputs (see :func:`measure_in_subprocess`);
    CPU only (on CUDA use torch.cuda.max_memory_allocated).
    """
    before = _vm_hwm_kib()
    fn()
    return (_vm_hwm_kib() - before) / 1024


def measure_in_subprocess(script: str, *args: str) -> float:
    """Run ``python script --memory-case ... args`` in a fresh interpreter; it prints one float (MiB)."""
    out = subprocess.run([sys.executable, script, *args], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])
