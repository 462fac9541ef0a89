"""Distillation data and loss: real frames moved by known motions, teacher-labelled pairs, the ``distill`` term, and
training batches that carry target flows (``data.flow_targets``)."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from paths import FOOTAGE

from nccflow.core.warping import backward_warp
from nccflow.data import DatasetLayoutError, DatasetSpecError, TeacherPairs, WarpConfig, WarpedFrames, from_spec
from nccflow.data.warped import random_homography, warp_pair
from nccflow.inference.classical import rlof_flow
from nccflow.inference.teacher import teacher_flow, write_teacher_pairs
from nccflow.losses.objective import LossConfig, UnsupervisedObjective, distill_loss, upsample_to
from nccflow.models import build_model
from nccflow.training.batches import AugmentedPairs
from nccflow.training.config import SMALL_PWC, AugmentConfig, load_config

TENNIS = FOOTAGE / "permissive" / "davis-tennis"


@pytest.fixture(scope="module")
def tennis():
    if not TENNIS.is_dir():
        pytest.skip(f"real footage not found at {TENNIS}")
    return from_spec(f"frames:{TENNIS}")


def _photo_error(sample, flow=None):
    """Mean |frame 1 - frame 2 warped back by the flow| over the valid pixels."""
    images, valid = sample["images"], sample["valid"]
    flow = sample["flow"] if flow is None else flow
    warped = backward_warp(images[1:2], flow[None])[0]
    return float((warped - images[0]).abs().mean(0)[valid].mean())


def test_warped_frames_flow_is_exact_on_real_frames(tennis):
    """Warping frame 2 back by the stated flow gives frame 1 up to the added noise, at the real size (480x854 scaled
    to 512), with objects and large motions; the same flow one pixel off does not."""
    data = WarpedFrames(tennis, 6, seed=3)
    moved, with_object = 0.0, 0
    for i in range(len(data)):
        s = data[i]
        assert s["images"].shape == (2, 3, 288, 512) and s["flow"].shape == (2, 288, 512)
        assert 0.2 < s["valid"].float().mean() <= 1.0
        exact = _photo_error(s)
        off = _photo_error(s, s["flow"] + torch.tensor([1.0, 0.0]).view(2, 1, 1))
        assert exact < 0.025, (i, exact)  # noise 0.01 per frame, bicubic resampling
        assert off > exact * 1.5, (i, exact, off)
        moved = max(moved, float(s["flow"].norm(dim=0).median()))
        with_object += int(s["flow"].flatten(1).std(1).max() > 0 and not torch.allclose(
            s["flow"], warp_pair(s["images"][0], np.eye(3))["flow"]))
    assert moved > 40  # large motions are drawn (translation up to 120 px)
    a, b = data[2], WarpedFrames(tennis, 6, seed=3)[2]
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["flow"], b["flow"])


def test_warped_object_occludes_the_background(tennis):
    """With an object in every pair, background pixels whose destination the object covers are not valid, and the
    object's own pixels move by its own motion (so the flow is not one homography)."""
    data = WarpedFrames(tennis, 4, seed=11, config=WarpConfig(object_probability=1.0, translation=(30.0, 30.0),
                                                             object_translation=(60.0, 60.0)))
    for i in range(len(data)):
        s = data[i]
        speed = s["flow"].norm(dim=0)
        assert (speed - 30).abs().min() < 3 and (speed > 45).any()  # background ~30 px and a faster object
        assert s["valid"].float().mean() < 0.999
        assert _photo_error(s) < 0.025


def test_still_pairs_leave_every_other_draw_as_it_was(tennis):
    """``still_probability``: that share of pairs keeps its background where it is (zero flow, every background
    pixel valid; the object still moves), and every other pair is the very pair drawn without it, so that adding
    still pairs to a round changes nothing else of its data; without them the pairs are those drawn before the
    option existed."""
    moving = WarpedFrames(tennis, 24, seed=5)
    mixed = WarpedFrames(tennis, 24, seed=5, config=WarpConfig(still_probability=0.5))
    still = 0
    for i in range(len(mixed)):
        a, b = moving[i], mixed[i]
        if torch.equal(a["flow"], b["flow"]):
            assert torch.equal(a["images"], b["images"]) and torch.equal(a["valid"], b["valid"])
            continue
        still += 1
        speed = b["flow"].norm(dim=0)
        assert float(speed.median()) == 0.0 and float(a["flow"].norm(dim=0).median()) > 0
        assert _photo_error(b) < 0.025  # the frames match where nothing moves, up to noise and brightness
    assert 6 <= still <= 18, still
    # the draws of rounds already trained (experiments/campaign, resumed exactly) are those 0.8.0 made: these sums
    # were printed by the code before still_probability existed
    for i, flow_sum, image_sum, valid in ((0, 7027625.235, 370246.885, 99342), (7, -8498676.18, 301433.089, 80329),
                                          (13, -1092047.121, 371374.901, 144594)):
        s = moving[i]
        assert float(s["flow"].double().sum()) == pytest.approx(flow_sum, rel=1e-6)
        assert float(s["images"].double().sum()) == pytest.approx(image_sum, rel=1e-6)
        assert int(s["valid"].sum()) == valid
    with pytest.raises(ValueError, match="still_probability"):
        WarpConfig(still_probability=1.5)


def test_random_homography_keeps_the_large_motion_split():
    """experiments/large_motion.py's footage-warped split draws its homographies through random_homography with the
    defaults: the same matrix as the split's own definition of 20-200 px, 3 degrees, 5 % zoom."""
    import math

    rng = np.random.default_rng(7200)
    m = random_homography(rng, 480, 854)
    rng = np.random.default_rng(7200)
    angle, zoom = math.radians(rng.uniform(-3, 3)), math.exp(rng.uniform(-0.05, 0.05))
    mag, direction = rng.uniform(20, 200), rng.uniform(0, 2 * math.pi)
    assert np.isclose(np.hypot(*(m[:2, :2] @ [427, 240] + m[:2, 2] - [427, 240])), mag, rtol=0.2)
    assert np.isclose(np.linalg.det(m[:2, :2]), zoom**2) and np.isclose(math.atan2(m[1, 0], m[0, 0]), angle)
    assert direction >= 0


def test_warped_and_teacher_specs(tennis, tmp_path):
    data = from_spec(f"warped:5:2:frames:{TENNIS}")
    assert isinstance(data, WarpedFrames) and len(data) == 5 and data.seed == 2
    for bad in ("warped:5", "warped:x:2:frames:a", "warped:5:2:"):
        with pytest.raises(DatasetSpecError, match="warped:LENGTH:SEED:SPEC"):
            from_spec(bad)
    with pytest.raises(DatasetLayoutError, match="teacher.json"):
        from_spec(f"teacher:{tmp_path}")


def test_training_warps_follow_the_config(tmp_path):
    """``data.warped`` sets the motions of a training run's ``warped`` parts (the campaign's small-motion stage): at
    a 2 px translation and nothing else, every pair moves by at most 2 px; as drawn by default, up to 120 px."""
    from nccflow.training.config import load_config
    from nccflow.training.trainer import Trainer

    small = ["data.warped.translation=[0,2]", "data.warped.rotation=0", "data.warped.zoom=0",
             "data.warped.perspective=0", "data.warped.object_probability=0"]
    base = ["data.train=warped:6:0:synthetic:4:0", "data.val=", "data.workers=0", f"out_dir={tmp_path / 'run'}"]
    largest = {}
    for label, extra in (("small", small), ("default", [])):
        trainer = Trainer(load_config("synthetic", overrides=base + extra), progress=False)
        try:
            warped = trainer.train_set.dataset
            assert isinstance(warped, WarpedFrames)
            largest[label] = max(float(warped[i]["flow"].norm(dim=0).max()) for i in range(len(warped)))
        finally:
            trainer.close()
    assert largest["small"] <= 2.0 + 1e-4 and largest["default"] > 10.0
    with pytest.raises(ValueError, match="translation must be"):
        load_config("synthetic", overrides=base + ["data.warped.translation=[5,2]"])


def test_rlof_and_teacher_flow_find_a_known_shift(tennis):
    """DenseRLOF on a real frame moved by (6, -4) px finds the shift; the teacher's confidence keeps most pixels and
    drops those that leave the frame."""
    frame = torch.nn.functional.interpolate(tennis[10]["images"][0:1], size=(240, 427), mode="bilinear",
                                            antialias=True)[0]
    m = np.eye(3)
    m[:2, 2] = [6.0, -4.0]
    pair = warp_pair(frame, m)
    x1, x2 = pair["images"][0:1], pair["images"][1:2]
    flow = rlof_flow(x1, x2)
    assert flow.shape == (1, 2, 240, 427)
    inner = flow[0, :, 20:-20, 20:-20]
    assert abs(float(inner[0].median()) - 6) < 0.2 and abs(float(inner[1].median()) + 4) < 0.2
    tflow, valid = teacher_flow(x1, x2, "rlof")
    assert torch.equal(tflow, flow)
    assert 0.8 < float(valid.mean()) < 1.0
    assert float(valid[0, 0, :, -3:].mean()) < 0.2  # these pixels move out of the frame
    with pytest.raises(ValueError, match="teacher must be one of rlof, dis or a flow function"):
        teacher_flow(x1, x2, "oracle")


def test_a_network_s_default_inference_is_a_teacher(tennis, tmp_path):
    """The ensemble teacher of the campaign: footage-cpu's whole default inference as a flow function labels a real
    frame moved by (6, -4) px with that shift, run both ways for the confidence, and names itself in teacher.json;
    a function without a name is refused, since teacher.json must say who labelled the pairs."""
    from nccflow import load_estimator

    frame = torch.nn.functional.interpolate(tennis[10]["images"][0:1], size=(240, 427), mode="bilinear",
                                            antialias=True)[0]
    m = np.eye(3)
    m[:2, 2] = [6.0, -4.0]
    pair = warp_pair(frame, m)
    estimator = load_estimator("footage-cpu", device="cpu", precision="float32")
    calls = []

    def default_inference(a, b):
        calls.append(a.shape)
        return estimator.predict_batch(a, b).flow

    flow, valid = teacher_flow(pair["images"][0:1], pair["images"][1:2], default_inference)
    assert len(calls) == 2  # forward and backward
    inner, kept = flow[0, :, 20:-20, 20:-20], valid[0, 0, 20:-20, 20:-20] > 0.5
    assert abs(float(inner[0][kept].median()) - 6) < 0.1 and abs(float(inner[1][kept].median()) + 4) < 0.1
    assert 0.8 < float(valid.mean()) < 1.0 and float(valid[0, 0, :, -3:].mean()) < 0.2
    sample = {"images": pair["images"]}
    assert write_teacher_pairs([sample], tmp_path / "t", default_inference, max_side=256, name="footage-cpu") == 1
    assert json.loads((tmp_path / "t" / "teacher.json").read_text())["teacher"] == "footage-cpu"
    assert TeacherPairs(tmp_path / "t")[0]["flow"].shape == (2, 144, 256)
    with pytest.raises(ValueError, match="needs a name"):
        write_teacher_pairs([sample], tmp_path / "u", default_inference)
    with pytest.raises(ValueError, match=r"forward flow must be a tensor of shape \(1, 2, 240, 427\)"):
        teacher_flow(pair["images"][0:1], pair["images"][1:2], lambda a, b: default_inference(a, b).permute(0, 2, 3, 1))


def test_teacher_folder_round_trip_and_resume(tennis, tmp_path):
    pairs = [tennis[i] for i in (0, 5)]
    assert write_teacher_pairs(pairs, tmp_path / "t", "dis", max_side=256, info={"clips": ["tennis"]}) == 2
    info = json.loads((tmp_path / "t" / "teacher.json").read_text())
    assert info["teacher"] == "dis" and info["pairs"] == 2 and info["clips"] == ["tennis"]
    data = TeacherPairs(tmp_path / "t")
    s = data[1]
    assert s["images"].shape == (2, 3, 144, 256) and s["flow"].shape == (2, 144, 256) and s["valid"].dtype == torch.bool
    resized = torch.nn.functional.interpolate(pairs[1]["images"], size=(144, 256), mode="bilinear", antialias=True)
    flow, valid = teacher_flow(resized[0:1], resized[1:2], "dis")
    assert torch.allclose(s["flow"], flow[0], atol=0.05)  # float16 storage
    assert torch.equal(s["valid"], valid[0, 0] > 0.5)
    stamp = (tmp_path / "t" / "000000.npz").stat().st_mtime_ns
    write_teacher_pairs(pairs, tmp_path / "t", "dis", max_side=256)  # resumes: existing pairs are kept as they are
    assert (tmp_path / "t" / "000000.npz").stat().st_mtime_ns == stamp
    (tmp_path / "t" / "000001.npz").write_bytes(b"not a pair")
    with pytest.raises(DatasetLayoutError, match="000001.npz: not a teacher pair"):
        data[1]


def test_distill_loss_against_a_float64_loop():
    g = torch.Generator().manual_seed(0)
    flow, target = torch.randn(2, 2, 5, 7, generator=g), torch.randn(2, 2, 5, 7, generator=g)
    valid = (torch.rand(2, 1, 5, 7, generator=g) > 0.4).float()
    total, count = 0.0, 0.0
    for b in range(2):
        for y in range(5):
            for x in range(7):
                d = ((flow[b, 0, y, x].double() - target[b, 0, y, x]) ** 2 + (flow[b, 1, y, x].double() - target[b, 1, y, x]) ** 2)
                total += float(valid[b, 0, y, x]) * float((d + 1e-6) ** 0.5)
                count += float(valid[b, 0, y, x])
    assert float(distill_loss(flow, target, valid)) == pytest.approx(total / count, rel=1e-5)
    assert float(distill_loss(flow, target, torch.zeros_like(valid))) == 0.0


def test_distill_power_is_the_robust_penalty_of_each_pixel_distance():
    """``LossConfig.distill_power`` q: the mean of d^q over the valid pixels (PWC-Net's robust form), whose pull on a
    pixel falls as its error grows (gradient q d^(q-1)); q = 1 is the end-point error; the preset's override reaches
    the term."""
    g = torch.Generator().manual_seed(1)
    flow, target = 5 * torch.randn(2, 2, 5, 7, generator=g), 5 * torch.randn(2, 2, 5, 7, generator=g)
    valid = (torch.rand(2, 1, 5, 7, generator=g) > 0.4).float()
    d = ((flow.double() - target.double()) ** 2).sum(1, keepdim=True).add(1e-6).sqrt()
    expected = float((d**0.4 * valid.double()).sum() / valid.double().sum())
    assert float(distill_loss(flow, target, valid, power=0.4)) == pytest.approx(expected, rel=1e-5)
    assert float(distill_loss(flow, target, valid, power=1.0)) == pytest.approx(float(distill_loss(flow, target, valid)))
    # one pixel 1 px off and one 50 px off: at q = 0.4 the far one pulls 50^-0.6 as hard, at q = 1 as hard
    flow = torch.zeros(1, 2, 1, 2, requires_grad=True)
    target = torch.tensor([[[[1.0, 50.0]], [[0.0, 0.0]]]])
    for power, ratio in ((0.4, 50**-0.6), (1.0, 1.0)):
        (grad,) = torch.autograd.grad(distill_loss(flow, target, torch.ones(1, 1, 1, 2), power=power), flow)
        assert float(grad[0, 0, 0, 1] / grad[0, 0, 0, 0]) == pytest.approx(ratio, rel=1e-3)
    for bad in (0.0, -1.0, 1.5):
        with pytest.raises(ValueError, match="distill_power must be in"):
            LossConfig(distill_power=bad)
    cfg = load_config("footage", overrides=["loss.distill=2.5", "loss.distill_power=0.4", "loss.distill_levels=all"])
    assert (cfg.loss.distill_power, cfg.loss.distill) == (0.4, 2.5)
    torch.manual_seed(0)
    net = build_model("pwc", **{**SMALL_PWC, "zero_heads": False}).eval()
    x1, x2 = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    targets = {"flow": torch.full((1, 2, 64, 64), 4.0), "valid": torch.ones(1, 1, 64, 64)}
    objective = UnsupervisedObjective(replace(cfg.loss, selfsup=0))
    _, terms = objective(net, x1, x2, 0, targets=targets)
    with torch.no_grad():
        levels = net(x1, x2)
    per_level = [float(distill_loss(upsample_to(f, (64, 64)), targets["flow"], targets["valid"], power=0.4))
                 for f in levels]
    assert float(terms["distill"]) == pytest.approx(np.mean(per_level), rel=1e-5)
    output = UnsupervisedObjective(replace(cfg.loss, selfsup=0, distill_levels="output"))(net, x1, x2, 0,
                                                                                           targets=targets)[1]
    assert float(output["distill"]) == pytest.approx(per_level[0], rel=1e-5)


def test_distill_term_joins_the_objective_only_with_targets_and_weight():
    torch.manual_seed(0)
    net = build_model("pwc", **SMALL_PWC)
    x1, x2 = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    targets = {"flow": torch.full((2, 2, 64, 64), 3.0), "valid": torch.ones(2, 1, 64, 64)}
    _, plain = UnsupervisedObjective(LossConfig(selfsup=0))(net, x1, x2, 0, targets=targets)
    assert "distill" not in plain  # weight 0 (every paper preset): not computed
    objective = UnsupervisedObjective(LossConfig(selfsup=0, distill=0.5))
    total, terms = objective(net, x1, x2, 0, targets=targets)
    ctx = objective.context(net, x1, x2, 0, targets=targets)
    assert float(terms["distill"]) == pytest.approx(float(distill_loss(ctx.flows["fw"], targets["flow"], targets["valid"])),
                                                    rel=1e-5)
    assert float(terms["distill"]) > 2.0  # the zero-initialised heads predict ~0 against a target of (3, 3)
    expected = sum(w * float(terms[k]) for k, w in (("census", 1.0), ("smooth", 4.0), ("non_intersection", 0.01),
                                                     ("non_blocking", 0.01), ("distill", 0.5)))
    assert float(total) == pytest.approx(expected, rel=1e-5)
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
    _, none = objective(net, x1, x2, 0)
    assert float(none["distill"]) == 0.0


def test_distill_at_every_level_is_the_mean_over_the_levels_at_the_image_size():
    """``distill_levels="all"``: the term is distill_loss of each decoded level brought to the image size (in image
    pixels), averaged over the levels; a level left out or not rescaled to image pixels changes it."""
    torch.manual_seed(0)
    net = build_model("pwc", **{**SMALL_PWC, "zero_heads": False})
    net.eval()  # no level dropout: the two calls below see the same flows
    x1, x2 = torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)
    targets = {"flow": torch.full((2, 2, 64, 128), 5.0), "valid": torch.ones(2, 1, 64, 128)}
    objective = UnsupervisedObjective(LossConfig(census=0, smooth=0, non_intersection=0, non_blocking=0, selfsup=0,
                                                 distill=1.0, distill_levels="all"))
    _, terms = objective(net, x1, x2, 0, targets=targets)
    with torch.no_grad():
        levels = net(x1, x2)
    assert len(levels) == 4  # 1/4 .. 1/32
    per_level = []
    for flow in levels:
        up = upsample_to(flow, (64, 128))  # by doublings, in image pixels
        per_level.append(float(distill_loss(up, targets["flow"], targets["valid"])))
    assert len(set(round(v, 3) for v in per_level)) == 4  # the levels differ, so each one counts
    assert float(terms["distill"]) == pytest.approx(np.mean(per_level), rel=1e-5)
    output = UnsupervisedObjective(LossConfig(census=0, smooth=0, non_intersection=0, non_blocking=0, selfsup=0,
                                              distill=1.0))(net, x1, x2, 0, targets=targets)[1]["distill"]
    assert float(output) == pytest.approx(per_level[0], rel=1e-5)
    # the coarse levels' own terms reach the coarsest decoder: its gradient points elsewhere than the output-only
    # term's (with the levels detached it would be that gradient over 4)
    grads = []
    for levels in ("output", "all"):
        net.zero_grad()
        cfg = LossConfig(census=0, smooth=0, non_intersection=0, non_blocking=0, selfsup=0, distill=1.0,
                         distill_levels=levels)
        UnsupervisedObjective(cfg)(net, x1, x2, 0, targets=targets)[0].backward()
        grads.append(net.decoders["5"].to_flow[0].weight.grad.clone())
    assert torch.nn.functional.cosine_similarity(grads[0].flatten(), grads[1].flatten(), dim=0) < 0.99
    with pytest.raises(ValueError, match="distill_levels must be one of"):
        LossConfig(distill_levels="coarse")


def test_batches_carry_targets_from_parts_that_have_them(tennis):
    """A mix of a part with exact flow and a part without: every item has flow and valid, zero and not valid for the
    frames-only part, and the flow follows the crop and the flip."""
    mix = torch.utils.data.ConcatDataset([WarpedFrames(tennis, 3, seed=0), tennis])
    aug = AugmentConfig(photometric=False)
    aug = AugmentConfig(photometric=False, geometric=type(aug.geometric)(crop_size=(192, 384), prob_flip_lr=1.0))
    pairs = AugmentedPairs(mix, aug, targets=True)
    warped, frames = pairs[(0, 1)], pairs[(5, 1)]
    assert warped["flow"].shape == (2, 192, 384) and warped["valid"].shape == (1, 192, 384)
    assert warped["valid"].mean() > 0.2 and frames["valid"].sum() == 0 and frames["flow"].abs().sum() == 0
    back = backward_warp(warped["images"][1:2], warped["flow"][None])[0]
    valid = warped["valid"][0] > 0.5
    assert float((back - warped["images"][0]).abs().mean(0)[valid].mean()) < 0.03
    assert "flow" not in AugmentedPairs(mix, aug)[(0, 1)]


def test_rlof_crash_is_an_error_in_isolation_not_the_end_of_the_process(tmp_path):
    """OpenCV 5.1's DenseRLOF dies with a segmentation fault on this real pair of the footage-warped split (the last
    frame of a held-out clip, warped by the split's own homography half out of the frame); isolated, the crash is one
    RLOFCrashError and the next pair works."""
    import subprocess
    import sys

    from nccflow.inference.classical import RLOFCrashError

    clip_path = FOOTAGE / "noncommercial" / "cotracker-teddy.mp4"
    if not clip_path.is_file():
        pytest.skip(f"{clip_path} not found")
    clip = from_spec(f"video:{clip_path}")
    frame = clip[len(clip) - 1]["images"][0]  # large_motion.WarpedFootage(per_clip=2)[11]: seed 7200 + 1100 + 1
    pair = warp_pair(frame, random_homography(np.random.default_rng(8301), *frame.shape[-2:]))["images"]
    np.save(tmp_path / "pair.npy", pair.numpy())
    code = (f"import numpy, torch; from nccflow.inference.classical import rlof_flow; "
            f"p = torch.from_numpy(numpy.load({str(tmp_path / 'pair.npy')!r})); rlof_flow(p[0:1], p[1:2])")
    crashed = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert crashed.returncode == -11, crashed.stderr[-300:]  # in-process, the crash ends the process
    with pytest.raises(RLOFCrashError, match="crashed on a 368x480 pair"):
        rlof_flow(pair[0:1], pair[1:2], isolated=True)
    other = warp_pair(clip[0]["images"][0], np.eye(3))["images"]
    assert torch.equal(rlof_flow(other[0:1], other[1:2], isolated=True), rlof_flow(other[0:1], other[1:2]))


def test_distill_loss_ignores_non_finite_targets_where_they_are_not_valid():
    """A homography's flow through the line at infinity, or a teacher's float16 overflow, is inf or NaN where it is
    not valid: the loss and its gradient stay finite and equal those of the valid pixels alone (the campaign's NaN at
    step 648 of sitting 1)."""
    g = torch.Generator().manual_seed(1)
    flow = torch.randn(1, 2, 4, 5, generator=g, requires_grad=True)
    target = torch.randn(1, 2, 4, 5, generator=g)
    valid = torch.ones(1, 1, 4, 5)
    valid[..., 0, :2] = 0
    bad = target.clone()
    bad[0, 0, 0, 0], bad[0, 1, 0, 1] = float("inf"), float("nan")
    bad[0, 0, 3, 4] = float("inf")  # not finite where valid says 1: left out too
    clean = valid.clone()
    clean[..., 3, 4] = 0
    loss = distill_loss(flow, bad, valid)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(flow.grad).all()
    assert float(loss) == pytest.approx(float(distill_loss(flow.detach(), target, clean)), rel=1e-6)
