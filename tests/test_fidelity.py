"""Known answers for the parts that follow UFlow's protocol (issue 15), mixed precision (issue 11.4) and
KITTI's two ground truths (issue 11.2)."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow.models.pwc as pwc
from nccflow.cli.main import main
from nccflow.core.warping import backward_warp, resize_flow
from nccflow.data import from_spec
from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator
from nccflow.inference.estimator import load_estimator
from nccflow.losses import LossConfig, UnsupervisedObjective
from nccflow.losses.smoothness import edge_weights, smoothness_loss
from nccflow.models import build_model
from nccflow.models.checkpoint import save_checkpoint

from . import reference_photometric as reference
from .standins import write_kitti

TINY = dict(channels=8, decoder_widths=(16, 16, 8, 8, 8), refine_widths=(16, 16, 8, 8, 8, 8))


def test_level_dropout_passes_the_coarse_flow_through(monkeypatch):
    """Dropping every level but the coarsest leaves the coarsest flow, upsampled, as the output (UFlow); the old
    behaviour (zeroing the upsampled coarse flow) would give a zero flow."""
    torch.manual_seed(0)
    model = build_model("pwc", level_dropout=0.1, **TINY).train()
    calls = []

    def keep_only_the_coarsest(p, training, like, groups=1):
        calls.append(1)
        return like.new_ones(()) if len(calls) == 1 else like.new_zeros(())

    monkeypatch.setattr(pwc, "level_keep", keep_only_the_coarsest)
    a, b = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    flows = model(a, b)
    assert len(calls) == 5  # four decoded levels and the refinement
    coarse = flows[-1]
    assert coarse.abs().max() > 0
    expected = coarse
    for _ in range(3):
        expected = 2.0 * F.interpolate(expected, scale_factor=2, mode="bilinear", align_corners=False)
    assert torch.allclose(flows[0], expected, atol=1e-6)


def test_level_dropout_draws_per_level_only_in_training():
    model = build_model("pwc", level_dropout=0.5, **TINY)
    a, b = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    model.eval()
    assert torch.equal(model(a, b)[0], model(a, b)[0])
    model.train()
    torch.manual_seed(1)
    outs = {float(model(a, b)[0].detach().abs().sum()) for _ in range(8)}
    assert len(outs) > 1


def test_level_dropout_draws_once_per_direction():
    """The objective stacks the forward and backward pass into one batch (groups=2): each half gets its own draw
    per level, as UFlow's two calls do. The same input in both halves therefore gives different flows in some
    steps (all five levels would have to agree by chance, 1 in 2^5 at p = 0.5 per step), and with groups=1 (one
    shared draw) always the same."""
    from nccflow.models.pwc import level_keep

    like = torch.zeros(6, 2, 3, 3)
    torch.manual_seed(3)
    expected = (torch.rand(2) > 0.5).float()
    torch.manual_seed(3)
    keep = level_keep(0.5, True, like, groups=2)
    assert keep.shape == (6, 1, 1, 1) and torch.equal(keep.view(-1), expected.repeat_interleave(3))
    with pytest.raises(ValueError, match="groups"):
        level_keep(0.5, True, torch.zeros(3, 2, 3, 3), groups=2)
    model = build_model("pwc", level_dropout=0.5, **TINY).train()
    a, b = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    x1, x2 = torch.cat([a, a]), torch.cat([b, b])
    torch.manual_seed(0)
    shared = [model(x1, x2)[0] for _ in range(6)]
    assert all(torch.equal(f[0], f[1]) for f in shared)
    split = [model(x1, x2, groups=2)[0] for _ in range(6)]
    assert sum(not torch.equal(f[0], f[1]) for f in split) >= 3


BOTH_WAYS_MUTATION = ("src/nccflow/models/pwc.py, PWCFlow.forward: in the both_ways branch return "
                      "self._decode(feats, swapped, groups) instead of 2 * groups (one draw for both directions)")


def test_level_dropout_draws_once_per_direction_on_the_training_path(monkeypatch):
    """The path PWCFlow training takes (``flows_both_ways`` -> ``forward(both_ways=True)``) against UFlow's two
    calls, one per direction, each drawing one keep factor per level for its whole batch.

    The reference: every one of the 2^5 keep patterns (four decoded levels and the refinement) forced in a
    separate one-direction call, a -> b and b -> a. Each step of the real path must give, in each direction, the
    flow of exactly one pattern, the same for both pairs of the batch (one draw per call), and over 12 steps the
    two directions must have drawn different patterns, each level on its own at least once (p = 0.5: equal
    by chance in all 12 steps with probability 2^-12 per level). Fails on ``BOTH_WAYS_MUTATION``: one draw for
    the stacked batch gives both directions the same pattern in every step."""
    import itertools

    from nccflow.losses.objective import flows_both_ways

    torch.manual_seed(0)
    model = build_model("pwc", level_dropout=0.5, **TINY).train()
    with torch.no_grad():  # non-zero biases: with UFlow's zero biases a dropped level before the refinement
        for name, p in model.named_parameters():  # leaves it nothing to add, and two patterns would agree
            if name.endswith("bias"):
                p.normal_(0.0, 0.1)
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(1, 3, 64, 64, generator=g), torch.rand(1, 3, 64, 64, generator=g)
    real_keep = pwc.level_keep
    patterns = list(itertools.product((0.0, 1.0), repeat=5))

    def forced(pattern):
        calls = iter(pattern)
        return lambda p, training, like, groups=1: like.new_full((), next(calls))

    refs = {}
    with torch.no_grad():
        for direction, (x1, x2) in (("fw", (a, b)), ("bw", (b, a))):
            for pattern in patterns:
                monkeypatch.setattr(pwc, "level_keep", forced(pattern))
                refs[direction, pattern] = model(x1, x2)[0][0]
    monkeypatch.setattr(pwc, "level_keep", real_keep)

    def which(direction, flow):
        found = [p for p in patterns if torch.allclose(flow, refs[direction, p], rtol=0, atol=1e-5)]
        assert len(found) == 1, f"{direction}: the flow matches {len(found)} of the 32 patterns"
        return found[0]

    drawn = []
    with torch.no_grad():
        for step in range(12):
            torch.manual_seed(100 + step)
            fw, bw = flows_both_ways(model, torch.cat([a, a]), torch.cat([b, b]))
            assert torch.equal(fw[0][0], fw[0][1]) and torch.equal(bw[0][0], bw[0][1])  # one draw per call
            drawn.append((which("fw", fw[0][0]), which("bw", bw[0][0])))
    assert any(f != r for f, r in drawn), "both directions drew the same pattern in all 12 steps"
    for level in range(5):
        assert any(f[level] != r[level] for f, r in drawn), f"call {level}: the directions never drew differently"
    assert {f for f, _ in drawn} != {(1.0,) * 5}  # some level was dropped at all


def test_the_objective_runs_both_directions_as_two_groups():
    """UnsupervisedObjective passes groups=2 with the stacked forward and backward batch, to the student too."""
    calls = []

    class Spy(torch.nn.Module):
        takes_groups = True  # the ability FlowNetwork declares, which the objective reads

        def __init__(self):
            super().__init__()
            self.net = build_model("pwc", **TINY)

        def forward(self, image1, image2, groups=1):
            calls.append((image1.shape[0], groups))
            return self.net(image1, image2, groups)

    a, b = _translated_pair(64, 64, 2)
    objective = UnsupervisedObjective(LossConfig(selfsup_start_step=0, selfsup_crop=8))
    objective(Spy().train(), a, b, 10)
    assert calls == [(2, 2)] * 3  # the pass with the losses, the teacher and the student


def test_self_supervision_ramp_matches_uflow():
    """UFlow's weight_selfsup_fn: w * clip((step - (after - 1)) / ramp, 0, 1)."""
    cfg = LossConfig(selfsup=0.6, selfsup_start_step=500_000, selfsup_ramp_steps=100_000)
    for step in (0, 499_998, 499_999, 500_000, 549_999, 599_998, 599_999, 900_000):
        uflow = 0.6 * min(max((step - (500_000 - 1)) / 100_000, 0.0), 1.0)
        assert cfg.selfsup_weight(step) == pytest.approx(uflow, abs=1e-12), step
    assert cfg.selfsup_weight(549_999) == pytest.approx(0.3)


def test_second_order_smoothness_weights_are_centred_on_the_stencil():
    """A step edge between columns 4 and 5: the second differences centred on column 4 and on column 5 both
    straddle it and get weight exp(-150) ~ 0; every other stencil gets weight 1."""
    image = torch.zeros(1, 3, 4, 10)
    image[..., 5:] = 1.0
    wx, wy = edge_weights(image, 150.0, stride=2)
    assert wx.shape == (1, 1, 4, 8) and wy.shape == (1, 1, 2, 10)
    centres = torch.arange(8) + 1  # stencil x, x+1, x+2 is centred on x + 1
    straddling = (centres == 4) | (centres == 5)
    assert torch.all(wx[0, 0, :, straddling] < 1e-30) and torch.all(wx[0, 0, :, ~straddling] == 1.0)
    assert torch.all(wy == 1.0)
    # A flow that bends at the edge on either side costs nothing; the same bend away from it does.
    x = torch.arange(10.0)
    for bend, cost in ((4, 0.0), (5, 0.0), (2, None)):
        flow = torch.zeros(1, 2, 4, 10)
        flow[:, 0] = (x - bend).clamp(min=0)
        value = smoothness_loss(flow, image, order=2).item()
        assert value == 0.0 if cost == 0.0 else value > 0.01


SMOOTHNESS_MUTATION = ("src/nccflow/losses/smoothness.py, smoothness_loss: after `wx, wy = edge_weights(...)` add "
                       "`if order == 1: wx, wy = torch.ones_like(wx), torch.ones_like(wy)` (stride-1 edge weights "
                       "forced to 1); the (2, *) cases catch the same line for the second order")


@pytest.mark.parametrize("order, factor", [(1, 1), (1, 4), (2, 1), (2, 4)])
def test_smoothness_matches_a_float64_loop_of_eq2(order, factor):
    """``smoothness_loss`` against a float64 loop of eq. (2) with UFlow's edge weighting exp(-mu mean_c |dI_c|)
    (``tests/reference_photometric.py``), mu = 150, on a flow at the image's resolution and at 1/4 of it (the
    image then brought down by 4x4 block means, as UFlow's two halvings do). The image is a faint texture,
    whose weights spread over (0, 1), with a step edge across which they vanish, so that weights of 1 give
    a loss at least 20 % larger. Fails on ``SMOOTHNESS_MUTATION``."""
    g = torch.Generator().manual_seed(10 * order + factor)
    h, w = 10, 12
    flow = 2.0 * torch.randn(2, 2, h, w, generator=g, dtype=torch.float64)
    image = 0.5 + 0.01 * factor * torch.rand(2, 3, h * factor, w * factor, generator=g, dtype=torch.float64)
    image[..., :, (w // 2) * factor:] += 0.3
    image[..., (h // 2) * factor:, :] -= 0.2
    expected = reference.smoothness(flow.numpy(), image.numpy(), order)
    assert smoothness_loss(flow, image, order=order).item() == pytest.approx(expected, rel=1e-9, abs=0)
    assert reference.smoothness(flow.numpy(), image.numpy(), order, mu=0.0) > 1.2 * expected
    # float32, the training dtype, within its rounding
    assert smoothness_loss(flow.float(), image.float(), order=order).item() == pytest.approx(expected, rel=1e-5)


CENSUS_MUTATIONS = (
    "src/nccflow/losses/photometric.py, _census_from_half_the_offsets: `0.81 + d1 * d1` -> `0.9 + d1 * d1`",
    "src/nccflow/losses/photometric.py, _census_from_half_the_offsets: `e / (0.1 + e)` -> `e / (0.2 + e)`",
    "src/nccflow/losses/photometric.py: _GREY = (0.2989, 0.5870, 0.1140) -> (1 / 3, 1 / 3, 1 / 3)",
    "src/nccflow/losses/photometric.py, census_loss: `patch: int = 7` -> `patch: int = 5`",
    "src/nccflow/losses/photometric.py, robust_l1: `q: float = 0.4` -> `q: float = 0.5`",
    "src/nccflow/losses/photometric.py, _CensusLoss.backward: `0.81 * torch.rsqrt(s2)` -> `0.9 * torch.rsqrt(s2)` "
    "(the gradient check)",
    "src/nccflow/losses/photometric.py, census_transform: `0.81 + diff * diff` -> `0.9 + diff * diff` "
    "(the descriptor check)",
)


def _census_inputs(h=14, w=16):
    """A faint texture (grey differences of a few levels, where 0.81 and 0.1 matter) with a bright square (large
    differences), the second frame a noisy copy, and a mask with holes; float64."""
    g = torch.Generator().manual_seed(4)
    image = 0.5 + 4.0 / 255 * torch.rand(2, 3, h, w, generator=g, dtype=torch.float64)
    image[..., 4:9, 5:11] += 0.3
    warped = image + 1.5 / 255 * torch.randn(2, 3, h, w, generator=g, dtype=torch.float64)
    warped[1, :, :, 8:] = torch.roll(warped[1, :, :, 8:], 1, dims=-1)
    mask = (torch.rand(2, 1, h, w, generator=g, dtype=torch.float64) > 0.25).double()
    return image, warped, mask


def test_census_loss_matches_a_float64_loop_of_uflows_definitions():
    """Eq. (1)'s census term against a float64 loop of UFlow's definitions (``tests/reference_photometric.py``:
    BT.601 grey x 255, 7x7 patch with zeros outside, d / sqrt(0.81 + d^2), soft Hamming with 0.1, (|x| + 0.01)^0.4,
    the 3-pixel border of the mask zeroed): the loss (each image normalised by its own mask, then the batch mean,
    as ``census_loss`` documents), the distance map of the fused path and of census_transform + soft_hamming, and
    the gradient with respect to the warped frame by central differences of the loop. Fails on each of
    ``CENSUS_MUTATIONS``."""
    from nccflow.losses.photometric import census_distance, census_loss, census_transform, soft_hamming

    image, warped, mask = _census_inputs()
    np_image, np_warped, np_mask = image.numpy(), warped.numpy(), mask.numpy()
    hamming = np.stack([reference.census_hamming(np_image[i], np_warped[i]) for i in range(2)])[:, None]
    per_image = [reference.census_loss(np_image[i], np_warped[i], np_mask[i, 0]) for i in range(2)]
    # the constants matter on these inputs: the loss moves by more than 1 % when any one of them does
    assert abs(reference.census_loss(np_image[0], np_warped[0], np_mask[0, 0], patch=5) - per_image[0]) > \
        0.01 * per_image[0]

    grey = torch.from_numpy(np.stack([reference.grey255(x) for x in np_image]))[:, None]
    grey_w = torch.from_numpy(np.stack([reference.grey255(x) for x in np_warped]))[:, None]
    assert torch.allclose(census_distance(grey, grey_w), torch.from_numpy(hamming), rtol=1e-10, atol=1e-10)
    assert torch.allclose(soft_hamming(census_transform(image), census_transform(warped)), torch.from_numpy(hamming),
                          rtol=1e-10, atol=1e-10)

    x = warped.clone().requires_grad_(True)
    loss = census_loss(image, x, mask)
    assert loss.item() == pytest.approx(float(np.mean(per_image)), rel=1e-10)
    (grad,) = torch.autograd.grad(loss, x)
    step = 1e-6
    for b, c, y, xx in ((0, 0, 6, 7), (0, 1, 3, 3), (1, 2, 8, 9), (1, 0, 10, 12), (0, 2, 4, 5)):
        def at(delta):
            moved = np_warped[b].copy()
            moved[c, y, xx] += delta
            return reference.census_loss(np_image[b], moved, np_mask[b, 0]) / 2  # the batch mean of two images
        numeric = (at(step) - at(-step)) / (2 * step)
        assert abs(numeric) > 1e-3
        assert grad[b, c, y, xx].item() == pytest.approx(numeric, rel=1e-5), (b, c, y, xx)
    # float32, the training dtype, within its rounding
    assert census_loss(image.float(), warped.float(), mask.float()).item() == \
        pytest.approx(float(np.mean(per_image)), rel=1e-5)


def _translated_pair(h, w, dx):
    g = torch.Generator().manual_seed(0)
    base = F.interpolate(torch.rand(1, 3, h // 4, w // 4 + 4, generator=g), size=(h, w + 16), mode="bilinear")
    return base[..., 8:8 + w], base[..., 8 + dx:8 + dx + w]


def test_bfloat16_and_float32_steps_give_the_same_loss():
    """The objective under bfloat16 autocast (train.amp on CPUs) within 1 % of float32, every term; the flow
    and warping grids stay float32."""
    torch.manual_seed(0)
    model = build_model("pwc", **TINY).train()
    a, b = _translated_pair(128, 128, 3)
    objective = UnsupervisedObjective(LossConfig(selfsup_start_step=0, selfsup_crop=16))
    torch.manual_seed(5)
    total32, terms32 = objective(model, a, b, 10)
    torch.manual_seed(5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total16, terms16 = objective(model, a, b, 10)
    assert total16.dtype == torch.float32
    assert total16.item() == pytest.approx(total32.item(), rel=0.01)
    for key in ("census", "smooth", "selfsup"):
        assert terms16[key].item() == pytest.approx(terms32[key].item(), rel=0.02, abs=1e-6), key


def test_warping_grid_stays_float32_under_autocast():
    """A bright column at x = 200 of a 256-wide bfloat16 map, sampled 0.25 px to the right: exactly 0.25 and
    0.75 at columns 199 and 200 (a bfloat16 grid is off by up to 0.4 px there)."""
    image = torch.zeros(1, 1, 4, 256, dtype=torch.bfloat16)
    image[..., 200] = 1.0
    flow = torch.full((1, 2, 4, 256), 0.25)
    flow[:, 1] = 0.0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = backward_warp(image, flow)
    assert out.dtype == torch.bfloat16
    assert out[0, 0, 0, 199].item() == 0.25 and out[0, 0, 0, 200].item() == 0.75


def test_evaluation_at_the_training_size_matches_a_hand_resized_reference(tmp_path):
    """A checkpoint trained at 64x96 evaluated on 50x70 pairs: resized to 64x96, flow resized back and scaled
    (checked by hand), and natively; a missing rescale would change the EPE."""
    torch.manual_seed(0)
    model = build_model("pwc", **TINY).eval()
    path = save_checkpoint(tmp_path / "m.pt", "pwc", TINY, model.state_dict(), step=7,
                           config={"augment": {"geometric": {"resize_to": [64, 96]}}})
    a, b = _translated_pair(50, 70, 2)
    gt = torch.zeros(2, 50, 70)
    gt[0] = 2.0

    class Pairs(torch.utils.data.Dataset):
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return {"images": torch.cat([a, b]), "flow": gt, "valid": torch.ones(50, 70, dtype=torch.bool)}

    with torch.no_grad():
        small = model(F.interpolate(a, size=(64, 96), mode="bilinear"), F.interpolate(b, size=(64, 96), mode="bilinear"))[0]
        by_hand = resize_flow(resize_flow(small, (64, 96)), (50, 70))[0]
        unscaled = F.interpolate(resize_flow(small, (64, 96)), size=(50, 70), mode="bilinear")[0]
    epe = lambda f: float(((f - gt) ** 2).sum(0).sqrt().mean())  # noqa: E731
    at_train = evaluate(load_estimator(path, device="cpu", precision="float32"), Pairs(), progress=False)
    native = evaluate(load_estimator(path, device="cpu", precision="float32", resolution="native"), Pairs(),
                      progress=False)
    assert at_train["resolution"] == "64x96" and native["resolution"] == "native"
    assert at_train["checkpoint"]["step"] == 7
    assert at_train["image"]["epe"] == pytest.approx(epe(by_hand), rel=1e-5)
    assert abs(epe(unscaled) - epe(by_hand)) > 1e-3 and abs(native["image"]["epe"] - epe(by_hand)) > 1e-3


def test_kitti_reports_all_and_non_occluded_pixels(tmp_path, capsys):
    rng = np.random.default_rng(3)
    root = write_kitti(tmp_path / "KITTI", rng, n=2, size=(24, 40))
    both, occ, noc = (from_spec(f"{name}:{root}:training") for name in ("kitti2015", "kitti2015-occ", "kitti2015-noc"))
    assert both.gt_folders == "flow_occ+flow_noc" and occ.gt_folders == "flow_occ" and noc.gt_folders == "flow_noc"
    zero = zero_flow_estimator()
    r_both, r_occ, r_noc = (evaluate(zero, d, progress=False)["image"] for d in (both, occ, noc))
    # Zero flow: EPE is the mean ground-truth magnitude over the pixels each folder marks valid.
    assert r_both["epe"] == pytest.approx(r_occ["epe"]) and r_both["epe_noc"] == pytest.approx(r_noc["epe"])
    s = both[0]
    valid, nocmask = s["valid"], ~s["occ"]
    mag = s["flow"].norm(dim=0)
    assert r_both["epe_occ"] == pytest.approx(float(np.mean([
        float(both[i]["flow"].norm(dim=0)[both[i]["valid"] & both[i]["occ"]].mean()) for i in range(2)])))
    assert float(mag[valid & nocmask].mean()) > 0 and not math.isnan(r_both["flall_noc"])
    # Only flow_occ/ downloaded: it is used alone, and eval says so.
    (root / "training" / "flow_noc").rename(root / "training" / "flow_noc.away")
    ckpt = save_checkpoint(tmp_path / "m.pt", "pwc", TINY, build_model("pwc", **TINY).state_dict())
    assert main(["eval", "--checkpoint", str(ckpt), "--data", f"kitti2015:{root}:training", "--out",
                 str(tmp_path / "e"), "--no-progress", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "only flow_occ/ exists" in out and "ground_truth: flow_occ" in out


def test_self_supervision_masks_include_the_in_frame_validity():
    """UFlow's student mask is 1 - consistency x in-frame: a student flow of +0.5 px with its exact backward
    flow is consistent everywhere, but its last column lands outside the frame, so only that column is
    distilled (towards the teacher's zero flow): loss = h (sqrt(0.5^2 + 1e-6) + sqrt(0 + 1e-6)) / (h w), the
    robust L1 summed over both flow channels over the mask's h w pixels, as UFlow does. Without the in-frame
    factor the column would count with weight 1 - exp(-0.0625 / (0.03^2 (h^2 + w^2))) ~ 0.13."""
    from nccflow.losses.selfsup import selfsup_loss

    h = w = 16
    teacher = torch.zeros(1, 2, h, w)
    student_fw, student_bw = torch.zeros(1, 2, h, w), torch.zeros(1, 2, h, w)
    student_fw[:, 0], student_bw[:, 0] = 0.5, -0.5
    loss = selfsup_loss(teacher, teacher, student_fw, student_bw, (0.0, 0.0))
    assert loss.item() == pytest.approx(h * (math.sqrt(0.25 + 1e-6) + 1e-3) / (h * w), rel=1e-5)
