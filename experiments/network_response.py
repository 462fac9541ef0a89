"""Does the network read its motion? Each network alone on real frames moved by known translations.

    python experiments/network_response.py                 # the response table (about a minute)
    python experiments/network_response.py --overfit 200   # also: can it fit four such pairs? (minutes a network)
    python experiments/network_response.py --teacher-items 60   # only: can it fit four of the campaign's crops?

``experiments/network_response.txt`` is the output of ``--overfit 80`` with ``--networks synthetic-cpu footage-cpu
campaign/footage-distill-w1-slow/checkpoints/step_00001428.pt`` (round 3's checkpoint, in git history at ad12ce0;
``docs/distillation.md`` says how to restore it), ``network_response_round6.txt`` of ``--networks footage-cpu
campaign/footage-levels-m24/checkpoints/step_00002208.pt`` (round 6, in git history at d574e24),
``network_response_round7.txt`` of ``--networks campaign/footage-levels-m48/checkpoints/step_00001152.pt`` (round 7,
in git history at 33c0d8b), ``network_response_round8.txt`` of ``--networks
campaign/footage-levels-m96/checkpoints/step_00002736.pt`` (round 8), ``network_response_round9.txt`` of ``--networks
campaign/footage-levels-m120/checkpoints/step_00001970.pt`` (round 9, in git history at 15ccf41),
``network_response_round10.txt`` of
``--networks`` round 8's checkpoint, round 10's steps 750 and 2760 (copies taken during the run, not kept) and round 10's
step 4278 (``campaign/footage-levels-m96-still/checkpoints/step_00004278.pt``, in git history at 204ae49),
``network_response_round11.txt`` of ``--networks`` round 10's steps 4278 and 5152 (in git history at 719932d), round
11's steps 750 and 2000 (copies taken during the run, not kept) and its step 3547
(``campaign/footage-levels-m96-robust/checkpoints/step_00003547.pt``),
``network_response_round12.txt`` of ``--networks`` round 11's step 4507 (in git history at 0656327), round 12's step
1263 (at 3087a34) and round 13's step 1263 (at 3de45f2; ``campaign/ROUND/checkpoints/step_N.pt`` each),
``network_response_teacher.txt`` of ``--teacher-items 60``.

**Response.** A frame of each held-out permissive clip (udacity-city, sam2-coffee; never trained on), a 192x384
window of it as frame 1, the same window moved by ``d`` px to the left as frame 2 (the content moves right by
``d``: the exact flow is ``(d, 0)`` everywhere; a negative ``d`` is the same pair in the other order). Each network alone (one pass at the window's size, nothing
classical, no refinement) and DIS medium: the median predicted x flow over the window's inner part (20 px from
each side, so that the pixels leaving the frame do not count), per ``d``. A network that reads its cost volume
follows ``d`` up to its search range; one that does not predicts about the same for every ``d``.

**Cost volume.** For the network's own normalised features of the two frames at 1/4 and 1/8 resolution, the
displacement (in cells of that level) whose correlation, averaged over the window less a border of the search
radius (where some displacements read the zero padding), is highest: the information
the decoder would need is there when it is ``d / 4`` and ``d / 8`` rounded (up to the radius, 4 cells).

**Overfit** (``--overfit N``): four such pairs (d = 3, 8, 14, 20 px, four frames), ``N`` steps of Adam (lr 2e-4)
on the ``distill`` term alone (:func:`nccflow.losses.objective.distill_loss`, the network's forward flow against
the exact one), from ``--overfit-from`` (``footage-cpu``, the campaign's start) and from a freshly initialised
network of its options (zero flow heads: it starts at zero flow); every
``N // 4`` steps the median predicted x flow of each pair. A network that can learn to read motion separates
the four; one that fits only the batch's mean flow predicts one value for all four.

**Teacher items** (``--teacher-items N``): the same check on four crops of the campaign's own teacher pairs, as the
trainer draws them (:class:`nccflow.training.batches.AugmentedPairs` with the latest round's augmentation; the
network sees the photometrically augmented frames): the EPE of each against its DenseRLOF target every ``N // 4``
steps, from ``--overfit-from``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from large_motion import HELD_OUT_CLIPS, _spec
from model_card import OpenCVFlow
from real_motion import machine

from nccflow import load_estimator
from nccflow.data import from_spec
from nccflow.losses.objective import distill_loss, flows_both_ways, upsample_to
from nccflow.models.checkpoint import load_checkpoint, resolve_checkpoint
from nccflow.models.cost_volume import cost_volume
from nccflow.models.pwc import normalize_features
from nccflow.models.registry import build_model

CLIPS = ("udacity-city", "sam2-coffee")
SHIFTS = (-10, -5, 0, 1, 2, 5, 10, 20, 40)
WINDOW = (192, 384)
TOP, LEFT = 40, 120  # the window's corner in frame 1 (LEFT >= the largest shift)
INNER = 20
NETWORKS = ("synthetic-cpu", "footage-cpu")  # and the campaign's latest checkpoint (latest_campaign_checkpoint)
OVERFIT_SHIFTS = (3, 8, 14, 20)


def latest_campaign_checkpoint() -> list[str]:
    """The latest checkpoint of the campaign's latest round (``train_distilled_model.LATEST``) as a one-path list,
    or an empty list while that round has none."""
    from train_distilled_model import CAMPAIGN, LATEST

    from nccflow.training.trainer import find_latest_checkpoint

    latest = find_latest_checkpoint(CAMPAIGN / LATEST)
    return [] if latest is None else [str(latest)]


def frames() -> list[torch.Tensor]:
    """One (3, H, W) frame of each clip of :data:`CLIPS`, from the middle of the clip."""
    out = []
    for name in CLIPS:
        clip = from_spec(_spec(HELD_OUT_CLIPS[name]))
        out.append(clip[len(clip) // 2]["images"][0])
    return out


def moved(frame: torch.Tensor, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(frame 1, frame 2) windows (1, 3, h, w) of ``frame``; frame 2's content is frame 1's moved right by ``d``
    (left for a negative ``d``: the pair of ``-d`` in the other order)."""
    if d < 0:
        return moved(frame, -d)[::-1]
    h, w = WINDOW
    return (frame[None, :, TOP:TOP + h, LEFT:LEFT + w], frame[None, :, TOP:TOP + h, LEFT - d:LEFT - d + w])


def network_alone(name: str):
    return load_estimator(name, device="cpu", precision="float32", max_side=max(WINDOW), coarse_to_fine=(),
                          starts=("zero",), classical=(), refine=False, colour_weight=0.0,
                          homography_margins=(0.0, 0.0))


def median_x(flow: torch.Tensor) -> float:
    """Median x flow (px) of a (1, 2, h, w) flow over its inner part."""
    return flow[0, 0, INNER:-INNER, INNER:-INNER].median().item()


def cost_peak(network, image1: torch.Tensor, image2: torch.Tensor, level: int) -> int:
    """The x displacement (cells of ``level``) of the highest window-averaged correlation of the two images'
    normalised features at ``level`` (2: 1/4)."""
    with torch.no_grad():
        f1, f2 = network.pyramid(image1 * 2 - 1)[level - 1], network.pyramid(image2 * 2 - 1)[level - 1]
        n1, n2 = normalize_features(f1, f2, network.pools_batch)
        r = network.max_displacement
        mean = cost_volume(n1, n2, r)[0, :, r:-r, r:-r].mean((1, 2))  # inside: no displacement reads padding
    return int(mean.argmax().item()) % (2 * r + 1) - r


def response(names) -> None:
    images = frames()
    print(f"median predicted x flow (px) on real frames moved right by d px (left for d < 0) ({', '.join(CLIPS)}; {WINDOW[0]}x"
          f"{WINDOW[1]} windows)")
    print(f"{'method':<66} {'clip':<14} " + " ".join(f"{f'd={d}':>7}" for d in SHIFTS))
    dis = OpenCVFlow("dis-medium")
    for label, method in [("DIS medium", dis), *((n, network_alone(n)) for n in names)]:
        for clip, frame in zip(CLIPS, images):
            cells = []
            for d in SHIFTS:
                a, b = moved(frame, d)
                flow = method.predict_batch(a, b).flow
                cells.append(f"{median_x(flow):7.1f}")
            print(f"{label[-66:]:<66} {clip:<14} " + " ".join(cells), flush=True)
    print("\nthe network's cost volume: x displacement (cells) of the highest mean correlation, at 1/4 and 1/8 "
          "(expected: d/4 and d/8 rounded, within +-4)")
    for name in names:
        network = network_alone(name).network
        for clip, frame in zip(CLIPS, images):
            peaks = [f"{cost_peak(network, *moved(frame, d), 2):>3}/{cost_peak(network, *moved(frame, d), 3):<3}"
                     for d in SHIFTS]
            print(f"{name[-66:]:<66} {clip:<14} " + " ".join(f"{p:>7}" for p in peaks), flush=True)


def overfit(name: str, steps: int) -> None:
    clip = from_spec(_spec(HELD_OUT_CLIPS[CLIPS[0]]))
    picks = np.linspace(0, len(clip) - 1, len(OVERFIT_SHIFTS) + 2)[1:-1].astype(int)
    pairs = [moved(clip[int(i)]["images"][0], d) for i, d in zip(picks, OVERFIT_SHIFTS)]
    a, b = torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs])
    target = torch.zeros(len(pairs), 2, *WINDOW)
    target[:, 0] = torch.tensor(OVERFIT_SHIFTS, dtype=torch.float32)[:, None, None]
    valid = torch.ones(len(pairs), 1, *WINDOW)
    print(f"\noverfit: {len(pairs)} pairs moved by {OVERFIT_SHIFTS} px, distill term alone, Adam lr 2e-4; median "
          "predicted x flow per pair")
    model = load_checkpoint(resolve_checkpoint(name))["model"]
    torch.manual_seed(0)
    starts = [(f"fresh ({name}'s options, untrained)", build_model(model["name"], **model["options"])),
              (name, network_alone(name).network)]
    for label, network in starts:
        torch.manual_seed(0)
        network.train()
        optimiser = torch.optim.Adam(network.parameters(), lr=2e-4)
        t0 = time.perf_counter()
        for step in range(steps + 1):
            if step % max(1, steps // 4) == 0:
                network.eval()
                with torch.no_grad():
                    flow = upsample_to(network(a, b)[0], WINDOW)
                network.train()
                medians = " ".join(f"{median_x(flow[i:i + 1]):6.1f}" for i in range(len(pairs)))
                print(f"{label[-50:]:<50} step {step:4d}: {medians}  ({time.perf_counter() - t0:.0f} s)", flush=True)
            if step == steps:
                break
            forward, _ = flows_both_ways(network, a, b)
            loss = distill_loss(upsample_to(forward[0].float(), WINDOW), target, valid)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()


def teacher_items(name: str, steps: int) -> None:
    from train_distilled_model import CAMPAIGN, LATEST, ROUNDS, TEACHER, overrides

    from nccflow.training.batches import AugmentedPairs
    from nccflow.training.config import load_config

    cfg = load_config("footage", overrides=overrides(CAMPAIGN / LATEST, ROUNDS[LATEST]))
    pairs = AugmentedPairs(from_spec(f"teacher:{TEACHER}"), cfg.augment, targets=True)
    items = [pairs[(i, 100 + i)] for i in (114, 228, 456, 570)]
    x, target, valid = (torch.stack([it[k] for it in items]) for k in ("net_images", "flow", "valid"))
    sizes = " ".join(f"{torch.nan_to_num(target[i]).norm(dim=0)[valid[i, 0] > 0].mean().item():5.1f}"
                     for i in range(len(items)))
    print(f"teacher items: four crops of {TEACHER.name} (mean |target| {sizes} px), distill term alone, Adam lr 2e-4, "
          f"from {name}; EPE (px) per item")
    torch.manual_seed(0)
    network = network_alone(name).network
    network.train()
    optimiser = torch.optim.Adam(network.parameters(), lr=2e-4)
    t0 = time.perf_counter()
    for step in range(steps + 1):
        forward, _ = flows_both_ways(network, x[:, 0], x[:, 1])
        flow = upsample_to(forward[0].float(), tuple(x.shape[-2:]))
        if step % max(1, steps // 4) == 0:
            epes = " ".join(f"{distill_loss(flow[i:i + 1], target[i:i + 1], valid[i:i + 1]).item():5.1f}"
                            for i in range(len(items)))
            print(f"step {step:4d}: {epes}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        if step == steps:
            break
        loss = distill_loss(flow, target, valid)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--networks", nargs="+", default=None,
                        help="registry names or checkpoint files (default: synthetic-cpu, footage-cpu and the latest "
                             "round's latest checkpoint)")
    parser.add_argument("--overfit", type=int, default=0, metavar="N", help="also N steps of the overfit check")
    parser.add_argument("--overfit-from", default="footage-cpu", help="the trained network of the overfit check")
    parser.add_argument("--teacher-items", type=int, default=0, metavar="N",
                        help="only N steps of the teacher-items check")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.teacher_items:
        teacher_items(args.overfit_from, args.teacher_items)
        print(f"({machine()})")
        return
    response(args.networks if args.networks is not None else [*NETWORKS, *latest_campaign_checkpoint()])
    if args.overfit:
        overfit(args.overfit_from, args.overfit)
    print(f"({machine()})")


if __name__ == "__main__":
    main()
