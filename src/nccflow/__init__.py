"""nccflow: unsupervised optical-flow learning with the NccFlow geometric losses.

Implements Wang, Ren and Wang, "NccFlow: Unsupervised Learning of Optical Flow With Non-occlusion from
Geometry" (IEEE T-ITS) in PyTorch: a UFlow-style PWC-Net, the census / smoothness / self-supervision
objective, and the paper's non-intersection and non-blocking losses.

The names below are imported on first use, so that ``import nccflow`` (and ``nccflow --help``) does not load
PyTorch until something needs it.
"""

from importlib import import_module

from .core.version import __version__  # noqa: F401  (the package version, re-exported)

_EXPORTS = {
    "Estimator": "inference.estimator", "FlowPrediction": "inference.estimator",
    "load_estimator": "inference.estimator", "SHIPPED_MODELS": "inference.shipped",
    "AdaptConfig": "inference.adapt",
    "non_intersection_loss": "losses", "non_blocking_loss": "losses", "geometry_violations": "losses",
    "census_loss": "losses", "UnsupervisedObjective": "losses", "LossConfig": "losses",
    "build_model": "models", "register_model": "models", "FlowNetwork": "models", "fit_to_network": "models",
    "TrainConfig": "training.config", "load_config": "training.config", "train": "training.trainer",
    "evaluate": "evaluation.evaluate",
    "FlowFormatError": "core.io", "read_flow": "core.io", "read_image": "core.io", "write_flow": "core.io",
    "write_image": "core.io",
    "MetricAggregator": "core.metrics", "flow_metrics": "core.metrics",
    "flow_to_rgb": "core.viz", "make_panel": "core.viz", "write_panel": "core.viz",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'nccflow' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_EXPORTS])
