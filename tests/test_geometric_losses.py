import math

import numpy as np
import pytest
import torch

from nccflow.losses import geometry_violations, non_blocking_loss, non_intersection_loss

from . import reference_geometry as ref


def _random(seed, b, h, w, scale, masked):
    g = torch.Generator().manual_seed(seed)
    flow = torch.randn(b, 2, h, w, generator=g, dtype=torch.float64) * scale
    image = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    mask = torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) if masked else torch.ones(b, 1, h, w, dtype=torch.float64)
    return flow, image, mask


@pytest.mark.parametrize("scale", [0.6, 1.0, 4.0, 30.0])
@pytest.mark.parametrize("masked", [False, True])
def test_non_intersection_matches_reference(scale, masked):
    flow, image, mask = _random(int(scale * 10) + masked, 2, 12, 14, scale, masked)
    expected = ref.non_intersection(flow.numpy(), image.numpy(), mask.numpy())
    got = non_intersection_loss(flow, image, mask if masked else None).item()
    assert expected > 0
    assert got == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("scale", [1.0, 5.0])
@pytest.mark.parametrize("masked", [False, True])
def test_non_intersection_released_matches_reference(scale, masked):
    flow, image, mask = _random(7 + masked, 2, 8, 10, scale, masked)
    expected = ref.non_intersection(flow.numpy(), image.numpy(), mask.numpy(), penalty="released")
    got = non_intersection_loss(flow, image, mask, penalty="released").item()
    assert expected > 0
    assert got == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("scale", [0.5, 1.5, 4.0, 25.0])
@pytest.mark.parametrize("masked", [False, True])
def test_non_blocking_matches_reference(scale, masked):
    flow, _, mask = _random(int(scale * 10) + 3 * masked, 2, 9, 10, scale, masked)
    expected = ref.non_blocking(flow.numpy(), mask.numpy())
    got = non_blocking_loss(flow, mask if masked else None).item()
    assert expected > 0
    assert got == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("scale", [1.5, 4.0])
@pytest.mark.parametrize("masked", [False, True])
def test_released_non_blocking_matches_reference(scale, masked):
    """The authors' normalisation and point-to-line distance against the independent loop of
    reference_geometry.non_blocking_released; the random flows include concave units where the two distances
    differ, so a point-to-segment distance under ``released`` fails this test."""
    flow, _, mask = _random(40 + int(scale * 10) + masked, 2, 9, 10, scale, masked)
    expected = ref.non_blocking_released(flow.numpy(), mask.numpy())
    got = non_blocking_loss(flow, mask, penalty="released").item()
    assert expected > 0
    assert got == pytest.approx(expected, rel=1e-9)


def test_released_non_blocking_measures_to_the_lines_through_the_edges():
    """A concave unit (D' pulled in to (1.6, 1.4)) and P' = (1.9, 1.5) inside it: the nearest edge segment is
    B'C' at 0.1, but the line through D'A' passes at |0.6 * 0.5 - 0.4 * 0.9| / |(0.6, 0.4)| = 0.06 / sqrt(0.52):
    the authors' code (released) uses the line, the paper's d_i the segment."""
    flow = torch.zeros(1, 2, 4, 4, dtype=torch.float64)
    flow[0, :, 2, 1] = torch.tensor([0.6, -0.6], dtype=torch.float64)  # D = (1, 2) -> (1.6, 1.4)
    flow[0, :, 0, 0] = torch.tensor([1.9, 1.5], dtype=torch.float64)  # P = (0, 0) -> (1.9, 1.5)
    line = 0.06 / math.sqrt(0.52)
    released = (math.exp(-1 / line) + 0.01) ** 0.4 / 12
    assert non_blocking_loss(flow, penalty="released").item() == pytest.approx(released, rel=1e-9)
    assert non_blocking_loss(flow).item() == pytest.approx(math.exp(-1 / 0.1) / 12, rel=1e-9)
    assert ref.non_blocking_released(flow.numpy(), np.ones((1, 1, 4, 4))) == pytest.approx(released, rel=1e-12)


def test_float32_agrees_with_float64():
    flow, image, mask = _random(3, 3, 16, 20, 3.0, True)
    for fn, args in ((non_intersection_loss, (image, mask)), (non_blocking_loss, (mask,))):
        a = fn(flow, *args).item()
        b = fn(flow.float(), *(x.float() for x in args)).item()
        assert b == pytest.approx(a, rel=1e-4)


def test_hand_built_crossing():
    # Centre m = (1, 1) flows by (2, 0) to (3, 1); its right-hand neighbour i = (2, 1) must not cross, so use
    # the lower neighbour i = (1, 2), flowing by (1, -2) to (2, 0). The segments y = 1 (x from 1 to 3) and
    # (1, 2) + mu (1, -2) meet at mu = 1/2, x = 1.5: lambda = 0.25, mu = 0.5.
    flow = torch.zeros(1, 2, 3, 3, dtype=torch.float64)
    flow[0, :, 1, 1] = torch.tensor([2.0, 0.0])
    flow[0, :, 2, 1] = torch.tensor([1.0, -2.0])
    image = torch.zeros(1, 3, 3, 3, dtype=torch.float64)
    image[0, :, 2, 1] = 0.3  # w = exp(-0.3)
    det = -2.0 * -2.0 + 1.0 * 0.0
    lam = (-0 * -2.0 + 1 * 1.0) / det
    mu = (1 * 2.0 - 0 * 0.0) / det
    assert (lam, mu) == (0.25, 0.5)
    expected = math.exp(-0.3) * (math.exp(-(0.25 ** 2)) + 0.01) ** 0.4 / 8 / 1
    assert non_intersection_loss(flow, image).item() == pytest.approx(expected, rel=1e-12)
    # The released penalty: rho(exp(-(1/4)^2)) + rho(exp(0)), normalised by the one crossing, over 8 directions.
    released = math.exp(-0.3) * ((math.exp(-(0.25 ** 2)) + 0.01) ** 0.4 + (1 + 0.01) ** 0.4) / 8
    assert non_intersection_loss(flow, image, penalty="released").item() == pytest.approx(released, rel=1e-12)


def test_parallel_segments_do_not_intersect():
    flow = torch.zeros(1, 2, 3, 3, dtype=torch.float64)
    flow[0, 0] = 1.0
    flow[0, 0, 1, 1] = 3.0  # collinear along x with its row neighbours: det = 0
    assert non_intersection_loss(flow, torch.rand(1, 3, 3, 3, dtype=torch.float64)).item() == 0.0


def test_hand_built_blocking():
    # A 4x4 unit with zero flow except the top-left peripheral pixel, which flows to (1.5, 1.375): inside the
    # unit square A=(1,1) B=(2,1) C=(2,2) D=(1,2), nearest edge A'B' at distance 0.375.
    flow = torch.zeros(1, 2, 4, 4, dtype=torch.float64)
    flow[0, :, 0, 0] = torch.tensor([1.5, 1.375])
    expected = math.exp(-1 / 0.375) / 12
    assert non_blocking_loss(flow).item() == pytest.approx(expected, rel=1e-12)
    mask = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    mask[0, 0, 0, 0] = 0.5
    assert non_blocking_loss(flow, mask).item() == pytest.approx(expected / 2, rel=1e-12)


def test_released_non_blocking_normalises_by_hits():
    """The authors' form: per position of P_i, the sum of rho(exp(-1/d)) m_P over its blocked pixels divided by
    the sum of m_P; the 12 positions summed and divided by 12. So the hand case gives rho(exp(-1/0.375)) / 12
    whatever the image size and whatever the weight of the blocked pixel, where the paper's form divides by the
    number of units and scales with the weight."""
    rho = (math.exp(-1 / 0.375) + 0.01) ** 0.4
    for size in (4, 9):
        flow = torch.zeros(1, 2, size, size, dtype=torch.float64)
        flow[0, :, 0, 0] = torch.tensor([1.5, 1.375])
        mask = torch.ones(1, 1, size, size, dtype=torch.float64)
        mask[0, 0, 0, 0] = 0.5
        assert non_blocking_loss(flow, penalty="released").item() == pytest.approx(rho / 12, rel=1e-12)
        assert non_blocking_loss(flow, mask, penalty="released").item() == pytest.approx(rho / 12, rel=1e-12)
        paper = math.exp(-1 / 0.375) / (12 * (size - 3) ** 2)
        assert non_blocking_loss(flow).item() == pytest.approx(paper, rel=1e-12)
    with pytest.raises(ValueError, match="penalty"):
        non_blocking_loss(flow, penalty="authors")
    # Two blocked pixels, the top-left peripheral of unit x0 = 0 and the top-right one of unit x0 = 4 (both at
    # distance 0.375): one hit at each of two positions gives 2 rho / 12; the paper's form divides by 5 units.
    flow = torch.zeros(1, 2, 4, 8, dtype=torch.float64)
    flow[0, :, 0, 0] = torch.tensor([1.5, 1.375])
    flow[0, :, 0, 7] = torch.tensor([-1.5, 1.375])
    assert geometry_violations(flow)["blocked"].tolist() == [2]
    assert non_blocking_loss(flow, penalty="released").item() == pytest.approx(2 * rho / 12, rel=1e-12)
    assert non_blocking_loss(flow).item() == pytest.approx(2 * math.exp(-1 / 0.375) / (12 * 5), rel=1e-12)
    # The same two hits at one position (top-left of units x0 = 0 and x0 = 4) share one normaliser: rho / 12.
    flow[0, :, 0, 7] = 0.0
    flow[0, :, 0, 4] = torch.tensor([1.5, 1.375])
    assert geometry_violations(flow)["blocked"].tolist() == [2]
    assert non_blocking_loss(flow, penalty="released").item() == pytest.approx(rho / 12, rel=1e-12)


def test_concave_quadrilateral_case_of_fig5b():
    # Concave A'B'C'D': D' pulled in to (1.6, 1.4), inside triangle A'B'C'. A point in the notch A'C'D' lies
    # in A'B'C' (the AC split says "inside") but in neither A'B'D' nor B'C'D': not blocked.
    def unit_with(p_target):
        flow = torch.zeros(1, 2, 4, 4, dtype=torch.float64)
        flow[0, :, 2, 1] = torch.tensor([1.6 - 1, 1.4 - 2])  # D = (1, 2) -> (1.6, 1.4)
        flow[0, :, 0, 0] = torch.tensor(p_target)  # P = (0, 0) -> p_target
        return flow

    A, B, C, D = (1, 1), (2, 1), (2, 2), (1.6, 1.4)
    P = (1.53, 1.47)  # in the notch A'C'D' that the concave D' cuts away: inside the AC split only
    first = ref.in_triangle(P, A, B, C) or ref.in_triangle(P, A, C, D)
    second = ref.in_triangle(P, A, B, D) or ref.in_triangle(P, B, C, D)
    assert first and not second
    assert non_blocking_loss(unit_with(P)).item() == 0.0
    Q = (1.9, 1.5)  # inside the quadrilateral: blocked by both splits
    assert non_blocking_loss(unit_with(Q)).item() > 0


@pytest.mark.parametrize("fn", ["ni", "nb"])
def test_zero_and_uniform_flow_give_exactly_zero(fn):
    image = torch.rand(2, 3, 12, 13)
    for value in (0.0, 1.0, -7.5, 1e4):
        flow = torch.full((2, 2, 12, 13), value, requires_grad=True)
        loss = non_intersection_loss(flow, image) if fn == "ni" else non_blocking_loss(flow)
        assert loss.item() == 0.0
        loss.backward()
        assert torch.isfinite(flow.grad).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_finite_on_extreme_and_degenerate_flows(dtype):
    g = torch.Generator().manual_seed(0)
    cases = [torch.randn(2, 2, 10, 10, generator=g) * 1e4, torch.randn(2, 2, 10, 10, generator=g) * 1e-4]
    folded = torch.zeros(1, 2, 10, 10)
    folded[0, 0, :, ::2] = 1.0  # columns collapse onto each other: zero-area quadrilaterals
    cases.append(folded.expand(2, -1, -1, -1).clone())
    vertex = torch.zeros(2, 2, 10, 10)
    vertex[:, :, 0, 0] = 1.0  # the peripheral pixel lands exactly on vertex A'
    cases.append(vertex)
    edge = torch.zeros(2, 2, 10, 10)
    edge[:, 0, 0, 0], edge[:, 1, 0, 0] = 1.5, 1.0  # lands exactly on edge A'B'
    cases.append(edge)
    for flow in cases:
        flow = flow.to(dtype).requires_grad_(True)
        total = non_intersection_loss(flow, torch.rand(2, 3, 10, 10, dtype=dtype)) + non_blocking_loss(flow)
        total = total + non_intersection_loss(flow, torch.rand(2, 3, 10, 10, dtype=dtype), penalty="released")
        total.backward()
        assert torch.isfinite(total) and torch.isfinite(flow.grad).all()


def test_small_images_give_connected_zero():
    flow = torch.randn(1, 2, 2, 5, requires_grad=True)
    loss = non_intersection_loss(flow, torch.rand(1, 3, 2, 5)) + non_blocking_loss(torch.randn(1, 2, 3, 9, requires_grad=True))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert (flow.grad == 0).all()


def test_bad_arguments():
    flow = torch.zeros(1, 2, 5, 5)
    with pytest.raises(ValueError, match="flow must be a \\(B, 2, H, W\\)"):
        non_blocking_loss(torch.zeros(1, 3, 5, 5))
    with pytest.raises(ValueError, match="float32 or float64"):
        non_blocking_loss(flow.long())
    with pytest.raises(ValueError, match="image must be"):
        non_intersection_loss(flow, torch.zeros(1, 3, 4, 5))
    with pytest.raises(ValueError, match="mask must be"):
        non_blocking_loss(flow, torch.ones(1, 2, 5, 5))
    with pytest.raises(ValueError, match="penalty"):
        non_intersection_loss(flow, torch.zeros(1, 3, 5, 5), penalty="nope")


def _flow_away_from_discontinuities(seed):
    # Rotation-like crossing flows: many crossings, none near the lambda/mu or inside-test boundaries.
    flow, image, mask = _random(seed, 1, 6, 7, 2.0, True)
    return flow.requires_grad_(True), image, mask


def test_gradcheck_non_intersection():
    for seed in range(3):
        flow, image, mask = _flow_away_from_discontinuities(seed)
        for penalty in ("paper", "released"):
            assert torch.autograd.gradcheck(lambda f: non_intersection_loss(f, image, mask, penalty=penalty), (flow,),
                                            eps=1e-7, atol=1e-6)


def test_gradcheck_non_blocking():
    flow, _, mask = _flow_away_from_discontinuities(11)
    assert non_blocking_loss(flow, mask).item() > 0
    assert torch.autograd.gradcheck(lambda f: non_blocking_loss(f, mask), (flow,), eps=1e-7, atol=1e-6)


def test_gradient_matches_finite_difference_on_hand_case():
    flow = torch.zeros(1, 2, 4, 4, dtype=torch.float64)
    flow[0, :, 0, 0] = torch.tensor([1.5, 1.375])
    flow.requires_grad_(True)
    non_blocking_loss(flow).backward()
    # d/dy of exp(-1/d)/12 with d = y' - 1: exp(-1/d) / d^2 / 12 at d = 0.375; x does not change d.
    expected = math.exp(-1 / 0.375) / 0.375**2 / 12
    assert flow.grad[0, 1, 0, 0].item() == pytest.approx(expected, rel=1e-9)
    assert flow.grad[0, 0, 0, 0].item() == pytest.approx(0.0, abs=1e-12)
    # A' and B' carry edge A'B'; P' projects on its midpoint, so moving either down by e reduces d by e / 2.
    assert flow.grad[0, 1, 1, 1].item() == pytest.approx(-expected / 2, rel=1e-9)
    assert flow.grad[0, 1, 1, 2].item() == pytest.approx(-expected / 2, rel=1e-9)
    assert flow.grad[0, 1, 2, 2].item() == 0.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    flow, image, mask = _random(5, 2, 32, 40, 3.0, True)
    for fn, args in ((non_intersection_loss, (image, mask)), (non_blocking_loss, (mask,))):
        cpu = fn(flow, *args).item()
        gpu = fn(flow.cuda(), *(a.cuda() for a in args)).item()
        assert gpu == pytest.approx(cpu, rel=1e-9)


def test_reference_sanity_numpy():
    assert ref.crossing((0, 0), (2, 0), (1, -1), (0, 2)) == pytest.approx((0.5, 0.5))
    assert ref.in_triangle((0.2, 0.2), (0, 0), (1, 0), (0, 1)) and not ref.in_triangle((1, 1), (0, 0), (1, 0), (0, 1))
    assert ref.point_segment_distance((0, 1), (-1, 0), (1, 0)) == pytest.approx(1.0)
    assert np.isclose(ref.rho(0.99), 1.0 ** 0.4)


@pytest.mark.parametrize("scale", [0.7, 2.0, 6.0])
def test_violation_counts_match_reference(scale):
    flow, _, mask = _random(int(scale * 10) + 5, 2, 9, 11, scale, True)
    crossings, blocked = ref.count_violations(flow.numpy(), mask.numpy())
    got = geometry_violations(flow, mask)
    assert sum(crossings) > 0 and sum(blocked) > 0
    assert got["crossings"].tolist() == crossings
    assert got["blocked"].tolist() == blocked
    everything = geometry_violations(flow)  # no mask: every pixel visible, so at least as many
    assert (everything["crossings"] >= got["crossings"]).all() and (everything["blocked"] >= got["blocked"]).all()


def test_violation_counts_of_hand_cases():
    crossing = torch.zeros(1, 2, 3, 3, dtype=torch.float64)  # the pair of test_hand_built_crossing
    crossing[0, :, 1, 1] = torch.tensor([2.0, 0.0])
    crossing[0, :, 2, 1] = torch.tensor([1.0, -2.0])
    assert {k: v.tolist() for k, v in geometry_violations(crossing).items()} == {"crossings": [1], "blocked": [0]}
    block = torch.zeros(1, 2, 4, 4)  # the unit of test_hand_built_blocking
    block[0, :, 0, 0] = torch.tensor([1.5, 1.375])
    assert geometry_violations(block)["blocked"].tolist() == [1]
    hidden = torch.ones(1, 1, 4, 4)
    hidden[0, 0, 0, 0] = 0.2  # the blocked pixel is occluded: not counted
    assert geometry_violations(block, hidden)["blocked"].tolist() == [0]
    assert geometry_violations(torch.zeros(3, 2, 2, 2))["crossings"].tolist() == [0, 0, 0]
