"""Float32 inference in the contiguous (NCHW) layout against channels-last (NHWC), measured in one run.

    python benchmarks/layout.py [--repeats 7]

Why: :func:`nccflow.core.precision.inference_network` runs every precision in channels-last, float32 included; this
is the evidence. Cases: the default shipped model (``footage-cpu``, its trained weights) and the UFlow-size network
(Glorot-initialised, untrained), batch 1 at 448x1024 and the coarse sizes of the default inference (the longer side at 384 and 192 px), random
inputs. The two layouts alternate call by call (the machine is shared and noisy: compare the ratio); each row gives
the median of ``--repeats`` calls after a warm-up, and the largest flow difference between the layouts (px at 1/4).
Output committed beside it: ``benchmarks/layout.txt``.
"""

from __future__ import annotations

import argparse
import copy
import platform
import statistics
import time

import torch

from nccflow import load_estimator
from nccflow.core.precision import inference_network, network_input
from nccflow.models import build_model

SIZES = ((448, 1024), (192, 384), (96, 192))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.manual_seed(0)
    print(f"# python benchmarks/layout.py --repeats {args.repeats}; {time.strftime('%Y-%m-%d')}; "
          f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, torch "
          f"{torch.__version__}")
    print(f"{'case':44s} {'NCHW s':>8s} {'NHWC s':>8s} {'ratio':>6s} {'max |diff| px':>14s}")
    for label, model in (("footage-cpu", load_estimator("footage-cpu", device="cpu").model),
                         ("uflow", build_model("pwc"))):
        model = model.eval()
        plain = copy.deepcopy(model)
        nhwc = inference_network(model, "float32")
        for h, w in SIZES:
            x1, x2 = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)
            calls = {"plain": lambda: plain(x1, x2)[0],
                     "nhwc": lambda: nhwc(network_input(x1, nhwc), network_input(x2, nhwc))[0]}
            times = {k: [] for k in calls}
            with torch.no_grad():
                outputs = {k: f() for k, f in calls.items()}  # warm-up
                for _ in range(args.repeats):
                    for k, f in calls.items():
                        t0 = time.perf_counter()
                        f()
                        times[k].append(time.perf_counter() - t0)
            a, b = (statistics.median(times[k]) for k in calls)
            diff = float((outputs["plain"] - outputs["nhwc"]).abs().max())
            print(f"{label + f' b1 {h}x{w} float32':44s} {a:8.3f} {b:8.3f} {b / a:6.2f} {diff:14.2e}", flush=True)


if __name__ == "__main__":
    main()
