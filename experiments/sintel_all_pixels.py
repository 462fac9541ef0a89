"""What Sintel's official definition (EPE and Fl over all pixels, the ``invalid/`` ones included) changes in the
committed figures on the real Sintel sample (issue 23): every method of the model cards, on the one pair
``alley_1/frame_0002`` of ``../shared/data/samples``, under both definitions.

    python experiments/sintel_all_pixels.py > experiments/sintel_all_pixels.txt

Needs ``opencv-python-headless`` (the ``baselines`` extra). Figures before nccflow's reader counted all pixels
(issue 23) used the valid-only definition (``epe_valid``); from then on ``epe`` / ``flall`` are over all pixels.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import torch

from nccflow import load_estimator
from nccflow.core.io import read_sintel_mask
from nccflow.core.metrics import flow_metrics
from nccflow.data import from_spec
from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_card import OpenCVFlow  # noqa: E402
from paths import SAMPLES  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    invalid = read_sintel_mask(SAMPLES / "Sintel/training/invalid/alley_1/frame_0002.png")
    print(f"# machine: {os.cpu_count()}-core {platform.machine()} CPU, {torch.get_num_threads()} thread, "
          f"torch {torch.__version__}")
    print(f"# alley_1/frame_0002: {int(invalid.sum())} of {invalid.size} pixels marked in invalid/\n")
    methods = {"nccflow synthetic-cpu": load_estimator("synthetic-cpu", device="cpu"),
               "nccflow footage-cpu": load_estimator("footage-cpu", device="cpu"),
               "zero flow": zero_flow_estimator(), "Farneback": OpenCVFlow("farneback"),
               "DIS fast": OpenCVFlow("dis-fast"), "DIS medium": OpenCVFlow("dis-medium")}
    print("| method | pass | EPE all pixels (official) | EPE valid only (before) | Fl % all pixels | Fl % valid only |")
    print("|---|---|---|---|---|---|")
    for name, method in methods.items():
        for pass_name in ("clean", "final"):
            ds = from_spec(f"sintel-{pass_name}:{SAMPLES}/Sintel:training")
            r = evaluate(method, ds, progress=False)["image"]
            # Fl over the valid-only pixels: the per-sample flow is not kept, so run the metric again on it.
            sample = ds[0]
            flow = method.predict_batch(sample["images"][0:1], sample["images"][1:2]).flow.detach().cpu()
            valid_only = flow_metrics(flow, sample["flow"][None], (sample["valid"] & ~sample["invalid"])[None])
            assert abs(valid_only["epe"] - r["epe_valid"]) < 1e-9
            print(f"| {name} | {pass_name} | {r['epe']:.4f} | {r['epe_valid']:.4f} | {r['flall']:.2f} | "
                  f"{valid_only['flall']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
