"""The homography candidate of footage-cpu's default inference (0.6.0; :mod:`nccflow.inference.classical`): how much
of DIS's flow one homography explains on each pair, and how its fit's parameters move the real samples.

    python experiments/homography_candidate.py > experiments/homography_candidate.txt

1. **Inlier fractions**: :func:`~nccflow.inference.classical.fit_homography` on DIS's flow (the default's points
   and threshold) for every pair of the real samples and of the large-motion split (``synthetic-large``,
   ``footage-warped``, ``synthetic-driving``; :mod:`large_motion`). The candidate is offered where the fraction is
   at least :data:`~nccflow.inference.classical.HOMOGRAPHY_MIN_INLIERS`.
2. **Fit parameters**: the default inference's EPE on the real samples when the homography is fitted to 2,000,
   4,000 (the default) or 12,000 points with inliers within 0.5, 1 (the default) or 2 px; the network's chains
   and DIS are computed once per pair, then chosen among and refined as the default does.

A few minutes on the 2-core CPU (the synthetic streets are rendered first).
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from large_motion import SyntheticDriving, WarpedFootage, synthetic_large  # noqa: E402
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

from nccflow import load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.inference.choice import fuse_flows  # noqa: E402
from nccflow.inference.classical import (  # noqa: E402
    HOMOGRAPHY_MIN_INLIERS,
    HOMOGRAPHY_POINTS,
    HOMOGRAPHY_THRESHOLD,
    dis_flow,
    fit_homography,
    homography_flow,
)
from nccflow.inference.refinement import refine_flow  # noqa: E402


def epe(flow: torch.Tensor, sample: dict) -> float:
    error = torch.linalg.norm(flow[0] - sample["flow"], dim=0)
    valid = sample.get("valid")
    return float(error[valid > 0.5].mean() if valid is not None else error.mean())


@torch.no_grad()
def main() -> None:
    print(f"# python experiments/homography_candidate.py; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}, OpenCV {cv2.__version__}")
    print(f"# defaults: {HOMOGRAPHY_POINTS} points, {HOMOGRAPHY_THRESHOLD} px, offered at >= {HOMOGRAPHY_MIN_INLIERS}")
    print("\n## 1. fraction of DIS's flow vectors within the threshold of its RANSAC homography, per pair")
    samples = {g: from_spec(spec.format(SAMPLES)) for g, spec in SAMPLE_GROUPS.items()}
    groups = {**samples, "synthetic-large (8)": synthetic_large(8), "footage-warped (12)": WarpedFootage(per_clip=2),
              "synthetic-driving (8)": SyntheticDriving(8)}
    for name, data in groups.items():
        fractions = []
        for i in range(len(data)):
            x = data[i]["images"]
            fractions.append(fit_homography(dis_flow(x[0:1], x[1:2])[0])[1])
        offered = sum(f >= HOMOGRAPHY_MIN_INLIERS for f in fractions)
        print(f"{name:24s} {' '.join(f'{f:.2f}' for f in fractions)}  (offered on {offered} of {len(fractions)})")

    print("\n## 2. the default's EPE on the real samples by the fit's points and threshold (px)")
    default = load_estimator("footage-cpu", device="cpu", precision="float32")
    settings = [(p, t) for p in (2000, 4000, 12000) for t in (0.5, 1.0, 2.0)]
    table = {s: {} for s in settings}
    for group, data in samples.items():
        for i in range(len(data)):
            sample = data[i]
            x1, x2 = sample["images"][0:1], sample["images"][1:2]
            h, w = x1.shape[-2:]
            chains = [default._chain(x1, x2, s, default.route(s, h, w)) for s in default.starts]
            dis = dis_flow(x1, x2)
            size = default._choice_size(default.passes(h, w)[-1], h)
            for points, threshold in settings:
                plane = homography_flow(dis, points=points, threshold=threshold)
                chosen = fuse_flows(x1, x2, [*chains, dis, plane], size=size, colour_weight=default.colour_weight)
                table[(points, threshold)].setdefault(group, []).append(
                    epe(refine_flow(x1, x2, chosen, default.refinement), sample))
    print(f"{'points':>7s} {'px':>4s} " + " ".join(f"{g[:22]:>22s}" for g in samples))
    for (points, threshold), row in table.items():
        mark = "  <- default" if (points, threshold) == (HOMOGRAPHY_POINTS, HOMOGRAPHY_THRESHOLD) else ""
        print(f"{points:7d} {threshold:4.1f} " + " ".join(f"{np.mean(v):22.3f}" for v in row.values()) + mark)


if __name__ == "__main__":
    main()
