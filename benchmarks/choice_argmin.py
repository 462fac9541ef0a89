"""Why the per-pixel choice (:func:`nccflow.inference.choice.fuse_flows`) takes the lowest cost by comparisons:
the first lowest of K costs of shape (B, 1, h, w) by ``argmin`` over the leading dimension against K - 1
comparisons (the same answer, ties to the first), at the default's judging size for a 448x1024 pair (168x384),
K = 3 and 4, B = 1 and 2; median of 50 calls each, this machine's torch threads.

    python benchmarks/choice_argmin.py

Output committed beside it: ``benchmarks/choice_argmin.txt``.
"""

from __future__ import annotations

import os
import platform
import statistics
import time

import torch

from nccflow.inference.choice import first_lowest


def median_ms(fn, calls: int = 50) -> float:
    fn()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main() -> None:
    print(f"# python benchmarks/choice_argmin.py; {time.strftime('%Y-%m-%d %H:%M')}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch "
          f"threads, torch {torch.__version__}")
    print(f"{'K x B x 1 x h x w':22s} {'argmin ms':>10s} {'comparisons ms':>15s} {'ratio':>6s}")
    g = torch.Generator().manual_seed(0)
    for k, b in ((3, 1), (4, 1), (4, 2)):
        costs = torch.rand(k, b, 1, 168, 384, generator=g)
        assert torch.equal(costs.argmin(0), first_lowest(costs))
        a, c = median_ms(lambda: costs.argmin(0)), median_ms(lambda: first_lowest(costs))
        print(f"{f'{k} x {b} x 1 x 168 x 384':22s} {a:10.2f} {c:15.2f} {a / c:6.1f}")


if __name__ == "__main__":
    main()
