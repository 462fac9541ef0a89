"""Speed and memory of the UFlow PWC-Net and the full NccFlow objective on this machine.

Prints: inference time at 448x1024 (batch 1, float32), one full training step at 384x512 (both directions, census,
smoothness, both geometric losses and self-supervision, backward and Adam step; float32, and amp as the trainer
runs it), each with peak extra memory
measured in a fresh process, and the cost volume against the naive 81-shift loop.
Run as ``python benchmarks/model.py``.
"""

from __future__ import annotations

import argparse

import torch
from _timing import measure_in_subprocess, peak_rss_growth, time_call

from nccflow.core.precision import channels_last, inference_network, network_input
from nccflow.losses import LossConfig, UnsupervisedObjective
from nccflow.models import build_model, cost_volume, cost_volume_naive


def inference(h, w, precision="float32"):
    model = inference_network(build_model("pwc").eval(), precision)
    x1, x2 = (network_input(torch.rand(1, 3, h, w), model) for _ in range(2))

    def run():
        with torch.no_grad():
            model(x1, x2)
    return run


def training_step(h, w, selfsup=True, amp=False):
    torch.manual_seed(0)
    model = build_model("pwc").train()
    objective = UnsupervisedObjective(LossConfig(selfsup=0.6 if selfsup else 0.0, selfsup_start_step=0))
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    x1, x2 = torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)
    if amp:  # as the trainer runs amp
        channels_last(model)
        x1, x2 = network_input(x1, model), network_input(x2, model)

    def run():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            loss, _ = objective(model, x1, x2, step=1000)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return run


def cost_volume_case(fn, h, w, train, bf16=False):
    layout = dict(dtype=torch.bfloat16, memory_format=torch.channels_last) if bf16 else {}
    f1 = torch.randn(1, 32, h, w).to(**layout).requires_grad_(train)
    f2 = torch.randn(1, 32, h, w).to(**layout).requires_grad_(train)

    def run():
        if train:
            fn(f1, f2).sum().backward()
        else:
            with torch.no_grad():
                fn(f1, f2)
    return run


CASES = {
    "inference 448x1024": lambda: inference(448, 1024),
    "  same, bfloat16 (precision)": lambda: inference(448, 1024, "bfloat16"),
    "training step 384x512": lambda: training_step(384, 512),
    "  same, self-supervision off": lambda: training_step(384, 512, selfsup=False),
    "  same, bf16 autocast (amp)": lambda: training_step(384, 512, amp=True),
    "cost volume fwd 112x256": lambda: cost_volume_case(cost_volume, 112, 256, False),
    "naive 81-shift fwd 112x256": lambda: cost_volume_case(cost_volume_naive, 112, 256, False),
    "cost volume fwd 112x256 bf16 NHWC": lambda: cost_volume_case(cost_volume, 112, 256, False, True),
    "naive 81-shift fwd 112x256 bf16 NHWC": lambda: cost_volume_case(cost_volume_naive, 112, 256, False, True),
    "cost volume fwd+bwd 96x128": lambda: cost_volume_case(cost_volume, 96, 128, True),
    "naive 81-shift fwd+bwd 96x128": lambda: cost_volume_case(cost_volume_naive, 96, 128, True),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--memory-case", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_case:
        run = CASES[args.memory_case]()
        print(peak_rss_growth(run))  # the first call: allocator growth included, the honest peak
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    print(f"{'case':<32} {'time s':>8} {'peak MiB':>9}")
    times = {}
    for name, make in CASES.items():
        t = time_call(make(), repeats=args.repeats)
        m = measure_in_subprocess(__file__, "--memory-case", name)
        times[name] = t
        print(f"{name:<32} {t:>8.3f} {m:>9.1f}", flush=True)
    print(f"targets: inference 448x1024 < 1.0 s (measured {times['inference 448x1024']:.3f}); "
          f"training step 384x512 < 4 s (measured {times['training step 384x512']:.3f})")
    print(f"cost volume speed-up over the naive loop: forward "
          f"{times['naive 81-shift fwd 112x256'] / times['cost volume fwd 112x256']:.2f}x, "
          f"forward+backward {times['naive 81-shift fwd+bwd 96x128'] / times['cost volume fwd+bwd 96x128']:.2f}x, "
          f"forward in bfloat16 channels-last "
          f"{times['naive 81-shift fwd 112x256 bf16 NHWC'] / times['cost volume fwd 112x256 bf16 NHWC']:.2f}x")


if __name__ == "__main__":
    main()
