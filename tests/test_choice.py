"""The per-pixel choice among candidate flows (nccflow.inference.choice): the local census error of eq. (1) and
its colour term, the lowest cost, the preferred candidate and its margins, and the estimator's choice made with
them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow

from .networks import ConstantFlow, _texture


def test_local_census_error_is_eq1s_distance_box_averaged():
    from nccflow.inference.choice import OUT_OF_FRAME_COST, local_census_error
    from nccflow.losses.photometric import census_transform, soft_hamming

    g = torch.Generator().manual_seed(0)
    x1, x2 = torch.rand(1, 3, 40, 56, generator=g), torch.rand(1, 3, 40, 56, generator=g)
    zero = torch.zeros(1, 2, 40, 56)
    reference = F.avg_pool2d(soft_hamming(census_transform(x1), census_transform(x2)), 5, 1, 2,
                             count_include_pad=False)
    assert torch.allclose(local_census_error(x1, x2, zero, window=5), reference, atol=1e-4)
    away = torch.full((1, 2, 40, 56), 100.0)  # every pixel leaves the frame
    assert torch.allclose(local_census_error(x1, x2, away, window=5), torch.full((1, 1, 40, 56), OUT_OF_FRAME_COST))


def test_the_colour_term_adds_lambda_times_the_rgb_difference():
    """``colour_weight`` = lambda adds lambda times the mean absolute RGB difference in 0-255 levels (255 where the
    flow leaves the frame) to the census distance before the box average."""
    from nccflow.inference.choice import OUT_OF_FRAME_COST, local_census_error

    g = torch.Generator().manual_seed(0)
    x1, x2 = torch.rand(1, 3, 40, 56, generator=g), torch.rand(1, 3, 40, 56, generator=g)
    zero = torch.zeros(1, 2, 40, 56)
    colour = F.avg_pool2d((x1 - x2).abs().mean(1, keepdim=True) * 255, 5, 1, 2, count_include_pad=False)
    assert torch.allclose(local_census_error(x1, x2, zero, window=5, colour_weight=0.2),
                          local_census_error(x1, x2, zero, window=5) + 0.2 * colour, atol=1e-3)
    away = torch.full((1, 2, 40, 56), 100.0)
    assert torch.allclose(local_census_error(x1, x2, away, window=5, colour_weight=0.2),
                          torch.full((1, 1, 40, 56), OUT_OF_FRAME_COST + 0.2 * 255))


def test_the_colour_term_judges_what_census_cannot():
    """On a smooth ramp every shift has the same census descriptors, so census alone cannot tell the true flow from
    no flow (their costs differ by rounding only); with the colour term the choice takes the true one."""
    from nccflow.inference.choice import fuse_flows, local_census_error

    h, w = 48, 96
    ramp = torch.linspace(0.1, 0.9, w).view(1, 1, 1, w).expand(1, 3, h, w).contiguous()
    x1, x2 = ramp, torch.roll(ramp, 5, -1)  # true flow (5, 0); the roll's wrap-around seam lies at x < 5
    true = torch.tensor([5.0, 0.0]).view(1, 2, 1, 1).expand(1, 2, h, w)
    still = torch.zeros(1, 2, h, w)
    inner = (slice(None), slice(None), slice(None), slice(20, w - 20))
    census = [local_census_error(x1, x2, f, window=9)[inner] for f in (still, true)]
    assert float((census[0] - census[1]).abs().max()) < 1e-6
    assert torch.equal(fuse_flows(x1, x2, [still, true], window=9, colour_weight=0.05)[inner], true[inner])
    est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", colour_weight=0.05)
    assert est.settings["colour_weight"] == 0.05 and nccflow.Estimator(ConstantFlow(), device="cpu",
                                                                       **est.settings).colour_weight == 0.05
    with pytest.raises(ValueError, match="colour_weight must be a number from 0"):
        fuse_flows(x1, x2, [still, true], colour_weight=-1.0)  # the public function checks it too


def test_a_colour_weight_is_recorded_so_that_equal_weights_compare_equal():
    """NumPy scalars are stored as their shortest decimal and -0.0 as 0.0: settings (and so a corpus folder's
    digest) do not change with the type a weight was given in."""
    recorded = {nccflow.Estimator(ConstantFlow(), device="cpu", colour_weight=w).settings["colour_weight"]
                for w in (0.03, np.float32(0.03), np.float64(0.03))}
    assert recorded == {0.03}
    zero = nccflow.Estimator(ConstantFlow(), device="cpu", colour_weight=-0.0).settings["colour_weight"]
    assert json.dumps(zero) == "0.0"


def test_the_estimator_judges_its_choice_with_its_colour_weight(samples):
    """The estimator's per-pixel choice uses its ``colour_weight``: on Chairs 00001 (flat chair backs) the default's
    candidates chosen with the weight 0.1 differ from census alone, and each answer is
    :func:`~nccflow.inference.choice.fuse_flows` of the same candidates with that weight."""
    from paths import SAMPLE_GROUPS

    from nccflow.data import from_spec
    from nccflow.inference.choice import fuse_flows
    from nccflow.inference.classical import classical_flows

    pair = from_spec(SAMPLE_GROUPS["chairs 00001-00003"].format(samples))[0]["images"]
    x1, x2 = pair[0:1], pair[1:2]
    h, w = x1.shape[-2:]
    base = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32", refine=False)
    with torch.no_grad():  # the chains as the estimator runs them (one batch of two)
        chains = base._chains(x1, x2) + classical_flows(base.classical, x1, x2)
    size = base._choice_size(base.passes(h, w)[-1], h)
    settings = {k: v for k, v in base.settings.items() if k != "precision"}
    flows = {}
    for weight in (0.0, 0.1):
        est = nccflow.Estimator(base.model, device="cpu", precision="float32", **{**settings, "colour_weight": weight})
        flows[weight] = est.predict_batch(x1, x2).flow
        # the homography (offered on this pair) preferred by the default's margins: the chains', then DIS's
        against_dis, against_chain = base.homography_margins
        margins = [against_chain] * len(base.starts) + [against_dis]
        expected = fuse_flows(x1, x2, chains, size=size, colour_weight=weight, margins=margins)
        assert torch.allclose(flows[weight], expected, atol=1e-4)
    assert float((flows[0.0] - flows[0.1]).norm(dim=1).gt(1).float().mean()) > 0.01


@pytest.mark.parametrize("size", [None, (48, 96), (48, 64)])
def test_fusion_takes_the_better_candidate_per_region(size):
    """Per region, the candidate that explains the pair, against the same flow with its axes swapped or its sign
    flipped; also when judged at a smaller size, the same in both axes or not (how the estimator chooses between
    its starts), the choice brought back to full size."""
    from nccflow.inference.choice import fuse_flows

    h, w = 96, 192
    x1 = _texture(h, w, seed=3)
    x2 = torch.roll(x1, (4, -6), (-2, -1))  # true flow (u, v) = (-6, 4) everywhere
    good, swapped, flipped = (torch.tensor(uv).view(1, 2, 1, 1).expand(1, 2, h, w)
                              for uv in ((-6.0, 4.0), (4.0, -6.0), (6.0, -4.0)))
    left = torch.cat([good[..., : w // 2], swapped[..., w // 2:]], -1)
    right = torch.cat([flipped[..., : w // 2], good[..., w // 2:]], -1)
    fused = fuse_flows(x1, x2, [left, right], window=9, size=size)
    assert fused.shape == (1, 2, h, w)
    inner = fused[0, :, 12:-12]
    away = torch.cat([inner[..., 24: w // 2 - 8], inner[..., w // 2 + 8: -24]], -1)  # off the edges and the seam
    assert torch.equal(away[0], torch.full_like(away[0], -6.0)) and torch.equal(away[1], torch.full_like(away[1], 4.0))
    assert float((inner[0, :, 24:-24] + 6).abs().mean()) < 0.5  # and mostly also at the seam


@pytest.mark.parametrize("size", [None, (48, 96)])
def test_fusion_of_a_batch_chooses_per_pair_as_each_pair_alone(size):
    """All candidates are judged in one batch (K B pairs): each pair of a batch of two still gets its own
    candidate, the one that explains it, among three, exactly as when it is fused alone."""
    from nccflow.inference.choice import fuse_flows

    h, w = 96, 192
    x1 = torch.cat([_texture(h, w, seed=3), _texture(h, w, seed=4)])
    x2 = torch.cat([torch.roll(x1[0:1], (4, -6), (-2, -1)), torch.roll(x1[1:2], (-2, 3), (-2, -1))])
    truth = torch.tensor([[-6.0, 4.0], [3.0, -2.0]]).view(2, 2, 1, 1).expand(2, 2, h, w)
    candidates = [torch.cat([truth[0:1], -truth[1:2]]), torch.cat([-truth[0:1], truth[1:2]]), torch.zeros(2, 2, h, w)]
    fused = fuse_flows(x1, x2, candidates, window=9, size=size)
    alone = torch.cat([fuse_flows(x1[i:i + 1], x2[i:i + 1], [c[i:i + 1] for c in candidates], window=9, size=size)
                       for i in range(2)])
    assert torch.equal(fused, alone)
    inner = (slice(None), slice(None), slice(12, -12), slice(24, -24))
    assert torch.equal(fused[inner], truth[inner])


def test_the_preferred_candidate_is_kept_unless_another_beats_it_by_its_margin():
    """``preferred_lowest``: the last of K costs is taken unless another costs less than (1 - its margin) times its
    cost, and then the lowest of those that do; margins 0 give the lowest cost with ties to the preferred one; where
    ``where`` is False the plain lowest (ties to the first); bad margins are refused in one line."""
    from nccflow.inference.choice import check_margins, first_lowest, preferred_lowest

    # columns: (chain, dis, homography) costs of one element each
    costs = torch.tensor([[9.0, 5.0, 8.0, 4.0, 10.0, 6.0, 10.0],
                          [9.0, 4.0, 6.0, 5.0, 10.0, 5.0, 4.0],
                          [10.0, 10.0, 10.0, 10.0, 10.0, 5.0, 10.0]])
    # against 10, the chain needs < 9 (margin 0.1), DIS < 5 (margin 0.5); at exactly the margin it does not win;
    # of two winners the lower; DIS lower than the chain but not by its margin: the chain
    pick = preferred_lowest(costs, (0.1, 0.5))
    assert pick.tolist() == [2, 1, 0, 0, 2, 2, 1]
    assert first_lowest(costs).tolist() == [0, 1, 1, 0, 0, 1, 1]
    assert preferred_lowest(costs, (0.0, 0.0)).tolist() == [0, 1, 1, 0, 2, 2, 1]  # ties: the preferred one
    where = torch.tensor([True, False, True, False, True, False, True])
    assert preferred_lowest(costs, (0.1, 0.5), where).tolist() == [2, 1, 0, 0, 2, 1, 1]
    assert check_margins([np.float64(0.5), np.float32(0.1)], 3) == (0.5, 0.1)
    for bad in ((0.1,), (0.1, 1.0), (0.1, -0.2), (0.1, True), "ab", None, (0.1, float("nan")), iter((0.1, 0.5))):
        with pytest.raises(ValueError, match=r"margins must be 2 numbers in \[0, 1\)"):
            preferred_lowest(costs, bad)
    assert preferred_lowest(costs[2:], ()).tolist() == [0] * 7  # one candidate: itself


def test_fuse_flows_checks_which_pairs_prefer_the_last_candidate():
    from nccflow.inference.choice import fuse_flows

    x = _texture(32, 32)
    flows = [torch.zeros(1, 2, 32, 32), torch.ones(1, 2, 32, 32)]
    for bad in (torch.ones(1), torch.tensor([True, False]), [True]):
        with pytest.raises(ValueError, match=r"fuse_flows: preferred must be None or a \(1,\) bool tensor"):
            fuse_flows(x, x, flows, margins=(0.2,), preferred=bad)


def test_the_estimators_homography_margins_choose_per_pair_as_each_pair_alone(samples):
    """With ``homography_margins`` the homography is preferred on the pairs where it dominates and only there: in
    a batch of a real Chairs frame under a known homography (the candidate offered) and the same frame with three
    bands moving apart (no homography explains half of DIS's flow: plain choice), each pair gets exactly its answer
    alone; the margins change the first pair's answer towards the truth and leave the second's as with (0, 0)."""
    from large_motion import warp_pair
    from paths import SAMPLE_GROUPS

    from nccflow.data import from_spec

    frame = from_spec(SAMPLE_GROUPS["chairs 00001-00003"].format(samples))[1]["images"][0]
    m = np.array([[1.02, 0.01, 30.0], [-0.01, 1.02, -20.0], [2e-5, 0.0, 1.0]])
    pair = warp_pair(frame, m)
    x1 = torch.cat([pair["images"][0:1], frame[None]])
    bands = frame[None].clone()
    for i, shift in enumerate((-12, 0, 12)):
        rows = slice(i * frame.shape[1] // 3, (i + 1) * frame.shape[1] // 3)
        bands[..., rows, :] = torch.roll(frame[None][..., rows, :], shift, -1)
    x2 = torch.cat([pair["images"][1:2], bands])

    def estimate(margins, a, b):
        est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32",
                                classical=("dis", "homography"), colour_weight=0.03, homography_margins=margins)
        return est.predict_batch(a, b).flow

    both = estimate((0.5, 0.1), x1, x2)
    alone = torch.cat([estimate((0.5, 0.1), x1[i:i + 1], x2[i:i + 1]) for i in range(2)])
    assert torch.equal(both, alone)
    plain = estimate((0.0, 0.0), x1, x2)
    assert torch.equal(both[1], plain[1])  # no dominant homography on the bands: the margins do not apply
    valid = pair["valid"]
    errors = [float((f[0] - pair["flow"]).norm(dim=0)[valid].mean()) for f in (both[0:1], plain[0:1])]
    assert errors[0] < 0.9 * errors[1], errors
    # which margin is whose: (m_dis, m_chain) reach fuse_flows as the chain's margin, then DIS's (its candidates'
    # order), so swapping them changes the answer
    from nccflow.inference.choice import fuse_flows
    from nccflow.inference.classical import classical_flows

    a, b = x1[0:1], x2[0:1]
    candidates = [torch.zeros(1, 2, *a.shape[-2:]), *classical_flows(["dis", "homography"], a, b)]
    expected = {m: fuse_flows(a, b, candidates, colour_weight=0.03, margins=m) for m in ((0.1, 0.5), (0.5, 0.1))}
    assert not torch.equal(*expected.values())
    assert torch.equal(both[0:1], expected[(0.1, 0.5)])
