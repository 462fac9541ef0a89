"""The model contract and the inference path: fitting inputs to a network (known sizes and values), the
coarse-to-fine passes and their fusion, adaptation at the size inference runs, and the guard on adaptation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow
from nccflow.models import FlowNetwork, fit_to_network
from nccflow.models.fitting import scaled_size


class ConstantFlow(FlowNetwork):
    """Returns the flow (u, v) px at 1/4 of its input, everywhere: the flow it reports is known exactly."""

    def __init__(self, u: float = 1.0, v: float = -0.5) -> None:
        super().__init__(multiple=32)
        self.register_buffer("uv", torch.tensor([u, v]).view(1, 2, 1, 1))
        self.seen: list[tuple[int, int]] = []

    def forward(self, image1, image2):
        self.check_input(image1, image2)
        self.seen.append(tuple(image1.shape[-2:]))
        b, _, h, w = image1.shape
        return [self.uv.expand(b, 2, h // 4, w // 4).clone()]


class ShortSightedShift(FlowNetwork):
    """Finds a global horizontal shift by brute force, but only within +-4 px at 1/4 of its input (+-16 px at its
    input): a network whose search range is too short for large motion at full size."""

    def __init__(self) -> None:
        super().__init__(multiple=32)
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, image1, image2):
        self.check_input(image1, image2)
        a, b = F.avg_pool2d(image1.mean(1, keepdim=True), 4), F.avg_pool2d(image2.mean(1, keepdim=True), 4)
        flow = torch.zeros(a.shape[0], 2, *a.shape[-2:])
        flow[:, 0] = self.shifts(a, b)
        return [flow + 0 * self.dummy]

    def shifts(self, a, b):
        """The horizontal shift(s) in [-4, 4] of the 1/4-scale grey images: one for the whole pair."""
        w = a.shape[-1]
        errors = [(a[..., 8:w - 8] - torch.roll(b, -d, -1)[..., 8:w - 8]).abs().mean() for d in range(-4, 5)]
        return float(torch.stack(errors).argmin()) - 4


class ShortSightedLocal(ShortSightedShift):
    """The same search range, but each pixel's own shift by block matching (9x9 boxes at 1/4 of the input): a
    local network too short-sighted for large motion at full size."""

    def shifts(self, a, b):
        errors = torch.cat([F.avg_pool2d((a - torch.roll(b, -d, -1)).abs(), 9, 1, 4, count_include_pad=False)
                            for d in range(-4, 5)], 1)
        return errors.argmin(1).float() - 4


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    small = torch.from_numpy(rng.random((1, 3, h // 8, w // 8))).float()
    return F.interpolate(small, size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)


@pytest.mark.parametrize("size, options, working, network", [
    ((436, 1024), {}, (436, 1024), (448, 1024)),
    ((436, 1024), {"mode": "resize"}, (448, 1024), (448, 1024)),
    ((400, 600), {}, (400, 600), (416, 608)),
    ((400, 600), {"mode": "resize"}, (384, 608), (384, 608)),
    ((436, 1024), {"max_side": 512}, (218, 512), (224, 512)),
    ((375, 1242), {"size": (384, 512)}, (384, 512), (384, 512)),
    ((20, 30), {"mode": "resize"}, (32, 32), (32, 32)),
])
def test_fit_sizes(size, options, working, network):
    fit = fit_to_network(*size, 32, **options)
    assert (fit.input_size, fit.working_size, fit.network_size) == (size, working, network)
    assert fit.network_size[0] % 32 == 0 and fit.network_size[1] % 32 == 0


def test_fit_pads_by_repeating_edges_and_brings_flow_back_in_input_pixels():
    x = torch.rand(1, 3, 436, 1024)
    fit = fit_to_network(436, 1024, 32)
    padded = fit.images(x)
    assert padded.shape[-2:] == (448, 1024)
    assert torch.equal(padded[..., :436, :], x) and torch.equal(padded[..., 447, :], x[..., 435, :])
    quarter = torch.ones(1, 2, 112, 256)  # 1 px at 1/4 of the network input
    assert torch.allclose(fit.flow(quarter), torch.full((1, 2, 436, 1024), 4.0))
    half = fit_to_network(436, 1024, 32, max_side=512)  # working 218x512: flows scale back by 2 in x and y
    assert torch.allclose(half.flow(torch.ones(1, 2, 56, 128)), torch.full((1, 2, 436, 1024), 8.0))
    with pytest.raises(ValueError, match="mode must be one of"):
        fit_to_network(10, 10, 32, mode="crop")


@pytest.mark.parametrize("mode, size, expect", [
    ("pad", (100, 71), (4.0, -2.0)),                               # padded to 128x96: 1/4 px -> x4
    ("resize", (100, 71), (4.0 * 71 / 64, -2.0 * 100 / 96)),       # resized to 96x64, then back
])
def test_estimator_values_on_the_pad_and_resize_paths(mode, size, expect):
    net = ConstantFlow(1.0, -0.5)
    est = nccflow.Estimator(net, device="cpu", mode=mode, precision="float32")
    flow = est.predict(np.zeros((*size, 3), np.uint8), np.zeros((*size, 3), np.uint8)).flow
    assert flow.shape == (*size, 2)
    np.testing.assert_allclose(flow[..., 0], expect[0], rtol=1e-5)
    np.testing.assert_allclose(flow[..., 1], expect[1], rtol=1e-5)
    assert est.network.seen == [est.fit(*size).network_size]  # the network the estimator runs (a copy of net)


def test_max_side_values():
    est = nccflow.Estimator(ConstantFlow(1.0, 1.0), device="cpu", max_side=512, precision="float32")
    flow = est.predict_batch(torch.zeros(1, 3, 436, 1024), torch.zeros(1, 3, 436, 1024)).flow
    assert torch.allclose(flow, torch.full_like(flow, 8.0))  # 218x512 working size: x4 then x2


def test_estimator_leaves_the_callers_model_alone():
    net = ConstantFlow().train()
    est = nccflow.Estimator(net, device="cpu", precision="float32")
    est.predict_batch(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 64))
    assert net.training and est.model is net
    with pytest.raises(TypeError, match="multiple"):
        nccflow.Estimator(torch.nn.Conv2d(3, 2, 1), device="cpu")


@pytest.mark.parametrize("options, message", [
    ({"fuse": "false"}, "fuse must be True or False"),  # bool("false") is True: a string must not turn it on
    ({"refine": 1}, "refine must be True or False"),
    ({"max_side": 0}, "max_side must be a positive integer"),
    ({"max_side": -5}, "max_side must be a positive integer"),
    ({"max_side": 384.5}, "max_side must be a positive integer"),
    ({"max_side": "384"}, "max_side must be a positive integer"),
    ({"max_side": True}, "max_side must be a positive integer"),
    ({"size": (64.5, 64)}, r"size\[0\] \(H\) must be a positive integer"),
    ({"size": (64,)}, "size must be two positive integers"),
    ({"coarse_to_fine": (100.7,)}, "each side of coarse_to_fine must be a positive integer"),
    ({"coarse_to_fine": 192}, "coarse_to_fine must be a sequence"),
    ({"coarse_to_fine": None}, "coarse_to_fine must be a sequence"),
    ({"size": 384}, "size must be two positive integers"),
    ({"size": (64, 0)}, r"size\[1\] \(W\) must be a positive integer"),
    ({"size": {"h": 64, "w": 96}}, "size must be two positive integers"),
    ({"starts": None}, "starts must be a non-empty subset"),
    ({"starts": 5}, "starts must be a non-empty subset"),
    ({"precision": "fp32"}, r"precision must be one of \('auto', 'float32', 'bfloat16'\)"),
    ({"global_pass": 0}, "global_pass must be a positive integer"),
    ({"global_pass": 96.0}, "global_pass must be a positive integer"),
    ({"global_pass": "96"}, "global_pass must be a positive integer"),
    ({"global_pass": 16}, "global_pass must be a side of at least 32 px"),
    ({"classical": "sift"}, "classical must name distinct candidates of \\['dis', 'homography'\\]"),
    ({"classical": ("dis", "dis")}, "classical must name distinct candidates"),
    ({"classical": None}, "classical must name distinct candidates"),
    ({"classical": "homography"}, "'homography' is fitted to DIS's flow .* needs 'dis' too"),
    ({"classical": 5}, "classical must name distinct candidates"),
    ({"colour_weight": -0.1}, "colour_weight must be a number from 0 \\(census alone\\) to 1000"),
    ({"colour_weight": float("nan")}, "colour_weight must be a number from 0"),
    ({"colour_weight": True}, "colour_weight must be a number from 0"),
    ({"colour_weight": "0.05"}, "colour_weight must be a number from 0"),
    ({"colour_weight": 1e300}, "colour_weight must be a number from 0"),
    ({"colour_weight": 10 ** 400}, "colour_weight must be a number from 0"),
    ({"homography_margins": (0.5,)}, r"homography_margins must be \(m_dis, m_chain\), two numbers in \[0, 1\)"),
    ({"homography_margins": (0.5, 1.0)}, "homography_margins must be \\(m_dis, m_chain\\)"),
    ({"homography_margins": (-0.1, 0.1)}, "homography_margins must be \\(m_dis, m_chain\\)"),
    ({"homography_margins": (True, 0.1)}, "homography_margins must be \\(m_dis, m_chain\\)"),
    ({"homography_margins": "0.5,0.1"}, "homography_margins must be \\(m_dis, m_chain\\)"),
    ({"homography_margins": 0.5}, "homography_margins must be \\(m_dis, m_chain\\)"),
    ({"homography_margins": (float("nan"), 0.1)}, "homography_margins must be \\(m_dis, m_chain\\)"),
    ({"homography_margins": {0.4, 0.15}}, "homography_margins must be \\(m_dis, m_chain\\)"),  # no order
])
def test_the_estimator_refuses_options_outside_their_domain(options, message):
    error = TypeError if set(options) <= {"fuse", "refine"} else ValueError
    with pytest.raises(error, match=message):
        nccflow.Estimator(ConstantFlow(), device="cpu", **{"precision": "float32", **options})


def test_fit_to_network_enforces_its_side_contract():
    """Where the contract is defined: a max_side of 0 was read as "no limit", a float one silently rounded."""
    for bad in (0, 2.5, True, "384"):
        with pytest.raises(ValueError, match="max_side must be a positive integer"):
            fit_to_network(100, 200, 32, max_side=bad)
    with pytest.raises(ValueError, match=r"size\[1\] \(W\) must be a positive integer"):
        fit_to_network(100, 200, 32, size=(64, 0))
    assert fit_to_network(100, 200, 32, max_side=np.int32(100)).working_size == (50, 100)
    for h in (64.5, np.float32(64), True):
        with pytest.raises(ValueError, match="input size must be two positive integers"):
            fit_to_network(h, 96, 32)
    for bad in (8.0, True, 0):
        with pytest.raises(ValueError, match="multiple must be a positive integer"):
            fit_to_network(64, 96, bad)


def test_the_estimator_accepts_numpy_scalars_for_its_options():
    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32", max_side=np.int64(96),
                            size=None, coarse_to_fine=np.array([64]), fuse=np.bool_(False), refine=np.bool_(False))
    assert est.settings["max_side"] == 96 and type(est.settings["max_side"]) is int
    assert est.settings["coarse_to_fine"] == [64] and type(est.settings["coarse_to_fine"][0]) is int
    assert est.settings["fuse"] is False


@pytest.mark.parametrize("make, message", [
    (lambda: (torch.full((1, 3, 32, 32), 200, dtype=torch.uint8),) * 2, "float tensor in \\[0, 1\\], got torch.uint8"),
    (lambda: (torch.full((1, 3, 32, 32), 200.0),) * 2, "must be RGB in \\[0, 1\\], got values in \\[200, 200\\]"),
    (lambda: (torch.full((1, 3, 32, 32), float("nan")), torch.zeros(1, 3, 32, 32)), "image1 must be RGB in"),
    (lambda: (torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 48)), "same size"),
    (lambda: (np.zeros((1, 3, 32, 32), np.float32),) * 2, "must be a torch tensor"),
])
def test_predict_batch_refuses_what_is_not_a_batch_of_images_in_0_1(make, message):
    """uint8 or 0-255 float images would otherwise run as images 255 times too bright (they did, before)."""
    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32")
    with pytest.raises(ValueError, match=f"predict_batch: .*{message}"):
        est.predict_batch(*make())
    assert est.network.seen == []
    with pytest.raises(TypeError, match="occlusion must be True or False"):
        est.predict_batch(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32), occlusion="false")


def test_predict_batch_takes_any_float_batch_within_the_tolerance_of_0_1():
    from nccflow.models.fitting import IMAGE_TOLERANCE

    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32")
    near = torch.full((1, 3, 32, 32), 1 + IMAGE_TOLERANCE / 2)
    for dtype in (torch.float16, torch.bfloat16, torch.float64):
        assert est.predict_batch(near.to(dtype), torch.zeros(1, 3, 32, 32, dtype=dtype)).flow.dtype == torch.float32
    with pytest.raises(ValueError, match="image2 must be RGB in"):
        est.predict_batch(near, near + IMAGE_TOLERANCE)


def test_predict_batch_of_an_empty_batch_is_empty():
    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32", refine=True)
    empty = torch.zeros(0, 3, 40, 56)
    out = est.predict_batch(empty, empty)
    assert out.flow.shape == (0, 2, 40, 56) and out.visible is None
    out = est.predict_batch(empty, empty, occlusion=True)
    assert out.flow.shape == (0, 2, 40, 56) and out.visible.shape == (0, 1, 40, 56)
    assert est.network.seen == []


def test_coarse_to_fine_finds_motion_beyond_the_search_range_of_one_pass():
    h, w, shift = 128, 512, 40  # 40 px: beyond the +-16 px the network can see at full size
    x1 = _texture(h, w)
    x2 = torch.roll(x1, -shift, -1)  # frame 2 at x - 40 shows frame 1 at x: flow u = -40
    one = nccflow.Estimator(ShortSightedShift(), device="cpu", precision="float32")
    chain = nccflow.Estimator(ShortSightedShift(), device="cpu", precision="float32", coarse_to_fine=(128,))
    u_one = float(one.predict_batch(x1, x2).flow[0, 0, :, 64:-64].mean())
    u_chain = float(chain.predict_batch(x1, x2).flow[0, 0, :, 64:-64].mean())
    assert abs(u_one + shift) >= 20  # one pass cannot reach it
    assert abs(u_chain + shift) < 1.5, u_chain
    assert [f.working_size for f in chain.passes(h, w)] == [(32, 128), (128, 512)]
    assert len(nccflow.Estimator(ShortSightedShift(), coarse_to_fine=(128, 1024)).passes(h, w)) == 2  # 1024 skipped
    with pytest.raises(ValueError, match="increasing"):
        nccflow.Estimator(ShortSightedShift(), coarse_to_fine=(384, 256))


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


def test_starts_with_one_route_run_each_pass_as_one_batch(samples):
    """The shipped default's two starts (zero, the pair's translation) share their route of passes (192 then 384
    px longer sides): on a real 384x512 Chairs pair each pass runs once, the two chains as a batch of two, and
    each chain is its chain run alone to within the rounding of a batch of two (oneDNN's kernels differ from a
    batch of one by up to about 2e-3 px: experiments/batched_chains.txt); with a ``global_pass`` coarser than
    the first pass, the translation's chain takes its own route, and each chain runs apart."""
    from paths import SAMPLE_GROUPS

    from nccflow.data import from_spec

    pair = from_spec(SAMPLE_GROUPS["chairs 00001-00003"].format(samples))[0]
    x1, x2 = pair["images"][0:1], pair["images"][1:2]
    default = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32")
    own = nccflow.Estimator(default.model, device="cpu", **{**default.settings, "global_pass": 96})
    batches = []

    def record(module, inputs, output):
        batches.append((inputs[0].shape[0], *inputs[0].shape[2:]))

    hooks = [est.network.register_forward_hook(record) for est in (default, own)]
    try:
        with torch.no_grad():
            chains = default._chains(x1, x2)
            assert batches == [(2, 160, 192), (2, 288, 384)]
            apart = [default._chain(x1, x2, start, default.route(start, 384, 512)) for start in default.starts]
            assert len(chains) == 2 and not torch.equal(chains[0], chains[1])
            for together, alone in zip(chains, apart):
                assert float((together - alone).abs().max()) < 2e-3
            batches.clear()
            chains = own._chains(x1, x2)
            assert batches == [(1, 160, 192), (1, 288, 384), (1, 96, 96), (1, 160, 192), (1, 288, 384)]
            assert torch.equal(chains[1], own._chain(x1, x2, "global", own.route("global", 384, 512)))
            # a network whose feature normalisation pools over the batch runs each chain apart: its answer would
            # otherwise depend on the other chain's
            pooled = nccflow.build_model("pwc", channels=8, decoder_widths=[8] * 5, refine_widths=[8] * 6,
                                         feature_norm="batch")
            apart_est = nccflow.Estimator(pooled, device="cpu", precision="float32", max_side=256,
                                          coarse_to_fine=(128,), starts=("zero", "global"))
            assert not apart_est.batches_chains and default.batches_chains
            small1, small2 = F.interpolate(x1, size=(96, 128)), F.interpolate(x2, size=(96, 128))
            for got, start in zip(apart_est._chains(small1, small2), apart_est.starts):
                assert torch.equal(got, apart_est._chain(small1, small2, start, apart_est.route(start, 96, 128)))
    finally:
        for hook in hooks:
            hook.remove()
    # the memory estimate counts the network once per start that shares a route
    from nccflow.inference.infer import inference_memory

    assert inference_memory(default, 448, 1024) > inference_memory(own, 448, 1024)
    assert inference_memory(apart_est, 448, 1024) == inference_memory(
        nccflow.Estimator(pooled, device="cpu", precision="float32", max_side=256, coarse_to_fine=(128,)), 448, 1024)


def test_adapt_trains_at_the_size_and_on_the_fit_inference_uses():
    net = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32").model
    seen = []
    handle = net.pyramid.register_forward_pre_hook(lambda m, args: seen.append(tuple(args[0].shape[-2:])))
    try:
        est = nccflow.Estimator(net, device="cpu", precision="float32")
        frames = [(_texture(400, 600, seed=t)[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8) for t in range(2)]
        adapted = est.adapt(frames, steps=1, progress=False)
        training = set(seen)
        seen.clear()
        adapted.predict(*frames)
        inference = set(seen)
    finally:
        handle.remove()
    assert training == inference == {(416, 608)}  # padded, as inference runs it (the old adapt stretched to 384x608)
    assert adapted.adapted["network_size"] == [416, 608]
    chained = nccflow.Estimator(net, device="cpu", precision="float32", coarse_to_fine=(192, 384), fuse=True)
    for guard in (True, False):  # kept or not, the estimator returned runs with every setting of the original
        assert chained.adapt(frames, steps=1, guard=guard, progress=False).settings == chained.settings


def _guard_clip():
    from nccflow.data.synthetic import SyntheticConfig, render_pair

    sample = render_pair(4, SyntheticConfig(size=(96, 128)))
    a, b = (sample["images"].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    return [a, b, a], sample


def test_guarded_adaptation_refuses_a_copy_that_explains_the_clip_worse():
    frames, _ = _guard_clip()
    est = nccflow.load_estimator("synthetic-cpu", device="cpu", precision="float32")
    ruined = est.adapt(frames, steps=12, lr=1e-2, progress=False)  # far too high a learning rate
    assert not ruined.adapted["kept"]
    assert ruined.adapted["after"]["census"] >= ruined.adapted["before"]["census"] or \
        ruined.adapted["after"]["occluded"] > ruined.adapted["before"]["occluded"] + 0.1
    np.testing.assert_array_equal(ruined.predict(frames[0], frames[1]).flow, est.predict(frames[0], frames[1]).flow)
    forced = est.adapt(frames, steps=12, lr=1e-2, guard=False, progress=False)
    assert forced.adapted["kept"] and not np.array_equal(forced.predict(frames[0], frames[1]).flow,
                                                         est.predict(frames[0], frames[1]).flow)


def test_held_out_split():
    from nccflow.inference.adapt import held_out_split

    assert held_out_split(3) == ([0, 1, 2], [0, 1, 2])
    assert held_out_split(9) == ([0, 1, 2, 4, 5, 6, 8], [3, 7])


@pytest.mark.parametrize("options, message", [({"steps": -5}, "steps must be a positive integer"),
                                              ({"batch_size": 0}, "batch_size must be a positive integer"),
                                              ({"lr": float("nan")}, "lr must be a positive number")])
def test_adapt_refuses_bad_settings(options, message):
    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32")
    with pytest.raises(ValueError, match=message):
        est.adapt([np.zeros((64, 64, 3), np.uint8)] * 2, progress=False, **options)


def test_adapt_refuses_frames_of_two_sizes_and_nan_frames():
    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32")
    with pytest.raises(ValueError, match="frame 1 is"):
        est.adapt([np.zeros((64, 64, 3), np.uint8), np.zeros((64, 96, 3), np.uint8)], steps=1, progress=False)
    nan = np.full((64, 64, 3), np.nan, np.float32)
    with pytest.raises(ValueError, match="non-finite|must lie in"):
        est.adapt([nan, nan], steps=1, progress=False)


def test_scaled_size():
    assert scaled_size(436, 1024, 256) == (109, 256) and scaled_size(100, 50, 256) == (100, 50)


def test_adaptation_improves_a_pair_with_a_known_answer():
    """A real photograph under a known homography (about 6 px of motion, exact flow): the default adaptation of
    synthetic-cpu on the pair lowers its end-point error (1.24 -> 0.85 px when written) and the guard keeps it."""
    from large_motion import warp_pair
    from skimage import data
    from skimage.transform import resize

    photo = resize(data.astronaut(), (128, 192), anti_aliasing=True).astype(np.float32)
    sample = warp_pair(torch.from_numpy(photo).permute(2, 0, 1),
                       np.array([[1.02, 0.01, 5.0], [-0.01, 1.02, 3.0], [0, 0, 1.0]]))
    a, b = ((x.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for x in sample["images"])
    gt, valid = sample["flow"].permute(1, 2, 0).numpy(), sample["valid"].numpy()
    est = nccflow.load_estimator("synthetic-cpu", device="cpu", precision="float32")
    adapted = est.adapt([a, b], progress=False)

    def epe(e):
        return float(np.linalg.norm(e.predict(a, b).flow - gt, axis=2)[valid].mean())

    before, after = epe(est), epe(adapted)
    assert adapted.adapted["kept"]
    assert after < 0.8 * before, (before, after)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_an_estimator_follows_its_networks_weights_and_its_records_are_read_only(precision):
    """The inference copy (channels-last, in either precision) is made again when the float32 network's weights
    change (an optimiser step, a load_state_dict), so predictions never come from stale weights; checkpoint /
    recommended / adapted are given at construction and handed out as copies; with_model keeps the settings and
    the records."""
    torch.manual_seed(0)
    net = nccflow.build_model("pwc", channels=8, decoder_widths=[8, 8, 8, 8, 8], refine_widths=[8, 8, 8, 8, 8, 8],
                              num_levels=3).eval()
    est = nccflow.Estimator(net, device="cpu", precision=precision, checkpoint={"path": "x.pt", "step": 3},
                            recommended={"max_side": 64})
    x1, x2 = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    before = est.predict_batch(x1, x2).flow
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(0.5)  # in place, as an optimiser step writes
    after = est.predict_batch(x1, x2).flow
    reference = nccflow.Estimator(net, device="cpu", precision=precision).predict_batch(x1, x2).flow
    assert not torch.equal(before, after) and torch.equal(after, reference)
    net.load_state_dict({k: v * 2 for k, v in net.state_dict().items()})
    assert not torch.equal(est.predict_batch(x1, x2).flow, after)
    est.checkpoint["step"] = 99
    est.recommended.clear()
    assert est.checkpoint == {"path": "x.pt", "step": 3} and est.recommended == {"max_side": 64}
    assert est.adapted is None
    other = est.with_model(net, adapted={"kept": True})
    assert other.settings == est.settings and other.checkpoint == est.checkpoint and other.adapted == {"kept": True}
    with pytest.raises(AttributeError):
        est.checkpoint = {}


def test_dominant_translation_recovers_a_known_pan_of_a_real_frame(samples):
    """On a real Sintel frame shifted by a known (dx, dy) (cropped views of one frame, so no wrap-around), the
    phase correlation finds the shift to within a pixel of the 256 px scale; a static pair gives zero."""
    from nccflow.core.io import read_image
    from nccflow.inference.estimator import dominant_translation

    frame = torch.from_numpy(read_image(samples / "Sintel/training/clean/alley_1/frame_0002.png")).permute(2, 0, 1)
    frame = frame.float()[None] / 255
    for dx, dy in ((-90, 30), (120, -45), (0, 0)):
        x1 = frame[..., 60:60 + 320, 150:150 + 720]
        x2 = frame[..., 60 - dy:60 - dy + 320, 150 - dx:150 - dx + 720]  # content of x1 at p appears at p + d
        t = dominant_translation(x1, x2)[0]
        assert abs(float(t[0]) - dx) <= 720 / 256 and abs(float(t[1]) - dy) <= 720 / 256, (dx, dy, t)


def test_global_start_finds_a_pan_beyond_every_pass():
    """A pan of 150 px is beyond the reach of the short-sighted network at every size of the chain; started from
    the dominant translation, the chain finds it."""
    h, w, shift = 128, 1024, 150
    x1 = _texture(h, w, seed=3)
    x2 = torch.roll(x1, -shift, -1)
    chain = nccflow.Estimator(ShortSightedShift(), device="cpu", precision="float32", coarse_to_fine=(256,))
    started = nccflow.Estimator(ShortSightedShift(), device="cpu", precision="float32", coarse_to_fine=(256,),
                                starts=("global",))
    assert abs(float(chain.predict_batch(x1, x2).flow[0, 0, :, 128:-256].mean()) + shift) > 50
    # within the stand-in network's own resolution (whole pixels at 1/4 of its input: 4 px)
    assert abs(float(started.predict_batch(x1, x2).flow[0, 0, :, 128:-256].mean()) + shift) <= 4
    assert started.settings["starts"] == ["global"] and chain.settings["starts"] == ["zero"]


def test_the_two_starts_compete_per_pixel():
    """A background that pans 150 px (beyond the local stand-in's reach at every size) behind a textured block
    that stays put: the chain from the dominant translation gets the background and loses the block, the chain
    from zero the reverse; with both starts, chosen per pixel after the last pass, both are right. Breaking the
    choice (always the first or the last chain) fails one of the two regions. Both chains run through every
    pass before the choice."""
    h, w, shift = 256, 1024, 150
    background, block = _texture(h, w, seed=3), _texture(h, w, seed=11)
    x1, x2 = background.clone(), torch.roll(background, -shift, -1)
    x1[..., 64:320], x2[..., 64:320] = block[..., 64:320], block[..., 64:320]  # off-centre: the Hann window
    flows = {}
    for starts in (("zero",), ("global",), ("zero", "global")):
        est = nccflow.Estimator(ShortSightedLocal(), device="cpu", precision="float32", coarse_to_fine=(256,),
                                starts=starts)
        u = est.predict_batch(x1, x2).flow[0, 0, 24:-24]
        flows[starts] = (float(u[:, 520:640].add(shift).abs().mean()), float(u[:, 660:840].add(shift).abs().mean()),
                         float(u[:, 110:274].abs().mean()))  # |error| on the background (clear of the pixels the
    # block hides in the second frame, 320-470) and on the block
    assert max(flows[("zero", "global")]) <= 4, flows
    assert min(flows[("zero",)][:2]) > 50 and flows[("zero",)][2] <= 4, flows
    assert min(flows[("global",)][:2]) <= 4 and flows[("global",)][2] > 50, flows


def test_starts_are_checked():
    for bad in ((), ("global", "zero"), ("zero", "pan"), ("zero", "zero")):
        with pytest.raises(ValueError, match="starts must be a non-empty subset"):
            nccflow.Estimator(ShortSightedShift(), device="cpu", starts=bad)
    assert nccflow.Estimator(ShortSightedShift(), device="cpu", starts="global").starts == ("global",)


def test_small_inputs_run_each_start_once_and_old_checkpoints_keep_their_start(tmp_path):
    """Without coarse passes, each start's chain is the full-size pass itself (the two as one batch: one network
    call), and ``fuse`` reuses the zero start's pass as its single pass (no second call); a checkpoint that recommends the earlier key
    ``global_init`` runs from the translation; the settings' description takes ``starts`` as a string too."""
    from nccflow.inference.shipped import describe_settings
    from nccflow.models.checkpoint import save_checkpoint

    net = ConstantFlow(1.0, -0.5)
    est = nccflow.Estimator(net, device="cpu", precision="float32", coarse_to_fine=(192,), starts=("zero", "global"),
                            fuse=True)
    x = _texture(64, 96, seed=2)  # a static pair: the translation is zero, both chains give the network's flow
    flow = est.predict_batch(x, x).flow
    assert est.network.seen == [(64, 96)] and torch.allclose(flow, torch.tensor([4.0, -2.0]).view(1, 2, 1, 1))
    model = nccflow.build_model("pwc", channels=8, decoder_widths=[8] * 5, refine_widths=[8] * 6, num_levels=3)
    path = save_checkpoint(tmp_path / "old.pt", "pwc", {"channels": 8, "decoder_widths": [8] * 5,
                                                        "refine_widths": [8] * 6, "num_levels": 3},
                           model.state_dict(), estimator={"global_init": True, "coarse_to_fine": [64]})
    assert nccflow.load_estimator(path, device="cpu").settings["starts"] == ["global"]
    assert "dominant translation" in describe_settings({"coarse_to_fine": [192], "starts": "global"})


def test_a_checkpoint_recommending_a_bad_setting_is_named_and_can_be_overridden(tmp_path, capsys):
    """A checkpoint from before the side contract may recommend max_side 0 (then "no limit"): loading it is a
    CheckpointError that names the file and the recommended keys (one line on the command line), the caller's own
    option wins, and a caller's own mistake is not blamed on the file."""
    from nccflow.cli.main import main
    from nccflow.core.io import write_image
    from nccflow.models.checkpoint import CheckpointError, save_checkpoint

    options = {"channels": 8, "decoder_widths": [8] * 5, "refine_widths": [8] * 6, "num_levels": 3}
    model = nccflow.build_model("pwc", **options)
    path = save_checkpoint(tmp_path / "old.pt", "pwc", options, model.state_dict(), estimator={"max_side": 0})
    with pytest.raises(CheckpointError, match=r"old\.pt: its recommended inference setting is invalid: max_side "
                                              r"must be a positive integer.*\['max_side'\]"):
        nccflow.load_estimator(path, device="cpu")
    assert nccflow.load_estimator(path, device="cpu", max_side=None).settings["max_side"] is None
    with pytest.raises(TypeError, match="^fuse must be True or False, got 'no'$"):  # the caller's, not the file's
        nccflow.load_estimator(path, device="cpu", max_side=None, fuse="no")
    image = tmp_path / "a.png"
    write_image(image, np.zeros((32, 48, 3), np.uint8))
    argv = ["infer", str(image), str(image), "--out", str(tmp_path / "o"), "--checkpoint", str(path), "--no-progress"]
    assert main(argv) == 2
    assert "old.pt: its recommended inference setting is invalid" in capsys.readouterr().err
    broken = save_checkpoint(tmp_path / "list.pt", "pwc", options, model.state_dict(), estimator=["max_side", 64])
    with pytest.raises(CheckpointError, match="'estimator' entry .* must be a mapping, got list"):
        nccflow.load_estimator(broken, device="cpu")


def test_both_starts_run_every_pass_before_the_choice_judged_at_the_final_working_size():
    """The default's path: with a working size below the input (max_side), each start's chain runs the coarse pass
    and then the final pass (the two chains as one batch per pass), and only then are the two compared, at the
    final pass's working size."""
    est = nccflow.Estimator(ConstantFlow(1.0, -0.5), device="cpu", precision="float32", max_side=384,
                            coarse_to_fine=(192,), starts=("zero", "global"))
    x = _texture(436, 1024, seed=2)
    est.predict_batch(x, x)
    assert est.network.seen == [(96, 192), (192, 384)]  # 82x192 and 164x384 padded to the multiple of 32
    final = est.passes(436, 1024)[-1]
    assert final.working_size == (164, 384) and est._choice_size(final, 436) == (164, 384)


def test_the_global_pass_runs_first_on_the_global_chain_only():
    """``global_pass``: one more pass, at that longer side, at the head of the translation's chain; none on the zero
    start's chain, and none where it is not coarser than the first pass."""
    x = torch.rand(1, 3, 256, 512)
    for global_pass, starts, expect in ((64, ("zero", "global"), 1), (64, ("zero",), 0), (128, ("zero", "global"), 0),
                                        (None, ("zero", "global"), 0)):
        est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32", coarse_to_fine=(128,),
                                starts=starts, global_pass=global_pass)
        est.predict_batch(x, x)
        seen = [max(s) for s in est.network.seen]  # the estimator runs its copy of the network
        assert seen.count(64) == expect, (global_pass, starts, seen)
        assert seen.count(128) == 1 + expect  # one batch of both chains unless their routes differ
    assert est.route("global", 256, 512) == est.passes(256, 512)
    est = nccflow.Estimator(ConstantFlow(), device="cpu", precision="float32", coarse_to_fine=(128,),
                            starts=("zero", "global"), global_pass=64)
    assert [max(f.working_size) for f in est.route("global", 256, 512)] == [64, 128, 512]
    assert est.settings["global_pass"] == 64 and nccflow.Estimator(ConstantFlow(), device="cpu",
                                                                   **est.settings).global_pass == 64


def test_a_classical_candidate_wins_where_the_network_is_wrong():
    """``classical=("dis",)``: OpenCV DIS's flow competes per pixel with the network's chains. A network that
    reports no motion on a pair shifted by 6 px gives 0 px alone and DIS's 6 px with the candidate."""
    grid = torch.rand(1, 3, 24, 32, generator=torch.Generator().manual_seed(3))
    frame = F.interpolate(grid, size=(192, 256), mode="bicubic", align_corners=False).clamp(0, 1)
    x1, x2 = frame[..., 8:-8, 8:-8], torch.roll(frame, 6, -1)[..., 8:-8, 8:-8]  # x2(p) = x1(p - 6): flow +6 px
    inner = (slice(None), slice(16, -16), slice(16, -16))
    for classical, expect in (((), 0.0), (("dis",), 6.0)):
        est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", classical=classical)
        flow = est.predict_batch(x1, x2).flow[0][inner]
        assert flow[0].median().item() == pytest.approx(expect, abs=0.3), classical
        assert flow[1].abs().median().item() < 0.3
    assert est.settings["classical"] == ["dis"]


def _homography_field(m: np.ndarray, h: int, w: int) -> torch.Tensor:
    """(1, 2, h, w) flow of the 3x3 homography ``m``: m p - p."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    q = np.tensordot(m, np.stack([xs, ys, np.ones_like(xs)]), 1)
    with np.errstate(divide="ignore", invalid="ignore"):  # a tilted plane's line at infinity may cross the frame
        return torch.from_numpy(np.stack([q[0] / q[2] - xs, q[1] / q[2] - ys]).astype(np.float32))[None]


def test_homography_flow_finds_the_dominant_homography_or_keeps_the_flow():
    """``homography_flow``: a flow that is one projective homography on 70 % of the frame (0.1 px noise) and
    another motion on the rest gives that homography's flow everywhere, the other region included; where the
    homography explains less than half of the flow (three bands moving apart), the flow comes back unchanged; per
    pair of a batch; non-finite flows and empty batches too."""
    from nccflow.inference.classical import HOMOGRAPHY_MIN_INLIERS, homography_flow

    h, w = 120, 160
    m = np.array([[1.03, 0.02, 6.0], [-0.01, 0.98, -4.0], [1e-4, -5e-5, 1.0]])
    truth = _homography_field(m, h, w)
    flow = truth + 0.1 * torch.randn(1, 2, h, w, generator=torch.Generator().manual_seed(0))
    flow[:, :, :60, :90] = torch.tensor([-20.0, 9.0]).view(1, 2, 1, 1)  # 28 % of the frame moves otherwise
    found = homography_flow(flow)
    assert (found - truth).abs().max() < 0.1
    bands = torch.zeros(1, 2, h, w)
    for i, shift in enumerate((-15.0, 0.0, 15.0)):  # each band a third: no homography explains half
        bands[:, 0, :, i * w // 3:(i + 1) * w // 3] = shift
    assert HOMOGRAPHY_MIN_INLIERS == 0.5 and torch.equal(homography_flow(bands), bands)
    lower = homography_flow(bands, min_inliers=0.3)  # a third is enough: one band's translation everywhere
    assert not torch.equal(lower, bands) and lower.std() < 1e-3
    assert min(float((lower - bands)[:, :, :, i * w // 3 + 2:(i + 1) * w // 3 - 2].abs().max()) for i in range(3)) < 1e-3
    both = homography_flow(torch.cat([flow, bands]))
    assert torch.allclose(both[0:1], found) and torch.equal(both[1:], bands)
    broken = flow.clone()
    broken[0, 0, 1, 1] = float("nan")  # a point of the fit's grid (every 2 px from 1 at this size)
    assert torch.equal(homography_flow(broken).nan_to_num(-1.0), broken.nan_to_num(-1.0))
    assert homography_flow(torch.zeros(0, 2, 8, 8, dtype=torch.float16)).dtype == torch.float32
    assert homography_flow(torch.zeros(0, 2, 8, 8)).shape == (0, 2, 8, 8)
    for bad, message in ((torch.zeros(1, 3, 8, 12), "floating"), (torch.zeros(2, 8, 12), "floating"),
                         (torch.zeros(1, 2, 8, 12, dtype=torch.int64), "floating")):
        with pytest.raises(ValueError, match=f"homography_flow: flow must be a {message}"):
            homography_flow(bad)
    for options in ({"points": 3}, {"threshold": 0.0}, {"min_inliers": 1.5}):
        with pytest.raises(ValueError, match="need points >= 4"):
            homography_flow(flow, **options)
    # a homography that maps part of a wide frame through the line at infinity (z <= 0 beyond x = 100): those
    # pixels keep the flow, the others get the homography's, clipped to 4 frame sides
    tilt = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [-0.01, 0.0, 1.0]])
    wide = _homography_field(tilt, 40, 180).nan_to_num(0.0, 0.0, 0.0)
    wide[:, :, :, 100:] = 3.0  # beyond the homography's reach; the 56 % before x = 100 are its inliers
    found = homography_flow(wide, min_inliers=0.4)
    assert torch.isfinite(found).all() and found.abs().max() <= 4 * 180 and found.abs().max() > 700
    assert torch.equal(found[:, :, :, 100:], wide[:, :, :, 100:])
    assert (found - wide)[:, :, :, :60].abs().max() < 1e-2  # nearer the line at infinity errors grow as 1 / z
    assert homography_flow(torch.zeros(1, 2, 3, 3)).abs().max() < 1e-6  # 9 points: still a fit


def test_the_homography_candidate_follows_a_plane_and_stays_out_where_none_dominates(samples):
    """``classical=("dis", "homography")`` with a network that reports no motion: on a real Chairs frame warped by a
    known homography (motion 25-45 px), the choice follows the homography (85 % of the pixels within 0.1 px of the
    truth, against 55 % for the DIS-only choice); on a synthetic street (a camera driving forward, no dominant plane) the candidate is DIS's flow itself,
    and the answer is the DIS-only one to the bit."""
    from large_motion import driving_pair, warp_pair
    from paths import SAMPLE_GROUPS

    from nccflow.data import from_spec
    from nccflow.inference.classical import classical_flows

    frame = from_spec(SAMPLE_GROUPS["chairs 00001-00003"].format(samples))[1]["images"][0]
    m = np.array([[1.02, 0.01, 30.0], [-0.01, 1.02, -20.0], [2e-5, 0.0, 1.0]])
    pair = warp_pair(frame, m)
    x1, x2, valid = pair["images"][0:1], pair["images"][1:2], pair["valid"]

    def estimate(classical, a, b):
        est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", classical=classical)
        return est.predict_batch(a, b).flow

    def errors(flow):
        return (flow[0] - pair["flow"]).norm(dim=0)[valid]

    plane, dis_only = errors(estimate(("dis", "homography"), x1, x2)), errors(estimate(("dis",), x1, x2))
    within = float(plane.lt(0.1).float().mean()), float(dis_only.lt(0.1).float().mean())  # 0.85, 0.55 measured
    assert within[0] > 0.8 and within[1] < 0.65 and plane.mean() < 0.85 * dis_only.mean(), (within, plane.mean(),
                                                                                           dis_only.mean())
    rng = np.random.default_rng(0)
    textures = tuple(cv2_blur(rng.random((256, 256, 3)).astype(np.float32)) for _ in range(4))
    street = driving_pair(7, textures, size=(160, 480))["images"]  # DIS's flow: 33 % inliers of one homography
    a, b = street[0:1], street[1:2]
    dis, plane = classical_flows(["dis", "homography"], a, b)
    assert torch.equal(dis, plane)
    assert torch.equal(estimate(("dis", "homography"), a, b), estimate(("dis",), a, b))


def test_the_driving_split_has_the_flow_of_its_frames():
    """``synthetic-driving``'s flow is exact: frame 2 sampled at p + flow(p) gives frame 1 back on the valid pixels
    (bar the few that frame 2 occludes); zero flow, the flow's inverse and the flow 5 % too long do not."""
    from large_motion import driving_pair

    from nccflow.core.warping import backward_warp

    rng = np.random.default_rng(0)
    textures = tuple(cv2_blur(rng.random((256, 256, 3)).astype(np.float32)) for _ in range(4))
    sample = driving_pair(5, textures, size=(160, 480))
    x1, x2 = sample["images"][0:1], sample["images"][1:2]
    valid = sample["valid"]
    assert valid.float().mean() > 0.5 and sample["flow"].norm(dim=0)[valid].max() > 20

    def error(flow):
        return (backward_warp(x2, flow[None]) - x1).abs().mean(1)[0][valid].median().item()

    right, zero, inverse = error(sample["flow"]), error(torch.zeros_like(sample["flow"])), error(-sample["flow"])
    scaled = error(1.05 * sample["flow"])  # 5 % too long
    assert right < 0.005 and min(zero, inverse) > 4 * right and scaled > 2 * right, (right, zero, inverse, scaled)


def test_the_driving_split_as_the_experiments_build_it():
    """The first street of ``SyntheticDriving`` at its real size with its real textures (frames of the held-out
    clips): KITTI's 375x1242, motion beyond 100 px, and the same exactness as above."""
    from large_motion import SyntheticDriving
    from paths import FOOTAGE

    from nccflow.core.warping import backward_warp

    if not FOOTAGE.is_dir():
        pytest.skip(f"footage not found at {FOOTAGE}")
    sample = SyntheticDriving(1)[0]
    assert sample["images"].shape == (2, 3, 375, 1242) and sample["meta"]["dataset"] == "synthetic-driving"
    valid, flow = sample["valid"], sample["flow"]
    assert valid.float().mean() > 0.5 and flow.norm(dim=0)[valid].max() > 100
    x1, x2 = sample["images"][0:1], sample["images"][1:2]

    def error(f):
        return (backward_warp(x2, f[None]) - x1).abs().mean(1)[0][valid].median().item()

    assert error(flow) < 0.5 * min(error(torch.zeros_like(flow)), error(1.05 * flow))


def cv2_blur(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(image, (0, 0), 1.5)


def test_the_dis_candidate_is_left_out_where_dis_cannot_run_and_checks_its_inputs():
    """DIS refuses frames below 8 px a side (or 12 px both): the estimator leaves the candidate out there instead of
    failing; ``dis_flow`` itself names what is wrong and runs on torch's thread count."""
    import cv2

    from nccflow.inference.classical import classical_applies, dis_flow
    from nccflow.inference.refinement import opencv_threads

    est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", classical=("dis",))
    for h, w in ((8, 8), (5, 300), (11, 11), (1, 40)):
        assert not classical_applies("dis", h, w)
        flow = est.predict_batch(torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)).flow
        assert flow.shape == (1, 2, h, w) and torch.isfinite(flow).all()
    assert classical_applies("dis", 8, 12) and dis_flow(torch.rand(2, 3, 8, 12), torch.rand(2, 3, 8, 12)).shape == (
        2, 2, 8, 12)
    assert dis_flow(torch.rand(0, 3, 32, 32), torch.rand(0, 3, 32, 32)).shape == (0, 2, 32, 32)
    for a, b, message in ((torch.rand(3, 32, 32), torch.rand(3, 32, 32), r"\(B, 3, H, W\)"),
                          (torch.rand(3, 3, 32, 32), torch.rand(2, 3, 32, 32), "same size"),
                          (torch.rand(1, 3, 32, 32) * 255, torch.rand(1, 3, 32, 32), r"in \[0, 1\]"),
                          (torch.rand(1, 3, 9, 9), torch.rand(1, 3, 9, 9), "DIS needs frames")):
        with pytest.raises(ValueError, match=message):
            dis_flow(a, b)
    threads, torch_threads = cv2.getNumThreads(), torch.get_num_threads()
    try:  # a process limited to one torch thread (a corpus worker) runs OpenCV on one, then gets its count back
        torch.set_num_threads(1)
        cv2.setNumThreads(2)
        with opencv_threads():
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2
    finally:
        torch.set_num_threads(torch_threads)
        cv2.setNumThreads(threads)
