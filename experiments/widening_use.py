"""How far a widened round has put its new units to use: ``python experiments/widening_use.py [--round R]``.

A widened round (``train_distilled_model.Round.widen``) starts from a trained network whose every trained unit reads
nothing from the new units (those weights are zero, :mod:`nccflow.models.widening`). For the round's latest
checkpoint (or ``--checkpoint``) this prints, per decoder level and for the refinement, the root-mean-square of the
weights from new units into trained units beside that of the weights among trained units, and the relative change
of the trained units' own weights since the start. A ratio near 0 says training has not yet routed anything through
the new units (a flat curve would then say nothing about capacity); a ratio near 1 says they carry as much as the
trained ones. Output: ``experiments/widening_use.txt`` (printed; commit it by hand beside the curve).
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import torch
from train_distilled_model import CAMPAIGN, ROUNDS

from nccflow.models.checkpoint import load_checkpoint
from nccflow.training.trainer import find_latest_checkpoint


def _rms(x: torch.Tensor) -> float:
    return float(x.pow(2).mean().sqrt()) if x.numel() else 0.0


def dense_layers(state: dict, prefix: str) -> list[torch.Tensor]:
    """The weights (out, in, 3, 3) of one decoder's dense layers and its head, in order."""
    keys = sorted((k for k in state if k.startswith(prefix + "layers.") and k.endswith(".0.weight")),
                  key=lambda k: int(k.split(".")[3]))
    return [state[k] for k in keys] + [state[prefix + "to_flow.0.weight"]]


def report(start: dict, trained: dict, old_widths: list[int], new_widths: list[int]) -> list[str]:
    """One line per decoder level: mean over layers of rms(new -> trained) / rms(trained -> trained), and of
    |W - W_start| / |W_start| for the trained block (the dense input layout of nccflow.models.pwc.FlowDecoder)."""
    lines = []
    levels = sorted({k.split(".")[1] for k in trained if k.startswith("decoders.")}, key=int, reverse=True)
    old_ctx, new_ctx = old_widths[-1], new_widths[-1]
    for level in levels:
        ratios, moved = [], []
        for k, (w, w0) in enumerate(zip(dense_layers(trained, f"decoders.{level}."),
                                        dense_layers(start, f"decoders.{level}."))):
            n_out = old_widths[k] if k < len(old_widths) else 2
            old_in, new_in, offset = [], [], 0
            for o, n in zip(reversed(old_widths[:k]), reversed(new_widths[:k])):  # newest block first
                old_in.append(torch.arange(offset, offset + o))
                new_in.append(torch.arange(offset + o, offset + n))
                offset += n
            if level == levels[0]:  # the coarsest decoder's own input: cost volume and features
                old_in.append(torch.arange(offset, w.shape[1]))
            else:  # [context (grown from old_ctx to new_ctx), flow, cost volume, features]
                old_in += [torch.arange(offset, offset + old_ctx), torch.arange(offset + new_ctx, w.shape[1])]
                new_in.append(torch.arange(offset + old_ctx, offset + new_ctx))
            old_idx, new_idx = torch.cat(old_in), torch.cat(new_in) if new_in else torch.arange(0)
            ratios.append(_rms(w[:n_out, new_idx]) / max(_rms(w[:n_out, old_idx]), 1e-12))
            block = w[:n_out, old_idx] - w0[:n_out, old_idx]
            moved.append(float(block.norm() / w0[:n_out, old_idx].norm().clamp_min(1e-12)))
        lines.append(f"decoder level {level}: new->trained / trained->trained rms {sum(ratios) / len(ratios):.3f}; "
                     f"trained weights moved {100 * sum(moved) / len(moved):.2f} %")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    widened = sorted(name for name, run in ROUNDS.items() if run.widen)
    parser.add_argument("--round", choices=widened, default=widened[-1])
    parser.add_argument("--checkpoint", type=Path, default=None)
    args = parser.parse_args()
    run = ROUNDS[args.round]
    path = args.checkpoint or find_latest_checkpoint(CAMPAIGN / run.name)
    start, trained = load_checkpoint(run.start), load_checkpoint(path)
    old = load_checkpoint(run.init_from)["model"]["options"]["decoder_widths"]
    print(f"# python experiments/widening_use.py --round {args.round}; {path.relative_to(CAMPAIGN.parent.parent)} "
          f"(step {trained['step']}) against its start {Path(run.start).name}; {platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}")
    print(f"# trained decoder widths {old}, widened to {list(run.widen[0])}")
    for line in report(start["state_dict"], trained["state_dict"], list(old), list(run.widen[0])):
        print(line)


if __name__ == "__main__":
    main()
