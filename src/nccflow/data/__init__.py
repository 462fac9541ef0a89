"""Datasets: the standard benchmarks in their official layouts, a user's own footage, and the built-in
synthetic dataset with exact ground truth; :func:`from_spec` builds any of them from a string."""

from .base import DatasetLayoutError, MissingDependencyError, natural_key
from .benchmarks import KITTI2012, KITTI2015, FlyingChairs, FlyingThings3D, KITTIMultiview, Sintel
from .export import export_chairs_layout
from .footage import FrameFolder, Video
from .spec import SPEC_NAMES, DatasetSpecError, from_spec
from .synthetic import SyntheticConfig, SyntheticFlow, render_pair

__all__ = [
    "DatasetLayoutError",
    "DatasetSpecError",
    "MissingDependencyError",
    "FlyingChairs",
    "FlyingThings3D",
    "FrameFolder",
    "KITTI2012",
    "KITTI2015",
    "KITTIMultiview",
    "SPEC_NAMES",
    "Sintel",
    "SyntheticConfig",
    "SyntheticFlow",
    "Video",
    "export_chairs_layout",
    "from_spec",
    "natural_key",
    "render_pair",
]
