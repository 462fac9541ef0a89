"""The variational refinement after the network (nccflow.inference.refinement) and where the estimator applies it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow
from nccflow.core.io import read_image
from nccflow.inference.refinement import VARIATIONAL, VariationalConfig, refine_flow, refinement_sizes

from .networks import ConstantFlow, _texture


def _shifted(x: torch.Tensor, dx: float, dy: float) -> torch.Tensor:
    """``x`` moved by (dx, dy) px (bicubic): the content at p appears at p + d, so the true flow is d everywhere."""
    h, w = x.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    grid = torch.stack([2 * (xs - dx) / (w - 1) - 1, 2 * (ys - dy) / (h - 1) - 1], -1)[None]
    return F.grid_sample(x, grid, mode="bicubic", padding_mode="border", align_corners=True).clamp(0, 1)


def _chairs_frame(samples) -> torch.Tensor:
    image = read_image(samples / "FlyingChairs_release/data/00001_img1.ppm")
    return torch.from_numpy(image).permute(2, 0, 1).float()[None, :, 16:-16, 16:-16] / 255  # 352x480


def _error(flow: torch.Tensor, d: tuple[float, float]) -> float:
    """Mean end-point error against the constant flow d, 20 px clear of the border."""
    return float((flow - torch.tensor(d).view(1, 2, 1, 1))[..., 20:-20, 20:-20].norm(dim=1).mean())


def test_refinement_moves_a_flow_towards_the_subpixel_truth_of_a_real_frame(samples):
    """A real frame moved by (2.6, -1.4) px, the flow started 0.72 px off at (2, -1) (whole pixels, as a coarse
    pass gives them): the 5-level refinement at least removes 40 % of the error (0.72 -> 0.39 measured), more
    than its finest level alone (0.67), and a wrong axis or scale between levels would send it away."""
    x1 = _chairs_frame(samples)
    d, start = (2.6, -1.4), (2.0, -1.0)
    x2 = _shifted(x1, *d)
    f0 = torch.tensor(start).view(1, 2, 1, 1).expand(1, 2, *x1.shape[-2:]).contiguous()
    before = _error(f0, d)
    pyramid = _error(refine_flow(x1, x2, f0), d)
    finest = _error(refine_flow(x1, x2, f0, VariationalConfig(levels=1)), d)
    assert pyramid <= 0.6 * before and pyramid < finest < before, (before, pyramid, finest)


def test_refinement_treats_each_pair_of_a_batch_alone_and_keeps_the_device(samples):
    x1 = _chairs_frame(samples)[..., :160, :224]
    pairs = [(x1, _shifted(x1, 1.7, 0.6)), (x1.flip(-1), _shifted(x1.flip(-1), -0.8, 1.3))]
    starts = [torch.full((1, 2, 160, 224), 1.0), torch.zeros(1, 2, 160, 224)]
    alone = torch.cat([refine_flow(a, b, f) for (a, b), f in zip(pairs, starts)])
    batched = refine_flow(torch.cat([a for a, _ in pairs]), torch.cat([b for _, b in pairs]), torch.cat(starts))
    assert batched.dtype == torch.float32 and batched.device == starts[0].device
    assert torch.allclose(alone, batched, atol=1e-5)


def test_refinement_pyramid_sizes():
    assert refinement_sizes(436, 1024) == [(109, 256), (154, 362), (218, 512), (308, 724), (436, 1024)]
    # levels whose shorter side would be under min_side (16) are skipped; the input size always runs
    assert refinement_sizes(40, 60) == [(20, 30), (28, 42), (40, 60)]
    assert refinement_sizes(8, 8) == [(8, 8)]
    assert refinement_sizes(400, 400, VariationalConfig(levels=3, ratio=0.5)) == [(100, 100), (200, 200), (400, 400)]


def test_refinement_refuses_bad_input():
    x = torch.rand(1, 3, 32, 48)
    with pytest.raises(ValueError, match="refine_flow needs"):
        refine_flow(x, x, torch.zeros(1, 2, 32, 40))
    with pytest.raises(ValueError, match="refine_flow needs"):
        refine_flow(x, x[:, :2], torch.zeros(1, 2, 32, 48))
    with pytest.raises(ValueError, match="image2 must be RGB in \\[0, 1\\], got values in \\[0, 255\\]"):
        refine_flow(x, torch.zeros(1, 3, 32, 48).index_fill_(3, torch.tensor([3]), 255.0), torch.zeros(1, 2, 32, 48))
    nan = torch.zeros(1, 2, 32, 48)
    nan[0, 0, 5, 5] = float("nan")
    with pytest.raises(ValueError, match="flow has non-finite values"):
        refine_flow(x, x, nan)
    with pytest.raises(ValueError, match="config must be a VariationalConfig"):
        refine_flow(x, x, torch.zeros(1, 2, 32, 48), {"levels": 3})
    assert refine_flow(x[:0], x[:0], torch.zeros(0, 2, 32, 48)).shape == (0, 2, 32, 48)
    for bad in ({"levels": 0}, {"ratio": 1.0}, {"omega": 2.0}, {"sor_iterations": 0}, {"levels": 2.5},
                {"alpha": -1.0}, {"alpha": float("nan")}, {"alpha": "20"}, {"sor_iterations": 10 ** 10}):
        with pytest.raises(ValueError, match="VariationalConfig"):
            VariationalConfig(**bad)


def test_refinement_config_edges():
    """NumPy scalars become Python numbers (settings stay JSON); a level count far beyond what the input allows costs
    nothing (the levels below min_side are never visited); weights that make the solver overflow are refused after
    it instead of returning a NaN flow."""
    config = VariationalConfig(levels=np.int64(3), alpha=np.float32(3.0))
    assert type(config.levels) is int and type(config.alpha) is float and config.alpha == 3.0
    assert refinement_sizes(100, 200, VariationalConfig(levels=10 ** 9)) == \
        refinement_sizes(100, 200, VariationalConfig(levels=7))
    x = _texture(32, 48, seed=1)
    with pytest.raises(ValueError, match="the solver diverged"):
        refine_flow(x, torch.roll(x, 1, -1), torch.zeros(1, 2, 32, 48), VariationalConfig(alpha=1e308))


def test_the_estimator_refines_its_answer_at_the_input_resolution():
    """With ``refine``, the estimator's flow is its passes' answer refined at the input size (the working size is
    smaller here: max_side), the setting is recorded, and anything but a bool is refused."""
    x1 = _texture(120, 200, seed=4)
    x2 = torch.roll(x1, 3, -1)
    plain = nccflow.Estimator(ConstantFlow(0.5, 0.0), device="cpu", precision="float32", max_side=96)
    refined = nccflow.Estimator(ConstantFlow(0.5, 0.0), device="cpu", precision="float32", max_side=96, refine=True)
    unrefined = plain.predict_batch(x1, x2).flow
    flow = refined.predict_batch(x1, x2).flow
    assert refined.network.seen == [(64, 96)] and flow.shape == (1, 2, 120, 200)
    assert torch.allclose(flow, refine_flow(x1, x2, unrefined, VARIATIONAL), atol=1e-6)
    assert _error(flow, (3.0, 0.0)) < 0.7 * _error(unrefined, (3.0, 0.0))
    assert refined.settings["refine"] is True and plain.settings["refine"] is False
    with pytest.raises(TypeError, match="refine must be True or False"):
        nccflow.Estimator(ConstantFlow(), device="cpu", refine="yes")


def test_the_refinement_parameters_are_an_option_recorded_in_the_settings(tmp_path):
    """``refinement`` (a VariationalConfig or a dict of its fields) is what the estimator refines with; its fields
    are in ``settings``, from which an estimator, a copy (``with_model``) or a checkpoint's recommendation makes
    the same refinement again; a field that is not one, or out of its domain, is named."""
    from nccflow.models.checkpoint import save_checkpoint

    x1 = _texture(120, 200, seed=4)
    x2 = torch.roll(x1, 3, -1)
    one_level = VariationalConfig(levels=1, fixed_point_iterations=3)
    est = nccflow.Estimator(ConstantFlow(0.5, 0.0), device="cpu", precision="float32", max_side=96, refine=True,
                            refinement={"levels": 1, "fixed_point_iterations": 3})
    assert est.refinement == one_level
    unrefined = nccflow.Estimator(ConstantFlow(0.5, 0.0), device="cpu", precision="float32", max_side=96)
    expected = refine_flow(x1, x2, unrefined.predict_batch(x1, x2).flow, one_level)
    assert torch.allclose(est.predict_batch(x1, x2).flow, expected, atol=1e-6)
    assert not torch.allclose(expected, refine_flow(x1, x2, unrefined.predict_batch(x1, x2).flow, VARIATIONAL),
                              atol=1e-3)  # the two configs do differ on this pair
    recorded = est.settings["refinement"]
    assert recorded["levels"] == 1 and recorded["fixed_point_iterations"] == 3 and recorded["alpha"] == 20.0
    assert est.with_model(est.model).refinement == one_level
    assert nccflow.Estimator(ConstantFlow(), device="cpu", **est.settings).refinement == one_level
    assert unrefined.settings["refinement"] == dataclasses.asdict(VARIATIONAL) and unrefined.refinement == VARIATIONAL
    off = nccflow.Estimator(ConstantFlow(), device="cpu", refinement=one_level)  # kept while refine is off
    assert off.with_model(off.model).refinement == one_level
    model = nccflow.build_model("pwc", channels=8, decoder_widths=[8] * 5, refine_widths=[8] * 6, num_levels=3)
    path = save_checkpoint(tmp_path / "m.pt", "pwc", {"channels": 8, "decoder_widths": [8] * 5,
                                                      "refine_widths": [8] * 6, "num_levels": 3},
                           model.state_dict(), estimator={"refine": True, "refinement": {"gamma": 20.0}})
    assert nccflow.load_estimator(path, device="cpu").refinement == VariationalConfig(gamma=20.0)
    with pytest.raises(ValueError, match=r"refinement: unknown VariationalConfig field\(s\) \['level'\]"):
        nccflow.Estimator(ConstantFlow(), device="cpu", refine=True, refinement={"level": 1})
    with pytest.raises(ValueError, match="refinement: VariationalConfig.alpha must be a finite number"):
        nccflow.Estimator(ConstantFlow(), device="cpu", refine=True, refinement={"alpha": -1.0})
    with pytest.raises(TypeError, match="refinement must be a VariationalConfig"):
        nccflow.Estimator(ConstantFlow(), device="cpu", refine=True, refinement="fast")


def test_inference_memory_counts_the_refinement():
    from nccflow.inference.infer import REFINE_BYTES_PER_PIXEL, inference_memory

    plain = nccflow.Estimator(ConstantFlow(), device="cpu", max_side=384)
    refined = nccflow.Estimator(ConstantFlow(), device="cpu", max_side=384, refine=True)
    # one pair is refined at a time: the term does not grow with the batch
    for batch in (1, 4):
        assert inference_memory(refined, 2000, 3000, batch) - inference_memory(plain, 2000, 3000, batch) == \
            int(REFINE_BYTES_PER_PIXEL * 2000 * 3000)
