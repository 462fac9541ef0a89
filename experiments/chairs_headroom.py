"""What keeps the default above 3.0 px on the FlyingChairs samples (issue 20), and what label-free inference could
still win there: the default's error per pair taken apart, and three remedies measured against oracles.

    python experiments/chairs_headroom.py > experiments/chairs_headroom.txt

Every figure is float32 EPE in px on ``../shared/data/samples`` at native resolution, with the shipped
``footage-cpu`` model. "default" is its shipped inference (192 then 384 px, two starts, refinement), "native" one
pass at the input size with the refinement. Parts:

1. Per pair: EPE; per speed band of the ground truth; the share of the error on the pixels that fail the
   estimator's forward-backward check (``predict_batch(occlusion=True)``).
2. The best of default and native chosen per pair by an oracle (the ground truth): a bound for any per-pair
   choice of the inference size.
3. An oracle start for the fast chair of pair 00003: the median ground-truth motion of its pixels moving more
   than 40 px, as a constant third start carried through the default's passes, alone and chosen per pixel with
   the two starts (:func:`nccflow.inference.choice.fuse_flows`, as the estimator chooses); and how many SIFT
   matches (OpenCV, Lowe's ratio 0.8) land on that chair, and how close they are to its motion (a label-free
   detector of such a start would need them).
4. Filling the pixels that fail the forward-backward check from their consistent neighbours before the
   refinement: a confidence-weighted guided filter (He et al. 2010, grey guide, at a quarter of the input size)
   of radius 8, 16 or 32 input px, on every sample group.
5. The two variants of ``experiments/real_motion.py`` that add a route from a 96 px pass
   (:class:`real_motion.GlobalAlsoFromACoarserPass`, :class:`real_motion.ThirdChainFromACoarserPass`) on the
   KITTI and Chairs pairs: EPE beside the label-free figures of the flows both ways
   (:func:`nccflow.evaluation.labelfree.label_free_metrics`), to see whether ``fb`` and ``photo``, the figures of
   the strided footage, rank them as the ground truth does.

Minutes on the 2-core CPU.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402
from real_motion import GlobalAlsoFromACoarserPass, ThirdChainFromACoarserPass  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.inference.choice import fuse_flows, label_free_metrics  # noqa: E402
from nccflow.inference.refinement import VARIATIONAL, grey255, refine_flow  # noqa: E402

BANDS = ((0, 10), (10, 40), (40, float("inf")))


def _box(x: torch.Tensor, r: int) -> torch.Tensor:
    return F.avg_pool2d(F.pad(x, (r, r, r, r), mode="replicate"), 2 * r + 1, stride=1)


def weighted_guided_fill(guide, flow, confidence, radius: int, eps: float = 1e-3):
    """The confidence-weighted guided filter of ``flow`` (B, 2, H, W) with the grey ``guide`` (B, 1, H, W) and
    weights ``confidence`` (B, 1, H, W) in [0, 1]: per window a linear model flow = a guide + b fitted to the
    confident pixels, averaged over the windows that cover each pixel."""
    weight = _box(confidence, radius) + 1e-6

    def mean(x):
        return _box(confidence * x, radius) / weight

    m_i, m_f = mean(guide), mean(flow)
    a = (mean(guide * flow) - m_i * m_f) / (mean(guide * guide) - m_i * m_i + eps)
    b = m_f - a * m_i
    return _box(a, radius) * guide + _box(b, radius)


def fill_inconsistent(x1, flow, visible, radius: int, scale: int = 4):
    """``flow`` where ``visible``, elsewhere :func:`weighted_guided_fill` of it computed at 1 / ``scale`` size."""
    h, w = x1.shape[-2:]
    grey = F.interpolate(x1.mean(1, keepdim=True), scale_factor=1 / scale, mode="area")
    small = F.interpolate(flow, scale_factor=1 / scale, mode="area") / scale
    conf = F.interpolate(visible, scale_factor=1 / scale, mode="area")
    filled = weighted_guided_fill(grey, small, conf, max(1, radius // scale))
    filled = F.interpolate(filled * scale, size=(h, w), mode="bilinear", align_corners=False)
    return visible * flow + (1 - visible) * filled


def epe_map(flow, sample):
    return (flow[0] - sample["flow"]).norm(dim=0)


def mean_epe(flow, sample):
    return epe_map(flow, sample)[sample["valid"]].mean().item()


def pairs(groups: dict, names=None):
    """(group, index, sample, image1, image2) of every pair of ``groups`` (of those named), in order."""
    for g, ds in groups.items():
        if names is None or g in names:
            for i in range(len(ds)):
                s = ds[i]
                yield g, i, s, s["images"][0:1], s["images"][1:2]


def main() -> None:
    torch.manual_seed(0)
    print(f"# machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"OpenCV {cv2.__version__}, python {platform.python_version()}")
    model = load_estimator("footage-cpu", device="cpu", precision="float32").model
    default = load_estimator("footage-cpu", device="cpu", precision="float32")
    native = Estimator(model, device="cpu", precision="float32", refine=True)
    print(f"# default settings: {default.settings}")
    groups = {g: from_spec(spec.format(SAMPLES)) for g, spec in SAMPLE_GROUPS.items()}
    chairs = groups["chairs 00001-00003"]

    print("\n## 1. the default per pair")
    for g, i, s, x1, x2 in pairs(groups):
        p = default.predict_batch(x1, x2, occlusion=True)
        e, v = epe_map(p.flow, s), s["valid"]
        mag = s["flow"].norm(dim=0)
        bands = []
        for lo, hi in BANDS:
            sel = v & (mag >= lo) & (mag < hi)
            if sel.any():
                bands.append(f"s{lo}-{'' if hi == float('inf') else hi}: {sel[v].float().mean():.3f} of px, "
                             f"EPE {e[sel].mean():.2f}, {e[sel].sum() / e[v].sum():.2f} of error")
        fail = v & (p.visible[0, 0] <= 0.5)
        print(f"{g} #{i}: EPE {e[v].mean():.3f}; " + "; ".join(bands) +
              f"; fb-inconsistent {fail[v].float().mean():.3f} of px, EPE {e[fail].mean():.2f}, "
              f"{e[fail].sum() / e[v].sum():.2f} of error")

    print("\n## 2. default or native chosen per pair by an oracle (chairs)")
    best = []
    for _, i, s, x1, x2 in pairs(groups, ("chairs 00001-00003",)):
        a, b = (mean_epe(m.predict_batch(x1, x2).flow, s) for m in (default, native))
        best.append(min(a, b))
        print(f"chairs #{i}: default {a:.3f}, native {b:.3f}")
    print(f"chairs mean of the better per pair: {np.mean(best):.3f}")

    print("\n## 3. an oracle start for the fast chair of pair 00003")
    s = chairs[2]
    x1, x2 = s["images"][0:1], s["images"][1:2]
    fast = s["flow"].norm(dim=0) > 40
    motion = s["flow"][:, fast].median(dim=1).values
    print(f"pixels moving > 40 px: {fast.float().mean():.3f} of the frame; their median motion "
          f"({motion[0]:.1f}, {motion[1]:.1f}) px")

    def fast_epe(flow):
        return epe_map(flow, s)[fast].mean().item()

    settings = {k: default.settings[k] for k in ("max_side", "coarse_to_fine", "starts")}
    plain = Estimator(model, device="cpu", precision="float32", **settings)
    passes = plain.passes(*x1.shape[-2:])
    chains = [plain._chain(x1, x2, start, passes) for start in plain.starts]
    size = plain._choice_size(passes[-1], x1.shape[-2])
    two = fuse_flows(x1, x2, chains, size=size)
    oracle = motion[None, :, None, None].expand(1, 2, *x1.shape[-2:]).contiguous()
    for fit in passes:
        oracle = plain._pass(x1, x2, fit, oracle)
    three = fuse_flows(x1, x2, [*chains, oracle], size=size)
    for label, flow in (("the two starts (default, unrefined)", two), ("the oracle start's chain alone", oracle),
                        ("the three chosen per pixel", three)):
        refined = refine_flow(x1, x2, flow, VARIATIONAL)
        print(f"{label}: EPE {mean_epe(flow, s):.3f}, on the fast chair {fast_epe(flow):.2f}; "
              f"refined: EPE {mean_epe(refined, s):.3f}")
    a = grey255(x1)[0, 0].numpy().astype(np.uint8)
    b = grey255(x2)[0, 0].numpy().astype(np.uint8)
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    matches = [m[0] for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
               if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    on_chair = [m for m in matches if fast[int(ka[m.queryIdx].pt[1]), int(ka[m.queryIdx].pt[0])]]
    off = [float(np.hypot(*(np.subtract(kb[m.trainIdx].pt, ka[m.queryIdx].pt) - motion.numpy())))
           for m in on_chair]
    print(f"SIFT: {len(ka)} keypoints, {len(matches)} matches pass the ratio test, {len(on_chair)} of them on the "
          f"fast chair, {sum(d <= 5 for d in off)} within 5 px of its median motion "
          f"(distances {sorted(round(d) for d in off)})")

    print("\n## 4. the forward-backward-inconsistent pixels filled before the refinement")
    for g, i, s, x1, x2 in pairs(groups):
        p = plain.predict_batch(x1, x2, occlusion=True)
        visible = (p.visible > 0.5).float()
        row = [f"none {mean_epe(refine_flow(x1, x2, p.flow, VARIATIONAL), s):.3f}"]
        for radius in (8, 16, 32):
            filled = fill_inconsistent(x1, p.flow, visible, radius)
            row.append(f"r{radius} {mean_epe(refine_flow(x1, x2, filled, VARIATIONAL), s):.3f}")
        print(f"{g} #{i}: " + ", ".join(row))

    print("\n## 5. a route from a 96 px pass: EPE against the label-free figures (flows both ways)")
    variants = {"default": default,
                "global start also from 96": GlobalAlsoFromACoarserPass(model, device="cpu", precision="float32",
                                                                        **settings, refine=True),
                "third chain from 96": ThirdChainFromACoarserPass(model, device="cpu", precision="float32",
                                                                  **settings, refine=True)}
    for g, i, s, x1, x2 in pairs(groups, ("kitti 2015 000000", "chairs 00001-00003")):
        for label, method in variants.items():
            both = method.predict_batch(torch.cat([x1, x2]), torch.cat([x2, x1])).flow
            lf = label_free_metrics(x1, x2, both[0:1], both[1:2])[0]
            print(f"{g} #{i}, {label}: EPE {mean_epe(both[0:1], s):.3f}, photo {lf['photo']:.2f}, "
                  f"fb {lf['fb']:.2f}, census {lf['census']:.3f}")


if __name__ == "__main__":
    main()
