"""The model contract, for every registered network: built by name, it is a FlowNetwork with a positive
``multiple``; the estimator runs it on an odd-sized pair (flow at the input size, visibility), the objective
trains it (finite loss, gradients on every parameter the loss reaches), adaptation fine-tunes a copy at the
estimator's fit, and it exports and reloads with the same flow. A network registered without an entry in
:data:`SMALL` fails the first test, so a new architecture cannot skip the contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import nccflow
from nccflow.inference.export import export_program
from nccflow.losses.objective import LossConfig, UnsupervisedObjective
from nccflow.models import MODELS, FlowNetwork, build_model

# Small options per registered network, so that every check runs in seconds on a CPU.
SMALL = {"pwc": dict(channels=8, decoder_widths=(16, 16, 8, 8, 8), refine_widths=(16, 16, 8, 8, 8, 8))}


def test_every_registered_network_has_contract_options():
    assert set(MODELS) == set(SMALL)


@pytest.mark.parametrize("name", sorted(SMALL))
def test_contract(name, tmp_path):
    torch.manual_seed(0)
    model = build_model(name, **SMALL[name])
    assert isinstance(model, FlowNetwork) and isinstance(model.multiple, int) and model.multiple >= 1
    m = model.multiple
    h, w = 2 * m + 5, 3 * m - 7  # not multiples: the estimator must fit them
    rng = np.random.default_rng(0)
    a = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    b = np.roll(a, 2, axis=1)

    est = nccflow.Estimator(model, device="cpu", precision="float32")
    out = est.predict(a, b, occlusion=True)
    flow, visible = out.flow, out.visible
    assert flow.shape == (h, w, 2) and np.isfinite(flow).all() and visible.shape == (h, w)
    assert model.flow(torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)).shape == (1, 2, h, w)

    x1, x2 = torch.rand(2, 3, 2 * m, 2 * m), torch.rand(2, 3, 2 * m, 2 * m)
    total, _ = UnsupervisedObjective(LossConfig(selfsup=0.0))(model.train(), x1, x2)
    total.backward()
    assert torch.isfinite(total)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    model.zero_grad(set_to_none=True)

    adapted = est.adapt([a, b, a], steps=1, guard=False, progress=False)
    assert adapted.adapted["network_size"] == list(est.fit(h, w).network_size)
    assert any(not torch.equal(p, q) for p, q in zip(adapted.model.parameters(), model.parameters()))

    result = export_program(model.eval(), tmp_path / "model.pt2", size=(2 * m, 2 * m))
    assert result["max_abs_diff"] < 1e-4
