"""How much the default's DIS candidate, and DIS itself, depend on how the frames become 8-bit grey (issue 20): the
real samples with footage-cpu's default and with DIS medium alone, DIS fed grey levels three ways: rounded (what
``nccflow.inference.classical`` does), truncated (what a first implementation did), and OpenCV's conversion of the
RGB frame truncated to uint8 (what the DIS baseline of ``experiments/model_card.py`` and ``real_motion.py`` does).

    python experiments/dis_grey_sensitivity.py > experiments/dis_grey_sensitivity.txt

The conversions differ by at most one grey level per pixel; a figure that moves much between them is fragile
evidence. Float32 EPE in px on ``../shared/data/samples`` at native resolution; a minute on the 2-core CPU.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import cv2
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

import nccflow.inference.classical as classical  # noqa: E402
from nccflow import load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.losses.photometric import grey255  # noqa: E402


def truncated(image: torch.Tensor):
    """(3, H, W) in [0, 1] -> (H, W) uint8 grey, truncated instead of rounded."""
    return grey255(image[None].float())[0, 0].clamp(0, 255).to(torch.uint8).numpy()


def opencv(image: torch.Tensor):
    """(3, H, W) in [0, 1] -> (H, W) uint8 grey as the DIS baseline makes it (``model_card.OpenCVFlow``)."""
    return cv2.cvtColor((image.permute(1, 2, 0).numpy() * 255).astype("uint8"), cv2.COLOR_RGB2GRAY)


def main() -> None:
    print(f"# machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, OpenCV {cv2.__version__}")
    default = load_estimator("footage-cpu", device="cpu", precision="float32")
    print(f"# default settings: {default.settings}")
    rounded = classical._grey_u8
    print("group #pair: EPE of the default with DIS's grey rounded / truncated / OpenCV's; of DIS alone the same")
    for group, spec in SAMPLE_GROUPS.items():
        ds = from_spec(spec.format(SAMPLES))
        for i in range(len(ds)):
            s = ds[i]
            x1, x2 = s["images"][0:1], s["images"][1:2]

            def epe(flow):
                return (flow[0] - s["flow"]).norm(dim=0)[s["valid"]].mean().item()

            row = []
            for convert in (rounded, truncated, opencv):
                classical._grey_u8 = convert
                try:
                    row.append((epe(default.predict_batch(x1, x2).flow), epe(classical.dis_flow(x1, x2))))
                finally:
                    classical._grey_u8 = rounded
            print(f"{group} #{i}: default " + " / ".join(f"{r[0]:.3f}" for r in row) + "; DIS " +
                  " / ".join(f"{r[1]:.3f}" for r in row), flush=True)


if __name__ == "__main__":
    main()
