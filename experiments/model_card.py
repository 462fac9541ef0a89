"""Numbers of the shipped ``synthetic-cpu`` model card: the model next to zero flow and OpenCV's Farneback
and DIS (fast and medium presets) on the synthetic test split and on each real sample.

    python experiments/model_card.py [--checkpoint synthetic-cpu] [--test-pairs 64]

Needs ``opencv-python-headless`` (the ``baselines`` extra). Prints a markdown table (per-image mean EPE / Fl).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from nccflow import load_estimator
from nccflow.data import SyntheticFlow, from_spec
from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator
from nccflow.models import FlowPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLES  # noqa: E402


class OpenCVFlow:
    """Farneback, DIS or OpenCV-contrib's DenseRLOF (``"dense-rlof"``, default parameters,
    :func:`nccflow.inference.classical.rlof_flow`) behind the ``predict_batch`` interface of nccflow estimators."""

    def __init__(self, method: str) -> None:
        import cv2

        self.cv2, self.method = cv2, method
        if method == "dis-fast":
            self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
        elif method == "dis-medium":
            self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def predict_batch(self, image1, image2, occlusion=False):
        cv2 = self.cv2
        if self.method == "dense-rlof":  # isolated: OpenCV's DenseRLOF crashes on some frames; zero flow there
            from nccflow.inference.classical import RLOFCrashError, rlof_flow

            try:
                return FlowPrediction(rlof_flow(image1, image2, isolated=True))
            except RLOFCrashError as e:
                self.crashes = getattr(self, "crashes", 0) + 1
                print(f"{e}: scored as zero flow", flush=True)
                return FlowPrediction(torch.zeros(image1.shape[0], 2, *image1.shape[-2:]))
        out = []
        for a, b in zip(image1, image2):
            g1 = cv2.cvtColor((a.permute(1, 2, 0).numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            g2 = cv2.cvtColor((b.permute(1, 2, 0).numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
            if self.method == "farneback":
                flow = cv2.calcOpticalFlowFarneback(g1, g2, None, 0.5, 3, 15, 3, 5, 1.2, 0)
            else:
                flow = self.dis.calc(g1, g2, None)
            out.append(torch.from_numpy(flow).permute(2, 0, 1))
        return FlowPrediction(torch.stack(out))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", default="synthetic-cpu")
    parser.add_argument("--test-pairs", type=int, default=64)
    args = parser.parse_args()
    est = load_estimator(args.checkpoint, device="cpu")
    size = tuple(est.recommended.get("train_size", (96, 128))) if hasattr(est, "recommended") else (96, 128)
    datasets = {"synthetic test (seed 2000)": SyntheticFlow(args.test_pairs, seed=2000, size=size)}
    if SAMPLES.is_dir():
        datasets.update({
            "chairs 00001-00003": from_spec(f"chairs:{SAMPLES}/FlyingChairs_release:all"),
            "sintel clean alley_1": from_spec(f"sintel-clean:{SAMPLES}/Sintel:training"),
            "sintel final alley_1": from_spec(f"sintel-final:{SAMPLES}/Sintel:training"),
            "kitti 2015 000000": from_spec(f"kitti2015:{SAMPLES}/KITTI2015:training"),
        })
    methods = {"nccflow synthetic-cpu": est, "zero flow": zero_flow_estimator(), "Farneback": OpenCVFlow("farneback"),
               "DIS fast": OpenCVFlow("dis-fast"), "DIS medium": OpenCVFlow("dis-medium")}
    print("| method | " + " | ".join(f"{d} EPE / Fl %" for d in datasets) + " |")
    print("|---|" + "---|" * len(datasets))
    for name, m in methods.items():
        cells = []
        for ds in datasets.values():
            r = evaluate(m, ds, progress=False)["image"]
            cells.append(f"{r['epe']:.2f} / {r['flall']:.1f}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
