"""Time of footage-cpu's default inference at 448x1024 against the 0.6.0 default (the same with the plain
choice, no margins for the homography), the 0.5.0 default (that without the homography candidate), the 0.4.0
default (that with census alone judging the choice), the 0.3.0 default (that without the DIS candidate) and its
parts, measured interleaved in one run so that the ratios are fair on a shared, noisy machine. The earlier
defaults run on this version's code. The two speed-ups of 0.7.1 are timed against their 0.7.0 code beside it: the
two chains as one batch against each start apart, and the choice's census from half the patch offsets against
every offset (the flows of the second are bit for bit equal; the first differs by the rounding of a batch of two);
and the whole default against itself run as 0.7.0 ran it (``As070``: both parts as in 0.7.0), so that their
ratio is measured in one run whatever the machine's speed.

    python benchmarks/default_inference.py [--rounds 15]

Every round times each case once, in turn; the table gives the median over the rounds and the ratio to the
0.3.0 default. The pair is Sintel alley_1 (clean) resized to 448x1024 (``real_motion.speed_pair``): DIS's time
depends on the content, the network's does not. Float32, this machine's torch threads. Output committed beside
it: ``benchmarks/default_inference.txt``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from real_motion import _DEFAULT, speed_pair  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.core.precision import BF16_CPU_FLAGS, cpu_flags  # noqa: E402
from nccflow.core.warping import resize_flow  # noqa: E402
from nccflow.inference import choice  # noqa: E402
from nccflow.inference.choice import local_census_error  # noqa: E402
from nccflow.inference.classical import dis_flow, homography_flow  # noqa: E402
from nccflow.inference.refinement import refine_flow  # noqa: E402
from nccflow.losses.photometric import census_distance, census_distance_naive, grey255  # noqa: E402


class As070(Estimator):
    """An estimator run as 0.7.0 ran it: each start's chain apart, and the choice's census computed from every
    patch offset, the first image's terms once per candidate (``choice.census_distance`` replaced for the call
    by :func:`census_distance_naive` on the candidates stacked as one batch, 0.7.0's local_census_error). Its flow
    of the benchmark's pair equals that of the 0.7.0 checkout (05e1d8b) bit for bit."""

    def _chains(self, x1, x2):
        h, w = x1.shape[-2:]
        return [self._chain(x1, x2, start, self.route(start, h, w)) for start in self.starts]

    def _flow(self, x1, x2):
        def every_offset(grey1, grey2):
            flat = grey2.reshape(-1, *grey2.shape[-3:])
            return census_distance_naive(grey1.expand(grey2.shape).reshape(flat.shape), flat).view(grey2.shape)

        choice.census_distance = every_offset
        try:
            return super()._flow(x1, x2)
        finally:
            choice.census_distance = census_distance


@torch.no_grad()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=15)
    args = parser.parse_args()
    x1, x2 = speed_pair()
    default = load_estimator("footage-cpu", device="cpu", precision="float32")
    old = Estimator(default.model, device="cpu", precision="float32", **_DEFAULT)
    network_only = Estimator(default.model, device="cpu", precision="float32", **{**_DEFAULT, "refine": False})
    flow = network_only.predict_batch(x1, x2).flow
    census_alone = Estimator(default.model, device="cpu", precision="float32",
                             **{**_DEFAULT, "classical": ("dis",)})
    no_plane = Estimator(default.model, device="cpu", precision="float32",
                         **{**_DEFAULT, "classical": ("dis",), "colour_weight": default.colour_weight})
    plain = Estimator(default.model, device="cpu", **{**default.settings, "homography_margins": (0.0, 0.0)})
    as070 = As070(default.model, device="cpu", **default.settings)
    dis = dis_flow(x1, x2)
    h, w = x1.shape[-2:]
    routes = [default.route(start, h, w) for start in default.starts]
    small = default._choice_size(routes[0][-1], h)
    a, b = F.interpolate(x1, size=small, mode="area"), F.interpolate(x2, size=small, mode="area")
    grey1, grey2 = grey255(a), grey255(b).repeat(4, 1, 1, 1)
    candidates = torch.stack([resize_flow(flow, small)] * 4)
    cases = {"default (0.7.1)": lambda: default.predict_batch(x1, x2),
             "the same default run as 0.7.0 ran it": lambda: as070.predict_batch(x1, x2),
             "0.6.0 default (no homography margins)": lambda: plain.predict_batch(x1, x2),
             "0.5.0 default (no homography candidate)": lambda: no_plane.predict_batch(x1, x2),
             "0.4.0 default (census alone judges)": lambda: census_alone.predict_batch(x1, x2),
             "0.3.0 default (no DIS candidate)": lambda: old.predict_batch(x1, x2),
             "  its network chains and choice, no refinement": lambda: network_only.predict_batch(x1, x2),
             "  the refinement alone": lambda: refine_flow(x1, x2, flow, default.refinement),
             "  DIS medium alone (the candidate)": lambda: dis_flow(x1, x2),
             "  the homography of DIS's flow alone": lambda: homography_flow(dis),
             "  its two chains as one batch (0.7.1)": lambda: default._chains(x1, x2),
             "  its two chains, each start apart (0.7.0)":
                 lambda: [default._chain(x1, x2, s, r) for s, r in zip(default.starts, routes)],
             f"  the choice's cost of 4 candidates at {small[0]}x{small[1]} (0.7.1)":
                 lambda: local_census_error(a, b, candidates, 9, 0.03),
             f"  census of 4 candidates at {small[0]}x{small[1]}, half the offsets (0.7.1)":
                 lambda: census_distance(grey1, grey2.view(4, 1, 1, *small)),
             f"  census of 4 candidates at {small[0]}x{small[1]}, every offset (0.7.0)":
                 lambda: census_distance_naive(grey1.repeat(4, 1, 1, 1), grey2)}
    times = {k: [] for k in cases}
    for fn in cases.values():
        fn()  # warm-up
    for _ in range(args.rounds):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    base = statistics.median(times["0.3.0 default (no DIS candidate)"])
    print(f"# python benchmarks/default_inference.py --rounds {args.rounds}; {time.strftime('%Y-%m-%d %H:%M')}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch "
          f"threads, torch {torch.__version__}; load average {os.getloadavg()[0]:.2f} at the end")
    flags = cpu_flags() or frozenset()
    model = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
                 platform.processor()) if flags else platform.processor()
    print(f"# CPU: {model}; AVX-512 {'yes' if 'avx512f' in flags else 'no'}, bfloat16 instructions "
          f"{sorted(flags & BF16_CPU_FLAGS) or 'none'}")
    print(f"# default settings: {default.settings}")
    print(f"# 448x1024 Sintel alley_1 pair, float32; median over {args.rounds} interleaved rounds (min - max)")
    print(f"{'case':66s} {'median s':>9s} {'min':>7s} {'max':>7s} {'/ 0.3.0':>8s}")
    for name, values in times.items():
        m = statistics.median(values)
        print(f"{name:66s} {m:9.3f} {min(values):7.3f} {max(values):7.3f} {m / base:8.2f}")


if __name__ == "__main__":
    main()
