"""The training campaign of ``footage-distill-cpu``: the network taught by a classical teacher and by real frames moved
by known motions, beside the paper's objective, from the permissive footage only. Resumable over several sittings:

    python experiments/train_distilled_model.py              # first sitting: teacher pairs, then training
    python experiments/train_distilled_model.py --resume     # every later sitting (exact resume)
    python experiments/train_distilled_model.py --resume --minutes 120   # a sitting's budget, then a checkpoint
    python experiments/train_distilled_model.py --weights    # write the shipped weights from the latest checkpoint

What it trains on (no ground truth of any benchmark, no frame of a held-out clip):

1. ``teacher``: pairs of the five training clips of ``footage-cpu`` (``train_footage_model.TRAIN_CLIPS``) at frame
   strides 1, 2, 4 and 8 (small to large real motion), scaled to a longer side of 512 px, labelled by OpenCV-contrib's
   DenseRLOF where its forward and backward flows agree (:func:`nccflow.inference.teacher.teacher_flow`). Written
   once to ``runs/teacher-rlof`` (deterministic; about 0.7 s a pair on the 2-core machine), never committed. A round
   whose ``teacher`` is a checkpoint labels the same pairs with that network's whole default inference instead (its
   passes, DIS and the homography as candidates, the choice, the refinement: the ensemble, with the better network
   in it), written once to ``runs/teacher-ROUND-STEP``.
2. ``warped``: frames of the same clips moved by random homographies (up to 120 px at 512 px) with, in 60 % of the
   pairs, a second real region moving on its own (:class:`nccflow.data.WarpedFrames`): exact flow and occlusions
   on real texture, blur and compression.
3. ``synthetic``: the built-in scenes at 256x448 with the footage preset's motion range (exact flow).

The objective is the footage preset's (census, smoothness, both geometric losses with the authors' normalisation,
self-supervision in the last 30 %) plus the ``distill`` term at :data:`DISTILL` towards each pair's target flow.
Random 192x384 crops (the network alone is then run at a longer side of 384-512 px), batch 4, starting from
``footage-cpu``'s weights. The run folder is ``experiments/campaign/footage-distill``; between sittings its
latest checkpoint and ``metrics.jsonl`` are committed (``--commit-files`` lists what to add).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from paths import FOOTAGE, ROOT
from torch.utils.data import Subset
from train_footage_model import TRAIN_CLIPS

from nccflow import load_estimator
from nccflow.data import from_spec
from nccflow.data.teacher import TEACHER_MANIFEST
from nccflow.inference.teacher import write_teacher_pairs
from nccflow.losses.objective import WEIGHTS as PAPER_TERMS
from nccflow.models import build_model
from nccflow.models.checkpoint import load_checkpoint, save_checkpoint
from nccflow.models.widening import widen_decoders
from nccflow.training.config import load_config
from nccflow.training.trainer import find_latest_checkpoint, train

CAMPAIGN = ROOT / "experiments" / "campaign"
RUN = CAMPAIGN / "footage-distill"
TEACHER = ROOT / "runs" / "teacher-rlof"
WEIGHTS = ROOT / "src" / "nccflow" / "weights" / "footage-distill-cpu.pt"
STRIDES = (1, 2, 4, 8)
PAIRS_PER_STRIDE = 40  # per clip: 5 clips x 4 strides x 40 = 800 teacher pairs
WARPED_PER_CLIP = 240
STEPS = 30_000


@dataclass(frozen=True)
class Round:
    """One run of the campaign: its folder under ``experiments/campaign``, the weight of the ``distill`` term, the
    checkpoint (or registry name) its network starts from, Adam's learning rate and the number of warped pairs made
    from each training clip, and whether the paper's terms train beside the ``distill`` term."""

    name: str
    distill: float
    init_from: str
    lr: float = 2e-4
    warped_per_clip: int = WARPED_PER_CLIP
    paper_terms: bool = True  # False: the distill term alone (census, smoothness, geometry, self-supervision at 0)
    distill_levels: str = "output"  # "all": the distill term on every decoded level (LossConfig.distill_levels)
    max_motion: float | None = None  # the warps' largest translation (px at 512; objects' 2/3 of it); None: 120/80
    still: float = 0.0  # the share of warped pairs whose background stays where it is (data.warped.still_probability)
    power: float = 1.0  # the distill term's per-pixel exponent (LossConfig.distill_power): 1, the end-point error
    teacher: str = "rlof"  # who labels the teacher pairs: "rlof" (DenseRLOF), or a checkpoint whose network runs
    # through footage-cpu's default inference (the ensemble teacher)
    widen: tuple[tuple[int, ...], tuple[int, ...]] | None = None  # (decoder_widths, refine_widths): the network of
    # init_from widened to them, computing the same flows (nccflow.models.widening), is where the round starts

    @property
    def start(self) -> str:
        """The checkpoint (or registry name) training starts from: ``init_from``, or its widened copy
        ``runs/widened-ROUND.pt`` (written by :func:`write_widened`)."""
        return str(ROOT / "runs" / f"widened-{self.name}.pt") if self.widen else self.init_from

    @property
    def teacher_folder(self) -> Path:
        """Where the round's teacher pairs are cached: ``runs/teacher-rlof``, or ``runs/teacher-ROUND-STEP`` for a
        checkpoint ``experiments/campaign/ROUND/checkpoints/step_STEP.pt``."""
        if self.teacher == "rlof":
            return TEACHER
        path = Path(self.teacher)
        return ROOT / "runs" / f"teacher-{path.parent.parent.name}-{int(path.stem.split('_')[-1])}"


# Round 1 pulled the network towards the targets at 0.1, where census pulls 1.2-1.7x harder than distill
# (experiments/distill_gradients.txt) and the curve stayed flat; round 2 starts from round 1's committed checkpoint
# with distill at 1, so the targets pull about 6x harder than census. Round 2 learned the warped pans by step 1500
# and lost ground everywhere from 1500 to 2000 (docs/distillation.md); round 3 goes on from its step 2000 at a
# quarter of the learning rate. Round 4 repeats round 2 (same start, weight and rate) with a third of the warped pairs
# (80 a clip: 17 % of the pairs instead of 43 %), the one change, to see whether the teacher's real small motion
# then holds. It moved along the same line; experiments/network_response.txt then showed that the network fits such
# targets within tens of steps alone, so round 5 asks whether the targets teach real motion at all with the paper's
# terms off (from footage-cpu, round 2's data and rate). Neither taught the network to read motion it could not read
# before: experiments/level_supervision.txt shows that 300 steps on the warps as drawn (up to 120 px) collapse
# footage-cpu to one flow for every pair, with the term on the output or on every level, while warps of up to 24 px
# with the term on every level at half the rate keep its reading of 0-10 px and start a response at 20-40 px. Round
# 6 is that curriculum's first stage in the full mix (teacher pairs, warps up to 24 px, synthetic; paper's terms
# on), from footage-cpu; round 7 doubles the warps (up to 48 px, objects 32 px) from its last checkpoint (step 2208),
# round 8 doubles them again (up to 96 px, objects 64 px) from round 7's last checkpoint (step 1152), and round 9 takes
# them to the range the campaign first drew (up to 120 px, objects 80 px) from round 8's last (step 2736). Round 9 read
# 20-40 px worse than round 8 (network_response_round9.txt), and round 8 invents motion on still teacher pairs
# (distill_targets_round8.txt): round 10 goes back to round 8's checkpoint and range with a quarter of the warped pairs
# still (data.warped.still_probability) at half the rate. It is the best network of the chain on most groups
# (docs/distillation.md, sitting 6), but from its step 4278 to 5152 it lost small motion again (a still teacher pair
# 10.9 -> 20.4 px, distill_targets_round11.txt) while the larger errors of the warped pairs, tens of px, set the
# term's mean. Round 11 goes on from round 10's step 4278 with the one change of PWC-Net's robust penalty (the
# distance to the power 0.4, at weight 1/0.4 so that a 1 px error pulls as before and a 50 px one ten times less).
# It won back the small motion and held-out footage and gave up part of round 10's KITTI and warped-pan figures
# (docs/distillation.md, sitting 7). Its synthetic validation stayed at 27-28 px from step 1000 to 4000 while the
# per-batch distill term swung 1.6-3.1 at a constant rate, the picture of a rate too high to settle: round 12 goes
# on from round 11's step 4507 with the one change of a quarter of the rate (1.25e-5), the step UFlow's schedule
# takes late in training, to measure what annealing alone adds. Round 13 is the iteration: the teacher pairs
# labelled again by the ensemble with round 11's step 4507 in it (footage-cpu's default inference with that network:
# through it that network scores best of the campaign on Chairs and KITTI, docs/distillation.md,
# sitting 8), round 12's rate, from round 11's step 4507. Sitting 9 took rounds 12 and 13 from step 1263 to 2526: every group at
# 384 px moved by at most 5 % and the two stayed within 4.3 % of each other (docs/distillation.md, sitting 9), so
# round 14 asks whether capacity is what holds the network: round 13's step 2526 with its decoders and refinement
# twice as wide (2.6x the parameters; nccflow.models.widening, which keeps its flows), round 13's recipe otherwise.
# UFlow's decoder widths would cost 4x a step and 20.5 MiB of weights (benchmarks/capacity.txt). By its step 1000 the
# weights from new units into trained ones had grown to 1-2 % of the trained ones' (experiments/widening_use.txt):
# at round 13's rate the new units barely take part, so a flat curve there says nothing about capacity. Round 15 is
# round 14 at four times the rate (5e-5, rounds 10 and 11's).
ROUNDS = {
    "footage-distill": Round("footage-distill", 0.1, "footage-cpu"),
    "footage-distill-w1": Round("footage-distill-w1", 1.0, str(RUN / "checkpoints" / "step_00000658.pt")),
    "footage-distill-w1-slow": Round("footage-distill-w1-slow", 1.0,
                                     str(CAMPAIGN / "footage-distill-w1" / "checkpoints" / "step_00002000.pt"), 5e-5),
    "footage-distill-w1-warped80": Round("footage-distill-w1-warped80", 1.0,
                                         str(RUN / "checkpoints" / "step_00000658.pt"), warped_per_clip=80),
    "footage-distill-only": Round("footage-distill-only", 1.0, "footage-cpu", paper_terms=False),
    "footage-levels-m24": Round("footage-levels-m24", 1.0, "footage-cpu", 1e-4, distill_levels="all", max_motion=24),
    "footage-levels-m48": Round("footage-levels-m48", 1.0,
                                str(CAMPAIGN / "footage-levels-m24" / "checkpoints" / "step_00002208.pt"), 1e-4,
                                distill_levels="all", max_motion=48),
    "footage-levels-m96": Round("footage-levels-m96", 1.0,
                                str(CAMPAIGN / "footage-levels-m48" / "checkpoints" / "step_00001152.pt"), 1e-4,
                                distill_levels="all", max_motion=96),
    "footage-levels-m120": Round("footage-levels-m120", 1.0,
                                 str(CAMPAIGN / "footage-levels-m96" / "checkpoints" / "step_00002736.pt"), 1e-4,
                                 distill_levels="all", max_motion=120),
    "footage-levels-m96-still": Round("footage-levels-m96-still", 1.0,
                                      str(CAMPAIGN / "footage-levels-m96" / "checkpoints" / "step_00002736.pt"), 5e-5,
                                      distill_levels="all", max_motion=96, still=0.25),
    "footage-levels-m96-robust": Round("footage-levels-m96-robust", 2.5,
                                       str(CAMPAIGN / "footage-levels-m96-still" / "checkpoints" / "step_00004278.pt"),
                                       5e-5, distill_levels="all", max_motion=96, still=0.25, power=0.4),
    "footage-levels-m96-robust-slow": Round("footage-levels-m96-robust-slow", 2.5,
                                            str(CAMPAIGN / "footage-levels-m96-robust" / "checkpoints"
                                                / "step_00004507.pt"),
                                            1.25e-5, distill_levels="all", max_motion=96, still=0.25, power=0.4),
    "footage-levels-m96-ensemble": Round("footage-levels-m96-ensemble", 2.5,
                                         str(CAMPAIGN / "footage-levels-m96-robust" / "checkpoints"
                                             / "step_00004507.pt"),
                                         1.25e-5, distill_levels="all", max_motion=96, still=0.25, power=0.4,
                                         teacher=str(CAMPAIGN / "footage-levels-m96-robust" / "checkpoints"
                                                     / "step_00004507.pt")),
}
# Rounds 14 and 15: round 13's recipe from its step 2526, widened (and round 15 at four times the rate).
_X2 = replace(ROUNDS["footage-levels-m96-ensemble"], name="footage-levels-m96-ensemble-x2",
              init_from=str(CAMPAIGN / "footage-levels-m96-ensemble" / "checkpoints" / "step_00002526.pt"),
              widen=((64, 64, 48, 32, 16), (64, 64, 64, 48, 32, 16)))
ROUNDS.update({_X2.name: _X2, f"{_X2.name}-fast": replace(_X2, name=f"{_X2.name}-fast", lr=5e-5)})
LATEST = "footage-levels-m96-ensemble-x2-fast"


def clip_specs(root: Path = FOOTAGE / "permissive") -> list[str]:
    return [clip.format(root) for clip, _ in TRAIN_CLIPS]


def teacher_pairs():
    """The teacher's input pairs, in a fixed order: per clip and stride, PAIRS_PER_STRIDE spread over the clip."""
    for spec in clip_specs():
        for stride in STRIDES:
            clip = from_spec(f"{spec}:{stride}")
            picks = sorted({int(i) for i in np.linspace(0, len(clip) - 1, min(PAIRS_PER_STRIDE, len(clip)))})
            yield from Subset(clip, picks)


def train_spec(warped_per_clip: int = WARPED_PER_CLIP, teacher: Path = TEACHER) -> str:
    warped = [f"warped:{warped_per_clip}:{k}:{spec}" for k, spec in enumerate(clip_specs())]
    return "+".join([f"teacher:{teacher}", *warped, "synthetic:800:0"])


def teacher_method(run: Round):
    """What labels ``run``'s teacher pairs: ``"rlof"``, or the round's teacher checkpoint's network through the
    shipped default inference (footage-cpu's settings, float32 on the CPU), as a flow function."""
    if run.teacher == "rlof":
        return "rlof"
    network = load_estimator(run.teacher, device="cpu", precision="float32").model
    estimator = load_estimator("footage-cpu", device="cpu", precision="float32").with_model(network)
    return lambda image1, image2: estimator.predict_batch(image1, image2).flow


def overrides(out: Path, run: Round) -> list[str]:
    return [f"data.train={train_spec(run.warped_per_clip, run.teacher_folder)}", "data.val=synthetic:32:3000",
            "data.flow_targets=true",
            "data.synthetic.size=[256,448]", "data.workers=1", f"init_from={run.start}", f"out_dir={out}",
            "tensorboard=false", "augment.geometric.crop_size=[192,384]", "augment.geometric.scale_range=[0.75,1.25]",
            f"loss.distill={run.distill}", f"optim.lr={run.lr}", "optim.batch_size=4", f"optim.steps={STEPS}",
            "optim.schedule=exponential", "optim.decay_after=15000", "optim.decay_every=5000",
            "val_every=1000", "checkpoint_every=250", "keep_last=2", "log_every=50",
            f"loss.distill_levels={run.distill_levels}", f"loss.distill_power={run.power:g}",
            *([] if run.max_motion is None else [f"data.warped.translation=[0,{run.max_motion:g}]",
                                                 f"data.warped.object_translation=[0,{2 * run.max_motion / 3:g}]"]),
            *([] if run.still == 0 else [f"data.warped.still_probability={run.still:g}"]),
            *([] if run.paper_terms else [f"loss.{name}=0" for name in PAPER_TERMS]),
            *([] if run.widen is None else [f"model.options.decoder_widths={list(run.widen[0])}".replace(" ", ""),
                                            f"model.options.refine_widths={list(run.widen[1])}".replace(" ", "")])]


def write_widened(run: Round) -> None:
    """``run.start``: the network of ``run.init_from`` widened to ``run.widen`` (seed 0, deterministic), written
    atomically once; its flows equal the trained network's (:func:`nccflow.models.widening.widen_decoders`)."""
    target = Path(run.start)
    if target.is_file():
        return
    data = load_checkpoint(run.init_from)
    network = build_model(data["model"]["name"], **data["model"]["options"])
    network.load_state_dict(data["state_dict"])
    wider, options = widen_decoders(network, data["model"]["options"], *run.widen)
    target.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(target, data["model"]["name"], options, wider.state_dict(), step=0, config=data["config"],
                    card=f"{Path(run.init_from).relative_to(ROOT)} widened to decoder_widths {list(run.widen[0])}, "
                         f"refine_widths {list(run.widen[1])} (nccflow.models.widening)")
    print(f"wrote {target} from {run.init_from}", flush=True)


def write_weights(out: Path) -> None:
    latest = find_latest_checkpoint(out)
    data = load_checkpoint(latest)
    save_checkpoint(WEIGHTS, data["model"]["name"], data["model"]["options"], data["state_dict"], step=data["step"],
                    config=data["config"], estimator={"max_side": 512, "train_size": [192, 384]},
                    card="nccflow footage-distill-cpu: a small PWC-Net trained from footage-cpu on permissive footage, "
                         "distilled from DenseRLOF and from known warps of real frames beside the NccFlow objective; "
                         "see docs/model_card_distill.md")
    print(f"wrote {WEIGHTS} ({WEIGHTS.stat().st_size / 2**20:.1f} MiB) from step {data['step']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resume", action="store_true", help="continue the run from its latest checkpoint")
    parser.add_argument("--max-steps", type=int, default=None, help="stop this sitting after N more steps")
    parser.add_argument("--minutes", type=float, default=None,
                        help="stop this sitting after the first step past M minutes of training (checkpoint saved)")
    parser.add_argument("--weights", action="store_true", help="only write the weights from the latest checkpoint")
    parser.add_argument("--teacher-only", action="store_true",
                        help="only write (or complete) the round's teacher pairs, then stop")
    parser.add_argument("--round", choices=sorted(ROUNDS), default=LATEST, help=f"the run (default {LATEST})")
    parser.add_argument("--out", type=Path, default=None, help="the run folder (default experiments/campaign/ROUND)")
    args = parser.parse_args()
    run = ROUNDS[args.round]
    args.out = args.out or CAMPAIGN / run.name
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stdout)
    if args.weights:
        write_weights(args.out)
        return
    info = {"clips": clip_specs(), "strides": list(STRIDES)}
    folder = run.teacher_folder
    manifest = folder / TEACHER_MANIFEST
    done = json.loads(manifest.read_text()) if manifest.is_file() else {}
    if {k: done.get(k) for k in info} != info or len(list(folder.glob("[0-9]*.npz"))) != done.get("pairs"):
        name = ("rlof" if run.teacher == "rlof" else "footage-cpu's default inference with the network of "
                f"{Path(run.teacher).resolve().relative_to(ROOT)}")
        write_teacher_pairs(teacher_pairs(), folder, teacher_method(run), max_side=512, info=info,
                            name=name)  # resumes a partial folder
    print(f"{folder}: {json.loads(manifest.read_text())['pairs']} teacher pairs", flush=True)
    if args.teacher_only:
        return
    if run.widen is not None and not args.resume:
        write_widened(run)
    cfg = load_config("footage", overrides=overrides(args.out, run))
    deadline = None if args.minutes is None else time.monotonic() + 60 * args.minutes
    # train() also turns SIGTERM into a checkpoint of the last step (the sitting's way to stop early)
    result = train(cfg, resume=args.resume, progress=False, max_steps=args.max_steps, deadline=deadline)
    print(f"stopped at step {result.step} of {cfg.optim.steps}", flush=True)


if __name__ == "__main__":
    main()
