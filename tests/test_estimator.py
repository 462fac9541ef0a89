"""The estimator (nccflow.inference.estimator): its passes at known sizes and values, the options it refuses,
the images it takes, coarse-to-fine, the starts' chains and the global pass, its records, and how it loads a
checkpoint's recommendation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow

from .networks import ConstantFlow, ShortSightedLocal, ShortSightedShift, _texture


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
