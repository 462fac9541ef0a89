"""Synthetic pairs per second on this CPU with one worker (one thread), at 384x512 and 448x1024.

Run as ``python benchmarks/data.py [--pairs 40]``. Target: at least 20 pairs/s at 384x512.
"""

from __future__ import annotations

import argparse
import time

import torch

from nccflow.data import SyntheticFlow


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--pairs", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(1)  # what one DataLoader worker gets
    for size in ((384, 512), (448, 1024)):
        for ground_truth, label in (("both", "frames + exact forward/backward flow and occlusion"),
                                    ("none", "frames only, as unsupervised training reads them")):
            ds = SyntheticFlow(length=args.pairs + 1, seed=123, size=size, ground_truth=ground_truth)
            ds[args.pairs]  # warm-up: texture bank and photographs are built once per process
            t = time.perf_counter()
            for i in range(args.pairs):
                ds[i]
            dt = time.perf_counter() - t
            print(f"{size[0]}x{size[1]}: {args.pairs / dt:.1f} pairs/s ({1000 * dt / args.pairs:.1f} ms per pair, "
                  f"one thread; {label})")


if __name__ == "__main__":
    main()
