import numpy as np
import pytest
import torch
from skimage import data
from skimage.transform import resize

import nccflow
from nccflow.core.warping import backward_warp, in_frame_mask, resize_flow
from nccflow.losses import (
    LossConfig,
    UnsupervisedObjective,
    brox_visibility,
    census_loss,
    range_map,
    smoothness_loss,
    wang_visibility,
)
from nccflow.models import FlowNetwork, build_model, cost_volume, cost_volume_naive, register_model
from nccflow.models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

TINY = dict(channels=8, decoder_widths=(16, 16, 8, 8, 8), refine_widths=(16, 16, 8, 8, 8, 8))


def _texture(h, w, seed=0):
    img = resize(data.astronaut(), (h + 40, w + 40), anti_aliasing=True).astype(np.float32)
    return img


def _translated_pair(h, w, dx, dy):
    img = _texture(h, w)
    a = img[20:20 + h, 20:20 + w]
    b = img[20 - dy:20 - dy + h, 20 - dx:20 - dx + w]  # b(p + d) = a(p): the flow from a to b is +d
    t = [torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1)[None] for x in (a, b)]
    return t[0], t[1]


def test_backward_warp_by_known_flow():
    img = torch.arange(20.0).view(1, 1, 4, 5)
    flow = torch.zeros(1, 2, 4, 5)
    flow[:, 0] = 1.0  # sample one pixel to the right
    out = backward_warp(img, flow)
    assert torch.allclose(out[..., :4], img[..., 1:])
    assert (out[..., 4] == 0).all()  # outside the frame
    assert in_frame_mask(flow)[0, 0, :, 4].sum() == 0 and in_frame_mask(flow)[0, 0, :, :4].all()
    half = torch.full((1, 2, 4, 5), 0.5)
    assert backward_warp(img, half)[0, 0, 0, 0] == pytest.approx((0 + 1 + 5 + 6) / 4)


def test_resize_flow_scales_values():
    flow = torch.ones(1, 2, 8, 8)
    out = resize_flow(flow, (16, 32))
    assert out.shape == (1, 2, 16, 32)
    assert torch.allclose(out[:, 0], torch.full((1, 16, 32), 4.0)) and torch.allclose(out[:, 1], torch.full((1, 16, 32), 2.0))


def test_range_map_occluding_square():
    # Backward flow of frame 2: a 4x4 square now at x 8..11 came from x 4..7 (it moved right by 4); the rest is
    # static. Nothing of frame 2 maps onto frame 1's x 8..11 of those rows: that background is hidden behind
    # the square in frame 2, so it is occluded.
    h, w = 16, 16
    bw = torch.zeros(1, 2, h, w)
    bw[0, 0, 6:10, 8:12] = -4.0
    count = range_map(bw)
    assert count.shape == (1, 1, h, w)
    assert count.sum().item() == pytest.approx(h * w)
    vis = wang_visibility(bw)
    assert (vis[0, 0, 6:10, 8:12] == 0).all()  # background hidden by the square: occluded
    assert (vis[0, 0, 6:10, 4:8] == 1).all() and vis[0, 0, :6].eq(1).all()
    assert count[0, 0, 6:10, 4:8].eq(2).all()  # the square's source and the background both land there


def test_brox_consistent_and_inconsistent():
    fw = torch.zeros(1, 2, 8, 8)
    fw[:, 0] = 2.0
    bw = -fw
    assert brox_visibility(fw, bw)[0, 0, :, :6].eq(1).all()
    assert brox_visibility(fw, torch.zeros_like(fw)).eq(0).all()  # |f + 0|^2 = 4 > 0.01 * 4 + 0.5


def test_census_identical_images_is_minimal():
    a, b = _translated_pair(32, 32, 2, 1)
    mask = torch.ones(1, 1, 32, 32)
    same = census_loss(a, a, mask).item()
    assert same == pytest.approx(0.01**0.4, rel=1e-4)  # rho(0)
    assert census_loss(a, b, mask).item() > same + 0.5


def test_smoothness_of_constant_flow_is_zero():
    img = torch.rand(1, 3, 16, 16)
    flow = torch.full((1, 2, 16, 16), 3.0)
    assert smoothness_loss(flow, img).item() == 0.0
    ramp = torch.arange(16.0).view(1, 1, 1, 16).expand(1, 2, 16, 16)
    assert smoothness_loss(ramp, img, order=1).item() > 0
    assert smoothness_loss(ramp, img, order=2).item() == 0.0


def test_cost_volume_matches_naive():
    f1, f2 = torch.randn(2, 8, 6, 7), torch.randn(2, 8, 6, 7)
    assert torch.allclose(cost_volume(f1, f2), cost_volume_naive(f1, f2), atol=1e-6)
    shifted = torch.zeros_like(f2)
    shifted[..., :, 1:] = f1[..., :, :-1]  # f2(p + (1, 0)) = f1(p)
    cv = cost_volume(f1, shifted)
    channel = (4 + 0) * 9 + (4 + 1)  # dy = 0, dx = +1
    assert torch.allclose(cv[:, channel, :, :-1], (f1 * f1).mean(1)[..., :-1], atol=1e-6)


@pytest.mark.parametrize("size", [(64, 64), (64, 96), (96, 128)])
def test_model_shapes(size):
    model = build_model("pwc", **TINY).eval()
    h, w = size
    flows = model(torch.rand(2, 3, h, w), torch.rand(2, 3, h, w))
    assert [f.shape for f in flows] == [(2, 2, h // s, w // s) for s in (4, 8, 16, 32)]
    assert torch.count_nonzero(flows[0]) > 0  # UFlow's Glorot initialisation: an untrained net predicts flow
    zeroed = build_model("pwc", zero_heads=True, **TINY).eval()
    assert torch.count_nonzero(zeroed(torch.rand(2, 3, h, w), torch.rand(2, 3, h, w))[0]) == 0
    with pytest.raises(ValueError, match="divisible by 32"):
        model(torch.rand(1, 3, 50, 64), torch.rand(1, 3, 50, 64))


def _by_hand(model, a, b, working, network):
    """The estimator's flow computed here without nccflow's fitting code: images (uint8 HxWx3) resized to
    ``working`` (bilinear, half-pixel), padded bottom/right by repeating edge pixels to ``network``, the 1/4
    flow upsampled to ``network`` and scaled, cropped to ``working``, resized to the input size and scaled."""
    import torch.nn.functional as F

    h, w = a.shape[:2]
    x1, x2 = (torch.from_numpy(x).permute(2, 0, 1)[None].float() / 255 for x in (a, b))

    def resize(t, size, flow=False):
        out = F.interpolate(t, size=size, mode="bilinear", align_corners=False)
        if flow:
            out = torch.cat([out[:, :1] * size[1] / t.shape[-1], out[:, 1:] * size[0] / t.shape[-2]], 1)
        return out

    if working != (h, w):
        x1, x2 = resize(x1, working), resize(x2, working)
    pad = (0, network[1] - working[1], 0, network[0] - working[0])
    x1, x2 = F.pad(x1, pad, mode="replicate"), F.pad(x2, pad, mode="replicate")
    with torch.no_grad():
        quarter = model.eval()(x1, x2)[0]
    flow = resize(quarter, network, flow=True)[..., :working[0], :working[1]]
    if working != (h, w):
        flow = resize(flow, (h, w), flow=True)
    return flow[0].permute(1, 2, 0).numpy()


@pytest.mark.parametrize("size, mode, max_side, working, network", [
    ((37, 53), "pad", None, (37, 53), (64, 64)),       # padded to the next multiples of 32
    ((64, 64), "pad", None, (64, 64), (64, 64)),       # nothing to fit
    ((100, 71), "resize", None, (96, 64), (96, 64)),   # resized to the nearest multiples
    ((100, 71), "pad", 64, (64, 45), (64, 64)),        # max_side: downsized (64 x 45.44 -> 45), then padded
])
def test_estimator_gives_the_network_flow_brought_back_to_the_input(size, mode, max_side, working, network):
    """Values, not only shapes: a random (Glorot) network's flow through the estimator equals the flow computed
    by hand from the same network (identical and different pairs, grey input too)."""
    torch.manual_seed(0)
    model = build_model("pwc", **TINY)
    est = nccflow.Estimator(model, device="cpu", precision="float32", mode=mode, max_side=max_side)
    rng = np.random.default_rng(0)
    a = (rng.random((*size, 3)) * 255).astype(np.uint8)
    b = np.roll(a, 2, axis=1)
    for x, y in ((a, a), (a, b)):
        flow = est.predict(x, y).flow
        assert flow.shape == (*size, 2) and flow.dtype == np.float32
        expected = _by_hand(model, x, y, working, network)
        assert np.abs(expected).max() > 0.5  # a random network: flows of several pixels, not zeros
        np.testing.assert_allclose(flow, expected, atol=1e-4, rtol=1e-4)
    grey = a[..., 0]
    out = est.predict(grey, grey, occlusion=True)
    flow, visible = out.flow, out.visible
    np.testing.assert_allclose(flow, _by_hand(model, np.repeat(grey[..., None], 3, 2), np.repeat(grey[..., None], 3, 2),
                                              working, network), atol=1e-4, rtol=1e-4)
    assert visible.shape == size and visible.dtype == bool
    with pytest.raises(ValueError, match="same size"):
        est.predict(a, a[:-1])


def test_registry_is_pluggable(monkeypatch):
    """A second architecture is one decorator away: registered, built by name with its options, and trained
    by the objective like the PWC-Net."""
    import nccflow.models.registry as registry

    monkeypatch.setattr(registry, "MODELS", dict(registry.MODELS))  # registrations stay in this test

    @register_model("tiny-test-net")
    class Tiny(FlowNetwork):
        def __init__(self, scale: float = 1.0) -> None:
            super().__init__(multiple=32)
            self.scale = torch.nn.Parameter(torch.tensor(scale))

        def forward(self, a, b):
            return [self.scale * torch.ones(a.shape[0], 2, a.shape[2] // 4, a.shape[3] // 4)]

    model = build_model("tiny-test-net", scale=2.0)
    assert isinstance(model, Tiny) and model.scale.item() == 2.0
    a, b = _translated_pair(64, 64, 1, 0)
    total, terms = UnsupervisedObjective(LossConfig(selfsup=0))(model, a, b)
    total.backward()
    assert torch.isfinite(total) and model.scale.grad is not None
    with pytest.raises(ValueError, match="unknown model"):
        build_model("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_model("pwc")(object)
    # the contract is enforced where networks are built: a plain module, or one without a valid multiple
    register_model("no-contract")(lambda: torch.nn.Conv2d(3, 2, 1))
    with pytest.raises(TypeError, match="not a nccflow.models.FlowNetwork"):
        build_model("no-contract")
    with pytest.raises(TypeError, match="multiple must be a positive int"):
        FlowNetwork(multiple=0)


def _objective_terms(cfg, steps=0):
    torch.manual_seed(0)
    model = build_model("pwc", zero_heads=True, **TINY)  # zero flow at the start: everything in frame
    a, b = _translated_pair(128, 128, 2, 1)
    return UnsupervisedObjective(cfg)(model, a, b, steps)


def test_zero_weight_skips_term(monkeypatch):
    import nccflow.losses.objective as obj

    called = []
    monkeypatch.setattr(obj, "non_blocking_loss", lambda *a, **k: called.append(1) or torch.zeros(()))
    total, terms = _objective_terms(LossConfig(non_blocking=0.0, selfsup=0.0))
    assert "non_blocking" not in terms and not called
    total, terms = _objective_terms(LossConfig(non_blocking=0.01, selfsup=0.0))
    assert "non_blocking" in terms and called


def _hand_objective(model, a, b, cfg, step):
    """Eq. (3) assembled here from the loss building blocks (each tested on its own), without the objective:
    the flows of both directions, UFlow's 1/4 -> 1/2 -> 1 upsampling, the visibility x in-frame masks, every
    term averaged over the two directions, and self-supervision from the teacher / student passes."""
    import torch.nn.functional as F

    from nccflow.losses import non_blocking_loss, non_intersection_loss
    from nccflow.losses.occlusion import visibility
    from nccflow.losses.selfsup import crop_and_resize, selfsup_loss

    def double(f):
        up = F.interpolate(f, scale_factor=2, mode="bilinear", align_corners=False)
        return 2 * up

    def both(x1, x2, train):
        model.train(train)
        flows = model(torch.cat([x1, x2]), torch.cat([x2, x1]))
        return flows[0][:1], flows[0][1:]

    fw, bw = both(a, b, True)
    full = {"fw": double(double(fw)), "bw": double(double(bw))}
    method = cfg.occlusion if step >= cfg.occlusion_after_steps else "none"
    masks = {k: visibility(full[k], full[o], method) * in_frame_mask(full[k]) for k, o in (("fw", "bw"), ("bw", "fw"))}
    low = {"fw": fw, "bw": bw}
    img = {"fw": (a, b), "bw": (b, a)}
    terms = {}
    for name, fn in (
        ("census", lambda k: census_loss(img[k][0], backward_warp(img[k][1], full[k]), masks[k])),
        ("smooth", lambda k: smoothness_loss(low[k], img[k][0], cfg.smooth_order, cfg.edge_constant)),
        ("non_intersection", lambda k: non_intersection_loss(full[k], img[k][0], masks[k], penalty=cfg.penalty)),
        ("non_blocking", lambda k: non_blocking_loss(full[k], masks[k], penalty=cfg.penalty)),
    ):
        terms[name] = 0.5 * (fn("fw") + fn("bw"))
    total = sum(getattr(cfg, k) * v for k, v in terms.items())
    weight = cfg.selfsup_weight(step)
    if weight > 0:
        with torch.no_grad():
            t_fw, t_bw = both(a, b, False)
        c = cfg.selfsup_crop
        s_fw, s_bw = both(crop_and_resize(a, c), crop_and_resize(b, c), True)
        frac = (c / a.shape[-2], c / a.shape[-1])
        terms["selfsup"] = 0.5 * (selfsup_loss(t_fw, t_bw, s_fw, s_bw, frac, cfg.sigma_teacher, cfg.sigma_student)
                                  + selfsup_loss(t_bw, t_fw, s_bw, s_fw, frac, cfg.sigma_teacher, cfg.sigma_student))
        total = total + weight * terms["selfsup"]
    return total, terms, masks


def test_objective_equals_eq3_assembled_by_hand():
    """The total and every term against :func:`_hand_objective`, for the paper's weights with the authors'
    ('released') normalisation, before and after self-supervision starts (step 14: half-way up the ramp, 0.3)."""
    cfg = LossConfig(smooth=4.0, non_intersection=0.01, non_blocking=0.01, penalty="released", selfsup=0.6,
                     selfsup_start_step=10, selfsup_ramp_steps=10, selfsup_crop=16, occlusion="wang")
    assert cfg.selfsup_weight(9) == 0.0 and cfg.selfsup_weight(14) == pytest.approx(0.3)
    assert cfg.selfsup_weight(100) == 0.6
    torch.manual_seed(0)
    model = build_model("pwc", level_dropout=0.0, **TINY)  # deterministic; Glorot: flows that fold and cross
    a, b = _translated_pair(128, 128, 2, 1)
    for step in (0, 14):
        total, terms = UnsupervisedObjective(cfg)(model, a, b, step)
        expected, parts, masks = _hand_objective(model, a, b, cfg, step)
        assert ("selfsup" in terms) == (step == 14) and terms["selfsup_weight"].item() == pytest.approx(
            cfg.selfsup_weight(step))
        for key, value in parts.items():
            assert value.item() > 0, key  # every term active, so a dropped or mis-weighted one shows
            assert terms[key].item() == pytest.approx(value.item(), rel=1e-5, abs=1e-9), key
        assert total.item() == pytest.approx(expected.item(), rel=1e-5)
        assert terms["visible_fraction"].item() == pytest.approx(masks["fw"].mean().item(), rel=1e-6)


def test_occlusion_masking_is_off_before_its_start_and_on_after():
    """Before ``occlusion_after_steps`` only the in-frame mask counts; from that step the brox mask multiplies
    it: a random network's forward and backward flows disagree, so fewer pixels stay visible."""
    cfg = LossConfig(occlusion="brox", occlusion_after_steps=5, selfsup=0)
    torch.manual_seed(1)
    model = build_model("pwc", level_dropout=0.0, **TINY)
    a, b = _translated_pair(128, 128, 2, 1)
    fractions = {}
    for step in (4, 5):
        total, terms = UnsupervisedObjective(cfg)(model, a, b, step)
        expected, parts, masks = _hand_objective(model, a, b, cfg, step)
        fractions[step] = terms["visible_fraction"].item()
        assert fractions[step] == pytest.approx(masks["fw"].mean().item(), rel=1e-6)
        assert terms["census"].item() == pytest.approx(parts["census"].item(), rel=1e-5)
    with torch.no_grad():
        fw = model.eval()(a, b)[0]
    in_frame = in_frame_mask(resize_flow(fw, (128, 128))).mean().item()
    assert fractions[4] == pytest.approx(in_frame, abs=0.02)  # in-frame only (the x4 resize vs two doublings)
    assert fractions[5] < fractions[4] - 0.05


def test_bad_config():
    with pytest.raises(ValueError, match="occlusion"):
        LossConfig(occlusion="magic")
    with pytest.raises(ValueError, match=">= 0"):
        LossConfig(census=-1)


@pytest.mark.parametrize("amp", [False, True])
def test_overfit_one_translated_pair(amp):
    """A real optimisation: 60 Adam steps of census + smoothness on one pair translated by (3, 2) px, in float32
    and under bfloat16 autocast (the CPU mixed precision of ``train.amp``)."""
    torch.manual_seed(0)
    h = w = 64
    a, b = _translated_pair(h, w, 3, 2)
    model = build_model("pwc", level_dropout=0.0, zero_heads=True, **TINY)
    objective = UnsupervisedObjective(LossConfig(selfsup=0, non_intersection=0, non_blocking=0, occlusion="none",
                                                 smooth=0.5))
    opt = torch.optim.Adam(model.parameters(), 1e-4)

    def epe():
        with torch.no_grad():
            model.eval()
            f = resize_flow(model(a, b)[0], (h, w))
            model.train()
        err = ((f[0, 0] - 3) ** 2 + (f[0, 1] - 2) ** 2).sqrt()
        return err[8:-8, 8:-8].mean().item()

    before = epe()
    for step in range(60):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            loss, _ = objective(model, a, b, step)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = epe()
    assert before == pytest.approx(13**0.5, rel=1e-3)  # zero flow at start
    assert after < 0.5


def test_checkpoint_round_trip_and_errors(tmp_path):
    model = build_model("pwc", **TINY)
    path = save_checkpoint(tmp_path / "m.pt", "pwc", TINY, model.state_dict(), step=3)
    est = nccflow.load_estimator(path, device="cpu")
    x = np.zeros((32, 32, 3), np.uint8)
    assert est.predict(x, x).flow.shape == (32, 32, 2)
    assert load_checkpoint(path)["step"] == 3
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an nccflow checkpoint"):
        nccflow.load_estimator(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="junk.pt"):
        nccflow.load_estimator(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="no such"):
        nccflow.load_estimator(tmp_path / "missing.pt")
    data = load_checkpoint(path)
    data["format_version"] = 99
    torch.save(data, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "future.pt")


def test_fused_census_equals_composed_definition():
    from nccflow.losses.photometric import census_transform, robust_l1, soft_hamming, zero_border

    g = torch.Generator().manual_seed(0)
    a = torch.rand(2, 3, 12, 14, generator=g, dtype=torch.float64)
    b = torch.rand(2, 3, 12, 14, generator=g, dtype=torch.float64, requires_grad=True)
    mask = (torch.rand(2, 1, 12, 14, generator=g, dtype=torch.float64) > 0.3).double()
    m = zero_border(mask, 3)
    per_image = (robust_l1(soft_hamming(census_transform(a), census_transform(b))) * m).sum((1, 2, 3))
    composed = (per_image / (m.sum((1, 2, 3)) + 1e-6)).mean()
    fused = census_loss(a, b, mask)
    assert fused.item() == pytest.approx(composed.item(), rel=1e-10)
    (ga,) = torch.autograd.grad(composed, b)
    (gb,) = torch.autograd.grad(fused, b)
    assert torch.allclose(ga, gb, rtol=1e-8, atol=1e-12)
    assert torch.autograd.gradcheck(lambda x: census_loss(a, x, mask), (b,))


@pytest.mark.parametrize("patch", [3, 5, 7])
def test_census_distance_from_half_the_offsets_is_bit_for_bit_every_offset(patch, monkeypatch):
    """The opposite offsets' terms read from half of them give exactly the per-offset sum, at a real choice size
    (168x384, four candidates against one first image), at the frame's edge (zero padding) and when split into
    chunks or bands of rows; an even patch (whose offsets are not symmetric) and mismatched sizes are refused."""
    import nccflow.losses.photometric as photometric
    from nccflow.losses.photometric import census_distance, census_distance_naive

    g = torch.Generator().manual_seed(patch)
    grey1 = torch.rand(1, 1, 168, 384, generator=g) * 255
    grey2 = torch.rand(4, 1, 1, 168, 384, generator=g) * 255
    grey2[0, 0, 0, :40, :40] = 0.0  # a dark corner: the padding's zeros equal the image there
    plain = census_distance_naive(grey1.expand(4, 1, 1, 168, 384).reshape(4, 1, 168, 384),
                                 grey2.view(4, 1, 168, 384), patch)
    assert torch.equal(census_distance(grey1, grey2, patch), plain.view(4, 1, 1, 168, 384))
    small1, small2 = torch.rand(3, 1, 5, 9, generator=g) * 255, torch.rand(3, 1, 5, 9, generator=g) * 255
    assert torch.equal(census_distance(small1, small2, patch), census_distance_naive(small1, small2, patch))
    monkeypatch.setattr(photometric, "_CENSUS_CHUNK", 1)  # one item at a time
    assert torch.equal(census_distance(small1, small2, patch), census_distance_naive(small1, small2, patch))
    assert torch.equal(census_distance(grey1, grey2, patch), plain.view(4, 1, 1, 168, 384))
    r = patch // 2  # one candidate at a time, in bands of 10 rows (each read with r rows of its neighbours)
    monkeypatch.setattr(photometric, "_CENSUS_CHUNK", (patch * patch // 2) * (384 + 2 * r) * (10 + r))
    assert torch.equal(census_distance(grey1, grey2, patch), plain.view(4, 1, 1, 168, 384))
    for bad in (4, 0, 7.0, True):
        with pytest.raises(ValueError, match="odd positive int"):
            census_distance(small1, small2, bad)
    with pytest.raises(ValueError, match="one H and W"):
        census_distance(small1[..., :4, :], small2, patch)


def test_local_census_error_of_k_flows_is_each_flows_error():
    from nccflow.inference.choice import local_census_error

    g = torch.Generator().manual_seed(1)
    x1, x2 = torch.rand(2, 3, 40, 56, generator=g), torch.rand(2, 3, 40, 56, generator=g)
    flows = torch.randn(3, 2, 2, 40, 56, generator=g) * 4
    together = local_census_error(x1, x2, flows, window=7, colour_weight=0.03)
    assert together.shape == (3, 2, 1, 40, 56)
    for k in range(3):
        assert torch.equal(together[k], local_census_error(x1, x2, flows[k], window=7, colour_weight=0.03))
    for bad in (flows[:, :1], flows[..., :40], flows[0, :, :1]):  # another batch, width, or channel count
        with pytest.raises(ValueError, match="local_census_error needs"):
            local_census_error(x1, x2, bad)


def test_shipped_model_loads_and_beats_zero_flow():
    from nccflow.data import SyntheticFlow
    from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator

    est = nccflow.load_estimator("synthetic-cpu", device="cpu")
    assert est.max_side == 256 and est.recommended["train_size"] == [96, 128]
    test = SyntheticFlow(8, seed=2000, size=(96, 128))
    ours = evaluate(est, test, progress=False)["image"]["epe"]
    zero = evaluate(zero_flow_estimator(), test, progress=False)["image"]["epe"]
    assert ours < 0.75 * zero
    a = np.zeros((300, 400, 3), np.uint8)
    assert est.predict(a, a).flow.shape == (300, 400, 2)  # downsized to max_side inside, flow at the input size


def test_a_new_term_is_one_function_and_one_line(monkeypatch):
    """A term added to the registry enters the total with its weight, averaged over the two directions, with the
    shared context (flows, masks, images of its direction); weight 0 does not compute it; names are unique."""
    import nccflow.losses.objective as obj

    monkeypatch.setattr(obj, "TERMS", dict(obj.TERMS))  # the registration stays in this test
    seen = []

    def magnitude(ctx):
        seen.append((ctx.direction, ctx.flow.shape, ctx.mask.shape, ctx.source is ctx.image1))
        return (ctx.source - backward_warp(ctx.target, ctx.flow)).abs().mul(ctx.mask).mean()

    cfg = LossConfig(selfsup=0.0)
    base_total, base = _objective_terms(cfg)
    obj.register_term(obj.Term("magnitude", magnitude, 0.5))
    total, terms = _objective_terms(cfg)
    assert [s[0] for s in seen] == ["fw", "bw"] and seen[0][3] and not seen[1][3]
    assert seen[0][1] == (1, 2, 128, 128) and seen[0][2] == (1, 1, 128, 128)
    assert float(terms["magnitude"]) > 0
    assert float(total) == pytest.approx(float(base_total) + 0.5 * float(terms["magnitude"]), rel=1e-5)
    assert {k: float(v) for k, v in terms.items() if k in base and k != "total"} == pytest.approx(
        {k: float(v) for k, v in base.items() if k != "total"})
    seen.clear()
    objective = obj.UnsupervisedObjective(cfg, terms=[obj.Term("magnitude", magnitude, lambda c, step: 0.0)])
    model = build_model("pwc", zero_heads=True, **TINY)
    a, b = _translated_pair(128, 128, 2, 1)
    total, terms = objective(model, a, b, 0)
    assert not seen and "magnitude" not in terms and float(total) == 0.0
    with pytest.raises(ValueError, match="already registered"):
        obj.register_term(obj.Term("census", magnitude, 1.0))
    with pytest.raises(ValueError, match="distinct"):
        obj.UnsupervisedObjective(cfg, terms=[obj.TERMS["census"], obj.TERMS["census"]])


def test_both_directions_share_one_pyramid_per_image():
    """PWCFlow's both_ways: the forward and backward flows equal the stacked two-direction call, and each image's
    pyramid runs once (one pyramid call on the 2B images, where the stacked call makes two)."""
    torch.manual_seed(0)
    model = build_model("pwc", **TINY).eval()
    a, b = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    calls = []
    hook = model.pyramid.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    shared = model(a, b, both_ways=True)
    assert calls == [4]
    calls.clear()
    stacked = model(torch.cat([a, b]), torch.cat([b, a]), groups=2)
    assert calls == [4, 4]
    hook.remove()
    for s, t in zip(shared, stacked):
        torch.testing.assert_close(s, t, rtol=1e-5, atol=1e-5)
    from nccflow.losses.objective import flows_both_ways

    fw, bw = flows_both_ways(model, a, b)
    torch.testing.assert_close(fw[0], stacked[0][:2], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(bw[0], stacked[0][2:], rtol=1e-5, atol=1e-5)
