"""nccflow: unsupervised optical-flow learning with the NccFlow geometric losses.

Implements Wang, Ren and Wang, "NccFlow: Unsupervised Learning of Optical Flow With Non-occlusion from
Geometry" (IEEE T-ITS) in PyTorch: a UFlow-style PWC-Net, the census / smoothness / self-supervision
objective, and the paper's non-intersection and non-blocking losses.
"""

__version__ = "0.2.0"

from .io import FlowFormatError, read_flow, read_image, read_sintel_mask, write_flow, write_image
from .metrics import MetricAggregator, flow_metrics
from .viz import flow_to_rgb, make_panel, write_panel
from .estimator import Estimator, load_estimator  # noqa: E402  (after __version__)

__all__ = [
    "Estimator",
    "load_estimator",
    "FlowFormatError",
    "MetricAggregator",
    "flow_metrics",
    "flow_to_rgb",
    "make_panel",
    "read_flow",
    "read_image",
    "read_sintel_mask",
    "write_flow",
    "write_image",
    "write_panel",
]
