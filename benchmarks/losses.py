"""Forward + backward time and peak extra memory of the NccFlow geometric losses at the Sintel training size.

Compares the package's losses with the census loss and with a straightforward implementation (one
shifted-slice tensor expression per neighbour, autograd through everything). Prints a table; run as
``python benchmarks/losses.py [--height 448 --width 1024 --batches 1 4]``.
"""

from __future__ import annotations

import argparse
import math

import torch
from _timing import measure_in_subprocess, peak_rss_growth, time_call

from nccflow.core.warping import backward_warp, pixel_grid
from nccflow.losses import non_blocking_loss, non_intersection_loss
from nccflow.losses.photometric import census_loss

NEIGHBOURS = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0)]
PERIPHERAL = [(a, b) for b in range(4) for a in range(4) if not (a in (1, 2) and b in (1, 2))]


def straightforward_non_intersection(flow, image, mask):
    """Eqs. (4)-(7) written the obvious way: a full-image expression per neighbour, autograd throughout."""
    b, _, h, w = flow.shape
    c = (slice(None), slice(1, h - 1), slice(1, w - 1))
    um, vm, mm, im = flow[:, 0][c], flow[:, 1][c], mask[:, 0][c], image[:, :, 1:-1, 1:-1]
    total = 0
    for dx, dy in NEIGHBOURS:
        s = (slice(None), slice(1 + dy, h - 1 + dy), slice(1 + dx, w - 1 + dx))
        ui, vi, mi = flow[:, 0][s], flow[:, 1][s], mask[:, 0][s]
        ii = image[:, :, 1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx]
        det = -um * vi + ui * vm
        ok = det.abs() > 1e-6
        safe = torch.where(ok, det, torch.ones_like(det))
        lam = (-dx * vi + dy * ui) / safe
        mu = (dy * um - dx * vm) / safe
        hit = (ok & (lam > 0) & (lam < 1) & (mu > 0) & (mu < 1)).to(flow.dtype)
        wi = torch.exp(-(ii - im).abs().sum(1) / 3)
        total = total + (hit * wi * (torch.exp(-(lam - mu) ** 2).abs() + 0.01) ** 0.4 * mm * mi).sum()
    return total / (8 * (h - 2) * (w - 2) * b)


def straightforward_non_blocking(flow, mask):
    """Eqs. (8)-(11) the obvious way: full-image expressions for each of the 12 peripheral pixels."""
    b, _, h, w = flow.shape
    pos = pixel_grid(b, h, w, flow) + flow
    hq, wq = h - 3, w - 3

    def at(a, c):
        return pos[:, 0, c:c + hq, a:a + wq], pos[:, 1, c:c + hq, a:a + wq], mask[:, 0, c:c + hq, a:a + wq]

    A, B, C, D = at(1, 1), at(2, 1), at(2, 2), at(1, 2)
    mq = A[2] * B[2] * C[2] * D[2]

    def cross(p, q, r):  # (q - p) x (r - p)
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def tri(p, t1, t2, t3):
        s = [cross(t2, t1, p), cross(t1, t3, p), cross(t3, t2, p)]
        return ((s[0] >= 0) & (s[1] >= 0) & (s[2] >= 0)) | ((s[0] <= 0) & (s[1] <= 0) & (s[2] <= 0))

    def seg(p, s, e):
        dx, dy = e[0] - s[0], e[1] - s[1]
        l2 = dx * dx + dy * dy
        t = (((p[0] - s[0]) * dx + (p[1] - s[1]) * dy) / l2.clamp_min(1e-12)).clamp(0, 1)
        return ((p[0] - s[0] - t * dx) ** 2 + (p[1] - s[1] - t * dy) ** 2).clamp_min(1e-12).sqrt()

    total = 0
    for a, c in PERIPHERAL:
        P = at(a, c)
        blocked = (tri(P, A, B, C) | tri(P, A, C, D)) & (tri(P, A, B, D) | tri(P, B, C, D))
        d = torch.minimum(torch.minimum(seg(P, A, B), seg(P, B, C)), torch.minimum(seg(P, C, D), seg(P, D, A)))
        total = total + (blocked.to(flow.dtype) * torch.exp(-1 / d) * P[2] * mq).sum()
    return total / (12 * hq * wq * b)


def make_inputs(b, h, w, seed=0, stress=False):
    """Inputs at (h, w). The objective applies the geometric losses to the network's 1/4-resolution flow
    upsampled bilinearly x4, so the default flow is built that way: a smooth random motion field (8 px standard
    deviation on a 1/32 grid, gradients around 0.35) plus 0.5 px noise on the 1/4 grid, upsampled to (h, w).
    It folds in places, as an estimated flow does. ``stress`` adds independent 0.5 px noise to every
    full-resolution pixel, which folds the flow almost everywhere (a worst case the objective never produces)."""
    g = torch.Generator().manual_seed(seed)
    up = torch.nn.functional.interpolate
    base = torch.randn(b, 2, max(h // 32, 2), max(w // 32, 2), generator=g) * 8
    quarter = up(base, size=(h // 4, w // 4), mode="bilinear", align_corners=False)
    quarter = quarter + torch.randn(b, 2, h // 4, w // 4, generator=g) * 0.5
    flow = up(quarter, size=(h, w), mode="bilinear", align_corners=False)
    if stress:
        flow = flow + torch.randn(b, 2, h, w, generator=g) * 0.5
    image = torch.rand(b, 3, h, w, generator=g)
    image2 = torch.rand(b, 3, h, w, generator=g)
    mask = (torch.rand(b, 1, h, w, generator=g) > 0.1).float()
    return flow, image, image2, mask


def forward_backward(loss_fn, flow):
    def run():
        f = flow.detach().requires_grad_(True)
        loss_fn(f).backward()
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--height", type=int, default=448)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stress", action="store_true", help="per-pixel noise on top (a folded worst case)")
    parser.add_argument("--memory-case", help=argparse.SUPPRESS)  # internal: one case in a fresh process
    args = parser.parse_args()
    if args.memory_case:
        flow, image, image2, mask = make_inputs(args.batches[0], args.height, args.width, stress=args.stress)
        fn = cases(flow, image, image2, mask)[args.memory_case]
        print(peak_rss_growth(forward_backward(fn, flow)))
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, size {args.height}x{args.width}, "
          f"{'stress input (per-pixel noise)' if args.stress else 'objective-like input (flow upsampled from 1/4)'}")
    print(f"{'batch':>5} {'loss':<34} {'fwd+bwd s':>10} {'peak MiB':>9}")
    for b in args.batches:
        flow, image, image2, mask = make_inputs(b, args.height, args.width, stress=args.stress)
        results = {}
        for name, fn in cases(flow, image, image2, mask).items():
            run = forward_backward(fn, flow)
            t = time_call(run, repeats=args.repeats)
            m = measure_in_subprocess(__file__, "--memory-case", name, "--batches", str(b), "--height",
                                      str(args.height), "--width", str(args.width), *(["--stress"] if args.stress else []))
            results[name] = (t, m)
            print(f"{b:>5} {name:<34} {t:>10.4f} {m:>9.1f}", flush=True)
        ours, naive, census = (results["both geometric (nccflow)"], results["both geometric (straightforward)"],
                               results["census (warp + census)"])
        print(f"{b:>5} ratios: time ours/straightforward = {ours[0] / naive[0]:.3f} (target <= 0.1), "
              f"ours/census = {ours[0] / census[0]:.3f} (target <= 0.5), "
              f"memory ours/straightforward = {ours[1] / max(naive[1], 1e-9):.3f} (target <= 0.5)", flush=True)
        # Agreement of the two implementations on these inputs.
        a = (non_intersection_loss(flow, image, mask).item(), non_blocking_loss(flow, mask).item())
        n = (straightforward_non_intersection(flow, image, mask).item(),
             straightforward_non_blocking(flow, mask).item())
        assert all(math.isclose(x, y, rel_tol=1e-3, abs_tol=1e-9) for x, y in zip(a, n)), (a, n)


def cases(flow, image, image2, mask):
    """The measured losses, each a function of the flow."""
    return {
        "census (warp + census)": lambda f: census_loss(image, backward_warp(image2, f), mask),
        "non_intersection (nccflow)": lambda f: non_intersection_loss(f, image, mask),
        "non_blocking (nccflow)": lambda f: non_blocking_loss(f, mask),
        "both geometric (nccflow)": lambda f: non_intersection_loss(f, image, mask) + non_blocking_loss(f, mask),
        "non_intersection (straightforward)": lambda f: straightforward_non_intersection(f, image, mask),
        "non_blocking (straightforward)": lambda f: straightforward_non_blocking(f, mask),
        "both geometric (straightforward)": lambda f: (straightforward_non_intersection(f, image, mask)
                                                      + straightforward_non_blocking(f, mask)),
    }


if __name__ == "__main__":
    main()
