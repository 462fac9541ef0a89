"""Slow, independent reference of the two NccFlow losses: plain loops over pixels, float64, with the
segment crossing solved as a 2x2 linear system and the triangle test done with barycentric coordinates."""

import math

import numpy as np

NEIGHBOURS = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0)]


def rho(x):
    return (abs(x) + 0.01) ** 0.4


def crossing(m, fm, i, fi):
    """Solve m + lam * fm = i + mu * fi; None when the segments are parallel (|det| <= 1e-6)."""
    mat = np.array([[fm[0], -fi[0]], [fm[1], -fi[1]]])
    if abs(np.linalg.det(mat)) <= 1e-6:
        return None
    lam, mu = np.linalg.solve(mat, np.asarray(i, float) - np.asarray(m, float))
    return lam, mu


def non_intersection(flow, image, mask, penalty="paper"):
    """flow (B, 2, H, W), image (B, 3, H, W), mask (B, 1, H, W) numpy float64."""
    b_, _, h, w = flow.shape
    out = []
    for b in range(b_):
        total = 0.0
        num = {d: 0.0 for d in NEIGHBOURS}
        den = {d: 0.0 for d in NEIGHBOURS}
        for y in range(1, h - 1):
            for x in range(1, w - 1):
                fm = flow[b, :, y, x]
                for dx, dy in NEIGHBOURS:
                    fi = flow[b, :, y + dy, x + dx]
                    sol = crossing((x, y), fm, (x + dx, y + dy), fi)
                    if sol is None:
                        continue
                    lam, mu = sol
                    if not (0 < lam < 1 and 0 < mu < 1):
                        continue
                    wi = math.exp(-sum(abs(image[b, c, y + dy, x + dx] - image[b, c, y, x]) for c in range(3)) / 3)
                    if penalty == "paper":
                        total += wi * rho(math.exp(-((lam - mu) ** 2))) * mask[b, 0, y, x] * mask[b, 0, y + dy, x + dx]
                    else:
                        mi = mask[b, 0, y + dy, x + dx]
                        num[(dx, dy)] += wi * mi * (rho(math.exp(-((lam - 0.5) ** 2))) + rho(math.exp(-((mu - 0.5) ** 2))))
                        den[(dx, dy)] += mi
        if penalty == "paper":
            out.append(total / 8 / ((h - 2) * (w - 2)))
        else:
            out.append(sum(num[d] / den[d] if den[d] > 0 else 0.0 for d in NEIGHBOURS) / 8)
    return float(np.mean(out))


def in_triangle(p, t1, t2, t3):
    """Barycentric coordinates, boundary inside; a degenerate triangle contains nothing here."""
    mat = np.array([[t2[0] - t1[0], t3[0] - t1[0]], [t2[1] - t1[1], t3[1] - t1[1]]])
    if abs(np.linalg.det(mat)) < 1e-12:
        return False
    s, t = np.linalg.solve(mat, np.asarray(p) - np.asarray(t1))
    return s >= 0 and t >= 0 and s + t <= 1


def point_segment_distance(p, a, b):
    p, a, b = (np.asarray(v, float) for v in (p, a, b))
    ab = b - a
    if ab @ ab == 0:
        return float(np.linalg.norm(p - a))
    t = min(1.0, max(0.0, float((p - a) @ ab / (ab @ ab))))
    return float(np.linalg.norm(p - (a + t * ab)))


def point_line_distance(p, a, b):
    """Distance from p to the infinite line through a and b, by projecting onto it (t unclamped)."""
    p, a, b = (np.asarray(v, float) for v in (p, a, b))
    ab = b - a
    if ab @ ab == 0:
        return 0.0
    t = float((p - a) @ ab / (ab @ ab))
    return float(np.linalg.norm(p - (a + t * ab)))


def non_blocking_released(flow, mask):
    """The authors' form (utils.not_flow_block_loss) on the paper's blocked test: for each of the 12 positions
    of P in the unit, sum rho(exp(-1/d)) m_P over its blocked P and divide by the sum of m_P there (0 if none);
    the 12 summed and divided by 12; d the distance to the nearest of the four lines through the edges."""
    b_, _, h, w = flow.shape
    out = []
    for b in range(b_):
        def moved(x, y):
            return (x + flow[b, 0, y, x], y + flow[b, 1, y, x])

        num, den = {}, {}
        for y0 in range(h - 3):
            for x0 in range(w - 3):
                A, B, C, D = moved(x0 + 1, y0 + 1), moved(x0 + 2, y0 + 1), moved(x0 + 2, y0 + 2), moved(x0 + 1, y0 + 2)
                for yy in range(y0, y0 + 4):
                    for xx in range(x0, x0 + 4):
                        if xx in (x0 + 1, x0 + 2) and yy in (y0 + 1, y0 + 2):
                            continue
                        P = moved(xx, yy)
                        first = in_triangle(P, A, B, C) or in_triangle(P, A, C, D)
                        second = in_triangle(P, A, B, D) or in_triangle(P, B, C, D)
                        if first and second:
                            d = min(point_line_distance(P, s, e) for s, e in ((A, B), (B, C), (C, D), (D, A)))
                            position = (xx - x0, yy - y0)
                            m = mask[b, 0, yy, xx]
                            num[position] = num.get(position, 0.0) + rho(math.exp(-1 / max(d, 1e-6))) * m
                            den[position] = den.get(position, 0.0) + m
        out.append(sum(num[k] / den[k] for k in num if den[k] > 0) / 12)
    return float(np.mean(out))


def non_blocking(flow, mask):
    b_, _, h, w = flow.shape
    out = []
    for b in range(b_):
        def moved(x, y):
            return (x + flow[b, 0, y, x], y + flow[b, 1, y, x])

        total = 0.0
        for y0 in range(h - 3):
            for x0 in range(w - 3):
                A, B, C, D = moved(x0 + 1, y0 + 1), moved(x0 + 2, y0 + 1), moved(x0 + 2, y0 + 2), moved(x0 + 1, y0 + 2)
                mq = mask[b, 0, y0 + 1, x0 + 1] * mask[b, 0, y0 + 1, x0 + 2] * mask[b, 0, y0 + 2, x0 + 2] * mask[b, 0, y0 + 2, x0 + 1]
                for yy in range(y0, y0 + 4):
                    for xx in range(x0, x0 + 4):
                        if xx in (x0 + 1, x0 + 2) and yy in (y0 + 1, y0 + 2):
                            continue
                        P = moved(xx, yy)
                        first = in_triangle(P, A, B, C) or in_triangle(P, A, C, D)
                        second = in_triangle(P, A, B, D) or in_triangle(P, B, C, D)
                        if first and second:
                            d = min(point_segment_distance(P, s, e) for s, e in ((A, B), (B, C), (C, D), (D, A)))
                            total += math.exp(-1 / max(d, 1e-6)) * mask[b, 0, yy, xx] * mq / 12
        out.append(total / ((h - 3) * (w - 3)))
    return float(np.mean(out))


def count_violations(flow, mask, threshold=0.5):
    """Per-image counts by plain loops: unordered crossing neighbour pairs with at least one 3x3-unit centre, and
    blocked (4x4 unit, peripheral pixel) pairs; only where every pixel involved has mask > threshold."""
    b_, _, h, w = flow.shape
    crossings, blocked = [], []
    for b in range(b_):
        def vis(x, y):
            return mask[b, 0, y, x] > threshold

        def moved(x, y):
            return (x + flow[b, 0, y, x], y + flow[b, 1, y, x])

        pairs = set()
        for y in range(1, h - 1):
            for x in range(1, w - 1):
                for dx, dy in NEIGHBOURS:
                    q = (x + dx, y + dy)
                    sol = crossing((x, y), flow[b, :, y, x], q, flow[b, :, q[1], q[0]])
                    if sol is not None and 0 < sol[0] < 1 and 0 < sol[1] < 1 and vis(x, y) and vis(*q):
                        pairs.add(frozenset([(x, y), q]))
        crossings.append(len(pairs))
        count = 0
        for y0 in range(h - 3):
            for x0 in range(w - 3):
                middle = [(x0 + 1, y0 + 1), (x0 + 2, y0 + 1), (x0 + 2, y0 + 2), (x0 + 1, y0 + 2)]
                A, B, C, D = (moved(*p) for p in middle)
                for yy in range(y0, y0 + 4):
                    for xx in range(x0, x0 + 4):
                        if (xx, yy) in middle or not all(vis(*p) for p in middle + [(xx, yy)]):
                            continue
                        P = moved(xx, yy)
                        if (in_triangle(P, A, B, C) or in_triangle(P, A, C, D)) and (
                                in_triangle(P, A, B, D) or in_triangle(P, B, C, D)):
                            count += 1
        blocked.append(count)
    return crossings, blocked
