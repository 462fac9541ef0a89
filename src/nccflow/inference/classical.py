"""Classical flow candidates for the estimator's per-pixel choice: flows that need no network, from OpenCV.

Each is a :class:`~nccflow.inference.candidates.Candidate` registered by name (:data:`CLASSICAL` are the built-in
ones), which the estimator's option ``classical`` names; each competes per pixel with the network's chains by
local census error (:mod:`nccflow.inference.choice`), then the refinement runs on the winner. DIS (Kroeger et al.
2016) finds strong expansion and shear that the small network misses at its working size: a camera driving
forward, walls beside it (``docs/real-motion.md``, ``synthetic-driving``). The dominant homography of DIS's flow
(the plane or the camera rotation that explains most of the frame, fitted by RANSAC) covers what neither judges
well alone: flat background, and background a moving object covers in the second frame, where census cannot tell
a right flow from a wrong one and a patch search finds false matches. It is a candidate only on the pairs where it
is dominant, and there the preferred one (:class:`~nccflow.inference.settings.Choice`).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..losses.photometric import grey255
from ..models.fitting import check_images
from .candidates import Candidate, register_candidate
from .refinement import grey_u8, opencv_threads

__all__ = ["CLASSICAL", "DIS", "Homography", "RLOFCrashError", "classical_applies", "classical_flow", "classical_flows",
           "dis_flow", "fit_homography", "homography_flow", "homography_flows", "rlof_flow"]

# The built-in classical candidates, by the name the estimator's ``classical`` option takes: OpenCV's DIS, and the
# dominant homography of DIS's flow (:func:`homography_flow`).
CLASSICAL = ("dis", "homography")
# OpenCV's DIS refuses smaller frames: both sides at least 8 px and one at least 12 px.
DIS_MIN_SIDES = (8, 12)
# The homography is fitted to about this many flow vectors on a regular grid, inliers within this distance (px);
# ``experiments/homography_candidate.txt`` shows the default's figures on the real samples for 2,000-12,000 points
# and 0.5-2 px.
HOMOGRAPHY_POINTS = 4000
HOMOGRAPHY_THRESHOLD = 1.0
# The homography is a candidate only where it is dominant: its inliers at least this fraction of the points. A
# camera driving forward past walls and cars explains far less on synthetic-driving and KITTI 000000, where one
# plane is wrong on most of the frame, than the Chairs and Sintel samples (``experiments/homography_candidate.txt``).
HOMOGRAPHY_MIN_INLIERS = 0.5


def classical_applies(name: str, h: int, w: int) -> bool:
    """Whether the built-in candidate ``name`` can run on an (h, w) frame (both need DIS:
    :data:`DIS_MIN_SIDES`); the estimator leaves it out of the choice where it cannot."""
    return name in CLASSICAL and min(h, w) >= DIS_MIN_SIDES[0] and max(h, w) >= DIS_MIN_SIDES[1]


def _grey_u8(image: Tensor) -> np.ndarray:
    """(3, H, W) RGB in [0, 1] -> (H, W) uint8 grey (BT.601 luma, as the census uses), rounded."""
    return grey_u8(grey255(image[None].float().cpu()))


def dis_flow(image1: Tensor, image2: Tensor) -> Tensor:
    """OpenCV's Dense Inverse Search with its medium preset (patch 8 px, stride 3, coarse-to-fine from a pyramid,
    its own variational refinement), on the grey images at the input resolution, one pair at a time on the CPU.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].

    Returns:
        (B, 2, H, W) float32 flow in px from image1 to image2, on image1's device; OpenCV runs on torch's thread
        count (:func:`~nccflow.inference.refinement.opencv_threads`).

    Raises:
        ValueError: images that are not a batch of float pairs in [0, 1]
            (:func:`~nccflow.models.fitting.check_images`), or frames smaller than DIS takes
            (:data:`DIS_MIN_SIDES`), in one line.
    """
    import cv2

    check_images(image1, image2, "dis_flow")
    b, _, h, w = image1.shape
    if not classical_applies("dis", h, w):
        raise ValueError(f"dis_flow: DIS needs frames with both sides >= {DIS_MIN_SIDES[0]} px and one >= "
                         f"{DIS_MIN_SIDES[1]} px, got {h}x{w}")
    if b == 0:
        return torch.zeros(0, 2, h, w, device=image1.device)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    with opencv_threads():
        flows = [torch.from_numpy(dis.calc(_grey_u8(x), _grey_u8(y), None)).permute(2, 0, 1)
                 for x, y in zip(image1, image2)]
    return torch.stack(flows).to(image1.device)


class RLOFCrashError(RuntimeError):
    """OpenCV's DenseRLOF crashed (a segmentation fault in its worker process) on a pair; names the pair's size."""


def _bgr_u8(image: Tensor) -> np.ndarray:
    """(3, H, W) RGB in [0, 1] -> (H, W, 3) uint8 BGR, rounded (OpenCV's channel order)."""
    rgb = (image.float().cpu().clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
    return np.ascontiguousarray(rgb[..., ::-1])


def _rlof_calc(first: np.ndarray, second: np.ndarray, threads: int) -> np.ndarray:
    """DenseRLOF with its default parameters on two (H, W, 3) uint8 BGR frames: (H, W, 2) float32 px."""
    import cv2

    cv2.setNumThreads(threads)
    return cv2.optflow.createOptFlow_DenseRLOF().calc(first, second, None)


_RLOF_POOL = None


def _rlof_isolated(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """:func:`_rlof_calc` in a worker process kept between calls; a crash there is an :class:`RLOFCrashError` here
    (and the next call starts a new worker)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    global _RLOF_POOL
    if _RLOF_POOL is None:
        import atexit

        _RLOF_POOL = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        atexit.register(_RLOF_POOL.shutdown)  # before the interpreter tears down what the pool's thread uses
    try:
        return _RLOF_POOL.submit(_rlof_calc, first, second, torch.get_num_threads()).result()
    except BrokenProcessPool as e:
        _RLOF_POOL = None
        raise RLOFCrashError(f"rlof_flow: OpenCV's DenseRLOF crashed on a {first.shape[1]}x{first.shape[0]} pair "
                             "(it does on some frames with large uniform regions)") from e


def rlof_flow(image1: Tensor, image2: Tensor, isolated: bool = False) -> Tensor:
    """OpenCV-contrib's dense robust local optical flow (``cv2.optflow.createOptFlow_DenseRLOF``, its default
    parameters: Senst et al. 2012-2016, sparse RLOF on a grid interpolated by edge-preserving interpolation), on
    the RGB images at the input resolution, one pair at a time on the CPU. A baseline of
    ``experiments/real_motion.py`` and the teacher of the distilled models (:mod:`nccflow.inference.teacher`).

    OpenCV 5.1's DenseRLOF dies with a segmentation fault on some frames with large uniform regions (seen on warped
    frames half black where the warp left the frame): with ``isolated`` it runs in a worker process, so that such a
    crash is an :class:`RLOFCrashError` instead of the end of the caller's process.

    Args:
        image1, image2: (B, 3, H, W) RGB in [0, 1].
        isolated: run OpenCV in a worker process (kept between calls; its start costs about a second).

    Returns:
        (B, 2, H, W) float32 flow in px from image1 to image2, on image1's device; OpenCV runs on torch's thread
        count.

    Raises:
        ValueError: images that are not a batch of float pairs in [0, 1], or frames smaller than DIS takes
            (:data:`DIS_MIN_SIDES`; RLOF's pyramid needs at least as much), in one line.
        ImportError: an OpenCV without the contrib modules (``opencv-contrib-python-headless`` has them).
        RLOFCrashError: with ``isolated``, OpenCV crashed on a pair.
    """
    import cv2

    check_images(image1, image2, "rlof_flow")
    b, _, h, w = image1.shape
    if not classical_applies("dis", h, w):
        raise ValueError(f"rlof_flow: needs frames with both sides >= {DIS_MIN_SIDES[0]} px and one >= "
                         f"{DIS_MIN_SIDES[1]} px, got {h}x{w}")
    if not hasattr(cv2, "optflow"):
        raise ImportError("rlof_flow needs OpenCV's contrib modules: pip install opencv-contrib-python-headless "
                          "(in place of opencv-python-headless; both install cv2)")
    if b == 0:
        return torch.zeros(0, 2, h, w, device=image1.device)
    flows = []
    for x, y in zip(image1, image2):
        first, second = _bgr_u8(x), _bgr_u8(y)
        if isolated:
            flow = _rlof_isolated(first, second)
        else:
            with opencv_threads():
                flow = cv2.optflow.createOptFlow_DenseRLOF().calc(first, second, None)
        flows.append(torch.from_numpy(flow).permute(2, 0, 1))
    return torch.stack(flows).float().to(image1.device)


def fit_homography(flow: Tensor, points: int = HOMOGRAPHY_POINTS,
                   threshold: float = HOMOGRAPHY_THRESHOLD) -> tuple[np.ndarray | None, float]:
    """The RANSAC fit of :func:`homography_flow` for one flow: the 3x3 homography (float64, pixels; None where none
    can be fitted: fewer than 4 grid points, a non-finite flow at one of them) and the fraction of the grid points
    within ``threshold`` px of it (0.0 without a fit).

    Args:
        flow: (2, H, W) px on the CPU. points, threshold: as in :func:`homography_flow`.
    """
    import cv2

    h, w = flow.shape[-2:]
    step = max(1, round((h * w / points) ** 0.5))
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    src = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    dst = src + flow[:, ys, xs].numpy().reshape(2, -1).T
    if len(src) < 4 or not np.isfinite(dst).all():
        return None, 0.0
    matrix, inliers = cv2.findHomography(src, dst, cv2.RANSAC, float(threshold))
    return (matrix, float(inliers.mean())) if matrix is not None else (None, 0.0)


def homography_flows(flow: Tensor, points: int = HOMOGRAPHY_POINTS, threshold: float = HOMOGRAPHY_THRESHOLD,
                     min_inliers: float = HOMOGRAPHY_MIN_INLIERS) -> tuple[Tensor, Tensor]:
    """The flow of the dominant homography of ``flow`` and the pairs where there is one: the 3x3 H that maps the
    most pixels p to p + flow(p) within ``threshold`` px, fitted by RANSAC (OpenCV's ``findHomography``,
    deterministic) to the flow at about ``points`` pixels of a regular grid, then applied to every pixel: H p - p,
    in px.

    A plane seen by a moving camera, or any scene seen by a rotating one, moves by a homography; so does the
    background of a panning shot. Where such a candidate is right it is right everywhere, also on flat surfaces and
    in regions covered in the second frame, where the per-pixel choice has no photometric evidence. It is a
    candidate only where it is dominant (``min_inliers``, :data:`HOMOGRAPHY_MIN_INLIERS`): where the flow is far
    from one homography (a camera driving forward), a plane fitted to part of it is wrong elsewhere, and on flat
    surfaces the choice cannot tell.

    Args:
        flow: (B, 2, H, W) floating px, from image1 to image2 (normally DIS's); not differentiated through.
        points: number of grid points the fit uses, at least 4.
        threshold: RANSAC inlier distance, px, > 0.
        min_inliers: the fraction of the points the homography must explain, in [0, 1].

    Returns:
        (B, 2, H, W) float32 px on ``flow``'s device: the homography's flow, and ``flow`` itself on the pairs
        without a dominant homography (also where none can be fitted: fewer than 4 grid points, a non-finite flow
        at one of them). Pixels that H maps through the line at infinity keep ``flow``; displacements are clipped
        to four times the frame's longer side (they leave the frame either way). And a (B,) bool tensor on
        ``flow``'s device: True on the pairs with a dominant homography.

    Raises:
        ValueError: ``flow`` not a floating (B, 2, H, W) tensor, or an argument out of its range, in one line.
    """
    if not isinstance(flow, Tensor) or flow.ndim != 4 or flow.shape[1] != 2 or not flow.is_floating_point():
        raise ValueError(f"homography_flow: flow must be a floating (B, 2, H, W) tensor, got "
                         f"{tuple(flow.shape) if isinstance(flow, Tensor) else type(flow).__name__}")
    if not (points >= 4 and threshold > 0 and 0 <= min_inliers <= 1):
        raise ValueError(f"homography_flow: need points >= 4, threshold > 0 and min_inliers in [0, 1], got "
                         f"{points}, {threshold}, {min_inliers}")
    b, _, h, w = flow.shape
    if b == 0:
        return torch.zeros(0, 2, h, w, device=flow.device), torch.zeros(0, dtype=torch.bool, device=flow.device)
    x = torch.arange(w, dtype=torch.float32)[None, :]  # (1, W), broadcast against y (H, 1)
    y = torch.arange(h, dtype=torch.float32)[:, None]
    limit = 4.0 * max(h, w)
    out, dominant = [], []
    for f in flow.detach().float().cpu():
        matrix, inliers = fit_homography(f, points, threshold)
        dominant.append(matrix is not None and inliers >= min_inliers)
        if not dominant[-1]:
            out.append(f)
            continue
        m = matrix.tolist()
        z = m[2][0] * x + m[2][1] * y + m[2][2]
        u = (m[0][0] * x + m[0][1] * y + m[0][2]).div_(z).sub_(x)
        v = (m[1][0] * x + m[1][1] * y + m[1][2]).div_(z).sub_(y)
        defined = (z > 0) & torch.isfinite(u) & torch.isfinite(v)
        moved = torch.stack([u.clamp_(-limit, limit), v.clamp_(-limit, limit)])
        out.append(torch.where(defined, moved, f))
    return torch.stack(out).to(flow.device), torch.tensor(dominant, dtype=torch.bool, device=flow.device)


def homography_flow(flow: Tensor, points: int = HOMOGRAPHY_POINTS, threshold: float = HOMOGRAPHY_THRESHOLD,
                    min_inliers: float = HOMOGRAPHY_MIN_INLIERS) -> Tensor:
    """The flow of :func:`homography_flows` alone: (B, 2, H, W) float32 px, the dominant homography's flow, and
    ``flow`` itself on the pairs without one."""
    return homography_flows(flow, points, threshold, min_inliers)[0]


def classical_flows(names, image1: Tensor, image2: Tensor) -> list[Tensor]:
    """The built-in candidates ``names`` (a name or names of :data:`CLASSICAL`) for (B, 3, H, W) pairs in [0, 1]:
    a list of (B, 2, H, W) float32 flows in px, in the order of ``names`` (the homography's where it is not
    dominant: DIS's flow); DIS runs once for both.

    Raises:
        ValueError: a name not in :data:`CLASSICAL`, or the images :func:`dis_flow` refuses.
    """
    names = (names,) if isinstance(names, str) else tuple(names)
    bad = [n for n in names if n not in CLASSICAL]
    if bad:
        raise ValueError(f"classical must name candidates of {list(CLASSICAL)}, got {bad[0]!r}")
    dis = dis_flow(image1, image2).float() if names else None
    return [dis if name == "dis" else homography_flow(dis) for name in names]


def classical_flow(name: str, image1: Tensor, image2: Tensor) -> Tensor:
    """The candidate ``name`` (one of :data:`CLASSICAL`) for (B, 3, H, W) pairs in [0, 1]: (B, 2, H, W) px."""
    return classical_flows([name], image1, image2)[0]


@register_candidate
class DIS(Candidate):
    """OpenCV's DIS flow at the input size (:func:`dis_flow`), a candidate on every pair."""

    name = "dis"
    words = "OpenCV's DIS flow at the input size"
    called = "DIS"

    def applies(self, h: int, w: int) -> bool:
        """DIS's own limit on the frame (:data:`DIS_MIN_SIDES`)."""
        return classical_applies(self.name, h, w)

    def flow(self, image1: Tensor, image2: Tensor, earlier: dict[str, Tensor]) -> tuple[Tensor, None]:
        """:func:`dis_flow` of (B, 3, H, W) pairs in [0, 1]: (B, 2, H, W) float32 px, on every pair."""
        return dis_flow(image1, image2).float(), None


@register_candidate
class Homography(Candidate):
    """The dominant homography of DIS's flow (:func:`homography_flows`): a candidate on the pairs where it is
    dominant, and there the preferred one."""

    name = "homography"
    words = "the dominant homography of DIS's flow (RANSAC)"
    called = "the homography"
    requires = ("dis",)
    requires_why = "is fitted to DIS's flow and offered only where that flow has a dominant homography"
    preferred = True

    def applies(self, h: int, w: int) -> bool:
        """Where DIS runs (:data:`DIS_MIN_SIDES`)."""
        return classical_applies(self.name, h, w)

    def flow(self, image1: Tensor, image2: Tensor, earlier: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The homography of ``earlier["dis"]`` ((B, 2, H, W) px) and the (B,) bool of the pairs it dominates."""
        return homography_flows(earlier["dis"])
