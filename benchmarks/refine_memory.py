"""Peak memory of the variational refinement (:func:`nccflow.inference.refinement.refine_flow`) per input pixel.

Each size runs in a fresh process: one random pair and flow of that size are made, then refined once; the growth
of the peak resident set across the refinement, divided by the pixel count, is what
``nccflow.inference.infer.REFINE_BYTES_PER_PIXEL`` rounds up. Also the refinement's wall time at each size.

    python benchmarks/refine_memory.py

Output committed beside it: ``benchmarks/refine_memory.txt`` (this machine).
"""

from __future__ import annotations

import platform
import subprocess
import sys

CHILD = """
import resource, sys, time, torch
from nccflow.inference.refinement import refine_flow
h, w = int(sys.argv[1]), int(sys.argv[2])
a, b, f = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w), torch.randn(1, 2, h, w)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
refine_flow(a, b, f)
seconds = time.perf_counter() - t0
grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
print(f"{h}x{w}: peak resident set +{grown / 2**20:.0f} MiB = {grown / (h * w):.0f} B per input pixel; {seconds:.2f} s")
"""


def main() -> None:
    import torch

    print(f"machine: {platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    for h, w in ((448, 1024), (1000, 1000), (2000, 2000), (3000, 3000)):
        out = subprocess.run([sys.executable, "-c", CHILD, str(h), str(w)], capture_output=True, text=True, check=True)
        print(out.stdout.strip(), flush=True)


if __name__ == "__main__":
    main()
