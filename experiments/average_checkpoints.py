"""Average the weights of checkpoints of one run (stochastic weight averaging, Izmailov et al. 2018).

    python experiments/average_checkpoints.py OUT.pt A.pt B.pt [C.pt ...]

Writes ``OUT.pt`` (atomically): the checkpoint of the last input with every floating-point tensor of its state dict
replaced by the uniform mean of that tensor over the inputs. The inputs must hold the same network (name, options
and parameter shapes); the network has no batch statistics, so the mean of the weights is the whole averaged model.
It keeps no optimiser state, so it is measured, never resumed. The step recorded is the last input's, and ``averaged_from`` lists every input with its step, so that
``distill_curve.py --checkpoint OUT.pt`` places the average at the point of the run where its newest member ends.

Why: along round 11 of the campaign at a constant rate the network alone moved by several px between checkpoints
1,000 steps apart on the same pairs (the warped pans 38 -> 51 px at 384 px while Chairs and KITTI improved;
``distill_curve.jsonl``), the picture of weights that wander around a basin rather than descend; the mean of such
points is often better than each (Izmailov et al., "Averaging weights leads to wider optima", UAI 2018).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from nccflow.models.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402


def average(paths: list[Path]) -> dict:
    """The checkpoint of ``paths[-1]`` with each floating-point tensor the mean of that tensor over ``paths``."""
    datas = [load_checkpoint(p) for p in paths]
    last = datas[-1]
    for path, data in zip(paths, datas):
        if data["model"] != last["model"] or data["state_dict"].keys() != last["state_dict"].keys():
            raise SystemExit(f"{path}: holds another network than {paths[-1]} ({data['model']['name']})")
    state = {}
    for key, tensor in last["state_dict"].items():
        if tensor.is_floating_point():
            state[key] = sum(d["state_dict"][key].double() for d in datas).div(len(datas)).to(tensor.dtype)
        else:
            state[key] = tensor
    return {**last, "state_dict": state,
            "averaged_from": [{"source": str(p), "step": int(d["step"])} for p, d in zip(paths, datas)]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("inputs", type=Path, nargs="+")
    args = parser.parse_args()
    if len(args.inputs) < 2:
        parser.error("inputs: at least two checkpoints to average")
    data = average(args.inputs)
    # the optimiser's moments, the scheduler and the random state belong to the last input's point of training, not
    # to the average: leaving them out makes the file one to measure, never one to resume
    extra = {k: v for k, v in data.items() if k in ("step", "config", "averaged_from")}
    out = save_checkpoint(args.out, data["model"]["name"], data["model"]["options"], data["state_dict"], **extra)
    print(f"wrote {out}: the mean of steps {', '.join(str(m['step']) for m in data['averaged_from'])}")


if __name__ == "__main__":
    main()
