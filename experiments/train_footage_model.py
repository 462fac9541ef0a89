"""The recipe of the shipped ``footage-cpu`` model and of its UFlow baseline, one command each:

    python experiments/train_footage_model.py            [--resume]   # NccFlow objective -> footage-cpu.pt
    python experiments/train_footage_model.py --baseline [--resume]   # the same with a3 = a4 = 0 (UFlow)

Fine-tunes the shipped ``synthetic-cpu`` network with the ``footage`` preset (3000 steps of batch 2, random
256x384 crops, self-supervision in the last 30 %) on the clips of ``../shared/data/footage/permissive/``
(licences that allow shipping the weights) except the held-out ones, each clip at two frame strides (the
second for larger motions), mixed with 2000 built-in synthetic pairs rendered at the crop size. No ground
truth is read. ``--resume`` continues an interrupted run from its last checkpoint (exactly), or, on a finished run, only
writes the weights again (with the current inference options). Measured on the
2-core development machine with one thread per run and the two runs side by side: see docs/model_card_footage.md.
The held-out clips (:data:`HELD_OUT`) are what ``experiments/footage_results.py`` chooses and reports on.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from paths import FOOTAGE

from nccflow.models.checkpoint import load_checkpoint, save_checkpoint
from nccflow.training.config import load_config
from nccflow.training.trainer import find_latest_checkpoint, train

WEIGHTS = Path(__file__).resolve().parents[1] / "src" / "nccflow" / "weights"
# (clip, second stride): the first stride is always 1
TRAIN_CLIPS = [("video:{}/sintel-trailer.mp4", 2), ("video:{}/udacity-highway.mp4", 3), ("frames:{}/sam2-bedroom", 2),
               ("video:{}/sam2-cups.mp4", 3), ("frames:{}/davis-tennis", 2)]
HELD_OUT = {"udacity-city": "video:{}/udacity-city.mp4", "sam2-coffee": "video:{}/sam2-coffee.mp4"}
# The footage preset's motion range when footage-cpu was trained (it has grown since: config.FOOTAGE_SYNTHETIC_MOTION).
AS_TRAINED = ["data.synthetic.max_motion=0.125", "data.synthetic.background_motion=0.025",
              "augment.geometric.scale_range=[0.8,1.25]"]
# The inference option shipped: None runs the network at each input's own size. Chosen without labels on the
# held-out permissive clips by `experiments/footage_results.py --part maxside` (docs/footage-results.md).
MAX_SIDE = None


def train_spec(root: Path = FOOTAGE / "permissive") -> str:
    parts = []
    for clip, stride in TRAIN_CLIPS:
        spec = clip.format(root)
        parts += [spec, f"{spec}:{stride}"]
    return "+".join(parts + ["synthetic:2000:0"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", action="store_true", help="UFlow: no non-intersection / non-blocking loss")
    parser.add_argument("--out", default=None, help="run folder (runs/footage-cpu or runs/footage-uflow)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--target", default=None, help="weights file written at the end")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    name = "footage-uflow" if args.baseline else "footage-cpu"
    out = args.out or f"runs/{name}"
    overrides = [f"data.train={train_spec()}", f"out_dir={out}", "tensorboard=false", "data.workers=1", *AS_TRAINED]
    if args.baseline:
        overrides += ["loss.non_intersection=0", "loss.non_blocking=0"]
    cfg = load_config("footage", overrides=overrides)
    latest = find_latest_checkpoint(out) if args.resume else None
    if latest is not None and load_checkpoint(latest)["step"] >= cfg.optim.steps:
        print(f"{out} finished at step {cfg.optim.steps}: writing the weights from {latest}")
    else:
        latest = train(cfg, resume=args.resume, progress=False).last_checkpoint
    data = load_checkpoint(latest)
    target = Path(args.target or (WEIGHTS / f"{name}.pt" if not args.baseline else Path(out) / f"{name}.pt"))
    objective = "UFlow (a3 = a4 = 0)" if args.baseline else "NccFlow"
    save_checkpoint(target, data["model"]["name"], data["model"]["options"], data["state_dict"],
                    step=data["step"], config=data["config"],
                    estimator={"max_side": MAX_SIDE, "train_size": list(cfg.augment.geometric.crop_size)},
                    card=f"nccflow {name}: a small PWC-Net fine-tuned from synthetic-cpu without ground truth on "
                         f"real footage (permissive licences), {objective} objective; see docs/model_card_footage.md")
    print(f"wrote {target} ({target.stat().st_size / 2**20:.1f} MiB) from step {data['step']}")


if __name__ == "__main__":
    main()
