"""Flow networks and their registry.

Every registered network is a :class:`FlowNetwork` (:mod:`nccflow.models.base`): it maps two (B, 3, H, W) RGB
images in [0, 1] to a list of flows, finest first, and has a required ``multiple`` (input sides must be divisible
by it). :func:`build_model` refuses a factory whose network breaks that contract. Inputs of any size reach a
network through :func:`fit_to_network` only. A second architecture is added with :func:`register_model` and
nothing else changes.
"""

from .base import FlowNetwork, FlowPrediction
from .cost_volume import cost_volume, cost_volume_naive
from .fitting import Fit, fit_to_network
from .pwc import PWCFlow
from .registry import MODELS, build_model, register_model, upgrade_options
from .widening import widen_decoders

__all__ = ["build_model", "register_model", "upgrade_options", "MODELS", "FlowNetwork", "FlowPrediction", "Fit",
"fit_to_network",
           "PWCFlow", "cost_volume", "cost_volume_naive", "widen_decoders"]
