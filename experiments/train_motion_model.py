"""The recipe of the ``footage-motion-cpu`` model: ``footage-cpu`` fine-tuned over the whole motion range.

    python experiments/train_motion_model.py [--resume]

``footage-cpu`` learnt from footage moving 3-17 px per frame and synthetic objects moving up to 48 px, and fails
where real pairs move 20-200 px (KITTI, fast pans; ``docs/real-motion.md``). This recipe continues it with the
``footage`` preset on the same permissive clips (the same two held out) at frame strides 1, 2, 4 and 8 (the
trailer, the dashcam and the tennis pan at stride 8 move 30-140 px), mixed with 4000 built-in synthetic scenes
whose objects move up to 0.3 and whose camera moves up to 0.12 of the frame width (up to 115 / 46 px at 256x384;
the preset's ``FOOTAGE_SYNTHETIC_MOTION``), random crops at scales 0.5-1.25, 1600 steps, self-supervision in the
last 15 %, float32 (bfloat16 ``amp`` is emulated, ten times slower, on CPUs without AVX-512-BF16 / AMX). No ground
truth is read. ``--resume`` continues an interrupted run exactly; on a finished run it only writes the weights
again.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from paths import FOOTAGE
from train_footage_model import TRAIN_CLIPS

from nccflow.models.checkpoint import load_checkpoint, save_checkpoint
from nccflow.training.config import load_config
from nccflow.training.trainer import find_latest_checkpoint, train

WEIGHTS = Path(__file__).resolve().parents[1] / "src" / "nccflow" / "weights"
STRIDES = (1, 2, 4, 8)
SYNTHETIC = "synthetic:4000:0"
# The footage preset carries the motion range (synthetic motions, crop scales); the strides are in the spec.
OVERRIDES = ["init_from=footage-cpu", "selfsup_start_fraction=0.85", "optim.steps=1600", "tensorboard=false",
             "data.workers=1"]


def train_spec(root: Path = FOOTAGE / "permissive") -> str:
    parts = []
    for clip, _ in TRAIN_CLIPS:
        spec = clip.format(root)
        parts += [spec if k == 1 else f"{spec}:{k}" for k in STRIDES]
    return "+".join(parts + [SYNTHETIC])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/footage-motion-cpu", help="run folder")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--target", default=str(WEIGHTS / "footage-motion-cpu.pt"), help="weights written at the end")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = load_config("footage", overrides=[f"data.train={train_spec()}", f"out_dir={args.out}", *OVERRIDES])
    latest = find_latest_checkpoint(args.out) if args.resume else None
    if latest is not None and load_checkpoint(latest)["step"] >= cfg.optim.steps:
        print(f"{args.out} finished at step {cfg.optim.steps}: writing the weights from {latest}")
    else:
        result = train(cfg, resume=args.resume, progress=False)
        if result.interrupted:  # the weights ship from the finished run only
            print(f"interrupted at step {result.step}: resume with --resume")
            return
        latest = result.last_checkpoint
    data = load_checkpoint(latest)
    target = Path(args.target)
    save_checkpoint(target, data["model"]["name"], data["model"]["options"], data["state_dict"],
                    step=data["step"], config=data["config"],
                    estimator={"train_size": list(cfg.augment.geometric.crop_size)},
                    card="nccflow footage-motion-cpu: footage-cpu fine-tuned without ground truth over the whole "
                         "motion range (permissive footage at strides 1-8, large-motion synthetic scenes); see "
                         "docs/model_card_footage.md")
    print(f"wrote {target} ({target.stat().st_size / 2**20:.1f} MiB) from step {data['step']}")


if __name__ == "__main__":
    main()
