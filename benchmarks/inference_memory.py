"""Peak memory of footage-cpu's default inference against the estimate the commands size their batches by
(:func:`nccflow.inference.infer.inference_memory`).

Each size runs in a fresh process: the shipped model is loaded with its default settings, one smooth random pair of
that size is made, a small pair is predicted first (to load the libraries imported on first use), then the pair;
the growth of the peak resident set across the prediction is
compared with the estimate for that batch (one pair, and a batch of four). The estimate should not fall below what was measured (the commands
refuse a pair, or shrink a batch, by it).

    python benchmarks/inference_memory.py

Output committed beside it: ``benchmarks/inference_memory.txt`` (this machine).
"""

from __future__ import annotations

import platform
import subprocess
import sys

CHILD = """
import resource, sys, time, torch
import torch.nn.functional as F
import nccflow
from nccflow.inference.infer import inference_memory
h, w, n = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
est = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32")
g = torch.Generator().manual_seed(0)
small = torch.rand(n, 3, h // 16, w // 16, generator=g)
x1 = F.interpolate(small, size=(h, w), mode="bilinear", align_corners=False)
x2 = torch.roll(x1, (3, -5), (-2, -1))
est.predict_batch(x1[..., :64, :96], x2[..., :64, :96])  # loads the lazily imported libraries (OpenCV, scikit-image)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
est.predict_batch(x1, x2)
seconds = time.perf_counter() - t0
grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
estimate = inference_memory(est, h, w, n)
print(f"{n} x {h}x{w}: peak resident set +{grown / 2**20:.0f} MiB ({grown / (n * h * w):.0f} B per input pixel); "
      f"estimate {estimate / 2**20:.0f} MiB ({estimate / (n * h * w):.0f} B per input pixel), "
      f"estimate / measured {estimate / grown:.2f}; {seconds:.2f} s")
"""


def main() -> None:
    import torch

    import nccflow

    est = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32")
    print(f"machine: {platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"nccflow {nccflow.__version__}")
    print(f"settings: {est.settings}")
    for n, h, w in ((1, 448, 1024), (1, 1080, 1920), (1, 2160, 3840), (4, 1080, 1920)):
        out = subprocess.run([sys.executable, "-c", CHILD, str(h), str(w), str(n)], capture_output=True, text=True, check=True)
        print(out.stdout.strip(), flush=True)


if __name__ == "__main__":
    main()
