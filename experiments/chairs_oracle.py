"""How far any per-pixel choice among the default's candidates can bring the FlyingChairs samples (issue 20's
Chairs <= 3.0 px target): the choice the default makes against the choice the ground truth would make.

    python experiments/chairs_oracle.py > experiments/chairs_oracle.txt

For each Chairs pair, with the shipped ``footage-cpu`` model and its default inference (float32):

- the EPE of each candidate the default chooses among per pixel: the chain from zero, the chain from the
  dominant translation (192 then 384 px), OpenCV DIS at the input size and the dominant homography of DIS's flow
  (since 0.6.0; :func:`nccflow.inference.classical.homography_flow`, DIS's flow itself where no homography
  explains half of it);
- the plain choice (the lowest local census error plus ``colour_weight`` times the colour difference,
  :func:`nccflow.inference.choice.fuse_flows`; the 0.6.0 default's) at colour weights 0 (census alone), the
  default's, and 0.1, the 0.5.0 default's choice (the same without the homography), and the default's choice
  since 0.7.0, which keeps the homography unless another candidate beats it by its margin
  (``homography_margins``; :func:`nccflow.inference.choice.preferred_lowest`);
- the oracle: per pixel the candidate nearest the ground truth, a bound for every label-free choice among them;
- the oracle with three more network chains at a 512 px working size (the Chairs frames' own size): from zero
  and from the translation through 192, 384 and 512 px, and from zero through 256 and 512 px.

Per pair, where the plain choice (0.6.0's) leaves a right homography: the share of pixels where the homography is
within 1 px of the truth, the share where the plain choice also takes it, and, where it is right but not taken,
the median ratio of the winner's local census cost to the homography's (costs at the input size).

Every flow is then refined as the default refines its choice (:func:`nccflow.inference.refinement.refine_flow`);
both figures are given. About two minutes on the 2-core CPU.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.inference.choice import fuse_flows, local_census_error  # noqa: E402
from nccflow.inference.classical import classical_flows  # noqa: E402
from nccflow.inference.refinement import refine_flow  # noqa: E402


def epe(flow: torch.Tensor, truth: torch.Tensor) -> float:
    return float(torch.linalg.norm(flow - truth, dim=1).mean())


def oracle(candidates: list[torch.Tensor], truth: torch.Tensor) -> torch.Tensor:
    """Per pixel, the candidate nearest the ground truth."""
    errors = torch.stack([torch.linalg.norm(c - truth, dim=1) for c in candidates], 1)
    pick = errors.argmin(1, keepdim=True)
    return torch.gather(torch.stack(candidates, 1), 1, pick[:, :, None].expand(-1, -1, 2, -1, -1))[:, 0]


@torch.no_grad()
def main() -> None:
    default = load_estimator("footage-cpu", device="cpu", precision="float32")
    wide = Estimator(default.model, device="cpu", precision="float32", max_side=512, coarse_to_fine=(192, 384))
    wide2 = Estimator(default.model, device="cpu", precision="float32", max_side=512, coarse_to_fine=(256,))
    unrefined = Estimator(default.model, device="cpu", **{**default.settings, "refine": False})
    print(f"# python experiments/chairs_oracle.py; {platform.processor() or platform.machine()}, {os.cpu_count()} "
          f"cores, torch {torch.__version__}, OpenCV {cv2.__version__}, python {platform.python_version()}")
    print(f"# default settings: {default.settings}")
    print("# EPE in px, each cell 'chosen -> refined'")
    weights = sorted({0.0, default.colour_weight, 0.1})
    rows = []
    for sample in from_spec(SAMPLE_GROUPS["chairs 00001-00003"].format(SAMPLES)):
        x1, x2, truth = sample["images"][0:1], sample["images"][1:2], sample["flow"][None]
        h, w = x1.shape[-2:]
        dis, plane = classical_flows(["dis", "homography"], x1, x2)
        names = {"zero chain": default._chain(x1, x2, "zero", default.route("zero", h, w)),
                 "translation chain": default._chain(x1, x2, "global", default.route("global", h, w)),
                 "DIS": dis, "homography of DIS": plane}
        size = default._choice_size(default.passes(h, w)[-1], h)
        more = [wide._chain(x1, x2, "zero", wide.route("zero", h, w)),
                wide._chain(x1, x2, "global", wide.route("global", h, w)),
                wide2._chain(x1, x2, "zero", wide2.route("zero", h, w))]
        flows = dict(names)
        for weight in weights:
            flows[f"choice, colour {weight:g}"] = fuse_flows(x1, x2, list(names.values()), size=size,
                                                             colour_weight=weight)
        flows["0.5.0 choice (no homography)"] = fuse_flows(x1, x2, list(names.values())[:3], size=size,
                                                           colour_weight=default.colour_weight)
        flows[f"choice, margins {' / '.join(f'{m:g}' for m in default.homography_margins)}"] = \
            unrefined.predict_batch(x1, x2).flow  # the default's own choice, before its refinement
        flows["oracle"] = oracle(list(names.values()), truth)
        flows["oracle with the 512 px chains"] = oracle([*names.values(), *more], truth)
        plain = fuse_flows(x1, x2, list(names.values()), size=size, colour_weight=default.colour_weight)
        right = torch.linalg.norm(plane - truth, dim=1) < 1  # (1, H, W): where the homography is within 1 px
        taken = torch.linalg.norm(plain - plane, dim=1) < 1e-6
        lost = right & ~taken
        costs = [local_census_error(x1, x2, f, 21, default.colour_weight) for f in names.values()]
        ratio = (torch.stack(costs[:3]).min(0).values / costs[3].clamp(min=1e-6))[:, 0][lost]
        where = (f"homography within 1 px on {float(right.float().mean()):.2f} of the pixels, taken by the plain "
                 f"choice on {float((right & taken).float().mean()):.2f}; where right but not taken, the winner's "
                 f"cost / the homography's (at the input size, window 21): median {float(ratio.median()):.3f}")
        row = {k: (epe(f, truth), epe(refine_flow(x1, x2, f, default.refinement), truth)) for k, f in flows.items()}
        rows.append(row)
        print(f"\n## pair {sample['meta']['name']} ({h}x{w})")
        for k, (chosen, refined) in row.items():
            print(f"{k:32s} {chosen:7.3f} -> {refined:7.3f}")
        print(f"# {where}")
    print(f"\n## mean over the {len(rows)} pairs")
    for k in rows[0]:
        chosen, refined = (float(np.mean([r[k][j] for r in rows])) for j in (0, 1))
        print(f"{k:32s} {chosen:7.3f} -> {refined:7.3f}")


if __name__ == "__main__":
    main()
