"""What the non-intersection loss sees in the *true* flow (docs/results.md, "The ground truth itself crosses"):
the crossing pairs of the ground-truth flows of the synthetic test split that ``experiments/ablation.py`` uses
(64 pairs of seed 2000 at the synthetic preset's size, on the pixels the ground truth marks visible), and the
geometry of those crossings.

    python experiments/crossing_geometry.py > experiments/crossing_geometry.txt

For every crossing pair (p, q) of 8-neighbours whose segments p -> p + f_p and q -> q + f_q intersect (eq. (5)
of the paper, as :func:`nccflow.losses.geometry_violations` counts them, at least one of the two a 3x3-unit
centre, both visible), it reports the angle between f_p and f_q, their lengths, |f_p - f_q|, and |lambda - mu|
(the argument of the paper's penalty, eq. (6)). Seconds on a CPU.
"""

from __future__ import annotations

import math
import os
import platform
import sys
from pathlib import Path

import numpy as np
import torch

from nccflow.data import SyntheticFlow
from nccflow.losses import geometry_violations
from nccflow.training.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation import TEST_SEED  # noqa: E402

# The four offsets that visit each unordered pair of 8-neighbours once.
HALF = ((1, 0), (0, 1), (1, 1), (-1, 1))


def crossing_pairs(flow: np.ndarray, visible: np.ndarray):
    """(f_p, f_q, lambda, mu) of every crossing pair of an (2, H, W) flow, with the rules of geometry_violations:
    |det| > 1e-6, 0 < lambda, mu < 1, both pixels visible, at least one of them inside the 1-pixel border."""
    _, h, w = flow.shape
    out = []
    for y in range(h):
        for x in range(w):
            for dx, dy in HALF:
                qx, qy = x + dx, y + dy
                if not (0 <= qx < w and 0 <= qy < h) or not (visible[y, x] and visible[qy, qx]):
                    continue
                interior = lambda a, b: 1 <= a <= w - 2 and 1 <= b <= h - 2  # noqa: E731
                if not (interior(x, y) or interior(qx, qy)):
                    continue
                fp, fq = flow[:, y, x].astype(np.float64), flow[:, qy, qx].astype(np.float64)
                # p + lam fp = q + mu fq, solved as a 2x2 system (independent of the library's closed form)
                mat = np.array([[fp[0], -fq[0]], [fp[1], -fq[1]]])
                if abs(np.linalg.det(mat)) <= 1e-6:
                    continue
                lam, mu = np.linalg.solve(mat, np.array([dx, dy], float))
                if 0 < lam < 1 and 0 < mu < 1:
                    out.append((fp, fq, lam, mu))
    return out


def main() -> None:
    torch.set_num_threads(1)
    size = tuple(load_config("synthetic").data.synthetic["size"])
    test = SyntheticFlow(64, seed=TEST_SEED, size=size)
    print(f"# machine: {os.cpu_count()}-core {platform.machine()} CPU, torch {torch.__version__}")
    print(f"# synthetic test split: 64 pairs, seed {TEST_SEED}, {size[0]}x{size[1]}; pixels visible in the ground truth")
    counts, library = [], []
    angles, lengths, differences, gaps = [], [], [], []
    for i in range(len(test)):
        s = test[i]
        visible = ~s["occ"]
        pairs = crossing_pairs(s["flow"].numpy(), visible.numpy())
        counts.append(len(pairs))
        library.append(int(geometry_violations(s["flow"][None], visible.float()[None, None])["crossings"][0]))
        for fp, fq, lam, mu in pairs:
            cos = float(fp @ fq / (np.linalg.norm(fp) * np.linalg.norm(fq)))
            angles.append(math.degrees(math.acos(max(-1.0, min(1.0, cos)))))
            lengths.extend([float(np.linalg.norm(fp)), float(np.linalg.norm(fq))])
            differences.append(float(np.linalg.norm(fp - fq)))
            gaps.append(abs(lam - mu))
    assert counts == library, "the loop and geometry_violations disagree"
    q = lambda v, p: float(np.percentile(v, p))  # noqa: E731
    print(f"crossing pairs per image: mean {np.mean(counts):.1f}, median {np.median(counts):.0f}, "
          f"min {min(counts)}, max {max(counts)} (geometry_violations gives the same counts)")
    print(f"all crossing pairs: {len(angles)}")
    print(f"angle between f_p and f_q (degrees): median {q(angles, 50):.2f}, 90th percentile {q(angles, 90):.2f}")
    print(f"flow length |f| (px): median {q(lengths, 50):.2f}")
    print(f"|f_p - f_q| (px): median {q(differences, 50):.3f}")
    print(f"|lambda - mu|: median {q(gaps, 50):.3f}, 90th percentile {q(gaps, 90):.3f}")


if __name__ == "__main__":
    main()
