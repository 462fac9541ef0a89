"""Loss functions of the NccFlow objective: the paper's geometric losses (its contribution) and the UFlow
terms it builds on (census, smoothness, occlusion, self-supervision), composed in :mod:`.objective`."""

from .geometric import geometry_violations, non_blocking_loss, non_intersection_loss
from .objective import TERMS, LossConfig, UnsupervisedObjective
from .occlusion import brox_visibility, range_map, visibility, wang_visibility
from .photometric import census_loss, census_transform
from .selfsup import selfsup_loss
from .smoothness import smoothness_loss

__all__ = [
    "LossConfig",
    "TERMS",
    "UnsupervisedObjective",
    "brox_visibility",
    "census_loss",
    "census_transform",
    "geometry_violations",
    "non_blocking_loss",
    "non_intersection_loss",
    "range_map",
    "selfsup_loss",
    "smoothness_loss",
    "visibility",
    "wang_visibility",
]
