"""The figures of docs/model_card.md that the shipped ``synthetic-cpu`` weights themselves can still give: what
the checkpoint records (steps, network), its parameter count, its validation EPE on the held-out synthetic
pairs the training run validated on, and the cost of one training step of its preset on this machine (the run's
own log and wall time were not kept).

    python experiments/synthetic_cpu_facts.py > experiments/synthetic_cpu_facts.txt
"""

from __future__ import annotations

import os
import platform
import time

import torch

from nccflow import load_estimator
from nccflow.data import SyntheticFlow
from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator
from nccflow.losses import UnsupervisedObjective
from nccflow.models import build_model
from nccflow.models.checkpoint import load_checkpoint, resolve_checkpoint
from nccflow.training.config import load_config


def step_seconds(cfg, step: int, repeats: int = 12) -> float:
    """Median seconds of one optimisation step (objective, backward, Adam) of the preset at ``step``, on a batch
    of its size and training resolution, one thread."""
    torch.manual_seed(0)
    model = build_model(cfg.model.name, **cfg.model.options).train()
    opt = torch.optim.Adam(model.parameters(), cfg.optim.lr)
    objective = UnsupervisedObjective(cfg.loss)
    data = SyntheticFlow(cfg.optim.batch_size, seed=0, size=tuple(cfg.data.synthetic["size"]))
    images = torch.stack([data[i]["images"] for i in range(len(data))])
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        loss, _ = objective(model, images[:, 0], images[:, 1], step)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - start)
    return sorted(times[2:])[len(times[2:]) // 2]


def main() -> None:
    torch.set_num_threads(1)
    print(f"# machine: {os.cpu_count()}-core {platform.machine()} CPU, 1 thread, torch {torch.__version__}; "
          f"load average at start {os.getloadavg()[0]:.2f} (other jobs share the machine)")
    path = resolve_checkpoint("synthetic-cpu")
    ckpt = load_checkpoint(path)
    est = load_estimator("synthetic-cpu", device="cpu")
    params = sum(p.numel() for p in est.network.parameters())
    print(f"checkpoint: step {ckpt['step']}, network {ckpt['model']['options']}, {params} parameters")
    cfg = load_config("synthetic")
    size = tuple(cfg.data.synthetic["size"])
    val = SyntheticFlow(64, seed=1000, size=size)  # the preset's validation split: synthetic:64:1000
    ours = evaluate(est, val, progress=False)["image"]
    zero = evaluate(zero_flow_estimator(), val, progress=False)["image"]
    print(f"validation (64 pairs, seed 1000, {size[0]}x{size[1]}): EPE {ours['epe']:.2f} px (zero flow "
          f"{zero['epe']:.2f} px)")
    ckpt_cfg = load_config("synthetic", updates={"optim.steps": ckpt["step"]})
    start = ckpt_cfg.loss.selfsup_start_step  # selfsup_start_fraction x optim.steps, resolved at load
    before, after = step_seconds(ckpt_cfg, start - 1), step_seconds(ckpt_cfg, ckpt["step"] - 1)
    print(f"one training step of the preset (batch {cfg.optim.batch_size}): {before:.2f} s before "
          f"self-supervision (steps 0-{start - 1}), {after:.2f} s after")
    minutes = (start * before + (ckpt["step"] - start) * after) / 60
    print(f"estimated training time of {ckpt['step']} steps from these (without validation and data loading): "
          f"{minutes:.0f} min")


if __name__ == "__main__":
    main()
