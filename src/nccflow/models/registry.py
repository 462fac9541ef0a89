"""The registry of flow networks: :func:`register_model` adds a factory by name, :func:`build_model` builds one
and refuses a factory whose network breaks the contract of :class:`~nccflow.models.base.FlowNetwork`, and
:func:`upgrade_options` completes the options of a network stored by an earlier version."""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from .base import FlowNetwork
from .pwc import PWCFlow

__all__ = ["MODELS", "register_model", "build_model", "upgrade_options"]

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
    model = MODELS[name](**options)
    if not isinstance(model, FlowNetwork):
        raise TypeError(f"model {name!r} built a {type(model).__name__}, not a nccflow.models.FlowNetwork")
    return model


# Options that did not exist in nccflow 0.1, with the behaviour its networks had: a network stored by 0.1
# (checkpoint or configuration) is rebuilt as it was trained.
_LEGACY = {"pwc": {"flow_head": "dense", "init": "torch", "zero_heads": True}}


def upgrade_options(name: str, options: dict, written_by: str | None) -> dict:
    """The options of a stored network completed for this version: ``written_by`` is the nccflow version
    that stored them; for 0.1 the options missing here get that version's behaviour."""
    options = dict(options)
    if str(written_by or "").startswith("0.1."):
        for key, value in _LEGACY.get(name, {}).items():
            options.setdefault(key, value)
    return options
