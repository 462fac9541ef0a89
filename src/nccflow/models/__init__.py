"""Flow networks and their registry.

Every registered network maps two (B, 3, H, W) RGB images in [0, 1] to a list of flows, finest first, and
exposes ``multiple`` (input sides must be divisible by it) and ``output_stride`` (resolution of the finest
flow). The objective only relies on that contract, so a second architecture is added with
:func:`register_model` and nothing else changes.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from .cost_volume import cost_volume, cost_volume_naive
from .pwc import PWCFlow

__all__ = ["build_model", "register_model", "MODELS", "PWCFlow", "cost_volume", "cost_volume_naive"]

MODELS: dict[str, Callable[..., nn.Module]] = {}


def register_model(name: str):
    """Decorator registering a network factory under ``name`` for :func:`build_model`."""

    def wrap(factory):
        if name in MODELS:
            raise ValueError(f"a model named {name!r} is already registered")
        MODELS[name] = factory
        return factory

    return wrap


register_model("pwc")(PWCFlow)


def build_model(name: str = "pwc", **options) -> nn.Module:
    """Build a registered network by name (``"pwc"``: UFlow's PWC-Net) with its keyword options."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; registered: {sorted(MODELS)}")
    return MODELS[name](**options)
