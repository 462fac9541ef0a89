"""Datasets: the standard benchmarks in their official layouts, a user's own footage, and the built-in
synthetic dataset with exact ground truth; :func:`from_spec` builds any of them from a string."""

from .base import DatasetLayoutError, MissingDependencyError, natural_key
from .benchmarks import KITTI2012, KITTI2015, FlyingChairs, FlyingThings3D, KITTIMultiview, Sintel
from .export import export_chairs_layout
from .footage import FrameFolder, Video
from .spec import SPEC_NAMES, DatasetSpecError, from_spec
from .synthetic import SyntheticConfig, SyntheticFlow, render_pair
from .teacher import TeacherPairs
from .warped import WarpConfig, WarpedFrames, random_homography, warp_pair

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
    "TeacherPairs",
    "Video",
    "WarpConfig",
    "WarpedFrames",
    "export_chairs_layout",
    "from_spec",
    "natural_key",
    "random_homography",
    "render_pair",
    "warp_pair",
]
