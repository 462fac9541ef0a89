"""Do the campaign's target flows explain its frames? A check of the data ``train_distilled_model.py`` trains on.

    python experiments/distill_targets.py        # prints the table, for the latest round's parts and motions
    python experiments/distill_targets.py --checkpoint footage-cpu --checkpoint PATH   # also the networks' EPE

``experiments/distill_targets.txt`` is the output of ``--round footage-distill-only`` with the checkpoints it names
(rounds 1-5 draw the same parts and motions).

For a few pairs of each part of the training set (the DenseRLOF teacher pairs, the warped frames of each clip, the
synthetic scenes), as stored and after the campaign's augmentation (crop, flips, scale), the mean absolute grey
difference (0-255) between frame 1 and frame 2, and between frame 1 and frame 2 warped back by the target flow
(:func:`nccflow.core.warping.backward_warp`), over the pixels where the target is valid and lands inside the frame.
A target in the wrong direction, unscaled by a resize or not negated by a flip leaves the second figure as large as
the first; a right one leaves what occlusions, blur and noise cause.

With ``--checkpoint`` (repeatable; a registry name or a checkpoint file), each network alone (one pass at the crop's
size, nothing classical, no refinement) on the same augmented crops: its mean EPE against the target over the valid
pixels, which is the ``distill`` term of that part (:func:`nccflow.losses.objective.distill_loss` up to its
robust epsilon). The training log holds only the term of whole mixed batches; this says which part it comes from.

With ``--per-pair`` (and ``--pairs N``, default 6), one row per pair under its part's row: the median and mean of
the target's length over its valid pixels, each network's EPE and DIS medium's (OpenCV, on the same augmented crop,
grey): a part's mean can hide that a network improves on its few large motions and loses on its many small ones.
``distill_targets_round8.txt`` is the output of ``--round footage-levels-m96 --pairs 16 --per-pair --checkpoint
footage-cpu --checkpoint campaign/footage-levels-m96/checkpoints/step_00002736.pt`` (round 8's last checkpoint); ``distill_targets_round10.txt`` of ``--round footage-levels-m96-still --pairs 16
--per-pair --checkpoint footage-cpu --checkpoint campaign/footage-levels-m96/checkpoints/step_00002736.pt --checkpoint
campaign/footage-levels-m96-still/checkpoints/step_00004278.pt`` (in git history at 204ae49; round 10's data, a quarter of its warped pairs
still, so its warped rows are not round 8's); ``distill_targets_round11.txt`` of ``--round footage-levels-m96-robust
--pairs 16 --per-pair --checkpoint footage-cpu --checkpoint campaign/footage-levels-m96-still/checkpoints/step_00004278.pt
--checkpoint campaign/footage-levels-m96-still/checkpoints/step_00005152.pt --checkpoint
campaign/footage-levels-m96-robust/checkpoints/step_00003547.pt`` (round 10's two at 204ae49 and 719932d; round 11's
data are round 10's, so the rows compare); ``distill_targets_round12.txt`` of ``--round footage-levels-m96-robust-slow
--pairs 16 --per-pair --checkpoint footage-cpu`` and ``--checkpoint`` round 11's step 4507, round 12's step 1263 and
round 13's step 1263 (at 0656327, 3087a34 and 3de45f2; on the DenseRLOF teacher's data, as in the files before);
``distill_targets_ensemble.txt`` of ``--round footage-levels-m96-ensemble --pairs 16`` (the ensemble teacher's
targets).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch
from real_motion import machine
from train_distilled_model import CAMPAIGN, LATEST, ROUNDS, clip_specs, overrides

from nccflow import load_estimator
from nccflow.core.warping import backward_warp
from nccflow.data import from_spec
from nccflow.training.batches import AugmentedPairs
from nccflow.training.config import load_config

PAIRS_PER_PART = 6


def residuals(images: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor) -> tuple[float, float, float]:
    """(|I1 - I2|, |I1 - warp(I2, flow)|) in grey levels 0-255 and the fraction of pixels compared.

    Args:
        images: (2, 3, H, W) in [0, 1]; flow: (2, H, W) px; valid: (H, W) or (1, H, W), nonzero where valid.
    """
    h, w = images.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    x2, y2 = xs + flow[0], ys + flow[1]
    inside = (x2 >= 0) & (x2 <= w - 1) & (y2 >= 0) & (y2 <= h - 1)
    ok = (valid.reshape(h, w) > 0) & torch.isfinite(flow).all(0) & inside
    grey = images.mean(1)  # (2, H, W)
    warped = backward_warp(images[1:2], torch.nan_to_num(flow)[None])[0].mean(0)
    before = (grey[0] - grey[1]).abs()[ok].mean().item() * 255
    after = (grey[0] - warped).abs()[ok].mean().item() * 255
    return before, after, ok.float().mean().item()


def network_epe(estimator, images: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor) -> float:
    """Mean EPE (px) of the network's flow of ``images`` (2, 3, H, W) against ``flow`` (2, H, W) over the pixels
    where ``valid`` (H, W) or (1, H, W) is nonzero and the target is finite."""
    predicted = estimator.predict_batch(images[0:1], images[1:2]).flow[0]
    ok = (valid.reshape(flow.shape[-2:]) > 0) & torch.isfinite(flow).all(0)
    return (predicted - torch.nan_to_num(flow)).norm(dim=0)[ok].mean().item()


def dis_epe(images: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor) -> float:
    """Mean EPE (px) of OpenCV DIS medium on ``images`` (2, 3, H, W) in grey against ``flow`` (2, H, W), over the
    pixels where ``valid`` (H, W) or (1, H, W) is nonzero and the target is finite."""
    grey = [(images[k].mean(0).numpy() * 255).round().astype(np.uint8) for k in (0, 1)]
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    predicted = torch.from_numpy(dis.calc(grey[0], grey[1], None)).permute(2, 0, 1)
    ok = (valid.reshape(flow.shape[-2:]) > 0) & torch.isfinite(flow).all(0)
    return (predicted - torch.nan_to_num(flow)).norm(dim=0)[ok].mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", default=[], help="also the EPE of this network alone")
    parser.add_argument("--round", choices=sorted(ROUNDS), default=LATEST,
                        help=f"the round whose parts and augmentation are drawn (default {LATEST}; "
                             "distill_targets.txt: footage-distill-only)")
    parser.add_argument("--pairs", type=int, default=PAIRS_PER_PART, help="pairs per part, spread over it")
    parser.add_argument("--per-pair", action="store_true",
                        help="also a row per pair: |target| median / mean, each network's EPE and DIS medium's")
    args = parser.parse_args()
    if args.pairs < 1:
        parser.error(f"--pairs must be at least 1, got {args.pairs}")
    torch.set_num_threads(1)
    run = ROUNDS[args.round]
    cfg = load_config("footage", overrides=overrides(CAMPAIGN / run.name, run))
    crop = max(cfg.augment.geometric.crop_size)
    networks = {c: load_estimator(c, device="cpu", precision="float32", max_side=crop, coarse_to_fine=(),
                                  starts=("zero",), classical=(), refine=False, colour_weight=0.0,
                                  homography_margins=(0.0, 0.0)) for c in args.checkpoint}
    parts = {"teacher (DenseRLOF)" if run.teacher == "rlof" else "teacher (ensemble)": f"teacher:{run.teacher_folder}"}
    parts |= {f"warped {spec.split('/')[-1]}": f"warped:{run.warped_per_clip}:{k}:{spec}"
              for k, spec in enumerate(clip_specs())}
    parts["synthetic"] = "synthetic:800:0"
    # the scenes as the trainer draws them (data.synthetic: 256x448, the footage preset's motion range)
    synthetic = {k: tuple(v) if k == "size" else v for k, v in cfg.data.synthetic.items()}
    print("mean |grey difference| (0-255) over valid pixels whose target lands in the frame: frame 1 against frame 2 "
          "-> against frame 2 warped back by the target")
    labels = [f"EPE {Path(c).parent.parent.name} {int(Path(c).stem.split('_')[-1])}" if Path(c).is_file()
              else f"EPE {c}" for c in networks]
    width = max([len(label) for label in labels], default=0)
    heads = "".join(f" {label:>{width}}" for label in labels)
    print(f"{'part':<32} {'stored':>16} {'augmented':>16} {'|target| px':>12} {'compared':>9}{heads}")
    for name, spec in parts.items():
        data = from_spec(spec, cfg.data.footage, cfg.data.warped, **synthetic)  # the round's motions
        augmented = AugmentedPairs(data, cfg.augment, targets=True)
        rows = {"stored": [], "augmented": []}
        sizes, shares, epes, lines = [], [], {c: [] for c in networks}, []
        for i in np.linspace(0, len(data) - 1, args.pairs).astype(int):
            sample = data[int(i)]
            valid = sample.get("valid")
            valid = torch.ones(sample["flow"].shape[-2:]) if valid is None else valid.float()
            rows["stored"].append(residuals(sample["images"], sample["flow"].float(), valid)[:2])
            item = augmented[(int(i), 1000 + int(i))]
            before, after, share = residuals(item["images"], item["flow"], item["valid"])
            rows["augmented"].append((before, after))
            finite = torch.isfinite(item["flow"]).all(0) & (item["valid"][0] > 0)
            length = item["flow"].norm(dim=0)[finite]
            sizes.append(length.mean().item())
            shares.append(share)
            for c, estimator in networks.items():
                epes[c].append(network_epe(estimator, item["images"], item["flow"], item["valid"]))
            if args.per_pair:
                cells = "".join(f" {e[-1]:{width}.1f}" for e in epes.values())
                head = f"  pair {int(i):<5} |target| median {length.median().item():6.1f} mean {length.mean().item():6.1f}"
                lines.append(f"{head:<89}{cells} DIS medium {dis_epe(item['images'], item['flow'], item['valid']):6.1f}")
        cells = [f"{np.mean([b for b, _ in r]):6.1f} -> {np.mean([a for _, a in r]):5.1f}" for r in rows.values()]
        tail = "".join(f" {np.mean(e):{width}.1f}" for e in epes.values())
        print(f"{name:<32} {cells[0]:>16} {cells[1]:>16} {np.mean(sizes):12.1f} {np.mean(shares):9.2f}{tail}",
              *lines, sep="\n", flush=True)
    print(f"({args.pairs} pairs per part, spread over it; augmented with the campaign's crop 192x384, flips and "
          f"scale 0.75-1.25; {machine()})")


if __name__ == "__main__":
    main()
