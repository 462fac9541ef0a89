"""nccflow: unsupervised optical-flow learning with the NccFlow geometric losses.

Implements Wang, Ren and Wang, "NccFlow: Unsupervised Learning of Optical Flow With Non-occlusion from
Geometry" (IEEE T-ITS) in PyTorch: a UFlow-style PWC-Net, the census / smoothness / self-supervision
objective, and the paper's non-intersection and non-blocking losses.

The names below are imported on first use, so that ``import nccflow`` (and ``nccflow --help``) does not load
PyTorch until something needs it.
"""

from importlib import import_module

__version__ = "0.2.0"

_EXPORTS = {
    "Estimator": "estimator", "load_estimator": "estimator", "SHIPPED_MODELS": "shipped",
    "non_intersection_loss": "losses", "non_blocking_loss": "losses", "geometry_violations": "losses",
    "census_loss": "losses", "UnsupervisedObjective": "losses", "LossConfig": "losses",
    "build_model": "models", "FlowNetwork": "models", "fit_to_network": "models",
    "FlowFormatError": "io", "read_flow": "io", "read_image": "io", "read_sintel_mask": "io", "write_flow": "io",
    "write_image": "io",
    "MetricAggregator": "metrics", "flow_metrics": "metrics",
    "flow_to_rgb": "viz", "make_panel": "viz", "write_panel": "viz",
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
