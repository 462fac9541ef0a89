"""Function-preserving widening (nccflow.models.widening): the wider network returns the trained one's flows, its
new units are wired to the output and learn, and bad widths are refused."""

from __future__ import annotations

import pytest
import torch

from nccflow.losses import LossConfig, UnsupervisedObjective
from nccflow.models import build_model
from nccflow.models.widening import widen_decoders
from nccflow.training.config import SMALL_PWC

# Random, not zero, flow heads: a network whose heads are zero returns zero flow and would hide a wrong map.
DENSE = {**SMALL_PWC, "zero_heads": False}
CONTEXT = {**DENSE, "flow_head": "context"}  # UFlow's head, which reads the last layer only
WIDER = ([40, 36, 30, 20, 12], [36, 40, 32, 28, 20, 12])


def _trained_like(options: dict, seed: int = 3):
    torch.manual_seed(seed)
    model = build_model("pwc", **options).eval()
    with torch.no_grad():  # biases away from zero, so that a bias copied to the wrong unit shows
        for m in model.modules():
            if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                m.bias.uniform_(-0.1, 0.1)
    return model


def _pair(h: int = 128, w: int = 192):
    torch.manual_seed(7)
    image1 = torch.rand(2, 3, h, w)
    return image1, torch.roll(image1, (3, 5), (2, 3)).clamp(0, 1)


@pytest.mark.parametrize("options", [DENSE, CONTEXT], ids=["dense-head", "context-head"])
def test_the_wider_network_returns_the_trained_networks_flows_at_every_level(options):
    model = _trained_like(options)
    wider, wider_options = widen_decoders(model, options, *WIDER)
    assert wider_options["decoder_widths"] == WIDER[0] and wider_options["refine_widths"] == WIDER[1]
    assert sum(p.numel() for p in wider.parameters()) > 1.3 * sum(p.numel() for p in model.parameters())
    image1, image2 = _pair()
    with torch.no_grad():
        before, after = model(image1, image2), wider(image1, image2)
    assert len(before) == len(after) == 4
    for old, new in zip(before, after):
        assert old.shape == new.shape
        assert old.abs().max() > 0.1  # the flows are not trivially zero
        torch.testing.assert_close(new, old, rtol=1e-4, atol=1e-4)
    # and it loads as a network of its options (what a checkpoint of it stores)
    rebuilt = build_model("pwc", **wider_options)
    rebuilt.load_state_dict(wider.state_dict())


def test_the_new_units_reach_the_output_and_move_it_after_one_step():
    model = _trained_like(DENSE)
    wider, _ = widen_decoders(model, DENSE, *WIDER)
    wider.train()
    wider.level_dropout = 0.0
    image1, image2 = _pair()
    objective = UnsupervisedObjective(LossConfig(selfsup=0.0))
    loss, _ = objective(wider, image1, image2)
    loss.backward()
    # the finest decoder's dense head reads [y4, y3, ..., y0, x0]; y4 holds 8 trained units, then 4 new ones, whose
    # weights into the head start at zero and must receive a gradient
    head = wider.decoders["2"].to_flow[0]
    assert head.weight[:, 8:12].abs().sum() == 0
    assert head.weight.grad[:, 8:12].abs().sum() > 0
    trained = [p.detach().clone() for p in wider.parameters()]
    torch.optim.SGD(wider.parameters(), lr=1e-2).step()
    wider.eval()
    with torch.no_grad():
        moved = wider(image1, image2)[0]
        reference = model(image1, image2)[0]
    assert (moved - reference).abs().max() > 1e-3
    assert any((p - q).abs().max() > 0 for p, q in zip(wider.parameters(), trained))


@pytest.mark.parametrize("widths, message", [
    (([32, 32, 24, 16], WIDER[1]), "decoder_widths must have 5 entries"),
    (([32, 16, 24, 16, 8], WIDER[1]), "decoder_widths must have 5 entries, each at least"),
    ((WIDER[0], [32, 32, 32, 24, 16, 4]), "refine_widths"),
])
def test_narrower_or_misshaped_widths_are_refused_with_the_option_named(widths, message):
    with pytest.raises(ValueError, match=message):
        widen_decoders(_trained_like(DENSE), DENSE, *widths)


def test_the_campaigns_use_report_sees_exactly_the_weights_from_new_units_into_trained_ones():
    """experiments/widening_use.py's report: zero at the start (every such weight is zero), and at one level only
    once a weight from a new unit into a trained one moves, with the trained weights' own change measured apart."""
    import importlib.util
    import sys
    from pathlib import Path

    experiments = Path(__file__).resolve().parents[1] / "experiments"
    sys.path.insert(0, str(experiments))
    try:
        spec = importlib.util.spec_from_file_location("widening_use", experiments / "widening_use.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(experiments))
    wider, _ = widen_decoders(_trained_like(DENSE), DENSE, *WIDER)
    start = {k: v.clone() for k, v in wider.state_dict().items()}
    old, old_refine = DENSE["decoder_widths"], DENSE["refine_widths"]
    lines = module.report(start, start, old, WIDER[0], old_refine)
    assert len(lines) == 5 and all(" rms 0.000;" in line and "moved 0.00 %" in line for line in lines)
    trained = {k: v.clone() for k, v in start.items()}
    trained["decoders.3.layers.1.0.weight"][:32, 32:40] = 0.05  # y0's 8 new units into layer 1's trained units
    trained["decoders.4.layers.0.0.weight"][:32, 8:12] = 0.05  # the grown context (8 -> 12) into layer 0
    lines = dict(line.split(": ", 1) for line in module.report(start, trained, old, WIDER[0], old_refine))
    assert " rms 0.000;" in lines["decoder level 5"] and " rms 0.000;" in lines["decoder level 2"]
    assert " rms 0.000;" in lines["refinement"]
    trained["refinement.body.2.0.weight"][:32, 32:36] = 0.05  # 4 of layer 1's 8 new units (32 -> 40) into layer 2
    trained["refinement.body.0.0.weight"][:32, :8] += 0.01  # a trained weight moves
    lines = dict(line.split(": ", 1) for line in module.report(start, trained, old, WIDER[0], old_refine))
    assert " rms 0.000;" not in lines["refinement"] and "moved 0.00 %" not in lines["refinement"]
    assert " rms 0.000;" not in lines["decoder level 3"] and " rms 0.000;" not in lines["decoder level 4"]
    assert all("moved 0.00 %" in line for name, line in lines.items() if name != "refinement")


def test_widening_is_seeded_and_leaves_the_callers_random_state_alone():
    model = _trained_like(DENSE)
    torch.manual_seed(11)
    expected = torch.rand(3)
    torch.manual_seed(11)
    a, _ = widen_decoders(model, DENSE, *WIDER, seed=5)
    assert torch.equal(torch.rand(3), expected)
    b, _ = widen_decoders(model, DENSE, *WIDER, seed=5)
    c, _ = widen_decoders(model, DENSE, *WIDER, seed=6)
    key = "decoders.2.layers.0.0.weight"
    assert torch.equal(a.state_dict()[key], b.state_dict()[key])
    assert not torch.equal(a.state_dict()[key], c.state_dict()[key])
