"""Guarded adaptation (nccflow.inference.adapt): it trains at the size and on the fit inference uses, keeps a copy
only when it explains held-out pairs better, refuses bad settings and frames, and improves a pair with a known
answer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nccflow

from .networks import ConstantFlow, _texture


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
