"""What a wider network costs on this machine: the campaign's network (``SMALL_PWC``) against wider PWC-Nets.

For each size it prints the parameters, the weights' size in float32, one training step of the distillation
campaign's shape (``experiments/train_distilled_model.py``: batch 4 of 192x384 crops, both directions, the footage
preset's objective with the ``distill`` term on every level and self-supervision off, as the campaign's steps run
until 70 % of its 30,000; backward and Adam step; float32) and the network pass of the default inference at 448x1024 (its two starts as one batch at the network's
size, 192x384, float32, no gradient). Times are medians of ``--repeats`` calls measured in one run, so the ratios
to the small network are what to read; the machine is shared and noisy.

Sizes: ``small`` is ``SMALL_PWC`` (the shipped CPU models); ``decoder-x2`` doubles its decoder and refinement
widths; ``decoder-uflow`` gives it UFlow's decoder and refinement widths with its 16 feature channels (what
:func:`nccflow.models.widening.widen_decoders` makes from a trained small network); ``uflow`` is UFlow's network
(32 feature channels; the paper's). Run as ``python benchmarks/capacity.py``.
"""

from __future__ import annotations

import argparse
import os
import platform

import torch
from _timing import time_call

from nccflow.losses import LossConfig, UnsupervisedObjective
from nccflow.models import build_model
from nccflow.training.config import SMALL_PWC

SIZES = {
    "small": dict(SMALL_PWC),
    "decoder-x2": {**SMALL_PWC, "decoder_widths": [64, 64, 48, 32, 16], "refine_widths": [64, 64, 64, 48, 32, 16]},
    "decoder-uflow": {**SMALL_PWC, "decoder_widths": [128, 128, 96, 64, 32],
                      "refine_widths": [128, 128, 128, 96, 64, 32]},
    "uflow": {},
}


def training_step(options: dict):
    """One campaign-shaped step (see the module docstring) of a network built with ``options``."""
    torch.manual_seed(0)
    model = build_model("pwc", **options).train()
    objective = UnsupervisedObjective(LossConfig(occlusion="wang", penalty="released", selfsup=0.0, distill=2.5,
                                                 distill_levels="all", distill_power=0.4))
    opt = torch.optim.Adam(model.parameters(), 1e-5)
    x1, x2 = torch.rand(4, 3, 192, 384), torch.rand(4, 3, 192, 384)
    targets = {"flow": 5 * torch.randn(4, 2, 192, 384), "valid": torch.ones(4, 1, 192, 384)}

    def run():
        loss, _ = objective(model, x1, x2, step=1000, targets=targets)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return run


def network_pass(options: dict):
    """The default inference's network pass at 448x1024: two starts as one batch at 192x384, no gradient."""
    model = build_model("pwc", **options).eval()
    x1, x2 = torch.rand(2, 3, 192, 384), torch.rand(2, 3, 192, 384)

    def run():
        with torch.no_grad():
            model(x1, x2)
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"# python benchmarks/capacity.py --repeats {args.repeats}; {platform.machine()}, {os.cpu_count()} cores, "
          f"{torch.get_num_threads()} torch threads, torch {torch.__version__}; load average "
          f"{os.getloadavg()[0]:.2f} at the start")
    print(f"{'size':<15} {'params':>10} {'MiB f32':>8} {'step s':>8} {'x small':>8} {'pass s':>8} {'x small':>8}")
    base = None
    for name, options in SIZES.items():
        params = sum(p.numel() for p in build_model("pwc", **options).parameters())
        step = time_call(training_step(options), repeats=args.repeats)
        forward = time_call(network_pass(options), repeats=2 * args.repeats)
        base = base or (step, forward)
        print(f"{name:<15} {params:>10,} {params * 4 / 2**20:>8.1f} {step:>8.2f} {step / base[0]:>8.2f} "
              f"{forward:>8.3f} {forward / base[1]:>8.2f}", flush=True)
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
