"""How far footage-cpu's default moves on the real samples when the input images change by less than one grey
level, and which candidate of its per-pixel choice moves it (issue 20: bfloat16 on KITTI).

    python experiments/input_sensitivity.py > experiments/input_sensitivity.txt

For each group of ``../shared/data/samples`` (per-image mean EPE, px, at native resolution) and each input:

- ``exact``: the images as read (the figures of the model card);
- ``rounded to bfloat16``: every RGB value rounded to bfloat16 (8 significant bits: at most half a grey level in
  0-255), the rounding the network's input gets at ``precision="bfloat16"``, here given to the whole float32
  pipeline (DIS, the choice and the refinement too);
- ``noise s``: uniform noise of +-0.5 grey levels added to every RGB value (seed s, clipped to [0, 1]), about the
  quantisation noise of 8-bit video;
- ``bfloat16 network``: the exact images, the network at ``precision="bfloat16"`` (the rest in float32).

Columns: the default's EPE; the EPE of each candidate it chooses from (the two chains, DIS, and the homography
where one dominates); the mean distance to the default's flow on the exact images. Float32 unless named.
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

from nccflow import load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402

INPUTS = ("exact", "rounded to bfloat16", "noise 1", "noise 2", "noise 3", "bfloat16 network")


def perturbed(images: torch.Tensor, name: str) -> torch.Tensor:
    """(2, 3, H, W) images in [0, 1] as the input ``name`` of the module docstring has them."""
    if name == "rounded to bfloat16":
        return images.to(torch.bfloat16).float()
    if name.startswith("noise"):
        generator = torch.Generator().manual_seed(int(name.split()[1]))
        return (images + (torch.rand(images.shape, generator=generator) - 0.5) / 255).clamp(0, 1)
    return images


def epe(flow: torch.Tensor, truth: torch.Tensor, valid: torch.Tensor) -> float:
    return float((flow[0] - truth).norm(dim=0)[valid].mean())


@torch.no_grad()
def main() -> None:
    float32 = load_estimator("footage-cpu", device="cpu", precision="float32")
    bfloat16 = load_estimator("footage-cpu", device="cpu", precision="bfloat16")
    print(f"# python experiments/input_sensitivity.py; {time.strftime('%Y-%m-%d %H:%M')}; "
          f"{platform.machine()}, torch {torch.__version__}; footage-cpu default {float32.settings}")
    print("# per-image mean EPE (px); candidates: chain from zero / chain from the translation / DIS / homography "
          "(- where none dominates); |moved|: mean distance to the default's flow on the exact images")
    print(f"{'group':22s} {'input':20s} {'default':>8s} {'candidates':>34s} {'|moved|':>8s}")
    for group, spec in SAMPLE_GROUPS.items():
        data = from_spec(spec.format(SAMPLES))
        rows = {name: ([], [], []) for name in INPUTS}
        exact = []
        for i in range(len(data)):
            item = data[i]
            truth = item["flow"]
            valid = item["valid"].bool().reshape(truth.shape[-2:])
            for name in INPUTS:
                estimator = bfloat16 if name == "bfloat16 network" else float32
                images = perturbed(item["images"], name)
                x1, x2 = images[0:1], images[1:2]
                flow = estimator.predict_batch(x1, x2).flow
                offers = estimator._candidates(x1, x2)
                errors = [epe(o.flow, truth, valid) for o in offers]
                if "homography" not in [o.name for o in offers]:
                    errors.append(float("nan"))
                if name == "exact":
                    exact.append(flow)
                final, per_candidate, moved = rows[name]
                final.append(epe(flow, truth, valid))
                per_candidate.append(errors)
                moved.append(float((flow - exact[i]).norm(dim=1).mean()))
        for name, (final, per_candidate, moved) in rows.items():
            columns = np.array(per_candidate).T  # a homography column of NaN where none dominated any pair
            means = [float("nan") if np.isnan(c).all() else float(np.nanmean(c)) for c in columns]
            text = " / ".join("-" if np.isnan(m) else f"{m:.3f}" for m in means)
            print(f"{group:22s} {name:20s} {np.mean(final):8.3f} {text:>34s} {np.mean(moved):8.3f}", flush=True)


if __name__ == "__main__":
    main()
