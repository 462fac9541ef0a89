"""Where the time of a training step and of an inference goes: share per part, UFlow-size PWC-Net.

    python benchmarks/profile_step.py [--size 384 512] [--threads N]

(Not named profile.py: that would shadow the standard library module torch imports.)

Each at float32 and on the fast path (``amp`` for the step, ``precision="bfloat16"`` for inference). One full
training step (both directions, census, smoothness, both geometric losses, self-supervision with its
teacher and student passes, backward, Adam) on random 384x512 pairs, and one inference at 448x1024, under
``torch.profiler``: the package's parts are wrapped in named scopes (the network's feature pyramid, cost volume,
decoders, context upsampling and refinement; warping; each loss), the backward pass and the optimiser step
are timed as wholes, and the data pipeline (the chairs preset's augmentation of a 384x512 synthetic pair,
frames only) is timed separately. Each part's share is of the step's wall time (data excluded, reported
beside it); "other" is what no scope covers (feature normalisation, upsampling of flows, concatenations).
A last table gives the throughput of single convolutions of the network's shapes in each precision and
layout. Below each table, the self time of the convolution kernels alone (forward and backward over all parts): the
time that would be left if everything else were free.
Wall times under the profiler are longer than ``benchmarks/model.py``'s (the profiler's own overhead): read the
shares. Output committed beside it: ``benchmarks/profile_step.txt``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import platform
import time

import torch
from _timing import time_call
from torch.profiler import ProfilerActivity, profile, record_function

import nccflow.losses.objective as objective_module
import nccflow.models.pwc as pwc_module
from nccflow.core.precision import channels_last, inference_network, network_input
from nccflow.data import SyntheticFlow
from nccflow.losses import LossConfig, UnsupervisedObjective
from nccflow.models import build_model
from nccflow.training.batches import AugmentedPairs
from nccflow.training.config import load_config

FUNCTIONS = {  # (module, attribute): scope
    (pwc_module, "cost_volume"): "network: cost volume",
    (pwc_module, "backward_warp"): "network: feature warping",
    (objective_module, "backward_warp"): "losses: image warping",
    (objective_module, "visibility"): "losses: occlusion masks",
    (objective_module, "census_loss"): "losses: census",
    (objective_module, "smoothness_loss"): "losses: smoothness",
    (objective_module, "non_intersection_loss"): "losses: non-intersection",
    (objective_module, "non_blocking_loss"): "losses: non-blocking",
    (objective_module, "selfsup_loss"): "losses: self-supervision",
}


def _scoped(fn, name):
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with record_function(name):
            return fn(*args, **kwargs)
    return run


@contextlib.contextmanager
def scopes(model):
    """Wrap the package's parts in named profiler scopes for the duration of the block."""
    saved = [(m, a, getattr(m, a)) for m, a in FUNCTIONS]
    for (module, attr), name in FUNCTIONS.items():
        setattr(module, attr, _scoped(getattr(module, attr), name))
    parts = {"network: feature pyramid": [model.pyramid], "network: decoders": list(model.decoders.values()),
             "network: context upsampling": list(model.context_up.values()),
             "network: refinement": [model.refinement] if model.refinement is not None else []}
    for name, modules in parts.items():
        for m in modules:
            m.forward = _scoped(m.forward, name)
    try:
        yield
    finally:
        for module, attr, fn in saved:
            setattr(module, attr, fn)
        for modules in parts.values():
            for m in modules:
                del m.forward


def _totals(prof, names) -> dict[str, float]:
    found = {e.key: e.cpu_time_total / 1e6 for e in prof.key_averages() if e.key in names}
    return {n: found.get(n, 0.0) for n in names}


CONVOLUTIONS = ("aten::mkldnn_convolution", "aten::convolution_backward", "aten::mkldnn_convolution_backward",
                "aten::slow_conv_transpose2d", "aten::slow_conv_transpose2d_backward")


def _convolution_seconds(prof) -> float:
    """Self time of the convolution kernels (forward and backward): what remains if everything else were free."""
    return sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in CONVOLUTIONS) / 1e6


def profile_step(h: int, w: int, amp: bool) -> tuple[dict, float]:
    """Shares of one training step; ``amp``: bfloat16 autocast with the trainer's channels-last layout."""
    torch.manual_seed(0)
    model = build_model("pwc").train()
    loss = UnsupervisedObjective(LossConfig(selfsup=0.6, selfsup_start_step=0))
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    x1, x2 = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)
    if amp:
        channels_last(model)
        x1, x2 = network_input(x1, model), network_input(x2, model)
    timings = {}

    def step():
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            total, _ = loss(model, x1, x2, step=1000)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        total.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        timings.update(forward=t1 - t0, backward=t2 - t1, optimizer=t3 - t2, step=t3 - t0)

    step()  # warm-up
    names = [*FUNCTIONS.values(), "network: feature pyramid", "network: decoders", "network: context upsampling",
             "network: refinement"]
    with scopes(model), profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    parts = _totals(prof, list(dict.fromkeys(names)))
    parts["backward (all parts)"] = timings["backward"]
    parts["optimizer (Adam)"] = timings["optimizer"]
    parts["other forward"] = max(0.0, timings["forward"] - sum(v for k, v in parts.items() if k.startswith(("network",
                                                                                                         "losses"))))
    return parts, timings["step"], _convolution_seconds(prof)


def profile_inference(h: int, w: int, precision: str) -> tuple[dict, float]:
    net = inference_network(build_model("pwc").eval(), precision)
    x1, x2 = (network_input(torch.rand(1, 3, h, w), net) for _ in range(2))
    with torch.no_grad():
        net(x1, x2)
        names = ["network: feature pyramid", "network: decoders", "network: context upsampling", "network: refinement",
                 "network: cost volume", "network: feature warping"]
        with scopes(net), profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            net(x1, x2)
            wall = time.perf_counter() - t0
    parts = _totals(prof, names)
    parts["other"] = max(0.0, wall - sum(parts.values()))
    return parts, wall, _convolution_seconds(prof)


def data_time(h: int, w: int, pairs: int = 8) -> float:
    cfg = load_config("chairs")
    data = SyntheticFlow(pairs, seed=0, size=(h, w))
    data.ground_truth = "none"
    augmented = AugmentedPairs(data, cfg.augment)
    augmented[(0, 0)]
    t0 = time.perf_counter()
    for i in range(pairs):
        augmented[(i, i)]
    return (time.perf_counter() - t0) / pairs


def convolution_throughput() -> list[str]:
    """GFLOP/s of single convolutions of the decoders' and the refinement's shapes at UFlow's finest level
    for a 448x1024 input (112x256), in float32, under bfloat16 autocast (NCHW) and in bfloat16 channels-last."""
    h, w = 112, 256
    rows = []
    for cin, cout, dilation in ((147, 128, 1), (275, 128, 1), (403, 96, 1), (499, 64, 1), (563, 32, 1),
                                (128, 128, 1), (128, 128, 8)):
        conv = torch.nn.Conv2d(cin, cout, 3, padding=dilation, dilation=dilation).eval()
        x = torch.randn(1, cin, h, w)
        flop = 2 * 9 * cin * cout * h * w
        fast = channels_last(copy.deepcopy(conv).to(torch.bfloat16))
        xl = network_input(x, fast)
        with torch.no_grad():
            f32 = time_call(lambda: conv(x), repeats=5)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                auto = time_call(lambda: conv(x), repeats=5)
            bf16 = time_call(lambda: fast(xl), repeats=5)
        rows.append(f"| {cin} -> {cout}, dilation {dilation} | {flop / f32 / 1e9:.0f} | {flop / auto / 1e9:.0f} | "
                    f"{flop / bf16 / 1e9:.0f} |")
    return rows


def _print(title: str, parts: dict, wall: float, convolutions: float) -> None:
    print(f"\n{title}: {wall:.3f} s")
    print("| part | seconds | share |\n|---|---|---|")
    for name, seconds in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {seconds:.3f} | {100 * seconds / wall:.1f} % |")
    print(f"convolution kernels alone (forward and backward, all parts): {convolutions:.3f} s = "
          f"{100 * convolutions / wall:.1f} % of the wall time")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, nargs=2, default=[384, 512])
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch "
          f"{torch.__version__}")
    h, w = args.size
    _print(f"training step {h}x{w} (batch 1, self-supervision on), float32", *profile_step(h, w, amp=False))
    _print(f"training step {h}x{w} (batch 1, self-supervision on), amp (bfloat16 autocast, channels-last)",
           *profile_step(h, w, amp=True))
    _print("inference 448x1024 (batch 1), float32", *profile_inference(448, 1024, "float32"))
    _print("inference 448x1024 (batch 1), bfloat16 (nccflow.core.precision)", *profile_inference(448, 1024, "bfloat16"))
    print("\nconvolution throughput, GFLOP/s (one 3x3 convolution at 112x256, batch 1)")
    print("| convolution | float32 | bfloat16 autocast, NCHW | bfloat16 channels-last |\n|---|---|---|---|")
    print("\n".join(convolution_throughput()))
    print(f"\ndata: {data_time(h, w):.3f} s per pair (chairs preset augmentation, {h}x{w} synthetic frames; in "
          "DataLoader workers, beside the step)")


if __name__ == "__main__":
    main()
