"""How far a widened round has put its new units to use: ``python experiments/widening_use.py [--round R]``.

A widened round (``train_distilled_model.Round.widen``) starts from a trained network whose every trained unit reads
nothing from the new units (those weights are zero, :mod:`nccflow.models.widening`). For the round's latest
checkpoint (or ``--checkpoint``) this prints, per decoder level and for the refinement, the root-mean-square of the
weights from new units into trained units beside that of the weights among trained units, and the relative change
of the trained units' own weights since the start. A ratio near 0 says training has not yet routed anything through
the new units (a flat curve would then say nothing about capacity); a ratio near 1 says they carry as much as the
trained ones. The start (``runs/widened-ROUND.pt``) is written again from the round's ``init_from`` when missing.
Output: ``experiments/widening_use.txt`` for the latest widened round, ``widening_use_roundN.txt`` for earlier ones
(printed; commit it by hand beside the curve).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import torch
from train_distilled_model import CAMPAIGN, ROUNDS, write_widened

from nccflow.models.checkpoint import load_checkpoint
from nccflow.training.trainer import find_latest_checkpoint


def _rms(x: torch.Tensor) -> float:
    return float(x.pow(2).mean().sqrt()) if x.numel() else 0.0


def dense_layers(state: dict, prefix: str) -> list[torch.Tensor]:
    """The weights (out, in, 3, 3) of one decoder's dense layers and its head, in order."""
    keys = sorted((k for k in state if k.startswith(prefix + "layers.") and k.endswith(".0.weight")),
                  key=lambda k: int(k.split(".")[3]))
    return [state[k] for k in keys] + [state[prefix + "to_flow.0.weight"]]


def _line(name: str, ratios: list[float], moved: list[float]) -> str:
    return (f"{name}: new->trained / trained->trained rms {sum(ratios) / len(ratios):.3f}; "
            f"trained weights moved {100 * sum(moved) / len(moved):.2f} %")


def _compare(w: torch.Tensor, w0: torch.Tensor, n_out: int, old_idx: torch.Tensor, new_idx: torch.Tensor):
    """rms(new -> trained) / rms(trained -> trained) and |W - W_start| / |W_start| of the trained block."""
    block = w[:n_out, old_idx]
    moved = float((block - w0[:n_out, old_idx]).norm() / w0[:n_out, old_idx].norm().clamp_min(1e-12))
    return _rms(w[:n_out, new_idx]) / max(_rms(block), 1e-12), moved


def report(start: dict, trained: dict, old_widths: list[int], new_widths: list[int],
           old_refine: list[int] | None = None) -> list[str]:
    """One line per decoder level (the dense input layout of nccflow.models.pwc.FlowDecoder), then one for the
    refinement when ``old_refine`` (its trained widths) is given: the mean over layers of rms(new -> trained) /
    rms(trained -> trained), and of |W - W_start| / |W_start| for the trained block."""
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
            ratio, move = _compare(w, w0, n_out, torch.cat(old_in), torch.cat(new_in) if new_in else torch.arange(0))
            ratios.append(ratio)
            moved.append(move)
        lines.append(_line(f"decoder level {level}", ratios, moved))
    if old_refine:
        ratios, moved = [], []
        old_in = torch.cat([torch.arange(old_ctx), new_ctx + torch.arange(2)])  # [context, flow]
        new_in = torch.arange(old_ctx, new_ctx)
        for k, n_out in enumerate([*old_refine, 2]):
            w, w0 = trained[f"refinement.body.{k}.0.weight"], start[f"refinement.body.{k}.0.weight"]
            ratio, move = _compare(w, w0, n_out, old_in, new_in)
            ratios.append(ratio)
            moved.append(move)
            old_in, new_in = torch.arange(n_out), torch.arange(n_out, w.shape[0])
        lines.append(_line("refinement", ratios, moved))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    widened = sorted(name for name, run in ROUNDS.items() if run.widen)
    parser.add_argument("--round", choices=widened, default=widened[-1])
    parser.add_argument("--checkpoint", type=Path, default=None)
    args = parser.parse_args()
    run = ROUNDS[args.round]
    path = (args.checkpoint or find_latest_checkpoint(CAMPAIGN / run.name)).resolve()
    write_widened(run)  # the start, if this checkout lacks it (deterministic; needs run.init_from)
    start, trained = load_checkpoint(run.start), load_checkpoint(path)
    old = load_checkpoint(run.init_from)["model"]["options"]
    print(f"# python experiments/widening_use.py {' '.join(sys.argv[1:])}; {path.relative_to(CAMPAIGN.parent.parent)} "
          f"(step {trained['step']}) against its start {Path(run.start).name}; {platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}")
    print(f"# trained decoder widths {old['decoder_widths']}, widened to {list(run.widen[0])}; refinement "
          f"{old['refine_widths']} to {list(run.widen[1])}")
    for line in report(start["state_dict"], trained["state_dict"], list(old["decoder_widths"]), list(run.widen[0]),
                       list(old["refine_widths"])):
        print(line)


if __name__ == "__main__":
    main()
