"""Fitting an input of any size to a network and bringing its flow back (nccflow.models.fitting): known sizes
and values on the pad and resize paths, and the side contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nccflow.models import fit_to_network
from nccflow.models.fitting import scaled_size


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


def test_scaled_size():
    assert scaled_size(436, 1024, 256) == (109, 256) and scaled_size(100, 50, 256) == (100, 50)
