"""The NccFlow geometric losses on non-occluded pixels (Section IV-B and IV-C of the paper).

* :func:`non_intersection_loss` -- neighbouring flow segments must not cross (3x3 units, eqs. (4)-(7)).
* :func:`non_blocking_loss` -- no pixel may flow into the quadrilateral of its four middle neighbours
  (4x4 units, eqs. (8)-(11)).
* :func:`geometry_violations` -- how many crossings and blocked pixels a flow has (a diagnostic, no gradient).

Both are sparse in practice: a pair of segments crosses, or a pixel lands inside a neighbouring quadrilateral,
only where the flow folds. So each loss first finds, without autograd, the few candidate units with cheap
full-image tensor expressions, then evaluates the penalty with autograd on the gathered candidates only.
The result is exact (the same formula on the same values) while time and memory stay close to those of a
handful of element-wise operations over the image. The indicator functions carry no gradient; the gradient
flows through lambda and mu (non-intersection) and through the distances d_i (non-blocking).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .photometric import robust_l1  # rho(x) = (|x| + 0.01)^0.4, the robust penalty of eq. (1)

__all__ = ["non_intersection_loss", "non_blocking_loss", "geometry_violations", "PENALTIES"]

PENALTIES = ("paper", "released")
DET_EPS = 1e-6
DIST_EPS = 1e-6
# Half of the 8-neighbourhood as (dx, dy): each unordered pair of neighbours is visited once, since swapping
# the two pixels swaps lambda and mu and flips the sign of det, which leaves every penalty unchanged.
_HALF_NEIGHBOURS = ((1, 0), (0, 1), (1, 1), (-1, 1))
# Peripheral pixels of a 4x4 unit as (dx, dy) from its top-left corner: all but the middle 2x2.
_PERIPHERAL = tuple((a, b) for b in range(4) for a in range(4) if not (a in (1, 2) and b in (1, 2)))


def _check_inputs(flow: Tensor, image: Tensor | None, mask: Tensor | None, fn: str) -> Tensor:
    if not isinstance(flow, Tensor) or flow.ndim != 4 or flow.shape[1] != 2:
        shape = tuple(flow.shape) if isinstance(flow, Tensor) else type(flow).__name__
        raise ValueError(f"{fn}: flow must be a (B, 2, H, W) tensor, got {shape}")
    if flow.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{fn}: flow must be float32 or float64, got {flow.dtype}")
    b, _, h, w = flow.shape
    if image is not None:
        if not isinstance(image, Tensor) or tuple(image.shape) != (b, 3, h, w):
            shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
            raise ValueError(f"{fn}: image must be a ({b}, 3, {h}, {w}) tensor to match flow, got {shape}")
        if not image.is_floating_point():
            raise ValueError(f"{fn}: image must be a float tensor with values in [0, 1], got {image.dtype}")
    if mask is None:
        return flow.new_ones(b, 1, h, w)
    if not isinstance(mask, Tensor) or tuple(mask.shape) != (b, 1, h, w):
        shape = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"{fn}: mask must be a ({b}, 1, {h}, {w}) tensor to match flow, got {shape}")
    if not mask.is_floating_point():
        raise ValueError(f"{fn}: mask must be a float tensor with values in [0, 1], got {mask.dtype}")
    return mask.to(flow.dtype)


def _crossing(um: Tensor, vm: Tensor, ui: Tensor, vi: Tensor, dx: int, dy: int):
    """Crossing coefficients of segments m -> m + f_m and i -> i + f_i, with i = m + (dx, dy), eq. (5).

    Returns (lambda, mu, intersects); where |det| <= 1e-6 the coefficients are computed with det = 1 so
    that they stay finite, and ``intersects`` is False.
    """
    det = ui * vm - um * vi
    ok = det.abs() > DET_EPS
    safe = torch.where(ok, det, torch.ones_like(det))
    lam = (dy * ui - dx * vi) / safe
    mu = (dy * um - dx * vm) / safe
    hit = ok & (lam > 0) & (lam < 1) & (mu > 0) & (mu < 1)
    return lam, mu, hit


def _gather(t: Tensor, bi: Tensor, pix: Tensor) -> list[Tensor]:
    """Values of each channel of ``t`` (B, C, H, W) at pixels ``pix`` (K, N) (flat y * W + x) of images
    ``bi`` (N,): a list of C tensors (K, N). One flat ``index_select`` per channel, whose backward is a
    cheap ``index_add`` (multi-dimensional advanced indexing is several times slower on the CPU)."""
    _, c, h, w = t.shape
    flat = t.reshape(-1)
    base = (bi * (c * h * w)).unsqueeze(0) + pix
    return [flat.index_select(0, (base + ch * h * w).reshape(-1)).view(pix.shape) for ch in range(c)]


def _crossing_candidates(um: Tensor, vm: Tensor, ui: Tensor, vi: Tensor, dx: int, dy: int) -> Tensor:
    """Division-free superset of :func:`_crossing`'s indicator over whole images: 0 < n / det < 1 implies
    n * det > 0 and |n| <= |det| for both numerators (the exact test then runs on the few candidates)."""
    det = ui * vm - um * vi
    # The numerators dy * u - dx * v for the four half-neighbourhood offsets, without multiplications.
    if (dx, dy) == (1, 0):
        nl, nm = -vi, -vm
    elif (dx, dy) == (0, 1):
        nl, nm = ui, um
    elif (dx, dy) == (1, 1):
        nl, nm = ui - vi, um - vm
    else:  # (-1, 1)
        nl, nm = ui + vi, um + vm
    adet = det.abs()
    return (adet > DET_EPS) & (nl * det > 0) & (nl.abs() <= adet) & (nm * det > 0) & (nm.abs() <= adet)


def _pair_slices(h: int, w: int, dx: int, dy: int):
    """Slices (rows, cols) of the pixels p and q = p + (dx, dy) over all pairs inside an h x w image."""
    y0, y1, x0, x1 = max(0, -dy), h - max(0, dy), max(0, -dx), w - max(0, dx)
    return (y0, y1, x0, x1), (slice(y0, y1), slice(x0, x1)), (slice(y0 + dy, y1 + dy), slice(x0 + dx, x1 + dx))


@torch.no_grad()
def _pair_candidates(flow: Tensor, dx: int, dy: int):
    """Candidate crossing pairs (p, q = p + (dx, dy)) of :func:`_crossing_candidates` over the batch, as image
    indices ``bi`` (N,), flat pixel indices ``pix_p``, ``pix_q`` (N,) and their stack ``pix`` (2, N)."""
    _, _, h, w = flow.shape
    (y0, _, x0, _), sp, sq = _pair_slices(h, w, dx, dy)
    f = flow.detach()
    idx = _crossing_candidates(f[:, 0, sp[0], sp[1]], f[:, 1, sp[0], sp[1]],
                               f[:, 0, sq[0], sq[1]], f[:, 1, sq[0], sq[1]], dx, dy).nonzero()
    bi, yp, xp = idx[:, 0], idx[:, 1] + y0, idx[:, 2] + x0
    pix_p = yp * w + xp
    pix_q = pix_p + (dy * w + dx)
    return bi, pix_p, pix_q, torch.stack([pix_p, pix_q])


def non_intersection_loss(flow: Tensor, image: Tensor, mask: Tensor | None = None, *,
                          penalty: str = "paper") -> Tensor:
    """Optical-flow non-intersection loss, eqs. (4)-(7) of the NccFlow paper.

    For every centre pixel m of a 3x3 unit (1 <= y <= H-2, 1 <= x <= W-2) and each neighbour i = m + d,
    d = (dx, dy) in {-1, 0, 1}^2 without (0, 0), the segments m -> m + f_m and i -> i + f_i cross where

        det    = -u_m v_i + u_i v_m,
        lambda = (-dx v_i + dy u_i) / det      (position of the crossing along f_m),
        mu     = (dy u_m - dx v_m) / det       (position along f_i),

    the pair intersecting iff |det| > 1e-6 and 0 < lambda < 1 and 0 < mu < 1. Colour weight (eq. (4)):
    w_i = exp(-(1/3) sum_RGB |I_i - I_m|). With rho(x) = (|x| + 0.01)^0.4:

    * ``penalty="paper"`` (eq. (6)-(7)): term = w_i rho(exp(-(lambda - mu)^2)) m_m m_i;
      L_k = (1/8) sum of the terms of intersecting pairs; per image sum_k L_k / ((H-2)(W-2)).
    * ``penalty="released"`` (the authors' TensorFlow code): term = w_i m_i [rho(exp(-(lambda - 1/2)^2)) +
      rho(exp(-(mu - 1/2)^2))]; each of the 8 directions is summed over the image and divided by the sum of
      m_i * intersects over the image (a direction with no crossing contributes 0), then the directions are
      averaged.

    Args:
        flow: (B, 2, H, W) flow in pixels, channel 0 = x (right), 1 = y (down); float32 or float64.
        image: (B, 3, H, W) RGB first frame in [0, 1].
        mask: (B, 1, H, W) non-occlusion weights in [0, 1] (1 = visible); all ones when None.
        penalty: ``"paper"`` or ``"released"``.

    Returns:
        Scalar tensor, the mean over the batch of the per-image losses. Images smaller than 3x3 give a zero
        connected to the graph. Zero and uniform flows give exactly 0 (every det is 0).
    """
    mask = _check_inputs(flow, image, mask, "non_intersection_loss")
    if penalty not in PENALTIES:
        raise ValueError(f"non_intersection_loss: penalty must be one of {PENALTIES}, got {penalty!r}")
    b, _, h, w = flow.shape
    zero = flow.sum() * 0.0
    if h < 3 or w < 3:
        return zero
    interior = torch.zeros(h, w, dtype=flow.dtype, device=flow.device)
    interior[1:-1, 1:-1] = 1.0
    released = penalty == "released"
    total = zero
    per_image = []  # released: (numerators, denominators) per direction, each (B,)
    for dx, dy in _HALF_NEIGHBOURS:
        bi, pix_p, pix_q, pix = _pair_candidates(flow, dx, dy)
        u, v = _gather(flow, bi, pix)  # with autograd
        lam, mu, hit = _crossing(u[0], v[0], u[1], v[1], dx, dy)
        if not bool(hit.all()):  # the candidates are a superset: keep the exact crossings only
            keep = hit.nonzero().squeeze(1)
            bi, pix_p, pix_q, pix = bi[keep], pix_p[keep], pix_q[keep], pix[:, keep]
            lam, mu = lam[keep], mu[keep]
        wi = torch.exp(-sum((c[1] - c[0]).abs() for c in _gather(image, bi, pix)) / 3.0).to(flow.dtype)
        (mp, mq), = _gather(mask, bi, pix)
        ip, iq = interior.reshape(-1)[pix_p], interior.reshape(-1)[pix_q]
        if not released:
            pen = robust_l1(torch.exp(-((lam - mu) ** 2)))
            total = total + (wi * mp * mq * (ip + iq) * pen).sum()
            continue
        pen = robust_l1(torch.exp(-((lam - 0.5) ** 2))) + robust_l1(torch.exp(-((mu - 0.5) ** 2)))
        # Direction d has centre p and neighbour q; direction -d has centre q and neighbour p.
        for centre, neighbour_mask in ((ip, mq), (iq, mp)):
            sel = centre * neighbour_mask
            num = zero.new_zeros(b).index_add(0, bi, wi * sel * pen)
            den = zero.new_zeros(b).index_add(0, bi, sel)
            per_image.append(torch.where(den > 0, num / den.clamp_min(1e-30), torch.zeros_like(num)))
    if released:
        return zero + torch.stack(per_image).sum(0).mean() / 8.0
    return total / (8.0 * (h - 2) * (w - 2) * b)


def _cross(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    return ax * by - ay * bx


def _segment_distance(px, py, sx, sy, ex, ey) -> Tensor:
    """Euclidean distance from points P to segments S-E, clamped below at 1e-6 (safe gradient)."""
    dx, dy = ex - sx, ey - sy
    len2 = dx * dx + dy * dy
    nonzero = len2 > 0
    t = ((px - sx) * dx + (py - sy) * dy) / torch.where(nonzero, len2, torch.ones_like(len2))
    t = torch.where(nonzero, t.clamp(0.0, 1.0), torch.zeros_like(t))
    qx, qy = px - sx - t * dx, py - sy - t * dy
    return (qx * qx + qy * qy).clamp_min(DIST_EPS**2).sqrt()


def _line_distance(px, py, sx, sy, ex, ey) -> Tensor:
    """Euclidean distance from points P to the infinite lines through S and E (the authors' ``d_ab`` ...:
    |(E - S) x (P - S)| / |E - S|), clamped below at 1e-6; 1e-6 where S = E (no line; the authors' code divides
    by |E - S| + 1e-8 and gets 0 there, which their clamp also turns into a vanishing penalty)."""
    dx, dy = ex - sx, ey - sy
    len2 = dx * dx + dy * dy
    nonzero = len2 > 0
    d = _cross(dx, dy, px - sx, py - sy).abs() / torch.where(nonzero, len2, torch.ones_like(len2)).sqrt()
    return torch.where(nonzero, d, torch.zeros_like(d)).clamp_min(DIST_EPS)


def _blocked(P, A, B, C, D) -> Tensor:
    """Eq. (9)-(10): P in (A'B'C' or A'C'D') and in (A'B'D' or B'C'D'); boundaries count as inside.

    Each argument is a pair (x, y) of tensors of the same shape; the six distinct cross products of the four
    triangle tests are computed once.
    """
    (px, py), (ax, ay), (bx, by), (cx, cy), (dx, dy) = P, A, B, C, D
    c_ab = _cross(ax - bx, ay - by, px - bx, py - by)  # (A - B) x (P - B)
    c_bc = _cross(bx - cx, by - cy, px - cx, py - cy)  # (B - C) x (P - C)
    c_cd = _cross(cx - dx, cy - dy, px - dx, py - dy)  # (C - D) x (P - D)
    c_da = _cross(dx - ax, dy - ay, px - ax, py - ay)  # (D - A) x (P - A)
    c_ac = _cross(cx - ax, cy - ay, px - ax, py - ay)  # (C - A) x (P - A)
    c_bd = _cross(dx - bx, dy - by, px - bx, py - by)  # (D - B) x (P - B)

    def inside(s1, s2, s3):
        return ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))

    in_abc = inside(c_ab, c_ac, c_bc)
    in_acd = inside(-c_ac, c_da, c_cd)
    in_abd = inside(c_ab, c_da, -c_bd)
    in_bcd = inside(c_bc, c_bd, c_cd)
    return (in_abc | in_acd) & (in_abd | in_bcd)


@torch.no_grad()
def _blocked_pairs(flow: Tensor):
    """The blocked (unit, P_i) pairs of eq. (10) over the batch, found without autograd: image indices ``bi``
    (N,), flat pixel indices ``pix`` (5, N) of P_i, A, B, C, D, and the position ``k`` (N,) of P_i in the unit
    (an index into ``_PERIPHERAL``). Candidates are the P_i' inside the bounding box
    of A'B'C'D' (a superset of the blocked ones); the exact test then runs on the candidates only."""
    _, _, h, w = flow.shape
    f = flow.detach()
    ys = torch.arange(h, dtype=f.dtype, device=f.device).view(1, h, 1)
    xs = torch.arange(w, dtype=f.dtype, device=f.device).view(1, 1, w)
    px, py = f[:, 0] + xs, f[:, 1] + ys
    hq, wq = h - 3, w - 3

    def window(t, a, c):
        return t[:, c:c + hq, a:a + wq]

    cx = torch.stack([window(px, a, c) for a, c in ((1, 1), (2, 1), (2, 2), (1, 2))])
    cy = torch.stack([window(py, a, c) for a, c in ((1, 1), (2, 1), (2, 2), (1, 2))])
    xmin, xmax = cx.amin(0), cx.amax(0)
    ymin, ymax = cy.amin(0), cy.amax(0)
    del cx, cy
    cand = torch.stack([
        (window(px, a, c) >= xmin) & (window(px, a, c) <= xmax)
        & (window(py, a, c) >= ymin) & (window(py, a, c) <= ymax)
        for a, c in _PERIPHERAL
    ])
    k, bi, y0, x0 = cand.nonzero().unbind(1)
    offsets = torch.tensor(_PERIPHERAL, device=f.device)[k]
    corner = y0 * w + x0
    # Pixel indices of P_i, A, B, C, D for every candidate: (5, N).
    pix = torch.stack([corner + offsets[:, 1] * w + offsets[:, 0], corner + (w + 1), corner + (w + 2),
                       corner + (2 * w + 2), corner + (2 * w + 1)])
    # Exact test of eq. (10) on the candidates, from the moved positions (no autograd).
    bases = (bi * (h * w)).unsqueeze(0) + pix
    px_flat, py_flat = px.reshape(-1), py.reshape(-1)
    cx = px_flat.index_select(0, bases.reshape(-1)).view(pix.shape)
    cy = py_flat.index_select(0, bases.reshape(-1)).view(pix.shape)
    keep = _blocked(*zip(cx, cy)).nonzero().squeeze(1)
    return bi.index_select(0, keep), pix.index_select(1, keep), k.index_select(0, keep)


def non_blocking_loss(flow: Tensor, mask: Tensor | None = None, *, penalty: str = "paper") -> Tensor:
    """Optical-flow non-blocking loss, eqs. (8)-(11) of the NccFlow paper.

    For every 4x4 unit with top-left (x0, y0), the middle pixels A = (x0+1, y0+1), B = (x0+2, y0+1),
    C = (x0+2, y0+2), D = (x0+1, y0+2) move to A', B', C', D' (p' = p + f_p), and each of the 12 peripheral
    pixels P_i to P_i'. P_i is blocked iff P_i' lies in (A'B'C' or A'C'D') and in (A'B'D' or B'C'D')
    (eq. (10)), a point being in triangle (T1, T2, T3) iff (T1 - T2) x (P - T2), (T3 - T1) x (P - T1),
    (T2 - T3) x (P - T3) are all >= 0 or all <= 0 (eq. (9)). With d_i the smallest distance from P_i' to the
    segments A'B', B'C', C'D', D'A' (``paper``; to the lines through them for ``released``):

        term_i = exp(-1 / max(d_i, 1e-6)) m_{P_i} m_A m_B m_C m_D   for blocked P_i, else 0,
        E_k = (1/12) sum_i term_i   (eq. (11)),   per image sum_k E_k / ((H-3)(W-3)).

    * ``penalty="paper"``: the definition above (eq. (11)).
    * ``penalty="released"`` (the normalisation, penalty and distance of the authors' TensorFlow code,
      ``not_flow_block_loss``): d_i is the distance from P_i' to the nearest of the four *lines* through the
      edges (the same as to the segments wherever A'B'C'D' is convex, smaller in a concave one); term_i =
      rho(exp(-1 / max(d_i, 1e-6))) m_{P_i}, rho(x) = (|x| + 0.01)^0.4; for each of the 12 positions of P_i
      in the unit, the terms are summed over the image and divided by the sum of m_{P_i} over its blocked
      pixels (a position with none contributes 0); the 12 are summed and divided by 12.

    The blocked test is the paper's eq. (10) in both forms: the released code's inside-test has a typo
    (``Ydp = Xap + Yda``) and an axis mix-up, which are not reproduced, so ``released`` is the authors'
    normalisation and distance on the paper's geometry, not a bit-for-bit copy of their loss.

    Args:
        flow: (B, 2, H, W) flow in pixels, channel 0 = x (right), 1 = y (down); float32 or float64.
        mask: (B, 1, H, W) non-occlusion weights in [0, 1]; all ones when None.
        penalty: ``"paper"`` or ``"released"``.

    Returns:
        Scalar tensor, the mean over the batch of the per-image losses (a graph-connected zero for images
        smaller than 4x4).
    """
    mask = _check_inputs(flow, None, mask, "non_blocking_loss")
    if penalty not in PENALTIES:
        raise ValueError(f"non_blocking_loss: penalty must be one of {PENALTIES}, got {penalty!r}")
    b, _, h, w = flow.shape
    zero = flow.sum() * 0.0
    if h < 4 or w < 4:
        return zero
    hq, wq = h - 3, w - 3
    bi, pix, k = _blocked_pairs(flow)
    grid_x, grid_y = (pix % w).to(flow.dtype), torch.div(pix, w, rounding_mode="floor").to(flow.dtype)
    u, v = _gather(flow, bi, pix)  # with autograd, on the blocked pixels only: the distances carry gradient
    xs, ys = u + grid_x, v + grid_y
    (masks,) = _gather(mask, bi, pix)
    (ppx, ax, bx, qx, dx), (ppy, ay, by, qy, dy) = xs, ys
    # The paper's d_i is the distance to the edges (segments); the authors' code measures it to the lines
    # through them, which is smaller where a concave A'B'C'D' puts the extension of an edge near P_i'.
    distance = _segment_distance if penalty == "paper" else _line_distance
    dist = torch.stack([
        distance(ppx, ppy, ax, ay, bx, by),
        distance(ppx, ppy, bx, by, qx, qy),
        distance(ppx, ppy, qx, qy, dx, dy),
        distance(ppx, ppy, dx, dy, ax, ay),
    ]).amin(0)
    if penalty == "paper":
        term = torch.exp(-1.0 / dist) * masks.prod(0)
        return zero + term.sum() / (12.0 * hq * wq * b)
    slot = bi * len(_PERIPHERAL) + k  # one bin per (image, position of P_i)
    num = zero.new_zeros(b * len(_PERIPHERAL)).index_add(0, slot, robust_l1(torch.exp(-1.0 / dist)) * masks[0])
    den = zero.new_zeros(b * len(_PERIPHERAL)).index_add(0, slot, masks[0].detach())
    per_position = torch.where(den > 0, num / den.clamp_min(1e-30), torch.zeros_like(num))
    return zero + per_position.view(b, -1).sum(1).mean() / 12.0


@torch.no_grad()
def geometry_violations(flow: Tensor, mask: Tensor | None = None, threshold: float = 0.5) -> dict[str, Tensor]:
    """Per-image counts of what the two geometric losses penalise: a diagnostic without gradient.

    * ``crossings``: unordered pairs of 8-neighbours (p, q), at least one of them the centre of a 3x3 unit,
      whose segments p -> p + f_p and q -> q + f_q intersect (eq. (5): |det| > 1e-6, 0 < lambda, mu < 1) -- the
      pairs that carry a term of :func:`non_intersection_loss`.
    * ``blocked``: (4x4 unit, peripheral pixel P_i) pairs with P_i' inside A'B'C'D' (eq. (10)) -- the terms of
      :func:`non_blocking_loss`.

    Only configurations whose pixels are all visible (``mask > threshold``) are counted.

    Args:
        flow: (B, 2, H, W) flow in pixels, channel 0 = x (right), 1 = y (down).
        mask: (B, 1, H, W) non-occlusion weights in [0, 1] (1 = visible); all visible when None.
        threshold: a pixel counts as visible where its mask exceeds this.

    Returns:
        ``{"crossings": (B,) int64, "blocked": (B,) int64}``.
    """
    mask = _check_inputs(flow, None, mask, "geometry_violations")
    b, _, h, w = flow.shape
    flow = flow.detach()
    crossings = torch.zeros(b, dtype=torch.int64, device=flow.device)
    blocked = torch.zeros(b, dtype=torch.int64, device=flow.device)
    if h >= 3 and w >= 3:
        interior = torch.zeros(h, w, dtype=torch.bool, device=flow.device)
        interior[1:-1, 1:-1] = True
        for dx, dy in _HALF_NEIGHBOURS:
            bi, pix_p, pix_q, pix = _pair_candidates(flow, dx, dy)
            u, v = _gather(flow, bi, pix)
            _, _, hit = _crossing(u[0], v[0], u[1], v[1], dx, dy)
            (m,) = _gather(mask, bi, pix)
            ok = hit & (m > threshold).all(0) & (interior.reshape(-1)[pix_p] | interior.reshape(-1)[pix_q])
            crossings += torch.bincount(bi[ok], minlength=b)
    if h >= 4 and w >= 4:
        bi, pix, _ = _blocked_pairs(flow)
        (m,) = _gather(mask, bi, pix)
        blocked += torch.bincount(bi[(m > threshold).all(0)], minlength=b)
    return {"crossings": crossings, "blocked": blocked}
