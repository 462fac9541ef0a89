"""The recipe of the shipped ``synthetic-cpu`` model, in one command (its cost per step on a 2-core CPU:
``experiments/synthetic_cpu_facts.txt``):

    python experiments/train_shipped_model.py [--steps 5000] [--out runs/synthetic-cpu]

Trains the ``synthetic`` preset (small PWC-Net, 96x128 built-in synthetic data, census + smoothness + both
NccFlow losses, self-supervision in the second half, no ground truth) and writes the weights, without optimiser
state, to ``src/nccflow/weights/synthetic-cpu.pt`` with the inference options the model expects: images are
downsized to at most ``max_side`` pixels so that real motions come near the scale it was trained on.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from nccflow.models.checkpoint import load_checkpoint, save_checkpoint
from nccflow.training.config import load_config
from nccflow.training.trainer import train

TARGET = Path(__file__).resolve().parents[1] / "src" / "nccflow" / "weights" / "synthetic-cpu.pt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--out", default="runs/synthetic-cpu")
    parser.add_argument("--max-side", type=int, default=256)
    parser.add_argument("--target", default=str(TARGET))
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = load_config("synthetic", overrides=[f"optim.steps={args.steps}", f"out_dir={args.out}", "val_every=1000",
                                              "checkpoint_every=1000", "tensorboard=false"])
    result = train(cfg, resume=args.resume, progress=False)
    data = load_checkpoint(result.last_checkpoint)
    size = list(cfg.data.synthetic["size"])
    save_checkpoint(args.target, data["model"]["name"], data["model"]["options"], data["state_dict"],
                    step=data["step"], config=data["config"],
                    estimator={"max_side": args.max_side, "train_size": size},
                    card="nccflow synthetic-cpu: a small PWC-Net trained without ground truth on 96x128 built-in "
                         "synthetic data on a CPU; see docs/model_card.md")
    print(f"wrote {args.target} ({Path(args.target).stat().st_size / 2**20:.1f} MiB) from step {data['step']}")


if __name__ == "__main__":
    main()
