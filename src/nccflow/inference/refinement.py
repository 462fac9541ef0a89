"""Variational refinement of an estimated flow at the input resolution (OpenCV's implementation).

The network finds the motion; this step sharpens it. Each level of a small image pyramid (finest = the input
size) minimises, from the flow it is given, the energy of Brox et al. (2004, "High accuracy optical flow
estimation based on a theory for warping": grey-value and gradient constancy with a smoothness term, each under
a robust penalty), as DIS does after its patch search (Kroeger et al. 2016, "Fast optical flow using dense
inverse search", its variational refinement):

    E(u) = sum_x  delta * Psi(|I2(x + u) - I1(x)|^2) + gamma * Psi(|grad I2(x + u) - grad I1(x)|^2)
                 + alpha * Psi(|grad u_x|^2 + |grad u_y|^2),          Psi(s^2) = sqrt(s^2 + eps^2),

linearised about the current flow and solved by fixed-point iterations with successive over-relaxation inside
(:class:`cv2.VariationalRefinement`, on grey images). It is not part of the NccFlow paper: the paper's losses
train the network, and this refines what the trained network outputs. The weights of the energy and the SOR
settings are OpenCV's defaults, and ``min_side`` is only a floor for tiny inputs; the pyramid (levels, ratio),
the fixed-point iterations and where the estimator applies it were compared in ``experiments/real_motion.py``
(``docs/real-motion.md``: small motion on the Chairs, Sintel and KITTI samples, 20-200 px on the synthetic-large
and footage-warped splits, label-free figures on strided held-out footage).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.warping import resize_flow
from ..losses.photometric import grey255
from ..models.fitting import check_images

__all__ = ["as_variational_config", "VariationalConfig", "VARIATIONAL", "refinement_sizes", "refine_flow"]


@dataclass(frozen=True)
class VariationalConfig:
    """Parameters of :func:`refine_flow` (the energy of the module docstring and its pyramid).

    Args:
        levels: pyramid levels, coarsest first, each ``ratio`` times the size of the next; the last is the input
            size. Levels whose shorter side would be below ``min_side`` px are skipped.
        ratio: size ratio between consecutive levels (1/sqrt(2): the coarsest of 5 levels is a quarter size).
        min_side: the smallest shorter side (px) a level may have.
        alpha: weight of the smoothness term. gamma: of gradient constancy. delta: of brightness constancy.
        fixed_point_iterations: outer (re-linearisation) iterations per level.
        sor_iterations: inner successive over-relaxation iterations per fixed-point iteration; omega: its
            relaxation factor.
    """

    levels: int = 5
    ratio: float = 2 ** -0.5
    min_side: int = 16
    alpha: float = 20.0
    gamma: float = 10.0
    delta: float = 5.0
    fixed_point_iterations: int = 10
    sor_iterations: int = 5
    omega: float = 1.6

    def __post_init__(self) -> None:
        for name in ("levels", "min_side", "fixed_point_iterations", "sor_iterations", "ratio", "alpha", "gamma",
                     "delta", "omega"):  # NumPy scalars (a config read from arrays) as Python numbers
            value = getattr(self, name)
            if isinstance(value, (np.integer, np.floating)):
                object.__setattr__(self, name, value.item())
        for name in ("levels", "min_side", "fixed_point_iterations", "sor_iterations"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 0 < value < 2 ** 31:
                raise ValueError(f"VariationalConfig.{name} must be a positive int, got {value!r}")
        for name in ("ratio", "alpha", "gamma", "delta", "omega"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
                raise ValueError(f"VariationalConfig.{name} must be a finite number >= 0, got {value!r}")
        if not 0 < self.ratio < 1 or not 0 < self.omega < 2:
            raise ValueError(f"VariationalConfig needs 0 < ratio < 1 and 0 < omega < 2 (successive over-relaxation), "
                             f"got ratio={self.ratio}, omega={self.omega}")


# The estimator's refinement (``Estimator(refine=True)``); chosen on docs/real-motion.md.
VARIATIONAL = VariationalConfig()


def as_variational_config(value, name: str = "refinement") -> VariationalConfig:
    """``value`` as a :class:`VariationalConfig`: None gives :data:`VARIATIONAL`; a dict gives the config with those
    fields (the others at their defaults: how settings recorded as JSON come back); a config is returned as is.

    Raises:
        ValueError: a dict with a field that is not one, or a value out of its domain, naming ``name``.
        TypeError: anything else.
    """
    if value is None:
        return VARIATIONAL
    if isinstance(value, VariationalConfig):
        return value
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(VariationalConfig.__dataclass_fields__))
        if unknown:
            raise ValueError(f"{name}: unknown VariationalConfig field(s) {unknown}; the fields are "
                             f"{list(VariationalConfig.__dataclass_fields__)}")
        try:
            return VariationalConfig(**value)
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from e
    raise TypeError(f"{name} must be a VariationalConfig, a dict of its fields or None, got {type(value).__name__}")


def refinement_sizes(h: int, w: int, config: VariationalConfig = VARIATIONAL) -> list[tuple[int, int]]:
    """The (H, W) of each pyramid level :func:`refine_flow` runs for an (h, w) input, coarsest first, (h, w) last."""
    sizes = []
    shorter = min(h, w)
    # levels below min_side are skipped: start at the coarsest that can reach it (one more for the rounding)
    reach = 0 if shorter <= config.min_side else int(math.log(config.min_side / shorter) / math.log(config.ratio)) + 1
    for k in range(min(config.levels - 1, reach), -1, -1):
        s = config.ratio ** k
        size = (max(1, round(h * s)), max(1, round(w * s)))
        if k == 0 or min(size) >= config.min_side:
            sizes.append(size)
    return sizes


def grey_u8(grey: Tensor) -> np.ndarray:
    """(1, 1, H, W) grey levels 0-255 (:func:`~nccflow.losses.photometric.grey255`, BT.601 luma as the census
    uses) -> (H, W) uint8 on the CPU, rounded: the 8-bit grey OpenCV's solvers take (the refinement, DIS)."""
    return grey[0, 0].round().clamp(0, 255).to(torch.uint8).cpu().numpy()


@contextlib.contextmanager
def opencv_threads():
    """OpenCV's thread count set to torch's for the block, then restored: a process limited to n threads (a
    corpus worker) stays within n while OpenCV runs (the refinement, DIS)."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(torch.get_num_threads())
    try:
        yield
    finally:
        cv2.setNumThreads(threads)


def refine_flow(image1: Tensor, image2: Tensor, flow: Tensor, config: VariationalConfig = VARIATIONAL) -> Tensor:
    """Refine ``flow`` by minimising the variational energy of the module docstring on each pyramid level.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].
        flow: (B, 2, H, W) flow from image1 to image2 in px (x right, y down), the starting point.
        config: the energy's weights and the pyramid (:class:`VariationalConfig`).

    Returns:
        (B, 2, H, W) float32 refined flow in px, on ``flow``'s device, without gradient (the solver is not
        differentiable). Runs on the CPU (OpenCV, with as many threads as torch uses), one pair at a time, whatever
        the tensors' device; deterministic, but an iterative solver: a start changed by 1e-4 px can move a few
        pixels by tenths of a pixel. Valid inputs less than 2 px on a side, or an empty batch, are returned as
        they are.

    Raises:
        ValueError: shapes that do not match, images that are not float tensors with finite values in [0, 1]
        (:func:`~nccflow.models.fitting.check_images`), a flow that is not finite, a ``config`` that is not a
        :class:`VariationalConfig`, or a solver that diverged (weights far beyond OpenCV's).
    """
    try:
        import cv2
    except ImportError as e:  # a broken install, e.g. two OpenCV packages writing one cv2 folder
        raise ImportError(f"refine_flow needs OpenCV (pip install opencv-python-headless; keep only one OpenCV "
                          f"package installed), or run without refinement (refine=False, --no-refine): {e}") from e

    if image1.shape != image2.shape or image1.ndim != 4 or image1.shape[1] != 3 or \
            flow.shape != (image1.shape[0], 2, *image1.shape[-2:]):
        raise ValueError(f"refine_flow needs (B, 3, H, W) images and a (B, 2, H, W) flow of their size, got "
                         f"{tuple(image1.shape)}, {tuple(image2.shape)} and {tuple(flow.shape)}")
    if not isinstance(config, VariationalConfig):
        raise ValueError(f"refine_flow: config must be a VariationalConfig, got {type(config).__name__}")
    check_images(image1, image2, "refine_flow")
    h, w = image1.shape[-2:]
    if min(h, w) < 2 or image1.shape[0] == 0:
        return flow.detach().float().clone()
    if not bool(torch.isfinite(flow.detach()).all()):
        raise ValueError("refine_flow: flow has non-finite values (NaN or inf)")
    sizes = refinement_sizes(h, w, config)
    x1, x2, current = image1.detach().float().cpu(), image2.detach().float().cpu(), flow.detach().float().cpu()
    solver = cv2.VariationalRefinement_create()
    solver.setAlpha(config.alpha)
    solver.setGamma(config.gamma)
    solver.setDelta(config.delta)
    solver.setFixedPointIterations(config.fixed_point_iterations)
    solver.setSorIterations(config.sor_iterations)
    solver.setOmega(config.omega)
    with opencv_threads():
        out = []
        for i in range(image1.shape[0]):
            f = current[i:i + 1]
            # grey first: the area average of the luma is the luma of the area average, at a third of the cost
            g1, g2 = grey255(x1[i:i + 1]), grey255(x2[i:i + 1])
            for size in sizes:
                a = F.interpolate(g1, size=size, mode="area") if size != (h, w) else g1
                b = F.interpolate(g2, size=size, mode="area") if size != (h, w) else g2
                level = np.ascontiguousarray(resize_flow(f, size)[0].permute(1, 2, 0).numpy(), dtype=np.float32)
                level = solver.calc(grey_u8(a), grey_u8(b), level)  # starts from ``level``, returns it refined
                f = torch.from_numpy(level).permute(2, 0, 1)[None]
            out.append(resize_flow(f, (h, w)))
    refined = torch.cat(out)
    if not bool(torch.isfinite(refined).all()):  # e.g. weights so large that the solver overflows
        raise ValueError(f"refine_flow: the solver diverged (non-finite flow) with {config}")
    return refined.to(flow.device)
